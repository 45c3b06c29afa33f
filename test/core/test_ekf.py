"""
Tests of kc_ros.core.ekf and of ``method: ekf`` through the pipeline.

Oracles: the rank of Phi_q (a partition has n_coords - rank columns and leaves a
full-rank dependent block); the constraint equations at all three levels,
evaluated from the model on every output frame; the exact four-bar of
kc_ros.studies.benchmark and the exact chain motion of kc_ros.studies.synthetic (its velocities
by central differences of the closed form); the paper's KCP-Newmark(3.5, 40) on
the same trials; the zero-lag (whole-trial) pipeline run on the frames up to n
for the fixed-lag output of frame n - N.
"""

from pathlib import Path

import numpy as np
import pytest

from kc_ros.core.ekf import partition
from kc_ros.core.errors import KcError
from kc_ros.core.kalman import process_noise_from_cutoff
from kc_ros.core.metrics import eta
from kc_ros.core.model import load_model
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import MEASURED, Pipeline, RECONSTRUCTED, UNRECOVERABLE
from kc_ros.studies.benchmark import make_fourbar_trial
from kc_ros.studies.synthetic import chain_coordinates, chain_model, chain_trial

CONFIG = Path(__file__).resolve().parents[2] / 'config'
EKF = {'method': 'ekf', 'kalman.measurement_noise': 0.05, 'kalman.process_noise': 1.2}
CRANK = 4
# Consistency of the outputs, relative to the size of the terms of each equation.
CONSISTENT = 1e-9


@pytest.fixture(scope='module')
def fourbar():
    return load_model(CONFIG / 'fourbar.yaml')


@pytest.fixture(scope='module')
def chain():
    return chain_model()


def planar(markers):
    """(n, 2, 2) marker arrays to the (n, 2, 3) of the API."""
    return np.concatenate([markers, np.zeros(markers.shape[:-1] + (1,))], axis=-1)


def params(overrides=None, **more):
    return load_params(None, overrides=dict(overrides or {}, **more))


def mean_eta(true, est):
    """eta (%) of each coordinate, averaged over the coordinates (the crank's qdd is n/a)."""
    return float(np.nanmean(eta(true, est)))


def residuals(model, q, qd, qdd):
    """
    Relative residuals of Phi = 0, Phi_q qd = 0 and Phi_q qdd + Phidot_q qd = 0 per frame.

    |Phi|_inf / L^2, |J qd|_inf / (|J|_inf |qd|_inf) and
    |J qdd + c|_inf / (|J|_inf |qdd|_inf + |c|_inf), from the model's own equations.
    """
    cons, L = model.constraints, model.length_scale
    out = []
    for qk, vk, ak in zip(q, qd, qdd):
        phi, J = cons.evaluate(qk)
        c = cons.convective(qk, vk)
        nj = np.abs(J).sum(axis=1).max()
        sv = nj * np.abs(vk).max()
        sa = nj * np.abs(ak).max() + np.abs(c).max()
        out.append((np.abs(phi).max() / L ** 2,
                    np.abs(J @ vk).max() / sv if sv > 0 else 0.0,
                    np.abs(J @ ak + c).max() / sa if sa > 0 else 0.0))
    return np.array(out)


def assert_consistent(model, traj, tol=CONSISTENT):
    for x in (traj.q, traj.qd, traj.qdd):
        assert np.isfinite(x).all()
    r = residuals(model, traj.q, traj.qd, traj.qdd)
    assert r.max(axis=0).max() <= tol, r.max(axis=0)


def push_all(pipe, t, markers):
    """Every frame through `push` (tags = input indices), then `flush`; per-push outputs."""
    per_push = [pipe.push(tk, mk, tag=k) for k, (tk, mk) in enumerate(zip(t, markers))]
    return per_push, pipe.flush()


# -- the partition -------------------------------------------------------------------------
def test_partition_of_the_fourbar_is_the_crank(fourbar):
    truth, _ = make_fourbar_trial('none')
    for k in (0, 37, 120, 199):
        J = fourbar.constraints.evaluate(truth.q[k])[1]
        np.testing.assert_array_equal(
            partition(J, fourbar.angle_index, fourbar.driver_index), [CRANK])


