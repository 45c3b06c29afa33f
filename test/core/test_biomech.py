"""
Tests of the 3D biomechanics features: calibration, occlusion, outliers, start-up.

Oracles: the synthetic chain of `kc_ros.studies.synthetic` (8 rigid bodies of 5
markers, 7 unmeasured joint centres, exact truth), the same stream with and
without an injected glitch, and the measured gait trials of ../shared/data
(skipped when the folder is absent) with the figures SOURCES.md gives for them.
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kc_ros import calibrate, config_path, FrameError, load_model, load_params, ModelError
from kc_ros import Pipeline
from kc_ros.core.model import model_from_dict, save_model
from kc_ros.core.pipeline import (DOWNWEIGHTED, MEASURED, RECONSTRUCTED, SOLVED, Trajectory,
                                  UNRECOVERABLE)
from kc_ros.studies.synthetic import chain_model, chain_model_dict, chain_motion

DATA = Path(__file__).resolve().parents[2].parent / 'shared' / 'data'
FIELDS = [f for f in Trajectory.__dataclass_fields__ if f != 'dropped']
NOISE = 0.001                          # metres, i.i.d. per coordinate
RATE = 100.0
PER_BODY = 5
N_BODIES = 8
N_MARKERS = N_BODIES * PER_BODY
N_POINTS = N_MARKERS + N_BODIES - 1     # markers, then the joint centres J1..J7


def marker(body, m):
    """Column of marker B{body}M{m} of the chain."""
    return body * PER_BODY + m


@pytest.fixture(scope='module')
def chain():
    return chain_model()


@pytest.fixture(scope='module')
def truth():
    """Times (n,), exact markers (n, 40, 3), joint centres (n, 7, 3) over one second."""
    t = np.arange(100) / RATE
    markers, joints = chain_motion(t)
    return t, markers, joints


@pytest.fixture(scope='module')
def noisy(truth):
    t, markers, _ = truth
    rng = np.random.default_rng(42)
    return markers + NOISE * rng.standard_normal(markers.shape)


@pytest.fixture(scope='module')
def clean_run(chain, truth, noisy):
    return Pipeline(chain).run(truth[0], noisy)


def true_points(markers, joints):
    """All points in model order (markers, then J1..J7), shape (n, 47, 3)."""
    return np.concatenate([markers, joints], axis=1)


def assert_same(a, b):
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


# -- (a) calibration and the model file round trip -------------------------------------------
def test_calibration_gives_the_true_rigid_distances(truth):
    t, markers, joints = truth
    model = model_from_dict(chain_model_dict(), '<chain>')
    assert model.needs_calibration and not model.shapes
    calibrated, spread = calibrate(model, markers)
    assert not calibrated.needs_calibration
    P = true_points(markers, joints)[0]
    expected = np.linalg.norm(P[model.pairs[:, 0]] - P[model.pairs[:, 1]], axis=1)
    np.testing.assert_allclose(calibrated.lengths, expected, rtol=0, atol=1e-9)
    assert spread.max() < 1e-9
    # the body shapes are the true bodies up to a proper rigid motion
    index = {n: i for i, n in enumerate(model.point_names)}
    assert set(calibrated.shapes) == set(model.bodies)
    for body, members in model.bodies.items():
        shape = calibrated.shapes[body]
        X = P[[index[n] for n in members]]
        assert shape.shape == X.shape
        np.testing.assert_allclose(shape.mean(axis=0), 0.0, atol=1e-12)
        u, _, vt = np.linalg.svd((X - X.mean(axis=0)).T @ shape)
        R = u @ vt
        assert np.linalg.det(R) > 0
        np.testing.assert_allclose(shape @ R.T + X.mean(axis=0), X, rtol=0, atol=1e-9)


def test_chain_model_is_calibrated_on_the_exact_motion(chain, truth):
    t, markers, joints = truth
    P = true_points(markers, joints)[0]
    expected = np.linalg.norm(P[chain.pairs[:, 0]] - P[chain.pairs[:, 1]], axis=1)
    np.testing.assert_allclose(chain.lengths, expected, rtol=0, atol=1e-9)


def test_save_and_load_keep_lengths_shapes_and_results(tmp_path, chain, truth, noisy):
    path = tmp_path / 'chain.yaml'
    _, spread = calibrate(model_from_dict(chain_model_dict(), '<chain>'), truth[1])
    save_model(chain, path, spread)
    loaded = load_model(path)
    assert not loaded.needs_calibration
    np.testing.assert_array_equal(loaded.pairs, chain.pairs)
    np.testing.assert_array_equal(loaded.lengths, chain.lengths)
    assert loaded.point_names == chain.point_names
    assert loaded.point_rules == chain.point_rules
    assert set(loaded.shapes) == set(chain.shapes)
    for body, shape in chain.shapes.items():
        np.testing.assert_array_equal(loaded.shapes[body], shape)
    t = truth[0][:40]
    M = noisy[:40].copy()
    M[0, [marker(2, 0), marker(2, 3), marker(5, 1)]] = np.nan     # the shapes start frame 0
    M[10:20, marker(4, 2)] = np.nan
    assert_same(Pipeline(loaded).run(t, M), Pipeline(chain).run(t, M))


# -- (b) occlusion ---------------------------------------------------------------------------
def test_one_hidden_marker_is_reconstructed_near_the_truth(chain, truth, noisy, clean_run):
    t, markers, _ = truth
    i = marker(3, 2)
    M = noisy.copy()
    M[40:60, i] = np.nan
    traj = Pipeline(chain).run(t, M)
    assert traj.converged.all() and traj.residual.max() < 1e-9
    np.testing.assert_array_equal(traj.point_status[40:60, i], RECONSTRUCTED)
    others = np.arange(N_MARKERS) != i
    np.testing.assert_array_equal(traj.point_status[:, :N_MARKERS][:, others], MEASURED)
    np.testing.assert_array_equal(traj.point_status[:, N_MARKERS:], SOLVED)
    np.testing.assert_array_equal(traj.point_status[60:, i], MEASURED)
    err = np.linalg.norm(traj.points[40:60, i] - markers[40:60, i], axis=1)
    assert err.max() < 3.0 * NOISE
    # frames without the occlusion do not see it
    np.testing.assert_array_equal(traj.points[:40], clean_run.points[:40])


def test_two_visible_markers_and_the_joint_centres_determine_a_body(chain, truth, noisy):
    """Body 4 keeps M0 and M4; with J4 and J5 that is four points, not in one plane."""
    t, markers, _ = truth
    hidden = [marker(4, m) for m in (1, 2, 3)]
    M = noisy.copy()
    M[40:60, hidden] = np.nan
    traj = Pipeline(chain).run(t, M)
    assert traj.converged.all() and traj.residual.max() < 1e-9
    np.testing.assert_array_equal(traj.point_status[40:60][:, hidden], RECONSTRUCTED)
    err = np.linalg.norm(traj.points[40:60][:, hidden] - markers[40:60][:, hidden], axis=2)
    assert np.sqrt(np.mean(err ** 2)) < 3.0 * NOISE
    assert err.max() < 6.0 * NOISE


@pytest.fixture(scope='module')
def last_body_hidden(chain, truth, noisy):
    """B7 (the end of the chain) keeps only M0: with J7, two points for a rigid body."""
    t = truth[0]
    hidden = [marker(7, m) for m in (1, 2, 3, 4)]
    M = noisy.copy()
    M[40:60, hidden] = np.nan
    return hidden, Pipeline(chain).run(t, M)


def test_undetermined_points_are_unrecoverable_and_nan(last_body_hidden, truth, clean_run):
    hidden, traj = last_body_hidden
    t, markers, joints = truth
    np.testing.assert_array_equal(traj.point_status[40:60][:, hidden], UNRECOVERABLE)
    for field in ('points', 'point_velocities', 'point_accelerations'):
        values = getattr(traj, field)
        assert np.isnan(values[40:60][:, hidden]).all(), field
        rest = np.ones(values.shape[1], bool)
        rest[hidden] = False
        assert np.isfinite(values[:, rest]).all(), field
    np.testing.assert_array_equal(traj.point_status[40:60, marker(7, 0)], MEASURED)
    np.testing.assert_array_equal(traj.point_status[40:60, N_MARKERS:], SOLVED)
    # the rest of the model: converged, consistent, near the truth and the unoccluded run
    assert traj.converged.all() and traj.residual.max() < 1e-9
    seen = [i for i in range(N_MARKERS) if i not in hidden]
    err = np.linalg.norm(traj.points[40:60][:, seen] - markers[40:60][:, seen], axis=2)
    assert np.sqrt(np.mean(err ** 2)) < 1.5 * NOISE
    err = np.linalg.norm(traj.points[40:60, N_MARKERS:] - joints[40:60], axis=2)
    assert np.sqrt(np.mean(err ** 2)) < 1.5 * NOISE
    others = list(range(marker(7, 0))) + list(range(N_MARKERS, N_POINTS))
    shift = np.linalg.norm(traj.points[40:60][:, others] - clean_run.points[40:60][:, others],
                           axis=2)
    assert shift.max() < 0.001
    # the markers come back
    np.testing.assert_array_equal(traj.point_status[60:, :N_MARKERS], MEASURED)
    assert np.isfinite(traj.points[60:]).all()


def test_an_undetermined_angle_is_not_reported_as_a_value(chain, last_body_hidden):
    _, traj = last_body_hidden
    joint7 = chain.angle_index[chain.angle_names.index('joint7')]   # J7 -> B7M2 (hidden)
    assert np.isnan(traj.q[40:60, joint7]).all()


# -- (c) a glitch and outlier down-weighting --------------------------------------------------
SPIKE_BODY, SPIKE_MARKER, SPIKE = 3, 2, slice(50, 55)


def glitch_runs(chain, truth, noisy, threshold):
    """The run with and without a 50 mm spike on B3M2 in frames 50-54; the spiked input."""
    t = truth[0]
    rng = np.random.default_rng(7)
    direction = rng.standard_normal(3)
    spiked = noisy.copy()
    spiked[SPIKE, marker(SPIKE_BODY, SPIKE_MARKER)] += 0.05 * direction / np.linalg.norm(
        direction)
    params = load_params(None, {'outliers.threshold': threshold})
    return Pipeline(chain, params).run(t, noisy), Pipeline(chain, params).run(t, spiked), spiked


def body_drag(clean, spiked):
    """Largest extra displacement (m) of the spiked body's other markers in the spike frames."""
    others = [marker(SPIKE_BODY, m) for m in range(PER_BODY) if m != SPIKE_MARKER]
    return np.linalg.norm(spiked.points[SPIKE][:, others] - clean.points[SPIKE][:, others],
                          axis=2).max()


