"""
The compiled frame path gives the numbers of the Python one (`kc_ros.core.frame_path`).

`Pipeline.push_batch`, `Pipeline.run` and `Pipeline.step` take runs of ordinary frames
the compiled way and hand the others to `Pipeline.push`; `Stream.push_batch` does the
stream's bookkeeping of such runs at once. Each is compared here, to 1e-12, with the
frame-by-frame Python loop, on streams with drops, restarts and occlusions, and the
compiled way is checked to be taken (else the comparison would be of a path with itself).
"""

from pathlib import Path
import re

import numpy as np
import pytest

from kc_ros import config_path, load_model, load_params, Pipeline
from kc_ros.core.estimates import Trajectory
from kc_ros.core.frame_path import FramePath
from kc_ros.core.stream import Stream
from kc_ros.studies.synthetic import chain_model, chain_trial

ROOT = Path(__file__).resolve().parents[2]
WALK = ROOT.parent / 'shared' / 'data' / 'opensim_walking5.c3d'


def reference(model, params, t, m, tags):
    """The frames pushed one by one the Python way: (Trajectory or None, tags, drops)."""
    pipe = Pipeline(model, params)
    pipe.compiled = False
    ests, drops = [], []
    for k in range(len(t)):
        try:
            ests += pipe.push(t[k], m[k], tag=tags[k])
        except Exception as exc:   # FrameError: the test compares the messages
            drops.append((tags[k], str(exc)))
    out = Trajectory.from_estimates(ests) if ests else None
    return out, [e.tag for e in ests], drops


def assert_same(a, b, tol=1e-12):
    """All fields of two trajectories: integers equal, floats to tol (NaN alike)."""
    assert (a is None) == (b is None)
    if a is None:
        return
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if name == 'dropped':
            assert list(x) == list(y)
            continue
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, name
        assert x.dtype == y.dtype, name
        if x.dtype.kind != 'f':
            np.testing.assert_array_equal(x, y, err_msg=name)
            continue
        np.testing.assert_array_equal(np.isnan(x), np.isnan(y), err_msg=name)
        fin = np.isfinite(x)
        scale = max(1.0, float(np.abs(x[fin]).max(initial=0.0)))
        np.testing.assert_allclose(x[fin], y[fin], rtol=0, atol=tol * scale, err_msg=name)


def check_batch(model, params, t, m, min_compiled):
    """push_batch (in two calls: the stream goes on) == push frame by frame."""
    tags = [f'f{k}' for k in range(len(t))]
    want, want_tags, want_drops = reference(model, params, t, m, tags)
    pipe = Pipeline(model, params)
    half = len(t) // 2
    first = pipe.push_batch(t[:half], m[:half], tags[:half])
    second = pipe.push_batch(t[half:], m[half:], tags[half:])
    got = Trajectory(**{f: np.concatenate([getattr(first.outputs, f), getattr(
        second.outputs, f)]) for f in Trajectory.__dataclass_fields__ if f != 'dropped'},
        dropped=[])
    assert_same(want, got)
    assert first.tags + second.tags == want_tags
    assert [(tag, str(exc)) for tag, exc in first.dropped + second.dropped] == want_drops
    path = FramePath.of(pipe)
    assert path.compiled_frames >= min_compiled * len(t), path.declined
    return pipe


@pytest.fixture(scope='module')
def fourbar():
    from kc_ros.studies.benchmark import make_fourbar_trial
    truth, markers = make_fourbar_trial('gaussian', seed=0)
    return load_model(config_path('fourbar.yaml')), truth.t, markers


def faulty(t, m):
    """A copy with refused, implausible, occluded frames, a long gap and bad stamps."""
    t, m = t.copy(), m.copy()
    t[20] = t[19]                 # not after the previous: refused (stamp_order)
    t[30] = np.nan                # refused (time)
    m[40] = np.nan                # all markers missing: refused
    m[50, 0] = 1e300              # implausible: made missing
    m[60:70, 1] = np.nan          # an occluded marker
    m[80, 1] += 3.0               # a spike
    t[120:] += 0.5                # a gap longer than smoother.max_gap: a restart
    return t, m


def test_fourbar_batch_is_push_frame_by_frame(fourbar):
    model, t, m = fourbar
    check_batch(model, load_params(None, {}), t, m, 0.95)


