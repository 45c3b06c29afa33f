"""
The --start / --end window of kc_bag import, calibrate and process, and the frame window
itself (`kc_ros.io.mocap_trial.FrameWindow`).
"""

import numpy as np
import pytest
import yaml

from kc_ros.bag import main
from kc_ros.core.calibration import calibrate
from kc_ros.core.errors import ParamError
from kc_ros.core.model import save_model
from kc_ros.io.bagio import BagReader, BagWriter
from kc_ros.io.mocap_files import read_mocap
from kc_ros.io.mocap_trial import FrameWindow, relative_ns
from kc_ros.studies.synthetic import chain_model_dict
from test_bag import cloud_array, decoded, raw_messages, run, stamp_ns
from test_calibrate_window import walk_trial
from test_calibration import write_bag

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')


@pytest.fixture(scope='module')
def trial():
    return walk_trial()


# ------------------------------------------------------------- kc_bag import

def write_trc(path, names, metres, rate):
    """A minimal TRC file in mm (the layout OpenSim writes)."""
    n, m, _ = metres.shape
    lines = [f'PathFileType\t4\t(X/Y/Z)\t{path.name}',
             'DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t'
             'OrigDataStartFrame\tOrigNumFrames',
             f'{rate:.2f}\t{rate:.2f}\t{n}\t{m}\tmm\t{rate:.2f}\t1\t{n}',
             'Frame#\tTime\t' + '\t\t\t'.join(names) + '\t\t\t',
             '\t\t' + '\t'.join(f'{a}{j + 1}' for j in range(m) for a in 'XYZ') + '\t', '']
    for k in range(n):
        values = ['' if np.isnan(v) else f'{v * 1e3:.6f}' for v in metres[k].ravel()]
        lines.append('\t'.join([str(k + 1), f'{k / rate:.6f}'] + values) + '\t')
    path.write_text('\n'.join(lines) + '\n')
    return path


@pytest.mark.parametrize('start, end, frames', [('0.5', '1.25', range(50, 125)),
                                                ('frame:7', None, range(7, 200)),
                                                (None, 'frame:3', range(3)),
                                                ('frame:199', '1.995', range(199, 200))])
def test_import_a_window(trial, tmp_path, capsys, start, end, frames):
    model, _, markers, _ = trial
    src = write_trc(tmp_path / 'walk.trc', model.marker_names, markers[400:600], 100.0)
    out = tmp_path / 'walk.mcap'
    argv = ['import', src, out] + (['--start', start] if start else []) \
        + (['--end', end] if end else [])
    code, text, err = run(capsys, *argv)
    assert code == 0, err
    assert f'{len(frames)} frames (' in text
    file = read_mocap(src)
    msgs = decoded(out)['/markers']
    assert len(msgs) == len(frames)
    for k, (msg, log, _) in zip(frames, msgs):
        assert stamp_ns(msg) == log == round(file.t[k] * 1e9)     # the file's times
        np.testing.assert_array_equal(cloud_array(msg), file.markers[k])


BAD_WINDOWS = [(['--start', 'abc'], "--start 'abc': expected seconds"),
               (['--end', 'frame:-1'], "--end 'frame:-1': frame:N needs"),
               (['--start', '-1'], "--start '-1': seconds from the first frame must be"),
               (['--start', 'nan'], "--start 'nan'"),
               (['--start', '1.5', '--end', '1.5'], '--end 1.5 is not after --start 1.5'),
               (['--start', 'frame:20', '--end', 'frame:10'], 'is not after --start frame:20'),
               (['--start', '1.0', '--end', 'frame:50'], 'the window holds no frame'),
               (['--start', '9'], '--start 9 is beyond the trial (it lasts 2.01 s'),
               (['--end', '2.02'], '--end 2.02 is beyond the trial (it lasts 2.01 s'),
               (['--start', 'frame:201'], '--start frame:201 is beyond the trial (it has 201 '
                                          'frames, the last is frame:200')]


@pytest.mark.parametrize('verb', ['import', 'calibrate', 'process'])
@pytest.mark.parametrize('window, message', BAD_WINDOWS)
def test_bad_windows_are_refused_naming_the_option(tmp_path, capsys, verb, window, message):
    model, exact, _, _ = walk_trial()
    path = tmp_path / 'chain.yaml'
    path.write_text(yaml.safe_dump(chain_model_dict(n_bodies=3)))
    if verb == 'process':                   # process needs a calibrated model
        save_model(calibrate(model, exact[:201])[0], path)
    out = tmp_path / ('out.yaml' if verb == 'calibrate' else 'out.mcap')
    if verb == 'import':
        argv = ['import', write_trc(tmp_path / 'in.trc', model.marker_names, exact[:201],
                                    100.0), out]
    else:
        write_bag(tmp_path / 'in.mcap', exact[:201], list(model.marker_names), rate=100.0)
        argv = ([verb, tmp_path / 'in.mcap', out, '--model', path] if verb == 'process'
                else [verb, tmp_path / 'in.mcap', '--model', path, '-o', out])
    code, _, err = run(capsys, *(argv + window))
    assert code == 2, err
    assert err.startswith(f'kc_bag {verb}: error: ') and message in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