def test_glitch_is_down_weighted_and_pulls_less(chain, truth, noisy):
    i = marker(SPIKE_BODY, SPIKE_MARKER)
    clean, spiked, raw = glitch_runs(chain, truth, noisy, 0.015)
    assert spiked.converged.all() and spiked.residual.max() < 1e-9
    np.testing.assert_array_equal(spiked.point_status[SPIKE, i], DOWNWEIGHTED)
    status = spiked.point_status[:, :N_MARKERS].copy()
    status[SPIKE, i] = MEASURED
    np.testing.assert_array_equal(status, MEASURED)
    np.testing.assert_array_equal(clean.point_status[:, :N_MARKERS], MEASURED)
    # the consistent marker stays with its body: most of the spike is removed
    moved = np.linalg.norm(spiked.points[SPIKE, i] - raw[SPIKE, i], axis=1)
    assert moved.min() > 0.03
    # without down-weighting the glitch drags its body visibly, with it much less
    plain_clean, plain_spiked, _ = glitch_runs(chain, truth, noisy, 0.0)
    np.testing.assert_array_equal(plain_spiked.point_status[:, :N_MARKERS], MEASURED)
    plain = body_drag(plain_clean, plain_spiked)
    assert plain > 0.001
    assert body_drag(clean, spiked) < 0.6 * plain
    # positions are memoryless: after the spike both runs are back on the clean one
    for a, b in ((clean, spiked), (plain_clean, plain_spiked)):
        np.testing.assert_allclose(b.points[60:], a.points[60:], rtol=0, atol=1e-9)


