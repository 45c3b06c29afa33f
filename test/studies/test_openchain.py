"""
Tests of kc_ros.studies.openchain: the planar leg with exact truth and the side-by-side
with biorbd.

Oracles: the model's own constraint equations (positions, velocities, accelerations) and
angle definitions at the truth, finite differences of the truth, biorbd's forward
kinematics of the written bioMod, and kc_ros on clean markers.
"""

import sys

import numpy as np
import pytest

from kc_ros import load_params, Pipeline
from kc_ros.studies.openchain import (BiorbdMissingError, compare_with_biorbd, corrupt_markers,
                                      DOF_NAMES, kc_columns, MARKER_NAMES, openchain_biomod,
                                      openchain_model, openchain_truth, PEER_COLUMNS, PeerRow,
                                      run_biorbd, truth_coordinates)

WARMUP = 0.5    # seconds left out of the scores


@pytest.fixture(scope='module')
def truth():
    return openchain_truth(duration=3.0, seed=3)


@pytest.fixture(scope='module')
def model():
    return openchain_model()


@pytest.fixture(scope='module')
def biomod(tmp_path_factory):
    pytest.importorskip('biorbd', reason='biorbd is not installed (pip install biorbd)')
    return openchain_biomod(tmp_path_factory.mktemp('biomod') / 'openchain.bioMod')


def test_truth_shapes_and_ranges(truth):
    n = len(truth.t)
    assert truth.q.shape == truth.qd.shape == truth.qdd.shape == (n, 5)
    assert truth.markers.shape == (n, len(MARKER_NAMES), 3)
    assert truth.dof_names == DOF_NAMES
    np.testing.assert_allclose(np.diff(truth.t), 0.01)
    assert np.all(truth.markers[..., 2] == 0.0)
    knee = truth.q[:, DOF_NAMES.index('knee')]
    assert -1.2 < knee.min() and knee.max() < -0.1     # flexed, never straight


def test_truth_satisfies_the_model_constraints(truth, model):
    cons = model.constraints
    Q, Qd, Qdd = (truth_coordinates(truth, model, k) for k in range(3))
    worst = [0.0, 0.0, 0.0]
    for q, qd, qdd in zip(Q, Qd, Qdd):
        phi, jac = cons.evaluate(q)
        worst[0] = max(worst[0], np.abs(phi).max())
        worst[1] = max(worst[1], np.abs(jac @ qd).max())
        worst[2] = max(worst[2], np.abs(jac @ qdd + cons.convective(q, qd)).max())
    assert max(worst) < 1e-9, worst


def test_model_angles_are_the_truth_joint_angles(truth, model):
    # Phi = 0 holds for theta + pi too: compare the angle definitions themselves.
    Q = truth_coordinates(truth, model)
    first = model.n_points * model.dimension
    for q in Q[::10]:
        diff = model.constraints.angle_values(q) - q[first:]
        np.testing.assert_allclose(np.angle(np.exp(1j * diff)), 0.0, atol=1e-12)
    assert [model.coordinate_names[c] for c in kc_columns(model)] == \
        ['PEL.x', 'PEL.y', 'pelvis_tilt', 'hip', 'knee']
    np.testing.assert_allclose(Q[:, kc_columns(model)], truth.q, atol=1e-15)


def test_truth_derivatives_match_finite_differences():
    h = 1e-4
    tr = openchain_truth(duration=0.05, h=h, seed=5)
    for x, v, a in ((tr.q, tr.qd, tr.qdd),
                    (tr.markers, tr.marker_velocities, tr.marker_accelerations),
                    (tr.points, tr.point_velocities, tr.point_accelerations)):
        fd1 = (x[2:] - x[:-2]) / (2 * h)
        fd2 = (x[2:] - 2 * x[1:-1] + x[:-2]) / h ** 2
        np.testing.assert_allclose(fd1, v[1:-1], atol=1e-5 * max(1.0, np.abs(v).max()))
        np.testing.assert_allclose(fd2, a[1:-1], atol=1e-4 * max(1.0, np.abs(a).max()))


def test_kcp_on_clean_markers_reproduces_the_joint_coordinates(truth, model):
    traj = Pipeline(model, load_params(None, {'method': 'kcp'})).run(truth.t, truth.markers)
    assert not traj.dropped
    keep = truth.t >= WARMUP
    est = traj.q[:, kc_columns(model)]
    assert np.abs(est[keep] - truth.q[keep]).max() < 1e-6


