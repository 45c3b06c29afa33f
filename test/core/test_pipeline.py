"""
Tests of kc_ros.core.pipeline: one marker stream through smoother and projection.

Oracles: the exact four-bar of kc_ros.studies.benchmark, the same computation put
together from NewmarkSmoother and Projector by hand, a rigid 3D cluster in
known motion, and the stream run without the frames that must be rejected.
"""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kc_ros import calibrate, FrameError, load_model, load_params, Pipeline
from kc_ros.core.metrics import eta
from kc_ros.core.model import model_from_dict
from kc_ros.core.pipeline import (DOWNWEIGHTED, Estimate, MEASURED, RECONSTRUCTED, SOLVED,
                                  Trajectory, UNRECOVERABLE)
from kc_ros.core.projector import Projector
from kc_ros.core.smoother import NewmarkSmoother, WARMUP
from kc_ros.studies.benchmark import fourbar_truth, make_fourbar_trial

CONFIG = Path(__file__).resolve().parents[2] / 'config'
CRANK, ROCKER = 4, 5
FIELDS = [f for f in Trajectory.__dataclass_fields__ if f != 'dropped']
CRITICAL = {'smoother.gamma': 1.0, 'smoother.beta': 0.5625}    # critically damped


@pytest.fixture(scope='module')
def fourbar():
    return load_model(CONFIG / 'fourbar.yaml')


@pytest.fixture(scope='module')
def trial():
    return make_fourbar_trial('none')


def params(overrides=None):
    return load_params(None, overrides=overrides)


def planar(markers):
    """(n, 2, 2) marker arrays to the (n, 2, 3) of the API."""
    return np.concatenate([markers, np.zeros(markers.shape[:-1] + (1,))], axis=-1)


def step_all(pipe, t, markers):
    return [pipe.step(tk, mk) for tk, mk in zip(t, markers)]


def stack(estimates):
    return Trajectory.from_estimates(estimates)


def assert_same(a, b):
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def by_hand(model, t, truth_q, p):
    """Smoother then projection per frame, composed from the parts (all markers seen)."""
    V, A = NewmarkSmoother(model.n_coords, p['smoother.gamma'], p['smoother.beta'],
                           p['smoother.cutoff_hz'], p['smoother.damping']).batch(t, truth_q)
    proj = Projector(model, p['method'], p['projection.penalty'], p['projection.tolerance'],
                     p['projection.max_iterations'])
    out = [proj.project(q, v, a, model.weights, q_start=q) for q, v, a in zip(truth_q, V, A)]
    return (np.array([o.q for o in out]), np.array([o.qd for o in out]),
            np.array([o.qdd for o in out]))