def test_glitch_does_not_drag_its_body(chain, truth, noisy):
    """Down-weighting should come within 1 mm of ignoring the marker in the spike frames."""
    clean, spiked, raw = glitch_runs(chain, truth, noisy, 0.015)
    weights = np.ones(raw.shape[:2])
    weights[SPIKE, marker(SPIKE_BODY, SPIKE_MARKER)] = 0.0
    ignored = Pipeline(chain).run(truth[0], raw, weights)
    assert body_drag(clean, ignored) < 0.0015          # dropping a marker costs ~1 mm here
    assert body_drag(ignored, spiked) < 0.001


# -- (d) calibration from the first frames of the stream -------------------------------------
def test_pipeline_calibrates_from_the_stream(truth, noisy):
    t, markers, joints = truth
    model = model_from_dict(chain_model_dict(), '<chain>')
    with pytest.raises(ModelError, match='set calibration.frames to calibrate it from the first '
                       'frames of the stream'):
        Pipeline(model)
    pipe = Pipeline(model, load_params(None, {'calibration.frames': 30}))
    for k in range(29):
        with pytest.raises(FrameError, match=f'calibrating the model from the stream: frame '
                           f'{k + 1} of 30'):
            pipe.step(t[k], noisy[k])
    with pytest.raises(FrameError, match=r'calibrated the model from 30 frames \(distance SD '
                       r'median [0-9.]+ mm\)'):
        pipe.step(t[29], noisy[29])
    assert not pipe.model.needs_calibration and pipe.calibration_spread is not None
    assert set(pipe.model.shapes) == set(model.bodies)
    P = true_points(markers, joints)[0]
    expected = np.linalg.norm(P[model.pairs[:, 0]] - P[model.pairs[:, 1]], axis=1)
    assert np.abs(pipe.model.lengths - expected).max() < 2.0 * NOISE
    estimates = [pipe.step(tk, mk) for tk, mk in zip(t[30:], noisy[30:])]
    assert estimates[0].restarted
    assert all(e.converged and e.residual < 1e-9 for e in estimates)
    traj = Trajectory.from_estimates(estimates)
    assert np.linalg.norm(traj.points[:, :N_MARKERS] - markers[30:], axis=2).max() \
        < 4.0 * NOISE


