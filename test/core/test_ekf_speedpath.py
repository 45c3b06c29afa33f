"""
The compiled kernels of ``method: ekf`` and ``method: kc`` against the solves they replace.

`kc_ros.core.ekf_kernels.kinematic_solve` must give the uncompiled `KinematicSolver.solve`
to the last bit (the EKF's repartitions and restarts hang on thresholds);
`kc_ros.core.kc_projector.KcProjector` the NumPy least-squares KC to rounding.
"""

from pathlib import Path

import numpy as np
import pytest

from kc_ros.core.ekf import ModelEKF, partition
from kc_ros.core.kc_kernels import cholesky_ratio, least_norm, normal_matrix
from kc_ros.core.kc_projector import KcProjector, make_projector
from kc_ros.core.kinematic_solve import KinematicSolver
from kc_ros.core.model import load_model
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import Pipeline
from kc_ros.core.projector import Projector
from kc_ros.studies.benchmark import make_fourbar_trial
from kc_ros.studies.synthetic import chain_model, chain_trial

CONFIG = Path(__file__).resolve().parents[2] / 'config'


@pytest.fixture(scope='module')
def fourbar():
    return load_model(CONFIG / 'fourbar.yaml')


@pytest.fixture(scope='module')
def chain():
    return chain_model()


def consistent_frames(model, count):
    """Consistent configurations of the model's benchmark motion (KCP of its markers)."""
    if model.name == 'fourbar':
        truth, markers = make_fourbar_trial('gaussian', seed=0)
        return [truth.q[k] for k in range(0, 10 * count, 10)]
    t, markers = chain_trial(duration=0.05 * count, rate=100.0, noise=0.0)
    pipe = Pipeline(model, load_params(None, {'method': 'kcp'}))
    out = []
    for k in range(5 * count):
        est = pipe.step(t[k], markers[k])
        if k % 5 == 0:
            assert est.converged and np.isfinite(est.q).all()
            out.append(est.q)
    return out


def solvers(model):
    """A compiled and an uncompiled `KinematicSolver` of the model."""
    fast = KinematicSolver(model, Projector(model, 'kcp'))
    slow = KinematicSolver(model, Projector(model, 'kcp'))
    slow._solve_kernel = None      # the NumPy/SciPy iteration
    assert fast._solve_kernel is not None
    return fast, slow


@pytest.mark.parametrize('name', ['fourbar', 'chain'])
def test_compiled_kinematic_solve_equals_the_uncompiled_one_bit_for_bit(name, request):
    model = request.getfixturevalue(name)
    fast, slow = solvers(model)
    rng = np.random.default_rng(3)
    seen = {'converged': 0, 'failed': 0}
    for q in consistent_frames(model, 4):
        ind = partition(slow.jacobian(q), model.angle_index, model.driver_index)
        # both choose their square row block here (`blocks`, cached per partition)
        T_last = slow.sensitivity(slow.jacobian(q), ind)[0]
        np.testing.assert_array_equal(fast.sensitivity(fast.jacobian(q), ind)[0], T_last)
        k = ind.size
        # small moves (Newton converges) and large ones (it may not: the unconverged path)
        for size in (1e-3, 1e-2, 0.3):
            scale = size * model.length_scale
            z = q[ind] + rng.normal(0.0, scale, k)
            zd, zdd = rng.normal(0.0, 1.0, k), rng.normal(0.0, 10.0, k)
            q_start = q + rng.normal(0.0, 0.1 * scale, q.size)
            a, Ta, ra = fast.solve(z, zd, zdd, q_start, ind, T_last)
            b, Tb, rb = slow.solve(z, zd, zdd, q_start, ind, T_last)
            assert a.converged == b.converged and a.iterations == b.iterations
            for x, y in ((a.q, b.q), (a.qd, b.qd), (a.qdd, b.qdd), (Ta, Tb)):
                np.testing.assert_array_equal(x, y)
            assert ra == rb
            assert (a.residual, a.velocity_residual) == (b.residual, b.velocity_residual)
            seen['converged' if a.converged else 'failed'] += 1
    assert seen['converged'] >= 4


