"""
Tests of streams as real trials come: a subject walking into the capture volume (first
frames empty, then one marker, then more), absurd values, poisoned filter states.

Oracles: the same stream started at a later frame (a stream that starts on a partial
frame must give the same outputs once the smoother's memory of that start is gone), the
clean trial (a rejected spike must leave what a missing sample leaves), the exact truth
of the generated trials.
"""

from pathlib import Path

import numpy as np
import pytest

from kc_ros import load_model, load_params, Pipeline
from kc_ros.core.frames import ABSOLUTE_BOUND, DISTANCE_LENGTHS, FrameBuilder
from kc_ros.core.kalman import CoordinateKalman
from kc_ros.core.smoother import NewmarkSmoother
from kc_ros.studies.benchmark import make_fourbar_trial
from kc_ros.studies.synthetic import chain_model, chain_trial

ROOT = Path(__file__).resolve().parents[2]
C3D = ROOT.parent / 'shared' / 'data' / 'c3dorg_Sample01_Eb015pr.c3d'
FIXED_NOISE = {'kalman.measurement_noise': 0.002, 'kalman.process_noise': 50.0}
PER_BODY = 5


@pytest.fixture(scope='module')
def chain():
    return chain_model()


@pytest.fixture(scope='module')
def fourbar():
    return load_model(ROOT / 'config' / 'fourbar.yaml')


def walking_in(M, first=5):
    """Frames before ``first`` empty, then 1 marker, then one more body a frame, then all."""
    M = M.copy()
    M[:first] = np.nan
    M[first, 1:] = np.nan
    n_bodies = M.shape[1] // PER_BODY
    for k in range(1, n_bodies):
        M[first + k, (k * PER_BODY):] = np.nan
    return M, first + n_bodies


def planar(markers):
    return np.concatenate([markers, np.zeros(markers.shape[:-1] + (1,))], axis=-1)


def params(**overrides):
    return load_params(None, overrides={k.replace('__', '.'): v for k, v in overrides.items()})


KALMAN = dict(smoother__lag_frames=5, **{k.replace('.', '__'): v for k, v in FIXED_NOISE.items()})


@pytest.mark.parametrize('overrides, progressive, after, tol', [
    # The markers seen before all are real measurements, which the Kalman filter forgets
    # within 0.5 s and the Newmark filter by a factor of about 7 every 0.5 s.
    ({}, False, 300, 1e-4), (KALMAN, False, 100, 1e-9),
    ({}, True, 300, 1e-4), (KALMAN, True, 100, 1e-9)],
    ids=['newmark', 'kalman', 'newmark-progressive', 'kalman-progressive'])
def test_a_stream_starting_on_one_marker_recovers(chain, overrides, progressive, after, tol):
    newmark = 'smoother__lag_frames' not in overrides
    t, M = chain_trial(duration=4.0 if newmark else 2.5, rate=100.0)
    if progressive:
        M, full = walking_in(M)
    else:
        M = M.copy()
        M[:5] = np.nan
        M[5, 1:] = np.nan
        full = 6
    p = params(**overrides)
    pipe = Pipeline(chain, p)
    walk = pipe.run(t, M)
    there = Pipeline(chain, p).run(t[full:], M[full:])
    n = len(there.t)
    assert np.array_equal(walk.t[-n:], there.t)
    # Every frame converges, those before all markers are seen too (their undetermined
    # points are reported as such).
    assert walk.converged.all() and there.converged.all()
    for field in ('q', 'qd'):
        a, b = getattr(walk, field)[-n:][after:], getattr(there, field)[after:]
        assert np.isfinite(a).all()
        np.testing.assert_allclose(a, b, rtol=0, atol=tol * max(1.0, np.abs(b).max()),
                                   err_msg=field)
    assert pipe.resets == 0


def test_seen_bodies_are_determined_whatever_the_others_do(chain):
    t, M = chain_trial(duration=0.3, rate=100.0)
    M = M.copy()
    M[:, 4 * PER_BODY:] = np.nan               # bodies 4..7 never seen
    M[:, 0] = np.nan                           # body 0 sees 4 of its 5 markers
    traj = Pipeline(chain, params()).run(t, M)
    assert traj.converged.all()
    names = chain.point_names
    seen_points = [i for i, n in enumerate(names)
                   if (n.startswith('B') and int(n[1]) < 4) or n in ('J1', 'J2', 'J3', 'J4')]
    unseen = [i for i, n in enumerate(names) if n.startswith('B') and int(n[1]) >= 4]
    assert np.isfinite(traj.points[:, seen_points]).all()
    assert np.isnan(traj.points[:, unseen]).all()
    # J4 joins body 3 (seen) and body 4 (unseen): solved from body 3, at its true place.
    from kc_ros.studies.synthetic import chain_motion
    _, joints = chain_motion(t)
    j4 = traj.points[:, names.index('J4')]
    assert np.abs(j4 - joints[:, 3]).max() < 0.02       # markers carry 2 mm noise