def test_run_lists_the_calibration_frames_as_dropped(truth, noisy):
    model = model_from_dict(chain_model_dict(), '<chain>')
    pipe = Pipeline(model, load_params(None, {'calibration.frames': 30}))
    traj = pipe.run(truth[0], noisy)
    assert [k for k, _ in traj.dropped] == list(range(30))
    assert 'calibrated the model' in traj.dropped[-1][1]
    assert len(traj.t) == 70 and traj.converged.all()


def test_reset_forgets_the_calibration_frames(truth, noisy):
    t = truth[0]
    pipe = Pipeline(model_from_dict(chain_model_dict(), '<chain>'),
                    load_params(None, {'calibration.frames': 30}))
    for k in range(10):
        with pytest.raises(FrameError):
            pipe.step(t[k], noisy[k])
    pipe.reset()
    with pytest.raises(FrameError, match='from the stream: frame 1 of 30'):
        pipe.step(t[0], noisy[0])


# -- (e) the first frame starts from the body shapes -----------------------------------------
def test_first_frame_with_missing_markers_converges(chain, truth):
    t, markers, joints = truth
    rng = np.random.default_rng(3)
    M = markers.copy()
    hidden = [marker(b, m) for b in range(N_BODIES) for m in rng.choice(PER_BODY, 2, False)]
    M[0, hidden] = np.nan                        # 2 of 5 markers of every body
    est = Pipeline(chain).step(t[0], M[0])
    assert est.converged and est.residual < 1e-9
    assert est.restarted
    np.testing.assert_array_equal(est.point_status[hidden], RECONSTRUCTED)
    np.testing.assert_allclose(est.points, true_points(markers, joints)[0], rtol=0, atol=1e-9)


def test_first_frame_places_a_body_from_its_neighbours_joint_centres(chain, truth, noisy):
    """Body 4 shows 2 markers in frame 0: J4 and J5, placed from bodies 3 and 5, complete it."""
    t, markers, _ = truth
    M = noisy.copy()
    hidden = [marker(4, m) for m in (1, 2, 3)] + [marker(0, 4), marker(6, 0)]
    M[:5, hidden] = np.nan
    traj = Pipeline(chain).run(t[:20], M[:20])
    assert traj.converged.all() and traj.residual.max() < 1e-9
    np.testing.assert_array_equal(traj.point_status[:5][:, hidden], RECONSTRUCTED)
    err = np.linalg.norm(traj.points[:5][:, hidden] - markers[:5][:, hidden], axis=2)
    assert err.max() < 6.0 * NOISE


def test_first_frame_without_shapes_is_harder(chain, truth):
    """The shapes are what makes frame 0 easy: the same frame from neighbours alone."""
    t, markers, _ = truth
    M = markers[0].copy()
    M[[marker(b, m) for b in range(N_BODIES) for m in (0, 3)]] = np.nan
    with_shapes = Pipeline(chain).step(t[0], M)
    without = Pipeline(replace(chain, shapes={})).step(t[0], M)
    assert with_shapes.converged and with_shapes.iterations <= 3
    assert without.iterations > with_shapes.iterations