# ------------------------------------------------------------- kc_bag process

def cut_bag(src, dst, first, stop, topic='/markers'):
    """Copy the input frames [first, stop) and the other messages logged among them."""
    reader = BagReader(src)
    items = list(reader.messages(decode=False))
    logs = [log for t, _, log, _ in items if t == topic]
    lo, hi = logs[first], logs[stop] if stop < len(logs) else np.inf
    with BagWriter(dst) as writer:
        for t in reader.topics():
            writer.add_channel(t, reader.channel_info(t))
        k = 0
        for t, data, log, pub in items:
            keep = first <= k < stop if t == topic else lo <= log < hi
            k += t == topic
            if keep:
                writer.write_serialized(t, data, log, pub)


@pytest.fixture(scope='module')
def fourbar(tmp_path_factory):
    raw = tmp_path_factory.mktemp('fourbar') / 'raw.mcap'
    assert main(['fourbar', str(raw), '--noise', 'gaussian', '--seed', '5']) == 0
    return raw


@pytest.mark.parametrize('start, end, first, stop', [('0.5', 'frame:150', 50, 150),
                                                     ('frame:120', None, 120, 201),
                                                     (None, '0.3', 0, 30)])
@pytest.mark.parametrize('extra', [[], ['-p', 'smoother.lag_frames:=5']])
def test_process_a_window_equals_process_of_the_window_cut_out(fourbar, tmp_path, capsys,
                                                               start, end, first, stop,
                                                               extra):
    window = tmp_path / 'window.mcap'
    argv = ['process', fourbar, window, *extra] + (['--start', start] if start else []) \
        + (['--end', end] if end else [])
    code, text, err = run(capsys, *argv)
    assert code == 0, err
    assert f'{stop - first} frames in (/markers)' in text
    assert f'frames {first}-{stop - 1} ({first / 100:.3f}-{(stop - 1) / 100:.3f} s' in text
    cut, cut_out = tmp_path / 'cut.mcap', tmp_path / 'cut_out.mcap'
    cut_bag(fourbar, cut, first, stop)
    assert run(capsys, 'process', cut, cut_out, *extra)[0] == 0
    got, want = raw_messages(window), raw_messages(cut_out)
    assert set(got) == set(want)
    for topic in want:
        if topic == '/diagnostics':       # they hold wall-clock timings: count and times
            assert [m[1:] for m in got[topic]] == [m[1:] for m in want[topic]]
        else:
            assert got[topic] == want[topic], topic
    # the frames are those of the window, with their own stamps; the truth goes along
    source = decoded(fourbar, ['/markers'])['/markers']
    frames = decoded(window)
    assert [stamp_ns(m) for m, _, _ in frames['/markers']] == \
        [stamp_ns(m) for m, _, _ in source[first:stop]]
    assert len(frames['/truth/coordinates']) == stop - first
    assert len(frames['/consistent/coordinates']) == stop - first


# ------------------------------------------------------------- the frame window

def test_frame_window_streams_other_topics_with_their_frames():
    """Other topics logged at a frame's time, before or after it, belong to that frame."""
    items = []
    for k in range(6):
        log = k * 10
        items += [('/a', f'a{k}', log, log), ('/m', f'm{k}', log, log),
                  ('/b', f'b{k}', log + 5, log + 5)]
    window = FrameWindow('frame:2', '0.000000040')
    kept = [data for _, data, _, _ in window.messages(iter(items), '/m')]
    assert kept == ['a2', 'm2', 'b2', 'a3', 'm3', 'b3']
    assert window.used == (2, 3, 20, 30)
    whole = FrameWindow()
    assert list(whole.messages(iter(items), '/m')) == items and whole.report() == ''
    with pytest.raises(ParamError, match='--end frame:7 is beyond the trial'):
        list(FrameWindow(None, 'frame:7').messages(iter(items), '/m'))
    assert [d for _, d, _, _ in FrameWindow('frame:5').messages(iter(items), '/m')] \
        == ['a5', 'm5', 'b5']


def test_relative_ns_matches_the_import_stamps():
    t = 3.2 + np.arange(1000) / 250.0
    rel = relative_ns(t)
    assert rel[0] == 0 and rel[250] == 10**9
    keep = FrameWindow('1', '2').indices(rel)
    assert (keep[0], keep[-1]) == (250, 499)