def test_partition_of_the_chain_has_no_angles_and_a_regular_dependent_block(chain):
    q = chain_coordinates(chain, np.array([0.0, 0.37]))
    assert chain.point_names[chain.n_markers:] == tuple(f'J{k}' for k in range(1, 8))
    for qk in q:
        phi, J = chain.constraints.evaluate(qk)
        assert np.abs(phi).max() < 1e-12          # the truth assembles the model
        rank = np.linalg.matrix_rank(J)
        ind = partition(J, chain.angle_index)
        assert ind.size == chain.n_coords - rank == 27
        assert np.all(np.diff(ind) > 0)
        assert not np.isin(ind, chain.angle_index).any()
        dep = np.setdiff1d(np.arange(chain.n_coords), ind)
        assert np.linalg.matrix_rank(J[:, dep]) == dep.size
        # with the model's drivers (its joint angles): they are kept, the rest fills up
        with_drivers = partition(J, chain.angle_index, chain.driver_index)
        assert with_drivers.size == ind.size
        assert np.isin(chain.driver_index, with_drivers).all()
        dep = np.setdiff1d(np.arange(chain.n_coords), with_drivers)
        assert np.linalg.matrix_rank(J[:, dep]) == dep.size


# -- the four-bar --------------------------------------------------------------------------
@pytest.mark.parametrize('pattern', ['none', 'gaussian', 'sinusoidal', 'nonstationary'])
def test_ekf_outputs_are_consistent_at_all_three_levels(fourbar, pattern):
    truth, markers = make_fourbar_trial(pattern, 0)
    traj = Pipeline(fourbar, params(EKF)).run(truth.t, planar(markers))
    assert len(traj.t) == len(truth.t) and traj.dropped == []
    assert traj.converged.all()
    assert_consistent(fourbar, traj)     # measured: at most 5e-15 relative


def test_ekf_on_the_clean_fourbar(fourbar):
    truth, markers = make_fourbar_trial('none')
    traj = Pipeline(fourbar, params(EKF)).run(truth.t, planar(markers))
    e_q, e_qd, e_qdd = (eta(truth.q, traj.q), eta(truth.qd, traj.qd),
                        eta(truth.qdd, traj.qdd))
    # measured, worst coordinate: q 0.123 % (P1.y), qd 10.5 % (P1.y), qdd 13.1 % (P2.x);
    # the filter's lag on a clean signal with noise levels set for the noisy ones
    assert np.nanmax(e_q) < 0.15
    assert np.nanmax(e_qd) < 12.0
    assert np.nanmax(e_qdd) < 15.0
    # the crank is the independent coordinate: its speed is tracked to a few percent
    assert e_qd[CRANK] < 9.0                   # measured 7.4 %


@pytest.mark.parametrize('pattern', ['gaussian', 'sinusoidal', 'nonstationary'])
def test_ekf_halves_the_derivative_errors_of_kcp_newmark(fourbar, pattern):
    # The product target: mean eta of qd and of qdd at most half the paper's method's.
    truth, markers = make_fourbar_trial(pattern, 0)
    kcp = Pipeline(fourbar, params()).run(truth.t, planar(markers))
    ekf = Pipeline(fourbar, params(EKF)).run(truth.t, planar(markers))
    # measured (kcp -> ekf): gaussian qd 19.8 -> 8.8, qdd 58.2 -> 23.7; sinusoidal
    # 20.5 -> 8.4, 55.1 -> 16.7; nonstationary 19.4 -> 6.0, 49.0 -> 9.9
    for field in ('qd', 'qdd'):
        true = getattr(truth, field)
        assert mean_eta(true, getattr(ekf, field)) <= 0.5 * mean_eta(true, getattr(kcp, field))


