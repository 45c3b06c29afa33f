"""
Every output is written atomically: a random temporary beside it, fsync, os.replace.

For each output of the tools (bags of `process`, `fourbar`, `import`; the model file of
`calibrate`; the figure of `plot`): a symlink planted at the temporary name that earlier
releases used, or at the random name itself, is never written through; a symlink at the
target is replaced, its file left alone; a full disk (ENOSPC injected into the writes)
leaves the existing output as it was and no temporary behind. Then the helper itself
(`kc_ros.core.atomic`): mode, fsync order, stale temporaries.
"""

import builtins
import errno
import io
import os
from pathlib import Path
import signal
import stat
import subprocess
import sys
import tempfile
import time
from types import SimpleNamespace

import numpy as np
import pytest
from std_msgs.msg import Header
import yaml

from kc_ros.bag import main
from kc_ros.core import atomic
from kc_ros.core.atomic import AtomicFile, PARTIAL_SUFFIX, remove_stale, write_text
from kc_ros.core.errors import ModelError
from kc_ros.core.model import load_model, model_from_dict, save_model
from kc_ros.io.bagio import BagReader, BagWriter
from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
from kc_ros.studies.synthetic import chain_model_dict, chain_motion

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / 'config' / 'kc_node.yaml'
PNG_MAGIC = b'\x89PNG\r\n\x1a\n'


def write_trc(path, names, frames_mm, rate=100.0):
    """A small TRC file (OpenSim's layout), positions in mm."""
    n_frames, n_markers, _ = frames_mm.shape
    lines = [f'PathFileType\t4\t(X/Y/Z)\t{path.name}',
             'DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t'
             'OrigDataStartFrame\tOrigNumFrames',
             f'{rate:.2f}\t{rate:.2f}\t{n_frames}\t{n_markers}\tmm\t{rate:.2f}\t1\t{n_frames}',
             'Frame#\tTime\t' + '\t\t\t'.join(names) + '\t\t\t',
             '\t\t' + '\t'.join(f'{a}{j + 1}' for j in range(n_markers) for a in 'XYZ') + '\t',
             '']
    for i in range(n_frames):
        values = '\t'.join(f'{v:.6f}' for v in frames_mm[i].ravel())
        lines.append(f'{i + 1}\t{i / rate:.6f}\t{values}\t')
    path.write_text('\n'.join(lines) + '\n')
    return path


@pytest.fixture(scope='module')
def inputs(tmp_path_factory):
    """The inputs of every verb that writes a file."""
    d = tmp_path_factory.mktemp('inputs')
    fourbar, processed = d / 'fourbar.mcap', d / 'processed.mcap'
    assert main(['fourbar', str(fourbar), '--noise', 'gaussian', '--duration', '0.5']) == 0
    assert main(['process', str(fourbar), str(processed), '--params', str(PARAMS)]) == 0
    rng = np.random.default_rng(11)
    trc = write_trc(d / 'trial.trc', ['A', 'B', 'C'], rng.uniform(-500, 500, (20, 3, 3)))
    chain = chain_model_dict(n_bodies=2)
    chain_file = d / 'chain.yaml'
    chain_file.write_text(yaml.safe_dump(chain))
    markers, _ = chain_motion(np.arange(0.0, 0.5, 0.01), n_bodies=2)
    static = d / 'static.mcap'
    with BagWriter(static) as w:
        w.add_topic('/markers', 'sensor_msgs/msg/PointCloud2', metadata={
            'kc_ros.marker_names': ','.join(model_from_dict(chain).marker_names)})
        for k, frame in enumerate(markers):
            ns = k * 10_000_000
            w.write('/markers', cloud_from_points(frame, Header(stamp=stamp_from_ns(ns))), ns)
    return SimpleNamespace(fourbar=fourbar, processed=processed, trc=trc, chain=chain_file,
                           static=static)


# verb -> (output name, argv from the inputs and the output, check of a written output)
def _bag_ok(path):
    return BagReader(path).summary()['complete'] and BagReader(path).summary()['message_count']


VERBS = {
    'process': ('out.mcap', lambda i, o: ['process', i.fourbar, o, '--params', PARAMS,
                                          '--force'], _bag_ok),
    'fourbar': ('out.mcap', lambda i, o: ['fourbar', o, '--noise', 'none', '--duration',
                                          '0.2', '--force'], _bag_ok),
    'import': ('out.mcap', lambda i, o: ['import', i.trc, o, '--force'], _bag_ok),
    'calibrate': ('out.yaml', lambda i, o: ['calibrate', i.static, '--model', i.chain, '-o',
                                            o, '--force'],
                  lambda p: not load_model(p).needs_calibration),
    'plot': ('out.png', lambda i, o: ['plot', i.processed, '--coordinates', 'P1.x', '-o', o,
                                      '--params', PARAMS],
             lambda p: p.read_bytes()[:8] == PNG_MAGIC),
}


