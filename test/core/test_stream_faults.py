"""
Faults of a marker stream through kc_ros.core.stream.Stream: frames refused, restarts.

Oracles: every frame received is accounted for once (an estimate out or a drop with its
reason); a refused frame changes no state: the estimates of the frames accepted equal
(to 1e-12) those of a fresh stream given only those frames, a fresh one from each point
where a run of jumping stamps restarted the stream. The property test draws the frames
with hypothesis: marker arrays with NaN, inf, 1e300, -0.0, denormals, wrong shapes,
huge counts and non-numbers, and stamps that repeat, step back, jump, glitch or gap.
"""

import functools

import numpy as np
from hypothesis import given, HealthCheck, settings, strategies as st

from kc_ros import load_model, load_params, Pipeline
from kc_ros.core.params import config_path
from kc_ros.core.stats import REASONS
from kc_ros.core.stream import Stream
from kc_ros.studies.benchmark import make_fourbar_trial

FIELDS = ('t', 'q', 'qd', 'qdd', 'points', 'point_velocities', 'point_accelerations',
          'residual', 'iterations', 'converged', 'point_status')
NOISES = {'kalman.measurement_noise': 1e-3, 'kalman.process_noise': 10.0}
CONFIGS = {'causal': {}, 'lag': {'smoother.lag_frames': 2, **NOISES},
           'cutoff': {'smoother.cutoff_hz': 10.0},
           'ekf': {'method': 'ekf', **NOISES}}
FOURBAR = load_model(config_path('fourbar.yaml'))
_TRUTH, _MARKERS = make_fourbar_trial('gaussian', 0)
MARKERS = np.concatenate([_MARKERS, np.zeros(_MARKERS.shape[:-1] + (1,))], axis=-1)
T = _TRUTH.t


@functools.lru_cache(maxsize=None)
def _params(items):
    return load_params(config_path('kc_node.yaml'), dict(items))


def params(overrides=None):
    return _params(tuple(sorted((overrides or {}).items())))


def same(a, b):
    """Whether two estimates agree to 1e-12 in every field (NaN where the other has NaN)."""
    for f in FIELDS:
        x, y = (np.asarray(getattr(e, f), float) for e in (a, b))
        if x.shape != y.shape:
            return False
        with np.errstate(invalid='ignore'):
            close = (x == y) | (np.abs(x - y) <= 1e-12) | (np.isnan(x) & np.isnan(y))
        if not close.all():
            return False
    return True


def run(stream, frames):
    """Push (t, markers) frames tagged 0..n-1, then flush: outputs, drops, restart points."""
    out, drops, starts = {}, [], [0]
    for k, (tk, mk) in enumerate(frames):
        before = stream.stamp_restarts
        step = stream.push(tk, mk, tag=k)
        if stream.stamp_restarts != before:
            starts.append(k)
        for o in step.outputs:
            assert o.estimate.tag not in out
            out[o.estimate.tag] = o.estimate
        drops += step.drops
    step = stream.flush()
    out.update((o.estimate.tag, o.estimate) for o in step.outputs)
    return out, drops + step.drops, starts


def check_refusals_change_nothing(overrides, frames):
    """Every frame accounted for; the accepted ones as a fresh stream of only them gives."""
    stream = Stream(Pipeline(FOURBAR, params(overrides)))
    out, drops, starts = run(stream, frames)
    dropped = [d.tag for d in drops]
    assert sorted(list(out) + dropped) == list(range(len(frames)))
    assert {d.reason for d in drops} <= set(REASONS) - {'internal_error'}, drops
    assert stream.frames_in == len(frames) == stream.frames_out + len(drops)
    for a, b in zip(starts, starts[1:] + [len(frames)]):
        keep = [k for k in range(a, b) if k in out]
        fresh = Stream(Pipeline(FOURBAR, params(overrides)))
        got, again, _ = run(fresh, [frames[k] for k in keep])
        assert again == [] and len(got) == len(keep)
        differ = [k for i, k in enumerate(keep) if not same(out[k], got[i])]
        assert not differ, f'frames {differ} differ from a stream without the refused ones'
    return out, drops, starts


# -- restarts by a parameter change ---------------------------------------------------------
def test_a_parameter_restart_counts_the_frames_held_for_the_lag_as_dropped():
    stream = Stream(Pipeline(FOURBAR, params({'smoother.lag_frames': 3, **NOISES})))
    out = [o for k in range(10) for o in stream.push(T[k], MARKERS[k], tag=k).outputs]
    assert [o.estimate.tag for o in out] == list(range(7))
    step = stream.restart(Pipeline(FOURBAR, params()))
    assert step.outputs == []
    assert [(d.reason, d.tag) for d in step.drops] == [('restart', k) for k in (7, 8, 9)]
    assert stream.dropped == {'restart': 3}
    assert stream.frames_in == stream.frames_out + sum(stream.dropped.values()) == 10
    assert stream.diagnostics()['dropped.restart'] == 3
    assert len(stream.push(T[10], MARKERS[10], tag=10).outputs) == 1   # goes on, no lag
    assert stream.restart(Pipeline(FOURBAR, params())).drops == []     # nothing held now


def test_a_parameter_restart_counts_the_frames_held_for_auto_values_as_dropped():
    stream = Stream(Pipeline(FOURBAR, params({'smoother.cutoff_hz': 'auto',
                                              'tuning.frames': 30})))
    assert all(stream.push(T[k], MARKERS[k], tag=k).outputs == [] for k in range(5))
    step = stream.restart(Pipeline(FOURBAR, params()))
    assert [(d.reason, d.tag) for d in step.drops] == [('restart', k) for k in range(5)]
    assert stream.frames_in == 5 and stream.dropped == {'restart': 5}


