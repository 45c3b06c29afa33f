"""
``kc_bag process IN... -o DIR``: several trials, serial, in a process pool and on a dask
LocalCluster, give the same output files as one run per trial.
"""

import numpy as np
import pytest

from kc_ros.bag.batch import expand_inputs, run_batch
from kc_ros.bag.cli import main
from kc_ros.core.errors import BagError
from kc_ros.io.bagio import BagReader


@pytest.fixture(scope='module')
def trials(tmp_path_factory):
    folder = tmp_path_factory.mktemp('trials')
    for seed in (1, 2, 3):
        assert main(['fourbar', str(folder / f'fb{seed}.mcap'), '--noise', 'gaussian',
                     '--seed', str(seed), '--duration', '0.5']) == 0
    return folder


def outputs(path):
    """Every output message of a processed bag: (topic, log time, raw bytes)."""
    return [(topic, log, bytes(data)) for topic, data, log, _
            in BagReader(path).messages(decode=False) if topic.startswith('/consistent')]


def single_runs(trials, folder):
    folder.mkdir()
    for bag in sorted(trials.glob('*.mcap')):
        assert main(['process', str(bag), str(folder / bag.name), '--no-progress']) == 0
    return folder


def test_serial_and_pool_equal_one_run_per_trial(trials, tmp_path, capsys):
    ref = single_runs(trials, tmp_path / 'single')
    assert main(['process', str(trials), '-o', str(tmp_path / 'serial')]) == 0
    assert main(['process', str(trials / '*.mcap'), '-o', str(tmp_path / 'pool'),
                 '--jobs', '2']) == 0
    assert main(['process', str(trials), '-o', str(tmp_path / 'views'), '--views',
                 '--jobs', '2']) == 0
    table = capsys.readouterr().out
    assert '3 of 3 trials processed' in table
    for bag in sorted(trials.glob('*.mcap')):
        expected = outputs(ref / bag.name)
        assert len(expected) > 0
        assert outputs(tmp_path / 'serial' / bag.name) == expected
        assert outputs(tmp_path / 'pool' / bag.name) == expected
        with_views = outputs(tmp_path / 'views' / bag.name)
        assert [m for m in with_views if 'skeleton' in m[0]]        # written with --views
        assert [m for m in with_views if m[0] in {t for t, _, _ in expected}] == expected


def test_local_cluster_gives_the_same_files(trials, tmp_path):
    pytest.importorskip('dask.distributed', reason='the optional extra kc_ros[cluster]')
    ref = single_runs(trials, tmp_path / 'single')
    inputs = expand_inputs([str(trials)])
    got = run_batch(inputs, tmp_path / 'dask', {}, jobs=2, scheduler='local')
    assert all(o.ok for o in got), [o.error for o in got]
    for bag in inputs:
        assert outputs(tmp_path / 'dask' / bag.name) == outputs(ref / bag.name)


def test_a_failing_trial_is_reported_and_the_others_go_on(trials, tmp_path, capsys):
    bad = tmp_path / 'in'
    bad.mkdir()
    (bad / 'broken.mcap').write_bytes(b'\x89MCAP0\r\n' + bytes(100))
    (bad / 'good.mcap').write_bytes((trials / 'fb1.mcap').read_bytes())
    assert main(['process', str(bad), '-o', str(tmp_path / 'out')]) == 1
    captured = capsys.readouterr()
    assert 'broken.mcap: FAILED' in captured.err
    assert '1 of 2 trials processed' in captured.out
    assert (tmp_path / 'out' / 'good.mcap').is_file()
    assert not (tmp_path / 'out' / 'broken.mcap').exists()


def test_inputs_are_expanded_and_checked(trials, tmp_path):
    both = expand_inputs([str(trials / 'fb1.mcap'), str(trials)])
    assert [p.name for p in both] == ['fb1.mcap', 'fb2.mcap', 'fb3.mcap']   # no duplicate
    other = tmp_path / 'other'
    other.mkdir()
    (other / 'fb1.mcap').write_bytes(b'')
    with pytest.raises(BagError, match='both be written as fb1.mcap'):
        expand_inputs([str(trials), str(other)])
    with pytest.raises(BagError, match='matches no file'):
        expand_inputs([str(tmp_path / 'none*.mcap')])
    with pytest.raises(BagError, match='no .mcap file'):
        expand_inputs([str(tmp_path / 'other' / '..' / 'other' / '..')])


def test_usage_errors(trials, tmp_path, capsys):
    assert main(['process', str(trials / 'fb1.mcap')]) == 2
    assert main(['process', str(trials / 'fb1.mcap'), str(tmp_path / 'o.mcap'),
                 '--jobs', '2']) == 2
    assert main(['process', str(trials), '-o', str(tmp_path / 'o'), '--jobs', '0']) == 2
    assert 'give IN OUT' in capsys.readouterr().err


def test_outputs_hold_the_trials(trials, tmp_path):
    got = run_batch(expand_inputs([str(trials)]), tmp_path / 'o', {}, jobs=1)
    assert [o.frames_in for o in got] == [o.frames_out for o in got]
    assert np.all([o.frames_in > 0 for o in got])