# -- (f) measured gait trials ----------------------------------------------------------------
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f'no measured data at {DATA} '
                                '(../shared/data next to the project)')


def real_run(model_file, calibration_trial, walk, threshold=0.015):
    """Calibrate a shipped model as bench/real_data.py does, then process the walk."""
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(config_path(model_file))
    static = read_mocap(DATA / calibration_trial)
    extra = {c: static.select([c]).markers[:, 0] for c in model.calibration_markers}
    model, spread = calibrate(model, static.select(model.marker_names).markers, extra)
    trial = read_mocap(DATA / walk).select(model.marker_names)
    params = load_params(None, {'outliers.threshold': threshold})
    return model, trial, Pipeline(model, params).run(trial.t, trial.markers)


def marker_pairs(model):
    """The within-body distances between two markers: (body, a, b)."""
    for (a, b), body in zip(model.pairs, model.pair_sources):
        if body != 'link' and a < model.n_markers and b < model.n_markers:
            yield body, a, b


@pytest.fixture(scope='module')
def gait():
    if not DATA.is_dir():
        pytest.skip(f'no measured data at {DATA}')
    return real_run('gait2392_lower.yaml', 'opensim_gait2392_subject01_static.trc',
                    'opensim_gait2392_subject01_walk1.trc')


@needs_data
def test_gait2392_walk_is_consistent(gait):
    model, trial, traj = gait
    assert model.calibration_markers and not model.needs_calibration
    assert not traj.dropped and len(traj.t) == trial.n_frames == 151
    assert traj.converged.all()
    n = model.n_markers
    P = traj.points[:, :n]
    for body, a, b in marker_pairs(model):
        sd = np.std(np.linalg.norm(P[:, a] - P[:, b], axis=1)) * 1e3
        assert sd < 1e-5, f'{body}: {model.point_names[a]}-{model.point_names[b]} {sd} mm'
    for (a, b), length in zip(model.pairs, model.lengths):     # joint centres too
        d = np.linalg.norm(traj.points[:, a] - traj.points[:, b], axis=1)
        np.testing.assert_allclose(d, length, rtol=0, atol=1e-8)
    clean = traj.point_status[:, :n] == MEASURED
    disp = np.linalg.norm(P - trial.markers, axis=2)
    assert np.sqrt(np.mean(disp[clean] ** 2)) < 0.008
    assert not (traj.point_status == UNRECOVERABLE).any()


@needs_data
def test_gait2392_midfoot_spike_is_down_weighted(gait):
    model, trial, traj = gait
    i = model.marker_names.index('L.Midfoot.Sup')
    frames = np.arange(36, 42)
    down = traj.point_status[frames, i] == DOWNWEIGHTED
    assert down.sum() >= 4
    moved = np.linalg.norm(traj.points[frames, i] - trial.markers[frames, i], axis=1)
    assert np.median(moved[down]) > 0.015 and moved.max() > 0.025
    # the frames before the spike are clean
    np.testing.assert_array_equal(traj.point_status[25:33, i], MEASURED)


@needs_data
def test_gait2392_knee_flexion_range_is_plausible(gait):
    model, _, traj = gait
    for name in ('r_knee_flexion', 'l_knee_flexion'):
        knee = np.degrees(traj.q[:, model.angle_index[model.angle_names.index(name)]])
        assert 30.0 < np.ptp(knee) < 90.0, name


@needs_data
def test_c3d_clusters_calibrated_on_the_walk_itself():
    pytest.importorskip('ezc3d', reason='reading C3D needs ezc3d')
    walk = 'c3dorg_Sample01_Eb015pr.c3d'
    model, trial, traj = real_run('c3d_sample01_clusters.yaml', walk, walk)
    assert not traj.dropped and traj.converged.all()
    assert np.isnan(trial.markers).any()
    assert (traj.point_status == RECONSTRUCTED).sum() > 0
    lost = traj.point_status == UNRECOVERABLE
    assert np.isfinite(traj.points[~lost]).all() and np.isnan(traj.points[lost]).all()
    i = model.marker_names.index('RSK1')
    down = traj.point_status[140:161, i] == DOWNWEIGHTED
    assert down.sum() > len(down) / 2
    P = traj.points
    for body, a, b in marker_pairs(model):
        d = np.linalg.norm(P[:, a] - P[:, b], axis=1)
        d = d[np.isfinite(d)]
        assert np.std(d) * 1e3 < 1e-5, body