def test_fourbar_batch_with_faults_is_push_frame_by_frame(fourbar):
    model, t, m = fourbar
    t, m = faulty(t, m)
    pipe = check_batch(model, load_params(None, {}), t, m, 0.7)
    declined = FramePath.of(pipe).declined
    assert declined['time'] and declined['restart'] and declined['all_missing']


def test_fourbar_with_outlier_reweighting_is_push_frame_by_frame(fourbar):
    """outliers.threshold: reweighted frames go the compiled way too, with the same numbers."""
    from kc_ros.core.estimates import DOWNWEIGHTED
    model, t, m = fourbar
    params = load_params(None, {'outliers.threshold': 0.5})
    t2, m2 = faulty(t, m)   # its 3 m spike: rejected (weight 0)
    check_batch(model, params, t2, m2, 0.5)
    m = m.copy()
    m[50:150, 0, 0] += 0.8   # 100 frames with a marker 0.8 m off: down-weighted, not rejected
    pipe = check_batch(model, params, t, m, 0.9)   # so those frames were compiled
    out = pipe.run(t, m)
    # the crank follows the marker part of the way: down-weighted on 63 of the 100 here
    assert (out.point_status[50:150, 0] == DOWNWEIGHTED).mean() > 0.4


def test_the_compiled_outlier_factors_and_their_margin():
    """The kernel's factors are outlier_factors'; a distance on c or 3 c is left to Python."""
    from kc_ros.core.estimators.projection import outlier_factors
    from kc_ros.core.frame_kernels import _outlier_factors
    c = 0.5
    X = np.array([[0.2, 0.0], [1.0, 0.0], [2.0, 0.0], [9.0, 9.0], [0.3, 0.1]])
    q = np.zeros(2 * len(X))
    seen = np.array([True, True, True, False, True])
    out = np.empty(len(X))
    assert _outlier_factors(q, X, seen, c, 2, out)
    r = np.linalg.norm(X, axis=1)
    np.testing.assert_array_equal(out, outlier_factors(r, c, seen))
    assert out.tolist() == [1.0, 0.25, 0.0, 1.0, 1.0]
    for at in (c, 3 * c, c * (1 + 1e-10)):   # on a decision, or within the margin
        assert not _outlier_factors(q, np.array([[at, 0.0]]), np.array([True]), c, 2,
                                    np.empty(1))


def test_fourbar_run_and_step_are_the_python_loop(fourbar):
    """run (compiled) == run with unit weights (the Python loop); step == push."""
    model, t, m = fourbar
    t, m = faulty(t, m)
    params = load_params(None, {'smoother.cutoff_hz': 8.0})   # gamma, beta per step
    pipe = Pipeline(model, params)
    compiled = pipe.run(t, m)
    assert_same(compiled, pipe.run(t, m, weights=np.ones(m.shape[:2])))
    assert FramePath.of(pipe).compiled_frames > len(t) // 2
    a, b = Pipeline(model, params), Pipeline(model, params)
    b.compiled = False
    for k in range(len(t)):
        try:
            got = a.step(t[k], m[k])
        except Exception as exc:
            with pytest.raises(type(exc), match='.'):
                b.push(t[k], m[k])
            continue
        want = b.push(t[k], m[k])[0]
        assert_same(*(Trajectory.from_estimates([e]) for e in (want, got)))
    assert FramePath.of(a).compiled_frames > len(t) // 2


def test_chain40_batch_is_push_frame_by_frame():
    t, m = chain_trial(duration=0.4, rate=100.0, noise=0.002)
    m = m.copy()
    m[10:20, 3] = np.nan         # markers occluded, reconstructed by their bodies
    m[25, :5] = np.nan
    check_batch(chain_model(), load_params(None, {}), t, m, 0.8)


@pytest.mark.parametrize('threshold', [0.0, 0.05])
def test_kc_frames_go_the_compiled_way_as_push(fourbar, threshold):
    # KC (drivers held, Newton for the rest) in the frame kernel: the same numbers, the
    # outlier reweighting included (KC ignores the weights: the passes project the same)
    model, t, m = fourbar
    t, m = faulty(t, m)
    m[50, 1] += 3.0                  # a spike for the reweighting
    params = load_params(None, {'method': 'kc', 'outliers.threshold': threshold})
    pipe = check_batch(model, params, t, m, 0.7)
    assert FramePath.of(pipe).kc


