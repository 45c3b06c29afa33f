"""
Calibration from real trials: a minimum number of frames per body or link instead of a
fraction of all frames, the summary of what calibrated each part, and the window of
kc_bag calibrate (the window of import and process: test_window.py).
"""

import re
import warnings

import numpy as np
import pytest
import yaml

from kc_ros import load_model
from kc_ros.core.calibration import calibrate
from kc_ros.core.errors import ModelError
from kc_ros.core.model import model_from_dict, point_table
from kc_ros.io.mocap_files import read_mocap
from kc_ros.studies.synthetic import chain_model_dict, chain_motion, chain_trial
from test_bag import run
from test_calibration import DATA, ROOT, write_bag

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

RATE, N = 250.0, 1250                 # a 5 s trial at 250 Hz
VISIBLE = slice(400, 900)             # the subject in view 40 % of the trial
WHOLE_BODY2 = 10                      # frames that see body2 whole
C3D = DATA / 'c3dorg_Sample01_Eb015pr.c3d'
CLUSTERS = ROOT / 'config' / 'c3d_sample01_clusters.yaml'


def walk_trial(noise=1e-3):
    """
    The 3-body chain at 250 Hz, in view 40 % of the time, with some bodies hidden.

    Outside frames 400-899 nothing is seen. Inside, B0M3 is hidden in 150 random frames
    (body0 whole in 350); body2 loses one of B2M0, B2M1, B2M2 in turn in every frame but
    the last 10, so it is seen whole in 10 frames while each of its distances is seen
    in about a third of the window.

    Returns
    -------
    model, exact markers, noisy markers with the gaps, the mask of seen samples

    """
    model = model_from_dict(chain_model_dict(n_bodies=3), '<chain3>')
    t, noisy = chain_trial(duration=N / RATE, rate=RATE, noise=noise, n_bodies=3)
    exact, _ = chain_motion(t, n_bodies=3)
    seen = np.zeros(noisy.shape[:2], bool)
    seen[VISIBLE] = True
    rng = np.random.default_rng(12)
    b0m3 = model.marker_names.index('B0M3')
    seen[rng.choice(np.arange(400, 900), 150, replace=False), b0m3] = False
    for k in range(400, 900 - WHOLE_BODY2):
        seen[k, model.marker_names.index(f'B2M{k % 3}')] = False
    markers = np.where(seen[..., None], noisy, np.nan)
    return model, exact, markers, seen


def truth(model, exact):
    """Exact distances of every pair, and the exact point table of the first frame."""
    P = point_table(model, exact[:1])[0]
    return np.linalg.norm(P[model.pairs[:, 0]] - P[model.pairs[:, 1]], axis=1), P


def points_seen(model, seen):
    """Point name -> frames that see it: a marker's mask, a joint centre (the mean of its
    parent's five markers) where all five are seen."""
    out = {n: seen[:, k] for k, n in enumerate(model.marker_names)}
    for k in range(1, 3):
        out[f'J{k}'] = np.all([out[f'B{k - 1}M{m}'] for m in range(5)], axis=0)
    return out


@pytest.fixture(scope='module')
def trial():
    return walk_trial()


@pytest.fixture(scope='module')
def chain_files(trial, tmp_path_factory):
    """The chain model file and the trial as a bag (marker names in the metadata)."""
    folder = tmp_path_factory.mktemp('walk')
    model, _, markers, _ = trial
    path = folder / 'chain.yaml'
    path.write_text(yaml.safe_dump(chain_model_dict(n_bodies=3)))
    write_bag(folder / 'walk.mcap', markers, list(model.marker_names), rate=RATE)
    return path, folder / 'walk.mcap'


# ------------------------------------------------------------- the core calibration