def test_ekf_fills_a_missing_marker(fourbar):
    truth, markers = make_fourbar_trial('gaussian', 0)
    m = planar(markers)
    gap = slice(60, 100)
    for missing in (0, 1):
        mm = m.copy()
        mm[gap, missing] = np.nan
        traj = Pipeline(fourbar, params(EKF)).run(truth.t, mm)
        assert len(traj.t) == len(truth.t)
        assert_consistent(fourbar, traj)
        status = traj.point_status
        assert (status[gap, missing] == RECONSTRUCTED).all()
        assert (status[gap, 1 - missing] == MEASURED).all()
        assert (status[:gap.start] == MEASURED).all() and (status[gap.stop:] == MEASURED).all()
        assert np.isfinite(traj.points[gap]).all()
        # the filled marker follows the truth well inside the noise (sigma 0.1 m);
        # measured RMS error 0.028 m (P1 missing), 0.0073 m (P2 missing)
        err = traj.points[gap, missing, :2] - truth.markers[gap, missing]
        assert np.sqrt(np.mean(err ** 2)) < 0.04


def test_step_is_the_same_loop_as_run(fourbar):
    truth, markers = make_fourbar_trial('sinusoidal', 0)
    pipe = Pipeline(fourbar, params(EKF))
    assert pipe.immediate
    traj = pipe.run(truth.t, planar(markers))
    pipe.reset()
    steps = [pipe.step(tk, mk) for tk, mk in zip(truth.t, planar(markers))]
    for field in ('q', 'qd', 'qdd', 'points', 'point_status'):
        np.testing.assert_array_equal(np.array([getattr(e, field) for e in steps]),
                                      getattr(traj, field), err_msg=field)


# -- the chain -----------------------------------------------------------------------------
def test_ekf_on_the_3d_chain_beats_kcp_newmark(chain):
    t, markers = chain_trial(duration=0.5)       # 50 frames (an EKF frame costs ~20 ms)
    d = 1e-6
    qd_true = (chain_coordinates(chain, t + d) - chain_coordinates(chain, t - d)) / (2.0 * d)
    sd = 0.002                                   # the trial's marker noise, m
    jerk = float(np.sqrt(process_noise_from_cutoff(4.0, sd, 0.01)))
    ekf = Pipeline(chain, params({'method': 'ekf', 'kalman.measurement_noise': sd,
                                  'kalman.process_noise': jerk})).run(t, markers)
    kcp = Pipeline(chain, params()).run(t, markers)
    assert len(ekf.t) == len(t) and ekf.converged.all()
    # measured, worst frame: 9e-16, 5.8e-9, 6.6e-9 (the penalty solve with weight on the
    # 27 independents only is left at about this by its 3 refinements; kcp: 1e-15)
    assert_consistent(chain, ekf, tol=1e-7)
    e_ekf, e_kcp = mean_eta(qd_true, ekf.qd), mean_eta(qd_true, kcp.qd)
    # measured: eta of qd averaged over the 148 coordinates, ekf 21.9 %, kcp 49.0 %
    assert e_ekf < 0.6 * e_kcp, (e_ekf, e_kcp)


def test_ekf_converges_on_every_frame_of_a_smaller_chain():
    model = chain_model(n_bodies=4)
    t, markers = chain_trial(duration=1.0, n_bodies=4)
    sd = 0.002
    jerk = float(np.sqrt(process_noise_from_cutoff(4.0, sd, 0.01)))
    traj = Pipeline(model, params({'method': 'ekf', 'kalman.measurement_noise': sd,
                                   'kalman.process_noise': jerk})).run(t, markers)
    assert traj.converged.all(), np.flatnonzero(~traj.converged)
    assert_consistent(model, traj)
    # Newton on the dependents from the first-order update: 2-3 factorisations a frame
    # (measured: at most 6 iterations, counting the final one)
    assert traj.iterations.max() <= 8, traj.iterations.max()


# -- lag and zero lag ----------------------------------------------------------------------
LAG5 = dict(EKF, **{'smoother.lag_frames': 5})