def spiked(markers, k, value):
    out = planar(markers)
    out[k, 0, 0] += value
    return out


@pytest.mark.parametrize('value', [1e300, 1e3])
@pytest.mark.parametrize('method, lag', [('kcp', 0), ('kc', 0), ('kcp', 5), ('kc', 5)])
def test_an_absurd_value_is_a_missing_sample(fourbar, method, lag, value):
    truth, markers = make_fourbar_trial('gaussian', seed=1)
    p = params(method=method, smoother__lag_frames=lag,
               **{k.replace('.', '__'): v for k, v in FIXED_NOISE.items()})
    k = 30
    missing = planar(markers)
    missing[k, 0] = np.nan
    pipe = Pipeline(fourbar, p)
    got = pipe.run(truth.t, spiked(markers, k, value))
    want = Pipeline(fourbar, p).run(truth.t, missing)
    assert got.converged.all()
    assert pipe.implausible_markers == 1
    for field in ('q', 'qd', 'qdd'):
        np.testing.assert_array_equal(getattr(got, field), getattr(want, field))
    # ...and the spike costs what a missing sample costs: nothing a second later.
    clean = Pipeline(fourbar, p).run(truth.t, planar(markers))
    scale = np.abs(truth.qd).max(axis=0)
    assert (np.abs(got.qd[k + 100:] - clean.qd[k + 100:]) / scale).max() < 0.01


def test_the_absurd_range_and_the_distance_from_the_last_estimate(fourbar, chain):
    frames = FrameBuilder(fourbar, 0.2)
    assert frames.max_distance == DISTANCE_LENGTHS * fourbar.length_scale
    truth, markers = make_fourbar_trial('none')
    m = planar(markers)[0]
    assert frames.screen(m) is m
    far = m.copy()
    far[1, 1] = 2.0 * ABSOLUTE_BOUND
    assert np.isnan(frames.screen(far)[1]).all() and np.isfinite(frames.screen(far)[0]).all()
    near = m.copy()
    near[0, 0] += 50.0                        # 50 m off: within reach (10 lengths of 8 m)
    assert frames.screen(near) is near
    ref = m[:, :2].copy()
    strict = FrameBuilder(fourbar, 0.2, max_distance=10.0)
    out = strict.screen(near, ref)
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()
    assert strict.implausible == 1
    # The chain: a marker 10 m from its body (reach 0.4 m lengths x 10 beyond the model).
    t, M = chain_trial(duration=0.01)
    X = M[0].copy()
    X[7] += (10.0, 0.0, 0.0)
    out = FrameBuilder(chain, 0.2).screen(X)
    assert np.isnan(out[7]).all() and np.isfinite(np.delete(out, 7, axis=0)).all()


# the test poisons the state itself: NumPy's warning on the poisoned step is the point
@pytest.mark.filterwarnings('ignore:invalid value encountered:RuntimeWarning')
def test_a_poisoned_newmark_state_restarts_the_stream(fourbar):
    truth, markers = make_fourbar_trial('gaussian', seed=2)
    M, k = planar(markers), 40
    pipe = Pipeline(fourbar, params())
    out = [pipe.step(truth.t[i], M[i]) for i in range(k)]
    pipe.smoother.v[0] = np.inf                 # what no input can do any more
    out += [pipe.step(truth.t[i], M[i]) for i in range(k, len(truth.t))]
    assert pipe.resets == 1
    restarted = Pipeline(fourbar, params()).run(truth.t[k + 1:], M[k + 1:])
    got = np.array([e.qd for e in out[k + 1:]])
    np.testing.assert_array_equal(got, restarted.qd)


