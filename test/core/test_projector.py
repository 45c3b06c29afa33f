"""
Tests of kc_ros.core.projector: KCP (eqs. 9-12), the KC baseline (eqs. 7-8) and raw.

Oracles: the exact four-bar of kc_ros.studies.benchmark, the KKT system of each
equality-constrained least-squares problem solved densely, the first-order
optimality condition of the position problem, and the NumPy reference of the
compiled kernel.
"""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kc_ros import calibrate, load_model
from kc_ros.core.model import model_from_dict
from kc_ros.core.projector import METHODS, Projector
from kc_ros.studies.benchmark import FourBarGeometry, fourbar_truth

CONFIG = Path(__file__).resolve().parents[2] / 'config'
PENALTIES = (1e2, 1e4, 1e6, 1e8)
CRANK, ROCKER = 4, 5
P2 = [2, 3]


@pytest.fixture(scope='module')
def fourbar():
    return load_model(CONFIG / 'fourbar.yaml')


@pytest.fixture(scope='module')
def truth():
    rng = np.random.default_rng(2024)
    return fourbar_truth(np.sort(rng.uniform(0.0, 2.0, 6)))


def noisy(truth, k, rng, sigma=0.05):
    """Raw positions, velocities and accelerations near the truth of frame k."""
    return (truth.q[k] + rng.normal(0.0, sigma, 6), truth.qd[k] + rng.normal(0.0, 1.0, 6),
            truth.qdd[k] + rng.normal(0.0, 10.0, 6))


def kkt(J, w, x_star, c):
    """min (x - x*)^T W (x - x*) s.t. J x + c = 0, by the dense KKT system."""
    n, m = J.shape[1], J.shape[0]
    K = np.block([[np.diag(w), J.T], [J, np.zeros((m, m))]])
    sol = np.linalg.lstsq(K, np.concatenate([w * x_star, -c]), rcond=None)[0]
    return sol[:n]


def scale(x):
    return max(1.0, float(np.abs(x).max()))


# -- KCP on the four-bar ----------------------------------------------------------------
@pytest.mark.parametrize('compiled', [True, False], ids=['compiled', 'numpy'])
@pytest.mark.parametrize('penalty', PENALTIES)
def test_kcp_reaches_the_manifolds(fourbar, truth, penalty, compiled):
    rng = np.random.default_rng(int(np.log10(penalty)))
    proj = Projector(fourbar, penalty=penalty, compiled=compiled)
    cons = fourbar.constraints
    L = fourbar.length_scale
    assert L == 8.0
    for k in range(truth.n_frames):
        p = proj.project(*noisy(truth, k, rng), np.ones(6))
        assert p.converged
        assert 1 <= p.iterations <= 20
        phi, J = cons.evaluate(p.q)
        assert np.abs(phi).max() <= 1e-10 * L ** 2
        conv = cons.convective(p.q, p.qd)
        assert np.abs(J @ p.qd).max() <= 1e-10 * scale(J) * scale(p.qd)
        assert np.abs(J @ p.qdd + conv).max() <= 1e-10 * scale(J) * scale(p.qdd)
        assert p.residual == pytest.approx(np.linalg.norm(phi), abs=1e-12)
        assert p.velocity_residual == pytest.approx(np.linalg.norm(J @ p.qd), abs=1e-10)
        assert p.acceleration_residual == pytest.approx(np.linalg.norm(J @ p.qdd + conv),
                                                        abs=1e-9)
        assert not p.free.any() and p.free.shape == (6,)
        assert p.multipliers.shape == (5,)


@pytest.mark.parametrize('weights', [np.ones(6), np.array([1.0, 2.0, 0.5, 3.0, 0.1, 10.0])],
                         ids=['identity', 'diagonal'])
def test_kcp_positions_are_optimal_and_independent_of_penalty(fourbar, truth, weights):
    rng = np.random.default_rng(5)
    cons = fourbar.constraints
    for k in range(truth.n_frames):
        q_star, qd_star, qdd_star = noisy(truth, k, rng)
        results = [Projector(fourbar, penalty=a).project(q_star, qd_star, qdd_star, weights)
                   for a in PENALTIES]
        for alpha, p in zip(PENALTIES, results):
            np.testing.assert_allclose(p.q, results[2].q, rtol=0, atol=1e-10)
            # first-order optimality: W (q - q*) in the row space of Phi_q, and the
            # multipliers are those of W (q - q*) + Phi_q^T lambda = 0
            J = cons.jacobian(p.q)
            g = weights * (p.q - q_star)
            mu = np.linalg.lstsq(J.T, g, rcond=None)[0]
            assert np.abs(J.T @ mu - g).max() <= 1e-9 * scale(g)
            # (the multipliers are known to about alpha |Phi|: a sanity check of sign and size)
            assert np.abs(g + J.T @ p.multipliers).max() <= \
                1e-6 * np.abs(g).max() + 1e-13 * alpha * scale(J)
        # the projection is near the truth (noise 5 cm) and is not the raw input
        assert np.abs(results[2].q - truth.q[k]).max() < 0.2
        assert np.abs(results[2].q - q_star).max() > 1e-3