def test_calibration_of_a_trial_in_view_40_percent_recovers_the_truth(trial):
    model, exact, markers, seen = trial
    true, P = truth(model, exact)
    calibrated, spread, usage = calibrate(model, markers, return_usage=True)
    # noise 1 mm: medians over >= 160 frames are within a few tenths of a millimetre
    err = np.abs(calibrated.lengths - true)
    assert err.max() < 0.6e-3, err.max()        # 0.31 mm measured
    assert np.median(err) < 0.2e-3
    # the frames each part used, from the masks themselves
    visible = points_seen(model, seen)
    whole = {b: int(np.all([visible[n] for n in pts], axis=0).sum())
             for b, pts in model.bodies.items()}
    assert usage.bodies == whole and whole['body2'] == WHOLE_BODY2
    assert usage.n_frames == N and usage.min_frames == 20
    assert set(usage.shapes) == {'body0', 'body1'} == set(calibrated.shapes)
    assert {src for src, _ in usage.distances.values()} == {'body2'}
    for (a, b), (_, n) in usage.distances.items():
        assert n == (visible[a] & visible[b]).sum() and n >= 20
    # the shapes found are the true rigid shapes (their distance matrices)
    names = model.point_names
    for body in usage.shapes:
        members = model.bodies[body]
        X = P[[names.index(n) for n in members]]
        D = np.linalg.norm(X[:, None] - X[None], axis=2)
        S = calibrated.shapes[body]
        np.testing.assert_allclose(np.linalg.norm(S[:, None] - S[None], axis=2), D,
                                   atol=0.5e-3)
    # frames that see nothing change nothing: the same as calibrating the window alone
    alone, alone_spread = calibrate(model, markers[VISIBLE])
    np.testing.assert_array_equal(calibrated.lengths, alone.lengths)
    np.testing.assert_array_equal(spread, alone_spread)


def test_the_old_fraction_rule_refused_that_trial_and_still_works(trial):
    model, _, markers, _ = trial
    with pytest.warns(DeprecationWarning, match='min_fraction'):
        with pytest.raises(ModelError, match=r'seen in \d+ of 1250 frames .* minimum of 625'):
            calibrate(model, markers, min_fraction=0.5)
    with pytest.warns(DeprecationWarning):
        old, _ = calibrate(model, markers[VISIBLE], min_fraction=0.2)
    np.testing.assert_array_equal(old.lengths, calibrate(model, markers[VISIBLE],
                                                         min_frames=100)[0].lengths)
    with pytest.raises(ModelError, match='not both'):
        calibrate(model, markers, min_frames=5, min_fraction=0.5)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ModelError, match='min_frames must be a whole number'):
            calibrate(model, markers, min_frames=bad)


def test_a_body_has_a_shape_from_exactly_min_frames_frames(trial):
    model, _, markers, _ = trial
    _, _, at = calibrate(model, markers, min_frames=WHOLE_BODY2, return_usage=True)
    _, _, above = calibrate(model, markers, min_frames=WHOLE_BODY2 + 1, return_usage=True)
    assert 'body2' in at.shapes and not at.distances
    assert 'body2' not in above.shapes and above.distances


def test_short_calibrations_keep_the_half_of_the_frames_rule():
    """calibration.frames of a stream (often 10-30 frames) needs half its frames, as before."""
    model, exact, _, _ = walk_trial()
    markers = exact[:10].copy()
    markers[:5, 0] = np.nan                               # B0M0 seen in 5 of 10 frames
    calibrated, _, usage = calibrate(model, markers, return_usage=True)
    assert usage.min_frames == 5 and 'body0' in usage.shapes
    markers[5, 0] = np.nan                                # 4 of 10: refused
    with pytest.raises(ModelError, match=re.escape(
            'both points seen in 4 of 10 frames (of body body0, seen whole in 4 frames), '
            'fewer than the minimum of 5')):
        calibrate(model, markers)


# ------------------------------------------------------------- kc_bag calibrate

def test_calibrate_refuses_a_part_seen_in_fewer_than_min_frames(chain_files, capsys, tmp_path):
    path, bag = chain_files
    out = tmp_path / 'out.yaml'
    code, _, err = run(capsys, 'calibrate', bag, '--model', path, '-o', out,
                       '--min-frames', 400)
    assert code == 2 and not out.exists()
    assert re.search(r'cannot calibrate the distance B0M\d-(B0M\d|J1): both points seen in 350 '
                     r'of 1250 frames \(of body body0, seen whole in 350 frames\), fewer '
                     r'than the minimum of 400 .*--min-frames', err), err
    code, _, err = run(capsys, 'calibrate', bag, '--model', path, '-o', out,
                       '--frames', 100, '--min-frames', 101)
    assert code == 2 and '--min-frames 101 is more than the 100 frames used' in err
    code, _, err = run(capsys, 'calibrate', bag, '--model', path, '-o', out,
                       '--min-frames', 0)
    assert code == 2 and '--min-frames 0' in err