# -- the exact four-bar -----------------------------------------------------------------
def test_exact_trial_positions_and_composition(fourbar, trial):
    truth, markers = trial
    p = params()
    traj = Pipeline(fourbar, p).run(truth.t, planar(markers))
    assert traj.converged.all()
    np.testing.assert_allclose(traj.q, truth.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.residual, 0.0, atol=1e-10)
    q, qd, qdd = by_hand(fourbar, truth.t, truth.q, p)
    np.testing.assert_allclose(traj.q, q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.qd, qd, rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.qdd, qdd, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(traj.point_status, MEASURED)
    np.testing.assert_array_equal(traj.restarted, [True] + [False] * (len(truth.t) - 1))


def test_exact_trial_derivatives_carry_the_filter_lag(fourbar, trial):
    truth, markers = trial
    k = slice(WARMUP, None)
    paper = Pipeline(fourbar).run(truth.t, planar(markers))
    # METHOD.md section 3: the causal (3.5, 40) costs ~17 % velocity and 28-68 % acceleration
    # error on the clean four-bar; a critically damped (1.0, 0.5625) 0.06 % and 3-4 %.
    vel = eta(truth.qd[k], paper.qd[k])
    assert np.all((vel > 15.0) & (vel < 19.0))
    acc = np.delete(eta(truth.qdd[k], paper.qdd[k]), CRANK)        # crank qdd is 0: n/a
    assert np.all((acc > 28.0) & (acc < 68.0))
    fast = Pipeline(fourbar, params(CRITICAL))
    traj = fast.run(truth.t, planar(markers))
    assert np.all(eta(truth.qd[k], traj.qd[k]) < 0.1)
    assert np.all(np.delete(eta(truth.qdd[k], traj.qdd[k]), CRANK) < 4.0)
    # after the start transient the clean trajectory is followed closely
    late = slice(50, None)
    np.testing.assert_allclose(traj.qd[late], truth.qd[late], rtol=0,
                               atol=2e-3 * np.abs(truth.qd).max())


def test_kc_on_exact_trial_is_exact(fourbar, trial):
    # The crank angle is a ramp, which the Newmark start and recursion reproduce exactly:
    # KC, driven by it, gives the exact derivatives from the second frame on.
    truth, markers = trial
    traj = Pipeline(fourbar, params({'method': 'kc'})).run(truth.t, planar(markers))
    np.testing.assert_allclose(traj.q, truth.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.qd[1:], truth.qd[1:], rtol=0, atol=1e-8)
    np.testing.assert_allclose(traj.qdd[1:], truth.qdd[1:], rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.qd[0], 0.0, atol=1e-12)      # v = 0 at the first sample


def test_crank_angle_is_unwrapped(fourbar, trial):
    truth, markers = trial
    traj = Pipeline(fourbar).run(truth.t, planar(markers))
    np.testing.assert_allclose(traj.q[:, CRANK], 2.0 * np.pi * truth.t, rtol=0, atol=1e-9)
    assert traj.q[-1, CRANK] == pytest.approx(4.0 * np.pi)
    assert np.abs(np.diff(traj.q[:, CRANK])).max() < 0.1
    assert np.abs(np.diff(traj.q[:, ROCKER])).max() < 0.1
    np.testing.assert_allclose(traj.q[:, ROCKER], truth.q[:, ROCKER], atol=1e-9)
    raw = Pipeline(fourbar, params({'method': 'raw'})).run(truth.t, planar(markers))
    np.testing.assert_allclose(raw.q[:, CRANK], 2.0 * np.pi * truth.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(raw.qd[1:, CRANK], 2.0 * np.pi, rtol=1e-9)


def test_run_equals_a_loop_of_step(fourbar):
    truth, markers = make_fourbar_trial('gaussian', seed=3, duration=0.5)
    pipe = Pipeline(fourbar)
    traj = pipe.run(truth.t, planar(markers))
    assert traj.dropped == []
    other = Pipeline(fourbar)
    assert_same(traj, stack(step_all(other, truth.t, planar(markers))))


def test_reset_gives_identical_results(fourbar):
    truth, markers = make_fourbar_trial('sinusoidal', seed=4, duration=0.5)
    pipe = Pipeline(fourbar)
    first = stack(step_all(pipe, truth.t, planar(markers)))
    pipe.reset()
    again = stack(step_all(pipe, truth.t, planar(markers)))
    assert_same(first, again)
    assert_same(first, stack(step_all(Pipeline(fourbar), truth.t, planar(markers))))


def test_uneven_time_steps(fourbar):
    rng = np.random.default_rng(21)
    t = np.round(np.cumsum(rng.uniform(0.005, 0.015, 200)), 9)   # stamps: ns resolution
    truth = fourbar_truth(t)
    p = params(CRITICAL)
    traj = Pipeline(fourbar, p).run(t, planar(truth.markers))
    assert traj.converged.all()
    np.testing.assert_allclose(traj.q, truth.q, rtol=0, atol=1e-9)
    _, qd, qdd = by_hand(fourbar, t, truth.q, p)
    np.testing.assert_allclose(traj.qd, qd, rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.qdd, qdd, rtol=0, atol=1e-5)
    k = slice(WARMUP, None)
    assert np.all(eta(truth.qd[k], traj.qd[k]) < 0.2)


def test_dropped_frames(fourbar, trial):
    truth, markers = trial
    keep = np.ones(len(truth.t), bool)
    keep[3::4] = False
    keep[100:110] = False                         # a 0.11 s hole, below max_gap
    p = params(CRITICAL)
    traj = Pipeline(fourbar, p).run(truth.t[keep], planar(markers[keep]))
    assert not traj.restarted[1:].any()
    np.testing.assert_allclose(traj.q, truth.q[keep], rtol=0, atol=1e-9)
    _, qd, _ = by_hand(fourbar, truth.t[keep], truth.q[keep], p)
    np.testing.assert_allclose(traj.qd, qd, rtol=0, atol=1e-6)
    # away from the start and the 0.11 s step, the clean trajectory is followed
    index = np.flatnonzero(keep)
    late = (index > 20) & ((index < 100) | (index > 140))
    np.testing.assert_allclose(traj.qd[late], truth.qd[keep][late], rtol=0,
                               atol=1e-2 * np.abs(truth.qd).max())


def test_long_gap_restarts_the_smoother(fourbar, trial):
    truth, markers = trial
    keep = (truth.t < 0.5) | (truth.t > 0.8)
    t = truth.t[keep]
    pipe = Pipeline(fourbar)
    assert pipe.max_gap == 0.2
    traj = pipe.run(t, planar(markers[keep]))
    gap = int(np.argmax(t > 0.8))
    expected = np.zeros(len(t), bool)
    expected[[0, gap]] = True
    np.testing.assert_array_equal(traj.restarted, expected)
    # the smoother starts again: v = a = 0, so the projected derivatives are 0
    np.testing.assert_allclose(traj.qd[gap], 0.0, atol=1e-12)
    np.testing.assert_allclose(traj.qdd[gap], 0.0, atol=1e-12)
    np.testing.assert_allclose(traj.q, truth.q[keep], rtol=0, atol=1e-9)
    # and the stream after the gap is that of a fresh pipeline started there
    fresh = Pipeline(fourbar).run(t[gap:], planar(markers[keep][gap:]))
    # (the crank differs by 2 pi: round-off at the precision of the velocity solve)
    np.testing.assert_allclose(traj.qd[gap:], fresh.qd, rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.qdd[gap:], fresh.qdd, rtol=0, atol=1e-5)
    short = Pipeline(fourbar, params({'smoother.max_gap': 0.5})).run(t, planar(markers[keep]))
    assert short.restarted.sum() == 1


# -- frames that cannot be used ---------------------------------------------------------
def test_frame_errors(fourbar):
    pipe = Pipeline(fourbar)
    good = np.array([[2.0, 0.0, 0.0], [7.0, 3.0, 0.0]])
    with pytest.raises(FrameError, match=r'markers must have shape \(2, 3\), got \(3, 3\)'):
        pipe.step(0.0, np.zeros((3, 3)))
    with pytest.raises(FrameError, match=r'markers must have shape \(2, 3\), got \(6,\)'):
        pipe.step(0.0, np.zeros(6))
    with pytest.raises(FrameError, match=r'markers must have shape \(2, 3\), got \(2, 4\)'):
        pipe.step(0.0, np.zeros((2, 4)))
    with pytest.raises(FrameError, match='^time nan is not finite$'):
        pipe.step(float('nan'), good)
    with pytest.raises(FrameError, match='^time inf is not finite$'):
        pipe.step(float('inf'), good)
    with pytest.raises(FrameError, match="^time 'soon' is not a number$"):
        pipe.step('soon', good)
    with pytest.raises(FrameError, match='^all markers missing$'):
        pipe.step(0.0, np.full((2, 3), np.nan))
    with pytest.raises(FrameError, match='^all markers missing$'):
        pipe.step(0.0, good, weights=[0.0, 0.0])
    pipe.step(0.01, good)
    with pytest.raises(FrameError, match=r'^stamp 0\.010000000 s is not after the previous '
                                         r'frame \(0\.010000000 s\)$'):
        pipe.step(0.01, good)
    with pytest.raises(FrameError, match=r'^stamp 0\.005000000 s is not after the previous '
                                         r'frame \(0\.010000000 s\)$'):
        pipe.step(0.005, good)


def test_rejected_frames_leave_the_state_unchanged(fourbar):
    truth, markers = make_fourbar_trial('gaussian', seed=5, duration=0.4)
    M = planar(markers)
    clean = stack(step_all(Pipeline(fourbar), truth.t, M))
    pipe = Pipeline(fourbar)
    estimates = []
    bad = [lambda k: (truth.t[k - 1], M[k]),                     # repeated stamp
           lambda k: (truth.t[k - 1] - 0.003, M[k]),             # stamp going back
           lambda k: (truth.t[k], np.full((2, 3), np.nan)),      # all missing
           lambda k: (truth.t[k], M[k][:1]),                     # wrong shape
           lambda k: (float('nan'), M[k])]                       # non-finite time
    for k in range(len(truth.t)):
        if k and k % 5 == 0:
            with pytest.raises(FrameError):
                pipe.step(*bad[(k // 5) % len(bad)](k))
        estimates.append(pipe.step(truth.t[k], M[k]))
    assert_same(clean, stack(estimates))


def test_run_drops_and_lists_bad_frames(fourbar):
    truth, markers = make_fourbar_trial('gaussian', seed=6, duration=0.2)
    M = planar(markers)
    t = truth.t.copy()
    t[7] = t[6]
    M[12] = np.nan
    traj = Pipeline(fourbar).run(t, M)
    assert [k for k, _ in traj.dropped] == [7, 12]
    assert 'not after the previous frame' in traj.dropped[0][1]
    assert traj.dropped[1][1] == 'all markers missing'
    assert len(traj.t) == len(t) - 2
    keep = np.setdiff1d(np.arange(len(t)), [7, 12])
    assert_same(traj, Pipeline(fourbar).run(t[keep], M[keep]))
    with pytest.raises(FrameError, match='no usable frame in the trial'):
        Pipeline(fourbar).run(t[:2], np.full((2, 2, 3), np.nan))


# -- missing markers and weights -------------------------------------------------------------
@pytest.mark.parametrize('marker', [0, 1], ids=['P1', 'P2'])
def test_missing_marker_is_reconstructed_on_the_manifold(fourbar, trial, marker):
    # The holes avoid the rocker's extreme positions (frames 8, 56, 108, 156), where crank
    # and coupler are collinear and P2 alone fixes P1 only to first order.
    truth, markers = trial
    M = planar(markers)
    hole = np.zeros(len(truth.t), bool)
    hole[15:35] = True
    hole[120] = True
    M[hole, marker, :] = np.nan
    M[130, marker, 1] = np.nan                    # one NaN component is a missing marker
    hole[130] = True
    traj = Pipeline(fourbar).run(truth.t, M)
    assert traj.converged.all()
    np.testing.assert_array_equal(traj.point_status[hole, marker], RECONSTRUCTED)
    np.testing.assert_array_equal(traj.point_status[~hole, marker], MEASURED)
    np.testing.assert_array_equal(traj.point_status[:, 1 - marker], MEASURED)
    P1, P2 = traj.points[:, 0, :2], traj.points[:, 1, :2]
    np.testing.assert_allclose(np.linalg.norm(P1, axis=1), 2.0, atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(P2 - P1, axis=1), 8.0, atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(P2 - [10.0, 0.0], axis=1), 5.0, atol=1e-10)
    # clean data: the constraints fill the hole with the truth
    np.testing.assert_allclose(traj.q, truth.q, rtol=0, atol=1e-8)
    assert np.isfinite(traj.qd).all() and np.isfinite(traj.qdd).all()
    np.testing.assert_allclose(traj.velocity_residual, 0.0, atol=1e-8)
    np.testing.assert_allclose(traj.acceleration_residual, 0.0, atol=1e-6)
    # causal: nothing before the hole changes
    seen = Pipeline(fourbar).run(truth.t[:15], planar(markers[:15]))
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(traj, f)[:15], getattr(seen, f), err_msg=f)


def test_marker_weights_per_frame(fourbar, trial):
    truth, markers = trial
    M = planar(markers)
    pipe = Pipeline(fourbar)
    for k in range(10):
        pipe.step(truth.t[k], M[k])
    est = pipe.step(truth.t[10], M[10], weights=[1.0, 0.0])
    np.testing.assert_array_equal(est.point_status, [MEASURED, RECONSTRUCTED])
    np.testing.assert_allclose(est.q, truth.q[10], atol=1e-8)
    est = pipe.step(truth.t[11], M[11], weights=[1.0, 0.5])
    np.testing.assert_array_equal(est.point_status, [MEASURED, DOWNWEIGHTED])
    np.testing.assert_allclose(est.q, truth.q[11], atol=1e-9)


def test_undetermined_missing_marker_is_unrecoverable():
    model = model_from_dict({'dimension': 2, 'markers': ['P', 'Q'], 'fixed': {'A': [0, 0]},
                             'links': [['A', 'P', 1.0], ['P', 'Q', 1.0]]})
    pipe = Pipeline(model)
    pipe.step(0.0, [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    est = pipe.step(0.01, [[1.0, 0.0, 0.0], [np.nan, np.nan, 0.0]])
    np.testing.assert_array_equal(est.point_status, [MEASURED, UNRECOVERABLE])
    assert np.isnan(est.points[1]).all() and np.isfinite(est.points[0]).all()
    assert np.isnan(est.point_velocities[1]).all()


# -- methods and outputs ------------------------------------------------------------------
@pytest.mark.parametrize('method', ['kcp', 'kc', 'raw'])
def test_methods_run_on_noisy_data(fourbar, method):
    truth, markers = make_fourbar_trial('gaussian', seed=8, duration=0.6)
    M = planar(markers)
    traj = Pipeline(fourbar, params({'method': method})).run(truth.t, M)
    assert traj.converged.all()
    assert np.isfinite(traj.q).all() and np.isfinite(traj.qd).all()
    raw_crank = np.unwrap(np.arctan2(markers[:, 0, 1], markers[:, 0, 0]))
    if method == 'raw':
        np.testing.assert_array_equal(traj.q[:, :4], markers.reshape(-1, 4))
        np.testing.assert_allclose(traj.q[:, CRANK], raw_crank, atol=1e-12)
        assert traj.residual.min() > 1e-3
        return
    np.testing.assert_allclose(traj.residual, 0.0, atol=1e-10 * 64)
    np.testing.assert_allclose(traj.velocity_residual, 0.0, atol=1e-8)
    np.testing.assert_allclose(traj.acceleration_residual, 0.0, atol=1e-6)
    assert np.abs(traj.q - truth.q).max() < 0.5
    if method == 'kc':
        np.testing.assert_allclose(traj.q[:, CRANK], raw_crank, atol=1e-12)


def test_estimate_fields(fourbar, trial):
    truth, markers = trial
    pipe = Pipeline(fourbar)
    pipe.step(truth.t[0], planar(markers[0]))
    est = pipe.step(truth.t[1], markers[1])         # (n_markers, dimension) is accepted
    assert isinstance(est, Estimate)
    assert est.t == truth.t[1] and isinstance(est.t, float)
    for name in ('q', 'qd', 'qdd'):
        assert getattr(est, name).shape == (fourbar.n_coords,)
    for name in ('points', 'point_velocities', 'point_accelerations'):
        assert getattr(est, name).shape == (fourbar.n_points, 3)
        np.testing.assert_array_equal(getattr(est, name)[:, 2], 0.0)
    np.testing.assert_array_equal(est.points[:, :2].ravel(), est.q[:4])
    np.testing.assert_array_equal(est.point_velocities[:, :2].ravel(), est.qd[:4])
    np.testing.assert_array_equal(est.point_accelerations[:, :2].ravel(), est.qdd[:4])
    assert est.point_status.shape == (2,) and est.point_status.dtype == np.int8
    for name in ('residual', 'velocity_residual', 'acceleration_residual'):
        assert isinstance(getattr(est, name), float)
    assert isinstance(est.iterations, (int, np.integer))
    assert bool(est.converged) is True and bool(est.restarted) is False
    traj = Pipeline(fourbar).run(truth.t[:5], planar(markers[:5]))
    assert traj.q.shape == (5, 6) and traj.points.shape == (5, 2, 3)
    assert traj.point_status.shape == (5, 2) and traj.t.shape == (5,)


# -- a 3D floating body with a joint centre -----------------------------------------------
LOCAL = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.05], [0.1, 0.3, 0.0], [0.05, 0.1, 0.25]])


def cluster_model(centre_in_body):
    data = {
        'dimension': 3, 'markers': ['M1', 'M2', 'M3', 'M4'],
        'fixed': {'O': [0.0, 0.0, 0.0], 'X': [1.0, 0.0, 0.0], 'Z': [0.0, 0.0, 1.0]},
        'points': {'J': {'between': ['M1', 'M3'], 'at': 0.5}},
        'links': [] if centre_in_body else [['M1', 'J', None], ['M2', 'J', None],
                                            ['M4', 'J', None]],
        'bodies': {'seg': ['M1', 'M2', 'M3', 'M4'] + (['J'] if centre_in_body else [])},
        'angles': {'yaw': {'vector': ['M1', 'M2'], 'reference': ['O', 'X'],
                           'axis': ['O', 'Z']}},
        'drivers': ['yaw']}
    return calibrate(model_from_dict(data), LOCAL[None])[0]


def cluster_motion(t):
    """Markers of the cluster spinning about z at 3 rad/s while wobbling and drifting."""
    spin = 0.5 + 3.0 * t
    R = Rotation.from_euler('zx', np.column_stack([spin, 0.3 * np.sin(2.0 * t)])).as_matrix()
    shift = np.column_stack([0.2 * t, np.sin(t), 1.0 + 0.1 * np.cos(3.0 * t)])
    markers = np.einsum('fij,mj->fmi', R, LOCAL) + shift[:, None, :]
    u = markers[:, 1] - markers[:, 0]
    yaw = np.unwrap(np.arctan2(u[:, 1], u[:, 0]))
    return markers, 0.5 * (markers[:, 0] + markers[:, 2]), yaw


@pytest.mark.parametrize('centre_in_body', [True, False], ids=['in body', 'three links'])
def test_3d_floating_body_with_joint_centre(centre_in_body):
    model = cluster_model(centre_in_body)
    assert not model.needs_calibration
    assert model.point_names == ('M1', 'M2', 'M3', 'M4', 'J')
    t = 0.01 * np.arange(250)                          # yaw turns past pi and 2 pi
    markers, centre, yaw = cluster_motion(t)
    M = markers.copy()
    M[100:120, 3] = np.nan                             # M4 occluded
    traj = Pipeline(model).run(t, M)
    assert traj.converged.all()
    np.testing.assert_allclose(traj.points[:, :4], markers, rtol=0, atol=1e-8)
    np.testing.assert_allclose(traj.points[:, 4], centre, rtol=0, atol=1e-8)
    np.testing.assert_allclose(traj.q[:, -1], yaw, rtol=0, atol=1e-8)
    assert yaw[-1] > 2.0 * np.pi + 0.5
    np.testing.assert_array_equal(traj.point_status[:, 4], SOLVED)
    np.testing.assert_array_equal(traj.point_status[100:120, 3], RECONSTRUCTED)
    np.testing.assert_array_equal(traj.point_status[:100, :4], MEASURED)
    np.testing.assert_allclose(traj.residual, 0.0, atol=1e-10)
    # noisy markers: still on the manifold, near the truth
    rng = np.random.default_rng(30)
    traj = Pipeline(model).run(t, markers + rng.normal(0.0, 0.002, markers.shape))
    assert traj.converged.all()
    np.testing.assert_allclose(traj.residual, 0.0, atol=1e-10)
    assert np.abs(traj.points[:, 4] - centre).max() < 0.01


# -- the estimators ---------------------------------------------------------------------
ESTIMATORS = [
    ('NewmarkPath', {}, False),
    ('KalmanPath', {'smoother.lag_frames': 5, 'kalman.measurement_noise': 0.05,
                    'kalman.process_noise': 30.0}, False),
    ('KalmanPath', {'kalman.measurement_noise': 0.05, 'kalman.process_noise': 30.0}, True),
    ('EkfPath', {'method': 'ekf', 'kalman.measurement_noise': 0.05,
                 'kalman.process_noise': 1.2}, False),
    ('EkfPath', {'method': 'ekf', 'smoother.lag_frames': 5, 'kalman.measurement_noise': 0.05,
                 'kalman.process_noise': 1.2}, False),
    ('EkfPath', {'method': 'ekf', 'kalman.measurement_noise': 0.05,
                 'kalman.process_noise': 1.2}, True),
]


@pytest.mark.parametrize('name, overrides, zero_lag', ESTIMATORS)
def test_estimators_share_one_interface_and_reset(fourbar, name, overrides, zero_lag):
    """
    Each estimator, driven on its own by frames, its warm starts and its projection, gives
    what the pipeline gives, and the same again after a reset.
    """
    from kc_ros.core import estimators
    from kc_ros.core.frames import FrameBuilder
    truth, markers = make_fourbar_trial('gaussian', duration=0.6)
    markers = planar(markers)
    p = params(overrides)
    pipe = Pipeline(fourbar, p, zero_lag=zero_lag)
    est = pipe.estimator
    assert type(est).__name__ == name and isinstance(est, estimators.Estimator)
    assert (pipe.ekf is not None) == (name == 'EkfPath')
    expected = list(pipe.run(truth.t, markers).q)

    frames = FrameBuilder(fourbar, p['smoother.max_gap'])
    track = estimators.Track(frames.first_guess)
    projection = estimators.FrameProjection(fourbar, pipe.projector, p['outliers.threshold'],
                                            p['outliers.iterations'])
    noise = (p['kalman.measurement_noise'], p['kalman.process_noise'])
    own = {'NewmarkPath': lambda: estimators.NewmarkPath(
               fourbar, NewmarkSmoother(fourbar.n_coords, p['smoother.gamma'],
                                        p['smoother.beta'], p['smoother.cutoff_hz'],
                                        p['smoother.damping']), track, projection),
           'KalmanPath': lambda: estimators.KalmanPath(fourbar, pipe.lag, noise, track,
                                                       projection),
           'EkfPath': lambda: estimators.EkfPath(fourbar, pipe.projector, pipe.lag, noise,
                                                 track, projection)}[name]()

    def run():
        out = []
        for k in range(len(truth.t)):
            out += own.advance(frames.prepare(truth.t[k], markers[k], None, k))
        out += own.flush()
        return out

    first = run()
    assert [e.tag for e in first] == list(range(len(truth.t)))
    np.testing.assert_array_equal(np.array([e.q for e in first]), expected)
    report = own.report()
    assert isinstance(report, dict)
    frames.reset()
    track.reset()
    own.reset()
    assert own.report() == {k: 0 for k in report}
    again = run()
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.q, b.q)
        np.testing.assert_array_equal(a.qdd, b.qdd)
    assert own.report() == report