def test_kc_chain_batch_is_push_frame_by_frame():
    # KC leaves coordinates of the chain undetermined (its joint angles drive it, not its
    # markers) and every frame reseats them from the markers' guess: the Python way.
    t, m = chain_trial(duration=0.3, rate=100.0, noise=0.002)
    pipe = check_batch(chain_model(), load_params(None, {'method': 'kc'}), t, m, 0.0)
    assert FramePath.of(pipe).declined['track_free'] > 0.5 * len(t)


def test_labelled_frames_go_the_compiled_way_as_push():
    # Labels first (repair or full), then the compiled step: the numbers and the labels
    # of the Python way, on swapped labels and on shuffled clouds with ghosts.
    t, m = chain_trial(duration=0.4, rate=100.0, noise=0.001, n_bodies=5, per_body=7)
    model = chain_model(5, 7)
    params = load_params(None, {'smoother.cutoff_hz': 6.0,
                                'labelling.distance_tolerance': 0.005})
    m = m.copy()
    m[12:20, 3] = np.nan                    # an occluded marker
    swapped = m.copy()
    swapped[20:24, [0, 1]] = m[20:24, [1, 0]]
    rng = np.random.default_rng(3)
    clouds = []
    for frame in m:
        seen = frame[np.isfinite(frame).all(axis=1)]
        pts = np.concatenate([seen, rng.uniform(-1.0, 1.0, (3, 3))])
        clouds.append(pts[rng.permutation(len(pts))])
    tags = list(range(len(t)))
    for mode, frames in (('repair', swapped), ('full', clouds)):
        p = params.replace({'input.labelling': mode})
        want, want_tags, want_drops = reference(model, p, t, frames, tags)
        pipe = Pipeline(model, p)
        ests = [e for k in range(len(t)) for e in pipe.push(t[k], frames[k], tag=k)]
        assert_same(want, Trajectory.from_estimates(ests))
        assert [e.tag for e in ests] == want_tags and not want_drops
        assert FramePath.of(pipe).compiled_frames >= 0.7 * len(t), FramePath.of(pipe).declined
        # the labeller acted (outputs equal to the Python way's: so were its labels)
        assert pipe.labeller.counts()['relabelled' if mode == 'repair' else 'ghosts'] > 0


def test_frames_after_an_unseen_body_go_the_compiled_way_as_push():
    # The last body of the chain unseen for 30 frames: its points are undetermined (held)
    # and the frames after the first of them are ordinary until its markers come back
    # (then its points start from their own markers: the Python way).
    t, m = chain_trial(duration=0.6, rate=100.0, noise=0.002)
    m = m.copy()
    m[10:40, 35:] = np.nan
    m[22, 3] = np.nan            # and another pattern among them
    pipe = check_batch(chain_model(), load_params(None, {}), t, m, 0.85)
    assert pipe._track.placed       # the patterns met with held points


class _Forgetful(dict):
    """A `Track.placed` that keeps nothing: every frame computes its placed points."""

    def setdefault(self, key, value):
        return value


def test_the_placed_patterns_change_no_output():
    t, m = chain_trial(duration=0.6, rate=100.0, noise=0.002)
    m = m.copy()
    m[10:40, 35:] = np.nan
    m[15:30, :5] = np.nan
    params = load_params(None, {})
    want, _, _ = reference(chain_model(), params, t, m, [None] * len(t))
    pipe = Pipeline(chain_model(), params)
    pipe.compiled = False
    pipe._track.placed = _Forgetful()
    ests = [e for k in range(len(t)) for e in pipe.push(t[k], m[k])]
    assert_same(want, Trajectory.from_estimates(ests))