@pytest.mark.parametrize('penalty', PENALTIES)
def test_kcp_velocities_and_accelerations_solve_their_kkt_systems(fourbar, truth, penalty):
    rng = np.random.default_rng(6)
    cons = fourbar.constraints
    w = np.array([1.0, 2.0, 0.5, 3.0, 0.1, 10.0])
    # present accuracy: about 2e-14 alpha relative (see the xfail test below)
    tol = max(1e-10, 1e-12 * penalty)
    proj = Projector(fourbar, penalty=penalty)
    for k in range(truth.n_frames):
        q_star, qd_star, qdd_star = noisy(truth, k, rng)
        p = proj.project(q_star, qd_star, qdd_star, w)
        J = cons.jacobian(p.q)
        qd_ref = kkt(J, w, qd_star, np.zeros(5))
        np.testing.assert_allclose(p.qd, qd_ref, rtol=0, atol=tol * scale(qd_ref))
        qdd_ref = kkt(J, w, qdd_star, cons.convective(p.q, p.qd))
        np.testing.assert_allclose(p.qdd, qdd_ref, rtol=0, atol=tol * scale(qdd_ref))


@pytest.mark.parametrize('compiled', [True, False], ids=['compiled', 'numpy'])
def test_kcp_velocities_exact_at_high_penalty(fourbar, truth, compiled):
    rng = np.random.default_rng(7)
    cons = fourbar.constraints
    proj = Projector(fourbar, penalty=1e8, compiled=compiled)
    for k in range(truth.n_frames):
        p = proj.project(truth.q[k], truth.qd[k], truth.qdd[k], np.ones(6))
        np.testing.assert_allclose(p.qd, truth.qd[k], rtol=0, atol=1e-10 * scale(truth.qd))
        np.testing.assert_allclose(p.qdd, truth.qdd[k], rtol=0, atol=1e-10 * scale(truth.qdd))
        q_star, qd_star, qdd_star = noisy(truth, k, rng)
        p = proj.project(q_star, qd_star, qdd_star, np.ones(6))
        J = cons.jacobian(p.q)
        qd_ref = kkt(J, np.ones(6), qd_star, np.zeros(5))
        np.testing.assert_allclose(p.qd, qd_ref, rtol=0, atol=1e-10 * scale(qd_ref))


def test_consistent_input_is_returned_unchanged(fourbar, truth):
    for compiled in (True, False):
        proj = Projector(fourbar, compiled=compiled)
        for k in range(truth.n_frames):
            p = proj.project(truth.q[k], truth.qd[k], truth.qdd[k], np.ones(6))
            assert p.converged and p.iterations == 1
            np.testing.assert_allclose(p.q, truth.q[k], rtol=0, atol=1e-13)
            # eps alpha |J|^2 |x| ~ 3e-8 relative at the default alpha = 1e6
            np.testing.assert_allclose(p.qd, truth.qd[k], rtol=0, atol=1e-7 * scale(p.qd))
            np.testing.assert_allclose(p.qdd, truth.qdd[k], rtol=0, atol=1e-7 * scale(p.qdd))
            np.testing.assert_allclose(p.multipliers, 0.0, atol=1e-13 * proj.alpha)