def test_a_poisoned_kalman_state_restarts_the_filter(fourbar):
    truth, markers = make_fourbar_trial('gaussian', seed=2)
    M, k = planar(markers), 40
    p = params(smoother__lag_frames=3, **{k.replace('.', '__'): v
                                          for k, v in FIXED_NOISE.items()})
    pipe = Pipeline(fourbar, p)
    out = []
    for i in range(len(truth.t)):
        if i == k:
            pipe.estimator.kalman.x[1, 1] = np.nan
        out += pipe.push(truth.t[i], M[i])
    out += pipe.flush()
    assert pipe.resets == 1 and len(out) == len(truth.t)
    qd = np.array([e.qd for e in out])
    assert np.isfinite(qd).all() and all(e.converged for e in out)
    clean = Pipeline(fourbar, p).run(truth.t, M)
    scale = np.abs(truth.qd).max(axis=0)
    assert (np.abs(qd[k + 100:] - clean.qd[k + 100:]) / scale).max() < 0.01


def test_smoother_restart_of_some_coordinates():
    rng = np.random.default_rng(3)
    Q = np.cumsum(rng.standard_normal((30, 4)), axis=0)
    h = 0.01
    whole = NewmarkSmoother(4)
    fresh = NewmarkSmoother(2)
    for k in range(30):
        if k == 12:
            whole.restart(np.array([False, True, False, True]))
        v, a = whole.step(h, Q[k])
        if k >= 12:
            vf, af = fresh.step(h, Q[k, 1::2])
            np.testing.assert_array_equal(v[1::2], vf)
            np.testing.assert_array_equal(a[1::2], af)
    other = NewmarkSmoother(4)
    for k in range(30):
        vo, _ = other.step(h, Q[k])
    np.testing.assert_array_equal(v[0::2], vo[0::2])
    assert whole.healthy(1e6) and not whole.healthy(1e-3)


def test_kalman_fresh_coordinates_start_again():
    rng = np.random.default_rng(4)
    Z = np.cumsum(rng.standard_normal((20, 3)), axis=0)
    kal = CoordinateKalman(3, 50.0, 0.01)
    one = CoordinateKalman(1, 50.0, 0.01)
    kal.start(Z[0])
    for k in range(1, 20):
        if k == 8:
            kal.step(0.01, Z[k], fresh=np.array([False, True, False]))
            one.start(Z[k, 1:2])
            continue
        x, v, a = kal.step(0.01, Z[k])
        if k > 8:
            xo, vo, ao = one.step(0.01, Z[k, 1:2])
            np.testing.assert_allclose([x[1], v[1], a[1]], [xo[0], vo[0], ao[0]], rtol=1e-12)


def test_the_c3d_walk_starting_on_one_marker():
    if not C3D.exists():
        pytest.skip(f'{C3D} is absent (shared data not installed)')
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(ROOT / 'config' / 'c3d_sample01_clusters_calibrated.yaml')
    trial = read_mocap(C3D).select(model.marker_names)
    t, M = trial.t, trial.markers.copy()
    k0 = int(np.flatnonzero(np.isfinite(M).all(axis=(1, 2)))[0])
    n = k0 + 150
    M[k0 - 3:k0, 1:] = np.nan
    p = params(smoother__lag_frames=5, **{k.replace('.', '__'): v
                                          for k, v in FIXED_NOISE.items()})
    walk = Pipeline(model, p).run(t[k0 - 3:n], M[k0 - 3:n])
    there = Pipeline(model, p).run(t[k0:n], M[k0:n])
    m, after = len(there.t), int(trial.rate_hz)
    assert walk.converged[-m:].all()
    for field in ('q', 'qd'):
        a, b = getattr(walk, field)[-m:][after:], getattr(there, field)[after:]
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.nanmax(np.abs(b)))


def test_a_frame_the_warm_start_misleads_is_projected_from_its_markers():
    """
    A heavily corrupted open chain (a member of the generated family: 8.8 % noise on a
    0.58 m thigh) where the last output, advanced, leads some frames' projections to no
    assembly (a residual of 0.59 m^2 in one, its velocities then 4e8 m/s): from the
    frame's own first guess they converge, as a new stream started there would.
    """
    from kc_ros.studies.family import family
    member = [m for m in family(24, 1) if m.label.startswith('#19 ')][0]
    trial = member.trial()
    pipe = Pipeline(trial.model, params(smoother__cutoff_hz=0.7, smoother__damping=1.0))
    out = pipe.run(trial.t, trial.markers)
    assert len(out.t) == len(trial.t)
    # measured: 4 of 2193 frames unconverged (49 without the second start), the
    # largest velocity 36 m/s against the truth's 7.9 (4.3e8 without)
    assert np.mean(out.converged) > 0.99
    assert np.abs(out.qd).max() < 20 * np.abs(trial.qd).max()
    assert pipe.warm_starts_replaced >= 10