def test_angle_weight_sets_the_model_weights():
    model = openchain_model(angle_weight=0.0)
    np.testing.assert_array_equal(model.weights[model.angle_index], 0.0)
    np.testing.assert_array_equal(openchain_model().weights[model.angle_index], 1.0)


def test_corrupt_markers_noise_and_occlusions(truth):
    noisy = corrupt_markers(truth, sigma=0.005, seed=1, occlusions=[('THI2', 1.0, 1.5)])
    again = corrupt_markers(truth, sigma=0.005, seed=1, occlusions=[('THI2', 1.0, 1.5)])
    np.testing.assert_array_equal(noisy, again)
    hidden = (truth.t >= 1.0) & (truth.t < 1.5)
    k = MARKER_NAMES.index('THI2')
    assert np.isnan(noisy[hidden, k]).all() and np.isfinite(noisy[~hidden]).all()
    err = (noisy - truth.markers)[~hidden][..., :2]
    assert abs(err.std() - 0.005) < 0.0005
    assert np.all(noisy[~hidden][..., 2] == 0.0)


def test_validation_messages(truth):
    with pytest.raises(ValueError, match='unknown marker'):
        corrupt_markers(truth, occlusions=[('NOPE', 0.0, 1.0)])
    with pytest.raises(ValueError, match='is before start'):
        corrupt_markers(truth, occlusions=[('ASIS', 1.0, 0.5)])
    with pytest.raises(ValueError, match='sigma must be'):
        corrupt_markers(truth, sigma=-1.0)
    with pytest.raises(ValueError, match='duration must be'):
        openchain_truth(duration=0.0)
    with pytest.raises(ValueError, match='derivative must be'):
        truth_coordinates(truth, openchain_model(), 3)


def test_missing_biorbd_is_a_clear_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, 'biorbd', None)    # makes `import biorbd` fail
    with pytest.raises(ImportError, match='biorbd is not installed: pip install biorbd'):
        compare_with_biorbd([])
    assert issubclass(BiorbdMissingError, ImportError)


def test_biomod_forward_kinematics_reproduces_the_truth(truth, biomod):
    import biorbd
    bmodel = biorbd.Model(str(biomod))
    assert bmodel.nbQ() == 5
    assert [n.to_string() for n in bmodel.markerNames()] == list(MARKER_NAMES)
    worst = 0.0
    for k in range(0, len(truth.t), 7):
        markers = np.array([m.to_array() for m in bmodel.markers(truth.q[k])])
        worst = max(worst, np.abs(markers - truth.markers[k]).max())
    assert worst < 1e-9


def test_biorbd_filter_carries_occluded_markers(truth, biomod):
    import biorbd
    bmodel = biorbd.Model(str(biomod))
    noisy = corrupt_markers(truth, sigma=0.002, seed=2,
                            occlusions=[('THI2', 1.0, 1.5), ('ASIS', 2.0, 2.2)])
    q, qd, qdd, seconds = run_biorbd(bmodel, truth.t, noisy, noise_factor=1e-8)
    assert np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(qdd).all()
    keep = truth.t >= WARMUP
    assert np.abs(q[keep] - truth.q[keep]).max() < 0.1
    assert seconds > 0


def test_compare_with_biorbd_rows(biomod):
    runs = [('kcp newmark 3.5/40', {'method': 'kcp', 'smoother.gamma': 3.5,
                                    'smoother.beta': 40.0}),
            ('kcp 6 Hz', {'method': 'kcp', 'smoother.cutoff_hz': 6.0})]
    rows = compare_with_biorbd(runs, seed=1, duration=2.0, noise_factors=(1e-9, 1e-8))
    assert [r.label for r in rows[:2]] == [label for label, _ in runs]
    assert len(rows) == len(runs) + 1
    assert rows[-1].label.startswith('biorbd EKF nf=') and 'best of 2' in rows[-1].label
    for row in rows:
        assert isinstance(row, PeerRow) and len(row) == len(PEER_COLUMNS) + 1
        assert np.isfinite(row[1:]).all(), row
    # Positions are scored in units of the signal: a few percent to a few tens.
    assert all(0.0 < r.eta_q < 100.0 for r in rows)