def test_bodies_barely_seen_project_their_determined_part_as_push():
    # The first body unseen and the second with 1 of its 5 markers for 30 frames: the full
    # projection fails, the determined part converges; later frames of that pattern go
    # that way first.
    t, m = chain_trial(duration=0.6, rate=100.0, noise=0.002)
    m = m.copy()
    m[10:40, :9] = np.nan
    pipe = check_batch(chain_model(), load_params(None, {}), t, m, 0.4)
    assert pipe.projector.unconverged
    # the kernel's failed full projection was not done again the Python way
    assert FramePath.of(pipe).declined['full_failed'] >= 1
    after = pipe.run(t, m)          # run starts a new stream: what it met is forgotten
    fresh = Pipeline(chain_model(), load_params(None, {})).run(t, m)
    assert_same(fresh, after, tol=0.0)
    assert np.asarray(after.converged).all()


@pytest.mark.skipif(not WALK.is_file(), reason=f'the measured trial {WALK} is absent')
def test_a_measured_walk_with_occlusions_is_push_frame_by_frame():
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(config_path('walking5_clusters_calibrated.yaml'))
    params = load_params(config_path('walking5_node.yaml'), {'outliers.threshold': 0.0})
    trial = read_mocap(WALK).select(model.marker_names)
    seen = np.isfinite(trial.markers).all(axis=(1, 2))
    start = int(np.flatnonzero(seen)[0]) - 20     # the subject entering: occlusions
    window = slice(max(start, 0), max(start, 0) + 200)
    t, m = trial.t[window], trial.markers[window]
    assert not np.isfinite(m).all()
    check_batch(model, params, t, m, 0.3)
    # with the trial's own outlier threshold (15 mm), and a 10 cm spike
    m = m.copy()
    m[150, 5] += 0.1
    check_batch(model, load_params(config_path('walking5_node.yaml')), t, m, 0.3)


def stream_case(fourbar, batch):
    """The four-bar with faults and a run of jumping stamps through a Stream with a clock."""
    model, t, m = fourbar
    t, m = faulty(t, m)
    t[150:154] += 100.0           # jumps, refused, then a restart at the stamps after
    t[154:] += 100.0
    tags = [k if not np.isfinite(tk) else int(round(tk * 1e9)) for k, tk in enumerate(t)]
    params = load_params(None, {'diagnostics_period': 0.1, 'input.stamp_jump_frames': 3})
    stream = Stream(Pipeline(model, params), clock=int)
    stream.pipeline.compiled = batch     # the per-frame reference: all the Python way
    step = (stream.push_batch if batch else stream.push_each)(t[:90], m[:90], tags[:90])
    more = (stream.push_batch if batch else stream.push_each)(t[90:], m[90:], tags[90:])
    return stream, step, more


TIMING = ('ms', 'rate', 'seconds', 'latency', 'cpu')


def wall(value):
    """A value with the wall-clock durations of its message taken out."""
    return re.sub(r'[0-9.e+-]+ s\b', '_ s', value) if isinstance(value, str) else value


def test_stream_batch_is_the_per_frame_loop(fourbar):
    want_stream, *want = stream_case(fourbar, batch=False)
    got_stream, *got = stream_case(fourbar, batch=True)
    for a, b in zip(want, got):
        assert_same(a.outputs, b.outputs)
        assert a.tags == b.tags
        assert a.drops == b.drops
        assert [k for k, _ in a.diagnostics] == [k for k, _ in b.diagnostics]
        for (_, x), (_, y) in zip(a.diagnostics, b.diagnostics):
            keep = [key for key in x if not any(w in key for w in TIMING)]
            assert {key: wall(x[key]) for key in keep} == {key: wall(y.get(key))
                                                           for key in keep}
    assert len(want[0].diagnostics) >= 5 and want[1].drops
    for name in ('received', 'published', 'not_converged', 'n_ok', 'iterations_sum',
                 'restarts', 'stamp_restarts', 'dropped', 'res_max', 'downweighted'):
        assert getattr(got_stream.stats, name) == getattr(want_stream.stats, name), name
    assert got_stream.worst == want_stream.worst
    assert got_stream.first_drops == want_stream.first_drops
    assert got_stream.last_tag == want_stream.last_tag
    assert want_stream.stats.stamp_restarts == 1
    assert FramePath.of(got_stream.pipeline).compiled_frames > 100