@pytest.mark.parametrize('penalty', [1e4, 1e6])
def test_compiled_equals_numpy_reference(fourbar, truth, penalty):
    rng = np.random.default_rng(8)
    compiled = Projector(fourbar, penalty=penalty)
    reference = Projector(fourbar, penalty=penalty, compiled=False)
    assert compiled._kernel is not None and reference._kernel is None
    weights = [np.ones(6), np.array([1.0, 1.0, 0.0, 0.0, 1.0, 0.0]),
               np.array([0.3, 0.3, 2.0, 2.0, 0.0, 5.0])]
    for k in range(truth.n_frames):
        q_star, qd_star, qdd_star = noisy(truth, k, rng)
        lam = rng.normal(0.0, 1e-3, 5)
        for w in weights:
            a = compiled.project(q_star, qd_star, qdd_star, w, multipliers=lam)
            b = reference.project(q_star, qd_star, qdd_star, w, multipliers=lam)
            assert a.converged and b.converged
            np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-10)
            # each carries its own round-off of eps alpha |J|^2 |x| (the xfail above)
            for field in ('qd', 'qdd'):
                x, y = getattr(a, field), getattr(b, field)
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-12 * penalty * scale(y),
                                           err_msg=field)
            np.testing.assert_allclose(a.multipliers, b.multipliers, rtol=1e-6,
                                       atol=1e-13 * penalty)
            np.testing.assert_array_equal(a.free, b.free)
            assert abs(a.iterations - b.iterations) <= 1


def test_warm_start_gives_the_same_solution(fourbar, truth):
    rng = np.random.default_rng(9)
    proj = Projector(fourbar)
    q_star, qd_star, qdd_star = noisy(truth, 0, rng)
    cold = proj.project(q_star, qd_star, qdd_star, np.ones(6))
    warm = proj.project(q_star, qd_star, qdd_star, np.ones(6), q_start=cold.q,
                        multipliers=cold.multipliers)
    np.testing.assert_allclose(warm.q, cold.q, rtol=0, atol=1e-10)
    assert warm.iterations <= 2 < cold.iterations