def run_verb(verb, inputs, out):
    argv = VERBS[verb][1](inputs, out)
    return main([str(a) for a in argv])


def temporaries(directory):
    """Names in `directory` that are temporaries of an output (this or earlier releases)."""
    return sorted(p.name for p in Path(directory).iterdir()
                  if p.name.endswith(PARTIAL_SUFFIX) or p.name.endswith('.partial'))


@pytest.mark.parametrize('verb', VERBS)
def test_symlink_at_the_old_predictable_name_is_not_followed(verb, inputs, tmp_path):
    name, _, ok = VERBS[verb]
    out, victim = tmp_path / name, tmp_path / 'victim.txt'
    victim.write_text('precious')
    out.write_text('old output')
    (tmp_path / f'.{name}.{os.getpid()}.partial').symlink_to(victim)
    assert run_verb(verb, inputs, out) == 0
    assert victim.read_text() == 'precious'
    assert ok(out) and not out.is_symlink()
    assert temporaries(tmp_path) == []   # the planted name was ours (this pid), unused


@pytest.mark.parametrize('verb', VERBS)
def test_symlink_at_the_random_name_is_not_followed(verb, inputs, tmp_path, monkeypatch):
    """mkstemp's O_EXCL: the planted name is skipped, the file made under the next one."""
    name, _, ok = VERBS[verb]
    out, victim = tmp_path / name, tmp_path / 'victim.txt'
    victim.write_text('precious')
    planted = tmp_path / f'.{name}.{os.getpid()}.planted{PARTIAL_SUFFIX}'
    planted.symlink_to(victim)
    monkeypatch.setattr(tempfile, '_get_candidate_names',
                        lambda: iter(['planted', 'fresh1', 'fresh2', 'fresh3']))
    monkeypatch.setattr(atomic, 'remove_stale', lambda path: [])  # leave the plant there
    assert run_verb(verb, inputs, out) == 0
    assert victim.read_text() == 'precious' and planted.is_symlink()
    assert ok(out)


@pytest.mark.parametrize('verb', VERBS)
def test_symlink_at_the_target_is_replaced_not_written_through(verb, inputs, tmp_path):
    name, _, ok = VERBS[verb]
    out, victim = tmp_path / name, tmp_path / 'victim.txt'
    victim.write_text('precious')
    out.symlink_to(victim)
    assert run_verb(verb, inputs, out) == 0
    assert victim.read_text() == 'precious'
    assert not out.is_symlink() and ok(out)


class _FullDisk:
    """A file whose writes fail with ENOSPC once `budget` bytes (or characters) went in."""

    def __init__(self, f, budget):
        self._f, self._left = f, budget

    def write(self, data):
        if len(data) > self._left:
            self._f.write(data[:self._left])
            self._left = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._left -= len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()
        return False


@pytest.fixture
def full_disk(tmp_path, monkeypatch):
    """Call with a byte budget: files opened for writing in tmp_path then run out of space."""
    real_open, root = io.open, os.path.realpath(tmp_path)

    def inside(file):
        where = f'/proc/self/fd/{file}' if isinstance(file, int) else file
        try:
            where = os.path.realpath(where)
        except (OSError, TypeError):
            return False
        return where.startswith(root + os.sep)

    def enable(budget):
        def fake_open(file, mode='r', *args, **kwargs):
            f = real_open(file, mode, *args, **kwargs)
            if any(c in mode for c in 'wax+') and inside(file):
                return _FullDisk(f, budget)
            return f
        monkeypatch.setattr(io, 'open', fake_open)
        monkeypatch.setattr(builtins, 'open', fake_open)
    return enable


@pytest.mark.parametrize('verb', VERBS)
def test_full_disk_leaves_the_existing_output_intact(verb, inputs, tmp_path, full_disk,
                                                     capsys):
    name, _, ok = VERBS[verb]
    out = tmp_path / name
    assert run_verb(verb, inputs, out) == 0
    before = out.read_bytes()
    full_disk(100)
    assert run_verb(verb, inputs, out) == 2
    err = capsys.readouterr().err
    assert str(out) in err and os.strerror(errno.ENOSPC) in err
    assert out.read_bytes() == before and ok(out)
    assert temporaries(tmp_path) == []


def test_save_model_on_a_full_disk_raises_and_keeps_the_file(tmp_path, full_disk, inputs):
    model = load_model(inputs.chain)
    path = tmp_path / 'model.yaml'
    path.write_text('name: kept\n')
    full_disk(10)
    with pytest.raises(ModelError, match=r'model\.yaml: cannot write: No space left'):
        save_model(model, path)
    assert path.read_text() == 'name: kept\n' and temporaries(tmp_path) == []