def test_the_sparse_kcp_kernel_is_the_dense_one(fourbar):
    """
    kcp_fast gives _kernels.kcp's numbers on the frames of streams with occlusions, alone
    and as the projector's kernel (`SparseKcp`).
    """
    from kc_ros.core._kernels import kcp as dense
    from kc_ros.core.kcp_kernel import jacobian_pattern
    from kc_ros.core.kcp_solve import kcp_fast, workspace
    model, t, m = fourbar
    ct, cm = chain_trial(duration=0.1, rate=100.0, noise=0.002)
    cm = cm.copy()
    cm[3:6, 2] = np.nan
    for model, t, m in ((model, *faulty(t, m)), (chain_model(), ct, cm)):
        pipe = Pipeline(model, load_params(None, {}))
        pipe.compiled = False    # every frame through the projector's kernel
        calls, kernel = [], pipe.projector._kernel
        pipe.projector._kernel = lambda *a: (calls.append(a), kernel(*a))[1]
        for k in range(len(t)):
            try:
                pipe.push(t[k], m[k])
            except Exception:   # the refused frames of `faulty`
                pass
        assert len(calls) >= 8
        _, _, pairs, L2, angp, const = pipe.projector.kernel_args
        n = model.n_coords
        pattern = jacobian_pattern(n, model.dimension, model.n_points, pairs, angp)
        ws = workspace(n, *pattern)
        zero_weight = 0
        for a in calls:
            want = dense(*a)
            q, qd, qdd, lam = np.empty(n), np.empty(n), np.empty(n), np.array(a[5])
            ok, *got = kcp_fast(*a[:5], *a[6:], *pattern, ws, q, qd, qdd, lam)
            assert ok
            for x, y in zip((q, qd, qdd, lam), want[:4]):
                np.testing.assert_array_equal(x, y)
            assert got == [want[5], want[6], want[7], want[8], want[9]]
            for x, y in zip(kernel(*a), want):
                np.testing.assert_array_equal(x, y)
            zero_weight += bool((a[3][:model.n_markers * model.dimension] <= 0).any())
        assert zero_weight >= 2    # frames with occluded markers among them


@pytest.mark.parametrize('name', ['fourbar.yaml', 'chain40', 'walking5_clusters_calibrated.yaml'])
def test_the_sparse_constraint_kernels_are_the_dense_ones(name):
    """
    kcp_kernel's evaluate, convective and angle_values (the EKF's and the sparse
    projection's) give _kernels' numbers to the bit, at configurations near and far from
    the model (random points and angles, constants among the points where the model has
    them).
    """
    from kc_ros.core import _kernels as dense, kcp_kernel as sparse
    from kc_ros.core.projector import Projector
    model = chain_model() if name == 'chain40' else load_model(config_path(name))
    dim, n_pts, pairs, L2, angp, const = Projector(model).kernel_args
    n, m = model.n_coords, model.constraints.n_constraints
    pattern = sparse.jacobian_pattern(n, dim, n_pts, pairs, angp)
    rng = np.random.default_rng(7)
    for scale in (1e-3, 1.0, 30.0):
        q = rng.standard_normal(n) * scale * model.length_scale
        q[n_pts * dim:] = rng.uniform(-np.pi, np.pi, n - n_pts * dim)
        qd = rng.standard_normal(n)
        for jac in (True, False):
            want_phi, want_J = np.empty(m), np.zeros((m, n))
            dense.evaluate(q, dim, n_pts, pairs, L2, angp, const, want_phi, want_J, jac)
            phi, J = np.empty(m), np.zeros((m, n))
            sparse.evaluate(q, dim, n_pts, pairs, L2, angp, const, *pattern, phi, J, jac)
            np.testing.assert_array_equal(phi, want_phi)
            if jac:
                np.testing.assert_array_equal(J, want_J)
        want, got = np.empty(m), np.empty(m)
        dense.convective(q, qd, dim, n_pts, pairs, angp, const, want)
        sparse.convective(q, qd, dim, n_pts, pairs, angp, const, got)
        np.testing.assert_array_equal(got, want)
        want, got = np.empty(len(angp)), np.empty(len(angp))
        dense.angle_values(q, dim, n_pts, angp, const, want)
        sparse.angle_values(q, dim, n_pts, angp, const, got)
        np.testing.assert_array_equal(got, want)
    assert len(angp) > 0 or name != 'fourbar.yaml'