def test_calibrate_summary_says_what_calibrated_each_part(trial, chain_files, capsys,
                                                          tmp_path):
    model, exact, markers, _ = trial
    path, bag = chain_files
    out = tmp_path / 'out.yaml'
    code, text, err = run(capsys, 'calibrate', bag, '--model', path, '-o', out)
    assert code == 0, err
    assert 'calibrated on 1250 frames' in text and 'frames 0-1249 (0.000-4.996 s' in text
    assert 'at least 20 frames per body shape' in text
    assert 'frames in view (a marker seen): 500 of 1250, from frame 400 to 899' in text
    rows = {line.split()[0]: line.split() for line in text.splitlines()
            if line.startswith('body')}
    # body1 holds J1, the mean of body0's markers: seen whole where B0M3 is seen
    assert rows['body0'][1:5] == ['350', 'yes', 'B0M3', '350']
    assert rows['body1'][1:5] == ['350', 'yes', 'J1', '350']
    assert rows['body2'][1:3] == ['10', 'no']
    assert 'no shape (their distances one by one): body2' in text
    assert re.search(r'B2M0-B2M1 \(body2\): \d+ frames, SD \d\.\d\d mm', text)
    np.testing.assert_allclose(load_model(out).lengths, calibrate(model, markers)[0].lengths,
                               rtol=0, atol=1e-15)
    assert 'frames 0-1249' in out.read_text().splitlines()[0]


@pytest.mark.parametrize('start, end', [('1.6', '3.6'), ('frame:400', 'frame:900'),
                                        ('1.6', 'frame:900')])
def test_calibrate_on_a_window(trial, chain_files, capsys, tmp_path, start, end):
    model, _, markers, _ = trial
    path, bag = chain_files
    out = tmp_path / 'out.yaml'
    code, text, err = run(capsys, 'calibrate', bag, '--model', path, '-o', out,
                          '--start', start, '--end', end)
    assert code == 0, err
    assert 'calibrated on 500 frames' in text and 'frames 400-899 (1.600-3.596 s' in text
    expected = calibrate(model, markers[VISIBLE])[0]
    np.testing.assert_array_equal(load_model(out).lengths, expected.lengths)
    code, text, err = run(capsys, 'calibrate', bag, '--model', path, '-o', out, '--force',
                          '--start', start, '--end', end, '--frames', 200)
    assert code == 0, err
    assert 'frames 400-599 (1.600-2.396 s' in text
    np.testing.assert_array_equal(load_model(out).lengths,
                                  calibrate(model, markers[400:600])[0].lengths)


# ------------------------------------------------------------- the real walk

@pytest.mark.skipif(not C3D.is_file(), reason=f'the c3d.org sample walk is not in {DATA}')
def test_real_c3d_walk_calibrated_on_a_window(tmp_path, capsys):
    """
    Frames 100-279 of the walk (40 %): as a window, and as a trial that sees nothing
    outside it (a subject in view 40 % of the time), the same calibration.
    """
    shipped = load_model(ROOT / 'config' / 'c3d_sample01_clusters_calibrated.yaml')
    model = load_model(CLUSTERS)
    windowed = tmp_path / 'window.yaml'
    code, text, err = run(capsys, 'calibrate', C3D, '--model', CLUSTERS, '-o', windowed,
                          '--start', '2', '--end', 'frame:280')
    assert code == 0, err
    assert 'calibrated on 180 frames' in text and 'frames 100-279 (2.000-5.580 s' in text
    file = read_mocap(C3D).select(model.marker_names)
    hidden = file.markers.copy()
    hidden[:100] = hidden[280:] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', DeprecationWarning)
        with pytest.raises(ModelError, match='seen in 180 of 450 frames'):
            calibrate(model, hidden, min_fraction=0.5)          # the old rule
    bag = tmp_path / 'hidden.mcap'
    write_bag(bag, hidden, list(model.marker_names), rate=file.rate_hz)
    whole = tmp_path / 'hidden.yaml'
    code, text, err = run(capsys, 'calibrate', bag, '--model', CLUSTERS, '-o', whole)
    assert code == 0, err
    assert all(f'{body:<14}{180:>7}  yes ' in text for body in model.bodies)
    fresh = load_model(windowed)
    np.testing.assert_allclose(load_model(whole).lengths, fresh.lengths, rtol=0, atol=1e-12)
    # against the calibration on the whole walk: cluster distances within 3 mm (2.0 mm
    # measured), the functional joint centres' distances within 30 mm (19.6 mm measured)
    names = model.point_names
    markers = np.array([names[a] in model.marker_names and names[b] in model.marker_names
                        for a, b in model.pairs])
    diff = np.abs(fresh.lengths - shipped.lengths)
    assert diff[markers].max() < 3e-3 and diff.max() < 30e-3, diff.max()