def test_ekf_on_the_compiled_solve_is_the_ekf_on_the_uncompiled_one(fourbar):
    truth, markers = make_fourbar_trial('gaussian', seed=1)
    runs = []
    for compiled in (True, False):
        ekf = ModelEKF(fourbar, Projector(fourbar, 'kcp'), 1.2 ** 2, 0.05)
        if not compiled:
            ekf.solver._solve_kernel = None
        ekf.start(truth.q[0])
        out = []
        for k in range(1, 80):
            m = markers[k, :, :2]
            proj = ekf.step(truth.t[k] - truth.t[k - 1], m, np.ones(fourbar.n_markers))
            out.append(np.concatenate((proj.q, proj.qd, proj.qdd, ekf.x, ekf.P.ravel())))
        runs.append(np.array(out))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_least_norm_is_lstsq_on_regular_and_singular_columns():
    rng = np.random.default_rng(5)
    for rows, cols, rank in ((7, 7, 7), (12, 7, 7), (12, 9, 6), (5, 8, 5)):
        A = rng.normal(size=(rows, rank)) @ rng.normal(size=(rank, cols))
        A[np.abs(A) < 0.3] = 0.0 if rank == cols else A[np.abs(A) < 0.3]
        b = rng.normal(size=rows)
        M, L = np.empty((cols, cols)), np.empty((cols, cols))
        regular = rows >= cols and (normal_matrix(A, M) or cholesky_ratio(M, L) > 1e-6)
        if rank < cols:
            assert not regular
        x = least_norm(A, M, L, regular, b)
        want = np.linalg.lstsq(A, b, rcond=None)[0]
        np.testing.assert_allclose(x, want, rtol=0, atol=1e-10 * np.abs(want).max())


def test_normal_matrix_and_its_factor():
    rng = np.random.default_rng(6)
    A = rng.normal(size=(9, 6))
    A[rng.random(A.shape) < 0.4] = 0.0
    M, L = np.empty((6, 6)), np.empty((6, 6))
    normal_matrix(A, M)
    np.testing.assert_allclose(M, A.T @ A, rtol=1e-14, atol=1e-14)
    ratio = cholesky_ratio(M, L)
    np.testing.assert_allclose(L @ L.T, M, rtol=1e-12, atol=1e-12)
    assert 0.0 < ratio <= 1.0
    M[2, 2] = -1.0
    assert cholesky_ratio(M, L) == 0.0          # not positive definite


@pytest.mark.parametrize('name', ['fourbar', 'chain'])
def test_compiled_kc_is_the_lstsq_kc(name, request):
    model = request.getfixturevalue(name)
    ref, new = Projector(model, 'kc'), make_projector(model, 'kc')
    assert isinstance(new, KcProjector) and not isinstance(make_projector(model), KcProjector)
    rng = np.random.default_rng(7)
    frames = consistent_frames(model, 3)
    for q0 in frames:
        q = q0 + rng.normal(0.0, 2e-3 * model.length_scale, q0.size)
        qd, qdd = rng.normal(0.0, 1.0, q.size), rng.normal(0.0, 10.0, q.size)
        w = np.ones(q.size)
        w[rng.random(q.size) < 0.1] = 0.0
        a = ref.project(q, qd, qdd, w, q_start=q)
        b = new.project(q, qd, qdd, w, q_start=q)
        assert a.converged and b.converged and a.iterations == b.iterations
        np.testing.assert_array_equal(a.free, b.free)
        for x, y in ((a.q, b.q), (a.qd, b.qd), (a.qdd, b.qdd)):
            np.testing.assert_allclose(y, x, rtol=0, atol=1e-11 * max(1.0, np.abs(x).max()))
        assert b.residual < 1e-9 and b.velocity_residual < 1e-9


def test_a_kc_pipeline_projects_with_the_compiled_kc(fourbar):
    pipe = Pipeline(fourbar, load_params(None, {'method': 'kc'}))
    assert isinstance(pipe.projector, KcProjector) and pipe.projector._kc_kernel is not None
    assert not isinstance(Pipeline(fourbar, load_params(None)).projector, KcProjector)
    truth, markers = make_fourbar_trial('gaussian', seed=2)
    ref = Pipeline(fourbar, load_params(None, {'method': 'kc'}))
    ref.projector._kc_kernel = None            # Projector._kc: NumPy least squares
    ref._projection.projector = ref.projector
    n = 60
    for k in range(n):
        a, b = pipe.step(truth.t[k], markers[k]), ref.step(truth.t[k], markers[k])
        assert a.converged == b.converged and a.iterations == b.iterations
        for x, y in ((a.q, b.q), (a.qd, b.qd), (a.qdd, b.qdd)):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-11 * max(1.0, np.abs(y).max()))