# -- weight-0 coordinates -----------------------------------------------------------------
@pytest.mark.parametrize('compiled', [True, False], ids=['compiled', 'numpy'])
@pytest.mark.parametrize('rocker_seen', [True, False])
def test_missing_marker_filled_exactly(fourbar, truth, compiled, rocker_seen):
    rng = np.random.default_rng(10)
    proj = Projector(fourbar, compiled=compiled)
    w = np.array([1.0, 1.0, 0.0, 0.0, 1.0, 1.0 if rocker_seen else 0.0])
    missing = w == 0
    for k in range(truth.n_frames):
        q_star = truth.q[k].copy()
        q_star[missing] = np.nan                      # not read: weight 0
        qd_star, qdd_star = truth.qd[k].copy(), truth.qdd[k].copy()
        qd_star[missing] = np.nan
        qdd_star[missing] = np.nan
        q_start = np.where(missing, truth.q[k] + rng.normal(0.0, 0.05, 6), truth.q[k])
        p = proj.project(q_star, qd_star, qdd_star, w, q_start=q_start)
        assert p.converged
        assert not p.free.any()
        np.testing.assert_allclose(p.q, truth.q[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose(p.qd, truth.qd[k], rtol=0, atol=1e-6)
        np.testing.assert_allclose(p.qdd, truth.qdd[k], rtol=0, atol=1e-5)


def chain_model():
    """A two-link open chain from a fixed point: Q can rotate about P."""
    return model_from_dict({'dimension': 2, 'markers': ['P', 'Q'], 'fixed': {'A': [0.0, 0.0]},
                            'links': [['A', 'P', 1.0], ['P', 'Q', 1.0]]})


@pytest.mark.parametrize('compiled', [True, False], ids=['compiled', 'numpy'])
def test_undetermined_weight_zero_point_is_reported_free(compiled):
    model = chain_model()
    proj = Projector(model, compiled=compiled)
    q_star = np.array([0.6, 0.8, 0.6 + np.cos(0.3) + 0.03, 0.8 + np.sin(0.3) - 0.02])
    w = np.array([1.0, 1.0, 0.0, 0.0])
    p = proj.project(q_star, np.zeros(4), np.zeros(4), w)
    np.testing.assert_array_equal(p.free, [False, False, True, True])
    assert p.converged
    assert np.abs(model.constraints.phi(p.q)).max() < 1e-10
    # the pull towards the start value keeps Q near where it was
    np.testing.assert_allclose(p.q[:2], [0.6, 0.8], atol=1e-12)
    assert np.linalg.norm(p.q[2:] - q_star[2:]) < 0.05
    # measured, Q is determined
    p = proj.project(q_star, np.zeros(4), np.zeros(4), np.ones(4))
    assert not p.free.any()
    # the free pattern is the same whatever the frame (cached per pattern)
    p = proj.project(q_star + 0.01, np.zeros(4), np.zeros(4), w)
    np.testing.assert_array_equal(p.free, [False, False, True, True])


# -- KC ---------------------------------------------------------------------------------------
@pytest.mark.parametrize('compiled', [True, False], ids=['compiled', 'numpy'])
def test_kc_with_exact_driver_recovers_the_truth(fourbar, truth, compiled):
    rng = np.random.default_rng(11)
    proj = Projector(fourbar, method='kc', compiled=compiled)
    for k in range(truth.n_frames):
        q_star, qd_star, qdd_star = noisy(truth, k, rng)
        q_star[CRANK], qd_star[CRANK], qdd_star[CRANK] = truth.q[k, CRANK], \
            truth.qd[k, CRANK], truth.qdd[k, CRANK]
        p = proj.project(q_star, qd_star, qdd_star, np.ones(6))
        assert p.converged and not p.free.any()
        np.testing.assert_allclose(p.q, truth.q[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose(p.qd, truth.qd[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose(p.qdd, truth.qdd[k], rtol=0, atol=1e-7)


def test_kc_holds_the_drivers_at_measured_values(fourbar, truth):
    rng = np.random.default_rng(12)
    cons = fourbar.constraints
    proj = Projector(fourbar, method='kc')
    for k in range(truth.n_frames):
        q_star, qd_star, qdd_star = noisy(truth, k, rng)
        qdd_star[CRANK] = 0.0
        p = proj.project(q_star, qd_star, qdd_star, np.ones(6))
        assert p.converged
        assert p.q[CRANK] == q_star[CRANK]
        assert p.qd[CRANK] == qd_star[CRANK]
        assert p.qdd[CRANK] == qdd_star[CRANK]
        phi, J = cons.evaluate(p.q)
        assert np.abs(phi).max() <= 1e-10 * fourbar.length_scale ** 2
        np.testing.assert_allclose(J @ p.qd, 0.0, atol=1e-10 * scale(p.qd))
        np.testing.assert_allclose(J @ p.qdd + cons.convective(p.q, p.qd), 0.0,
                                   atol=1e-9 * scale(p.qdd))
        # the oracle: the exact four-bar driven at the measured crank angle and speed
        exact = fourbar_truth([0.0], FourBarGeometry(crank_phase=q_star[CRANK],
                                                     crank_speed=qd_star[CRANK]))
        np.testing.assert_allclose(p.q[:CRANK], exact.q[0, :CRANK], atol=1e-9)
        rocker = exact.q[0, ROCKER] + 2 * np.pi * np.round(
            (p.q[ROCKER] - exact.q[0, ROCKER]) / (2 * np.pi))
        assert p.q[ROCKER] == pytest.approx(rocker, abs=1e-9)
        np.testing.assert_allclose(p.qd, exact.qd[0], atol=1e-9)
        np.testing.assert_allclose(p.qdd, exact.qdd[0], atol=1e-7)


# -- raw ----------------------------------------------------------------------------------
def test_raw_passes_through(fourbar, truth):
    rng = np.random.default_rng(13)
    proj = Projector(fourbar, method='raw')
    cons = fourbar.constraints
    q_star, qd_star, qdd_star = noisy(truth, 0, rng)
    p = proj.project(q_star, qd_star, qdd_star, np.ones(6))
    np.testing.assert_array_equal(p.q, q_star)
    np.testing.assert_array_equal(p.qd, qd_star)
    np.testing.assert_array_equal(p.qdd, qdd_star)
    assert p.q is not q_star
    phi, J = cons.evaluate(q_star)
    assert p.residual == pytest.approx(np.linalg.norm(phi), rel=1e-14)
    assert p.velocity_residual == pytest.approx(np.linalg.norm(J @ qd_star), rel=1e-14)
    assert p.acceleration_residual == pytest.approx(
        np.linalg.norm(J @ qdd_star + cons.convective(q_star, qd_star)), rel=1e-14)
    assert p.residual > 1e-3 and p.iterations == 0 and p.converged
    q_star[P2] = np.nan
    p = proj.project(q_star, qd_star, qdd_star, np.ones(6))
    assert np.isnan(p.residual)
    np.testing.assert_array_equal(p.free, np.isnan(q_star))


# -- behaviour at the edges --------------------------------------------------------------
def test_unknown_method_refused(fourbar):
    assert METHODS == ('kcp', 'kc', 'raw')
    with pytest.raises(ValueError, match=r"method must be one of \('kcp', 'kc', 'raw'\), "
                                         r"got 'lsq'"):
        Projector(fourbar, method='lsq')


@pytest.mark.parametrize('compiled', [True, False], ids=['compiled', 'numpy'])
def test_non_convergence_is_reported_not_raised(fourbar, truth, compiled):
    proj = Projector(fourbar, max_iterations=1, compiled=compiled)
    p = proj.project(truth.q[0] + 0.5, truth.qd[0], truth.qdd[0], np.ones(6))
    assert not p.converged and p.iterations == 1
    assert p.residual > 1e-6
    tight = Projector(fourbar, tolerance=1e-30, max_iterations=3, compiled=compiled)
    p = tight.project(truth.q[0] + 0.05, truth.qd[0], truth.qdd[0], np.ones(6))
    assert not p.converged and p.iterations == 3


@pytest.mark.parametrize('compiled', [True, False], ids=['compiled', 'numpy'])
def test_model_without_constraints_projects_to_itself(compiled):
    model = model_from_dict({'dimension': 2, 'markers': ['P']})
    q = np.array([0.3, -0.4])
    p = Projector(model, compiled=compiled).project(q, 2 * q, 3 * q, np.ones(2))
    np.testing.assert_allclose(p.q, q)
    np.testing.assert_allclose(p.qd, 2 * q)
    assert p.converged


# -- a 3D floating body ---------------------------------------------------------------------
LOCAL = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.05], [0.1, 0.3, 0.0], [0.05, 0.1, 0.25]])


def cluster():
    """Four markers on a rigid body, its centre J (unmeasured), and a yaw angle about z."""
    model = model_from_dict({
        'dimension': 3, 'markers': ['M1', 'M2', 'M3', 'M4'],
        'fixed': {'O': [0.0, 0.0, 0.0], 'X': [1.0, 0.0, 0.0], 'Z': [0.0, 0.0, 1.0]},
        'points': {'J': {'between': ['M1', 'M3'], 'at': 0.5}},
        'bodies': {'seg': ['M1', 'M2', 'M3', 'M4', 'J']},
        'angles': {'yaw': {'vector': ['M1', 'M2'], 'reference': ['O', 'X'],
                           'axis': ['O', 'Z']}},
        'drivers': ['yaw']})
    return calibrate(model, LOCAL[None])[0]


def cluster_q(rng):
    R = Rotation.random(random_state=rng).as_matrix()
    markers = LOCAL @ R.T + rng.normal(0.0, 1.0, 3)
    J = 0.5 * (markers[0] + markers[2])
    u = markers[1] - markers[0]
    return np.concatenate([markers.ravel(), J, [np.arctan2(u[1], u[0])]])


@pytest.mark.parametrize('compiled', [True, False], ids=['compiled', 'numpy'])
def test_kcp_3d_body(compiled):
    model = cluster()
    rng = np.random.default_rng(14)
    cons = model.constraints
    proj = Projector(model, compiled=compiled)
    w = model.weights.copy()
    assert np.all(w[12:15] == 0.0) and np.all(w[:12] == 1.0)
    for _ in range(4):
        q = cluster_q(rng)
        np.testing.assert_allclose(cons.phi(q), 0.0, atol=1e-14)
        # exact measurement: J is filled exactly
        p = proj.project(q, np.zeros(16), np.zeros(16), w, q_start=q + (w == 0) * 0.01)
        assert p.converged and not p.free.any()
        np.testing.assert_allclose(p.q, q, atol=1e-9)
        # noisy measurement: on the manifold and optimal
        q_star = q + rng.normal(0.0, 0.005, 16) * (w > 0)
        qd_star = rng.normal(0.0, 1.0, 16)
        p = proj.project(q_star, qd_star, np.zeros(16), w)
        assert p.converged
        phi, J = cons.evaluate(p.q)
        assert np.abs(phi).max() <= 1e-10 * model.length_scale ** 2
        g = w * (p.q - q_star)
        mu = np.linalg.lstsq(J.T, g, rcond=None)[0]
        assert np.abs(J.T @ mu - g).max() <= 1e-8 * scale(g)
        np.testing.assert_allclose(p.qd, kkt(J, np.where(w > 0, w, 1e-9), qd_star * (w > 0),
                                             np.zeros(len(phi))), atol=1e-6)
        # one marker missing: still determined by the rigid body
        w4 = w.copy()
        w4[9:12] = 0.0
        p = proj.project(q, np.zeros(16), np.zeros(16), w4, q_start=q + (w4 == 0) * 0.01)
        assert p.converged and not p.free.any()
        np.testing.assert_allclose(p.q, q, atol=1e-8)