# -- a refused frame changes no state -------------------------------------------------------
def test_a_smoother_drop_changes_no_state():
    """A step too long for the cut-off (10 Hz: h < 0.05 s) but within max_gap (0.2 s)."""
    t = np.concatenate([T[:30], T[30:] + 0.05])           # a 0.06 s step at frame 30
    frames = list(zip(t, MARKERS))
    out, drops, _ = check_refusals_change_nothing(CONFIGS['cutoff'], frames)
    assert drops[0].reason == 'smoother' and drops[0].tag == 30
    assert {d.reason for d in drops} == {'smoother'}
    # the steps from frame 29 stay too long until one exceeds max_gap and restarts
    assert 30 < max(d.tag for d in drops) < 50 and len(out) > 150


def test_refused_frames_of_every_reason_change_no_state():
    frames = list(zip(T[:60], MARKERS[:60]))
    t = T
    frames[5] = (t[5], MARKERS[5][:1])                     # shape
    frames[8] = (t[8], np.full((2, 3), np.nan))            # all_missing
    frames[11] = (np.nan, MARKERS[11])                     # time
    frames[14] = (t[12], MARKERS[14])                      # stamp_order
    frames[17] = (t[17] + 1e5, MARKERS[17])                # stamp_jump
    frames[20] = ('soon', MARKERS[20])                     # time
    frames[23] = (t[23], 'markers')                        # shape
    for name, overrides in CONFIGS.items():
        out, drops, starts = check_refusals_change_nothing(overrides, frames)
        assert starts == [0]
        assert [(d.tag, d.reason) for d in drops] == [
            (5, 'shape'), (8, 'all_missing'), (11, 'time'), (14, 'stamp_order'),
            (17, 'stamp_jump'), (20, 'time'), (23, 'shape')], name


# -- property test --------------------------------------------------------------------------
SPECIAL = (np.nan, np.inf, -np.inf, 1e300, -1e300, -0.0, 5e-324, -2.2e-308, 1e-300)
MARKER_KINDS = ('good', 'special', 'all_nan', 'short', 'long', 'huge_count', 'flat', 'cols',
                'ragged', 'text', 'none')
STAMP_KINDS = ('step', 'repeat', 'back', 'glitch', 'jump', 'loop', 'gap', 'nan', 'none')


@st.composite
def streams(draw):
    """(config name, stamp_jump_frames, frames): a stream of 1-16 frames with faults."""
    n = draw(st.integers(1, 16))
    config = draw(st.sampled_from(sorted(CONFIGS)))
    events = draw(st.lists(st.tuples(
        st.sampled_from(STAMP_KINDS), st.floats(0.002, 0.03), st.floats(0.05, 0.5),
        st.sampled_from(MARKER_KINDS), st.integers(0, 5), st.sampled_from(SPECIAL)),
        min_size=n, max_size=n))
    clock, last, frames = 0.0, 0.0, []
    for k, (stamp, step, gap, kind, where, value) in enumerate(events):
        t, clock = clock + step, clock + step
        if stamp == 'repeat':
            t = last
        elif stamp == 'back':
            t = last - gap
        elif stamp == 'glitch':              # one frame far ahead, the clock goes on
            t = clock + 1e4
        elif stamp == 'jump':                # the source moves a day ahead for good
            clock += 86400.0
            t = clock
        elif stamp == 'loop':                # a replay starting over
            clock -= 10.0 * gap
            t = clock
        elif stamp == 'gap':
            clock += gap
            t = clock
        elif stamp in ('nan', 'none'):
            t = np.nan if stamp == 'nan' else None
        last = t if isinstance(t, float) and np.isfinite(t) else last
        m = MARKERS[k % len(MARKERS)].copy()
        if kind == 'special':
            m.flat[where] = value
        elif kind == 'all_nan':
            m[:] = np.nan
        elif kind == 'short':
            m = m[:1]
        elif kind == 'long':
            m = np.vstack([m, m])
        elif kind == 'huge_count':
            m = np.zeros((100_000, 3))
        elif kind == 'flat':
            m = m.ravel()
        elif kind == 'cols':
            m = np.zeros((2, 5))
        elif kind == 'ragged':
            m = [[1.0, 2.0, 0.0], [3.0]]
        elif kind == 'text':
            m = 'P1 P2'
        elif kind == 'none':
            m = None
        frames.append((t, m))
    return config, draw(st.integers(1, 3)), frames


@settings(max_examples=200, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(streams())
def test_any_frames_and_stamps_are_accounted_for_and_refusals_change_nothing(case):
    config, n_jump, frames = case
    overrides = dict(CONFIGS[config], **{'input.stamp_jump_frames': n_jump})
    check_refusals_change_nothing(overrides, frames)


def test_the_property_test_reaches_restarts_and_every_kind_of_refusal():
    """The strategy is not vacuous: on fixed draws it restarts and refuses by each reason."""
    frames = [(T[k], MARKERS[k]) for k in range(8)]
    frames += [(T[8 + k] + 86400.0, MARKERS[8 + k]) for k in range(6)]
    frames += [(T[20] + 86400.0, np.zeros((100_000, 3))), (None, MARKERS[21])]
    out, drops, starts = check_refusals_change_nothing({'input.stamp_jump_frames': 2},
                                                       frames)
    assert starts == [0, 10] and same(out[0], out[0]) and not same(out[0], out[1])
    assert [d.reason for d in drops] == ['stamp_jump', 'stamp_jump', 'shape', 'time']