def test_fixed_lag_returns_every_frame_in_order(fourbar):
    truth, markers = make_fourbar_trial('gaussian', 0)
    m = planar(markers)
    n = len(truth.t)
    pipe = Pipeline(fourbar, params(LAG5))
    assert not pipe.immediate
    per_push, flushed = push_all(pipe, truth.t, m)
    assert [len(o) for o in per_push] == [0] * 5 + [1] * (n - 5)
    for k, out in enumerate(per_push[5:], start=5):
        assert out[0].tag == k - 5
        assert out[0].t == truth.t[k - 5]
    assert [e.tag for e in flushed] == list(range(n - 5, n))
    estimates = [o[0] for o in per_push[5:]] + flushed
    assert [e.tag for e in estimates] == list(range(n))
    traj = Pipeline(fourbar, params(LAG5)).run(truth.t, m)
    np.testing.assert_array_equal(traj.t, truth.t)
    np.testing.assert_array_equal(traj.qd, np.array([e.qd for e in estimates]))
    assert_consistent(fourbar, traj)
    lag0 = Pipeline(fourbar, params(EKF)).run(truth.t, m)
    # measured: qd 8.79 -> 2.81 %, qdd 23.7 -> 18.3 %
    assert mean_eta(truth.qd, traj.qd) < 0.5 * mean_eta(truth.qd, lag0.qd)
    assert mean_eta(truth.qdd, traj.qdd) < 0.9 * mean_eta(truth.qdd, lag0.qdd)


def test_fixed_lag_output_is_the_whole_trial_smoothing_of_the_frames_so_far(fourbar):
    truth, markers = make_fourbar_trial('gaussian', 0)
    m = planar(markers)
    pipe = Pipeline(fourbar, params(LAG5))
    lagged = {e.tag: e for out in push_all(pipe, truth.t, m)[0] for e in out}
    for k in (3, 60, 150):
        offline = Pipeline(fourbar, params(EKF), zero_lag=True)
        for j in range(k + 6):
            offline.push(truth.t[j], m[j], tag=j)
        want = [e for e in offline.flush() if e.tag == k][0]
        for field in ('t', 'q', 'qd', 'qdd'):
            np.testing.assert_allclose(getattr(lagged[k], field), getattr(want, field),
                                       rtol=1e-12, atol=1e-12, err_msg=f'{field} {k}')


def test_zero_lag_smooths_the_whole_trial(fourbar):
    truth, markers = make_fourbar_trial('gaussian', 0)
    m = planar(markers)
    n = len(truth.t)
    pipe = Pipeline(fourbar, params(EKF), zero_lag=True)
    assert not pipe.immediate
    per_push, flushed = push_all(pipe, truth.t, m)
    assert all(out == [] for out in per_push)
    assert [e.tag for e in flushed] == list(range(n))
    np.testing.assert_array_equal([e.t for e in flushed], truth.t)
    traj = Pipeline(fourbar, params(EKF), zero_lag=True).run(truth.t, m)
    assert_consistent(fourbar, traj)
    lag5 = Pipeline(fourbar, params(LAG5)).run(truth.t, m)
    # measured: lag 5 -> zero lag, q 0.334 -> 0.126 %, qd 2.81 -> 0.343 %,
    # qdd 18.3 -> 0.663 %
    for field in ('q', 'qd', 'qdd'):
        true = getattr(truth, field)
        assert mean_eta(true, getattr(traj, field)) < 0.5 * mean_eta(true, getattr(lag5, field))