def test_fsync_failure_keeps_the_target(tmp_path, monkeypatch):
    """fsync can report ENOSPC (delayed allocation, NFS): nothing is replaced."""
    path = tmp_path / 'out.txt'
    path.write_text('old')

    def failing(fd):
        raise OSError(errno.ENOSPC, 'No space left on device')
    monkeypatch.setattr(os, 'fsync', failing)
    with pytest.raises(OSError, match='No space'):
        write_text(path, 'new')
    assert path.read_text() == 'old' and temporaries(tmp_path) == []


def test_fsync_of_file_then_rename_then_fsync_of_directory(tmp_path, monkeypatch):
    calls, real_fsync, real_replace = [], os.fsync, os.replace

    def fsync(fd):
        calls.append(('fsync', stat.S_ISDIR(os.fstat(fd).st_mode)))
        real_fsync(fd)

    def replace(src, dst):
        calls.append(('replace', Path(src).read_text()))
        real_replace(src, dst)
    monkeypatch.setattr(os, 'fsync', fsync)
    monkeypatch.setattr(os, 'replace', replace)
    write_text(tmp_path / 'a.txt', 'data')
    # the data is on disk before the rename makes it visible; then the rename itself
    assert calls == [('fsync', False), ('replace', 'data'), ('fsync', True)]


def test_new_file_has_the_mode_of_a_plain_open(tmp_path):
    mask = os.umask(0o027)
    try:
        write_text(tmp_path / 'a.txt', 'x')
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / 'a.txt').stat().st_mode) == 0o640


def test_exception_inside_discards_and_overwrite_false_refuses(tmp_path):
    path = tmp_path / 'a.txt'
    path.write_text('old')
    with pytest.raises(RuntimeError):
        with AtomicFile(path, 'w') as out:
            out.file.write('half')
            raise RuntimeError('stop')
    assert path.read_text() == 'old' and temporaries(tmp_path) == []
    with pytest.raises(FileExistsError):
        AtomicFile(path, 'w', overwrite=False)
    dangling = tmp_path / 'dangling'
    dangling.symlink_to(tmp_path / 'nowhere')
    with pytest.raises(FileExistsError):
        AtomicFile(dangling, 'w', overwrite=False)
    assert temporaries(tmp_path) == []


def _dead_pid():
    child = subprocess.Popen([sys.executable, '-c', 'pass'])
    child.wait()
    return child.pid


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path):
    dead, alive = _dead_pid(), os.getppid()
    stale = [f'.out.mcap.{dead}.abc_12{PARTIAL_SUFFIX}', f'.out.mcap.{dead}.partial']
    kept = [f'.out.mcap.{alive}.xyz99{PARTIAL_SUFFIX}',     # a live writer of the same file
            f'.other.mcap.{dead}.abc12{PARTIAL_SUFFIX}',    # another target's
            f'.out.mcap.{dead}.abc12.kc-partialx', 'out.mcap.old']
    for name in stale + kept:
        (tmp_path / name).write_text('x')
    with AtomicFile(tmp_path / 'out.mcap') as out:
        out.file.write(b'new')
        mine = out.tmp.name
        assert remove_stale(tmp_path / 'out.mcap') == []   # its own open temporary stays
        assert (tmp_path / mine).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(kept + ['out.mcap'])


def test_a_signal_is_held_while_a_temporary_is_created_or_removed():
    with atomic.interrupt_on_signals():
        with pytest.raises(atomic.Interrupted) as caught:
            with atomic._held():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)   # the handler has run: the signal waits for the step
                done = True
        assert done and caught.value.signum == signal.SIGTERM
        os.kill(os.getpid(), signal.SIGHUP)   # after the first one: ignored during clean-up
        time.sleep(0.05)


def test_an_ignored_signal_stays_ignored():
    old = signal.signal(signal.SIGHUP, signal.SIG_IGN)   # as under nohup
    try:
        with atomic.interrupt_on_signals():
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGHUP)
            time.sleep(0.05)
            with pytest.raises(atomic.Interrupted):
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1)
    finally:
        signal.signal(signal.SIGHUP, old)


def test_a_signal_while_the_temporary_is_created_leaves_none(tmp_path, monkeypatch):
    real = tempfile.mkstemp

    def mkstemp_then_signal(*args, **kwargs):
        made = real(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        return made
    monkeypatch.setattr(tempfile, 'mkstemp', mkstemp_then_signal)
    with atomic.interrupt_on_signals():
        with pytest.raises(atomic.Interrupted):
            AtomicFile(tmp_path / 'out.mcap')
    assert temporaries(tmp_path) == [] and not (tmp_path / 'out.mcap').exists()