def test_a_long_gap_restarts_the_smoothing(fourbar):
    # Frames 100-129 dropped: a 0.31 s gap (> smoother.max_gap 0.2 s) restarts the filter,
    # and the whole-trial smoothing is that of the two pieces on their own.
    truth, markers = make_fourbar_trial('gaussian', 0)
    keep = np.r_[0:100, 130:len(truth.t)]
    t, m = truth.t[keep], planar(markers)[keep]
    both = Pipeline(fourbar, params(EKF), zero_lag=True).run(t, m)
    np.testing.assert_array_equal(np.flatnonzero(both.restarted), [0, 100])
    first = Pipeline(fourbar, params(EKF), zero_lag=True).run(t[:100], m[:100])
    second = Pipeline(fourbar, params(EKF), zero_lag=True).run(t[100:], m[100:])
    for field in ('q', 'qd', 'qdd'):
        np.testing.assert_array_equal(getattr(both, field)[:100], getattr(first, field))
    # the stream keeps its angles continuous (the crank is a turn further on)
    turns = (both.q[100:] - second.q)[:, fourbar.angle_index] / (2.0 * np.pi)
    np.testing.assert_allclose(turns, np.round(turns), rtol=0, atol=1e-9)
    both_q = both.q[100:].copy()
    both_q[:, fourbar.angle_index] -= 2.0 * np.pi * np.round(turns)
    # the restart frame's projection starts from the last output: round-off apart
    for got, want in ((both_q, second.q), (both.qd[100:], second.qd),
                      (both.qdd[100:], second.qdd)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    lag = Pipeline(fourbar, params(LAG5)).run(t, m)
    np.testing.assert_array_equal(lag.t, t)
    assert_consistent(fourbar, lag)


@pytest.mark.parametrize('overrides, zero_lag', [
    (LAG5, False),
    ({'method': 'ekf'}, False),                           # kalman.* default to 'auto'
    ({'smoother.cutoff_hz': 'auto'}, False),
    (EKF, True),
])
def test_step_refuses_a_lag_or_an_auto_value(fourbar, overrides, zero_lag):
    truth, markers = make_fourbar_trial('none')
    pipe = Pipeline(fourbar, params(overrides), zero_lag=zero_lag)
    assert not pipe.immediate
    with pytest.raises(KcError, match=r'Pipeline\.step needs smoother\.lag_frames 0 and no '
                                      r"auto value; use push\(\) and flush\(\)"):
        pipe.step(truth.t[0], planar(markers)[0])
    # the refusal leaves the stream untouched: push still takes the first frame
    assert pipe.push(truth.t[0], planar(markers)[0]) == []


# -- measured gait trials (../shared/data) ------------------------------------------------
DATA = Path(__file__).resolve().parents[2].parent / 'shared' / 'data'
MEASURED_TRIALS = [('c3d_sample01_clusters_calibrated.yaml', 'c3dorg_Sample01_Eb015pr.c3d'),
                   ('gait2392_lower_calibrated.yaml', 'opensim_gait2392_subject01_walk1.trc')]


def c3d_walk():
    """The c3d.org walk and its calibrated cluster model (skips without the data)."""
    walk = 'c3dorg_Sample01_Eb015pr.c3d'
    if not (DATA / walk).is_file():
        pytest.skip(f'no measured data at {DATA / walk} (../shared/data next to the project)')
    pytest.importorskip('ezc3d', reason='reading C3D needs ezc3d')
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(CONFIG / 'c3d_sample01_clusters_calibrated.yaml')
    return model, read_mocap(DATA / walk).select(model.marker_names)


@pytest.mark.parametrize('model_file, walk', MEASURED_TRIALS)
def test_ekf_follows_a_measured_walk_consistently(model_file, walk):
    if not (DATA / walk).is_file():
        pytest.skip(f'no measured data at {DATA / walk} (../shared/data next to the project)')
    if walk.endswith('.c3d'):
        pytest.importorskip('ezc3d', reason='reading C3D needs ezc3d')
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(CONFIG / model_file)
    trial = read_mocap(DATA / walk).select(model.marker_names)
    pipe = Pipeline(model, params({'method': 'ekf'}))          # 'auto' noise levels
    traj = pipe.run(trial.t, trial.markers)
    assert len(traj.t) == trial.n_frames and not traj.dropped
    assert traj.converged.all(), np.flatnonzero(~traj.converged)
    # measured: no restart on the gait2392 walk; on the c3d walk 0 or 1, depending on the
    # last bits of the steps (a decision of the gate sits on an edge there): a margin
    assert pipe.ekf_restarts <= (0 if 'gait2392' in model_file else 1)
    # NaN only for points reported unrecoverable, and only missing markers are: on the c3d
    # walk LFT1, unseen for its first 25 frames while the filter is still uncertain, and
    # the left foot, all three markers unseen for the last 4 frames (measured: 25 frames)
    lost = traj.point_status == UNRECOVERABLE
    assert np.isfinite(traj.points[~lost]).all() and np.isnan(traj.points[lost]).all()
    assert not lost[:, model.n_markers:].any()
    assert not (lost[:, :model.n_markers] & np.isfinite(trial.markers).all(axis=2)).any()
    assert lost.any(axis=1).sum() <= 0.06 * len(traj.t)
    ok = np.isfinite(traj.q).all(axis=1)
    r = residuals(model, traj.q[ok], traj.qd[ok], traj.qdd[ok])
    assert r.max(axis=0).max() <= CONSISTENT, r.max(axis=0)
    # the markers stay near the model (centimetres: skin and soft-tissue motion)
    seen = traj.point_status[:, :model.n_markers] == MEASURED
    gap = np.linalg.norm(traj.points[:, :model.n_markers] - trial.markers, axis=2)
    assert np.sqrt(np.mean(gap[seen] ** 2)) < 0.02


def test_diagnostics_report_the_filter_events(fourbar):
    from kc_ros.core.stats import tuning_report
    truth, markers = make_fourbar_trial('gaussian', 0)
    pipe = Pipeline(fourbar, params(EKF))
    pipe.run(truth.t, planar(markers))
    report = tuning_report(pipe)
    assert report['lag_frames'] == '0'
    assert report['ekf.repartitions'] == str(pipe.ekf.repartitions) == '0'   # the crank
    assert report['ekf.projected_updates'] == str(pipe.ekf.nearest_frames)
    assert report['ekf.restarts'] == str(pipe.ekf_restarts) == '0'
    assert 'ekf.restarts' not in tuning_report(Pipeline(fourbar, params()))


def test_diagnostics_of_a_pipeline_still_calibrating(fourbar):
    from kc_ros.core.stats import tuning_report
    open_model = fourbar.with_lengths(np.full(fourbar.lengths.shape, np.nan))
    pipe = Pipeline(open_model, params(EKF, **{'calibration.frames': 10}))
    assert pipe.projector is None and pipe.ekf is None
    assert tuning_report(pipe) == {'lag_frames': '0'}


def test_ekf_down_weights_the_mistracked_c3d_marker():
    from kc_ros.core.pipeline import DOWNWEIGHTED
    model, trial = c3d_walk()
    # the shipped parameter file's threshold; fixed noise values (the ones 'auto' chooses)
    pipe = Pipeline(model, params({'method': 'ekf', 'outliers.threshold': 0.015,
                                   'kalman.measurement_noise': 0.004165,
                                   'kalman.process_noise': 74.8}))
    traj = pipe.run(trial.t, trial.markers)
    assert traj.converged.all()
    # The test is the frame's consistency with the model (as KCP's), not the distance after
    # the update: that one holds the filter's lag behind the swinging foot, and judged on
    # it the left foot lost all its markers at frame 23 and the filter restarted 3 times.
    # With this rule the filter still races (and restarts) after the left foot's markers
    # go, at frame 21, and how often again in the frames after depends on the rounding: 3
    # restarts with one BLAS thread here (the package's setting), 2 with two, 0-1 on other
    # CPUs. The bound keeps a margin over what was seen; it does not make the count stable.
    assert pipe.ekf_restarts <= 4
    i = model.marker_names.index('RSK1')
    down = traj.point_status[140:161, i] == DOWNWEIGHTED
    assert down.sum() > len(down) / 2
    # measured: markers down-weighted on 48 of the 450 frames
    assert (traj.point_status == DOWNWEIGHTED).any(axis=1).sum() < 0.2 * len(traj.t)


def test_smoothing_across_partition_changes(monkeypatch):
    """
    The whole-trial smoother hardly depends on where the partition changes: changing it
    four times (the default thresholds, 3x |T| and 0.2 rcond), it stays near the run that
    keeps one partition. (Mapping the states linearly, without the accelerations' convective
    part, doubled its acceleration error: 32.2 % against 17.5 %.)
    """
    import kc_ros.core.ekf as ekf_module
    from kc_ros.studies.comparison import _scores
    from kc_ros.studies.synthetic import chain_states
    model = chain_model()
    t, markers = chain_trial(duration=2.0, noise_seed=1)
    true = chain_states(model, t)
    sd = 0.002
    fixed = {'method': 'ekf', 'kalman.measurement_noise': sd,
             'kalman.process_noise': float(np.sqrt(process_noise_from_cutoff(8.0, sd, 0.01)))}

    def zero_lag():
        pipe = Pipeline(model, params(fixed), zero_lag=True)
        tr = pipe.run(t, markers)
        assert_consistent(model, tr)
        return np.array(_scores(true, (tr.q, tr.qd, tr.qdd), t)[:3]), pipe.ekf.repartitions

    changed, n_changed = zero_lag()                  # the default thresholds
    monkeypatch.setattr(ekf_module, '_REPARTITION_GROWTH', np.inf)
    monkeypatch.setattr(ekf_module, '_CONDITION_DROP', 0.0)
    kept, n_kept = zero_lag()
    # measured: kept 0.10 / 1.60 / 17.47 %, changed (4 times) 0.10 / 1.64 / 18.47 %
    assert n_kept == 0 and n_changed >= 3
    assert (changed <= 1.2 * kept).all(), (changed, kept)


def test_zero_lag_ekf_over_the_c3d_walk_with_its_parameter_file():
    """
    Every frame out of the whole-trial smoother, restarts included. (A restart used to
    leave the failed update in the smoother beside the restart's state, solved with the
    restart's partition: flush raised and the bag tool wrote no output at all.)
    """
    model, trial = c3d_walk()
    pipe = Pipeline(model, load_params(CONFIG / 'c3d_sample01_node.yaml', {'method': 'ekf'}),
                    zero_lag=True)
    out = []
    for k, (tk, mk) in enumerate(zip(trial.t, trial.markers)):
        out += pipe.push(tk, mk, tag=k)
    out += pipe.flush()
    assert [e.tag for e in out] == list(range(trial.n_frames))
    assert all(e.converged for e in out)
    # measured: 2 restarts; 6 smoothed frames before the first (35-47, where the filter
    # was losing the subject) find no consistent frame and keep their filtered estimate
    assert pipe.ekf_restarts <= 3 and pipe.smoothing_fallbacks <= 0.05 * len(out)
    lost = np.array([e.point_status for e in out]) == UNRECOVERABLE
    q = np.array([e.q for e in out])
    ok = np.isfinite(q).all(axis=1)
    assert ok.sum() >= 0.9 * len(out) and not lost[ok].any()
    r = residuals(model, q[ok], np.array([e.qd for e in out])[ok],
                  np.array([e.qdd for e in out])[ok])
    assert r.max(axis=0).max() <= CONSISTENT, r.max(axis=0)


def test_ekf_on_the_c3d_walk_never_races():
    """
    A poisoned filter state is caught in the frame it appears: no output frame moves a
    marker more than one model length scale per step at its velocity or acceleration.

    On the c3d walk with its parameter file, the left foot's update where LFT1 reappears
    (frame 26) once gave 514 m/s and 1.5e7 m/s^2 before the filter restarted a frame later.
    """
    from kc_ros.core.estimators.ekf_path import _ABSURD
    model, trial = c3d_walk()
    pipe = Pipeline(model, load_params(CONFIG / 'c3d_sample01_node.yaml', {'method': 'ekf'}))
    traj = pipe.run(trial.t, trial.markers)
    assert traj.converged.all()
    h = np.diff(traj.t)
    cols = model.n_markers
    v = np.nanmax(np.linalg.norm(traj.point_velocities[1:, :cols], axis=2), axis=1)
    a = np.nanmax(np.linalg.norm(traj.point_accelerations[1:, :cols], axis=2), axis=1)
    # per coordinate the check bounds |v| h; a point's norm is at most sqrt(3) times that
    limit = np.sqrt(3) * _ABSURD * model.length_scale
    assert np.all(v * h <= limit) and np.all(0.5 * a * h * h <= limit)
    # gait: feet reach a few hundred m/s^2 at heel strike, not thousands
    assert np.nanpercentile(a, 99) < 500.0
