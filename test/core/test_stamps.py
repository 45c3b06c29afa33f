"""
Tests of kc_ros.core.stamps and of the stamp check of kc_ros.core.stream.Stream.

Oracles: the same stream without the refused frames (a refused frame changes nothing), a
fresh stream started at the frame where a run of jumping stamps restarts the stream (a
restart is a new stream), and the counters of `Stream` and its /diagnostics.
"""

import logging

import numpy as np
import pytest

from kc_ros import FrameError, load_params, Pipeline
from kc_ros.core.params import config_path
from kc_ros.core.stamps import StampGuard
from kc_ros.core.stream import Stream

FIELDS = ('t', 'q', 'qd', 'qdd', 'points', 'point_velocities', 'point_accelerations',
          'residual', 'iterations', 'converged', 'point_status')
NOISES = {'kalman.measurement_noise': 1e-3, 'kalman.process_noise': 10.0}
DAY = 86400.0


def params(overrides=None):
    return load_params(config_path('kc_node.yaml'), overrides)


def run(stream, t, m, tags=None):
    """Push every frame, then flush: {tag: estimate}, [drops], resets after each push."""
    out, drops, resets = {}, [], []
    for k, (tk, mk) in enumerate(zip(t, m)):
        step = stream.push(tk, mk, tag=k if tags is None else tags[k])
        out.update((o.estimate.tag, o.estimate) for o in step.outputs)
        drops += step.drops
        resets.append(stream.stamp_restarts)
    step = stream.flush()
    out.update((o.estimate.tag, o.estimate) for o in step.outputs)
    return out, drops + step.drops, resets


def assert_same(a, b):
    for f in FIELDS:
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=1e-12,
                                   err_msg=f)


def test_one_frame_a_day_ahead_is_dropped_and_the_clock_stays(fourbar, trial):
    t, m = trial
    t = t.copy()
    t[20] += DAY
    stream = Stream(Pipeline(fourbar, params()))
    out, drops, _ = run(stream, t, m)
    assert [(d.reason, d.tag) for d in drops] == [('stamp_jump', 20)]
    assert 'input.max_stamp_jump' in drops[0].message
    assert sorted(out) == [k for k in range(len(t)) if k != 20]
    keep = [k for k in range(len(t)) if k != 20]
    want, _, _ = run(Stream(Pipeline(fourbar, params())), t[keep], m[keep], tags=keep)
    for k in keep:
        assert_same(out[k], want[k])
    assert stream.diagnostics()['resets'] == '0'


@pytest.mark.parametrize('shift', [DAY, -5.0], ids=['ahead', 'back'])
@pytest.mark.parametrize('overrides', [{}, {'smoother.lag_frames': 3, **NOISES},
                                       {'method': 'ekf', **NOISES}],
                         ids=['causal', 'lag', 'ekf'])
def test_a_run_of_agreeing_jumps_restarts_the_stream_as_a_fresh_one(
        fourbar, trial, caplog, shift, overrides):
    """A publisher restarted a day later, or a bag looping back: a new stream there."""
    t, m = trial
    n_jump = params()['input.stamp_jump_frames']
    start = 80                           # the first frame at the new time
    t = np.concatenate([t[:start], t[start:] + shift])
    stream = Stream(Pipeline(fourbar, params(overrides)))
    with caplog.at_level(logging.WARNING, logger='kc_ros.core.stream'):
        out, drops, resets = run(stream, t, m)
    jumped = list(range(start, start + n_jump))
    restart = start + n_jump
    assert [(d.reason, d.tag) for d in drops] == [('stamp_jump', k) for k in jumped]
    assert resets[restart - 1] == 0 and resets[restart] == 1 and resets[-1] == 1
    assert sorted(out) == [k for k in range(len(t)) if k not in jumped]
    assert stream.frames_in == len(out) + len(drops) == len(t)
    assert stream.diagnostics()['resets'] == '1'
    warned = [r for r in caplog.records if 'restarts there' in r.getMessage()]
    assert len(warned) == 1
    # before: the stream that never saw the jump; after: a stream started at the restart
    before, _, _ = run(Stream(Pipeline(fourbar, params(overrides))), t[:start], m[:start])
    after, _, _ = run(Stream(Pipeline(fourbar, params(overrides))), t[restart:], m[restart:],
                      tags=list(range(restart, len(t))))
    for k in range(start):
        assert_same(out[k], before[k])
    for k in range(restart, len(t)):
        assert_same(out[k], after[k])


def test_small_steps_back_stay_stamp_order_and_never_restart(fourbar, trial):
    t, m = trial
    stream = Stream(Pipeline(fourbar, params()))
    for k in range(10):
        stream.push(t[k], m[k], tag=k)
    n_jump = params()['input.stamp_jump_frames']
    for j in range(3 * n_jump):          # a second publisher half a second behind
        step = stream.push(t[9] - 0.5 + 0.01 * j, m[10], tag=('late', j))
        assert [d.reason for d in step.drops] == ['stamp_order']
    assert stream.stamp_restarts == 0
    assert len(stream.push(t[10], m[10], tag=10).outputs) == 1


def test_jumps_that_disagree_never_restart(fourbar, trial):
    t, m = trial
    stream = Stream(Pipeline(fourbar, params()))
    for k in range(10):
        stream.push(t[k], m[k], tag=k)
    n_jump = params()['input.stamp_jump_frames']
    for j in range(3 * n_jump):          # garbage stamps, each far from the one before
        step = stream.push(t[9] + DAY * (1 + j % 2) + 10.0 * j, m[10], tag=('bad', j))
        assert [d.reason for d in step.drops] == ['stamp_jump']
    assert stream.stamp_restarts == 0
    assert len(stream.push(t[10], m[10], tag=10).outputs) == 1
    assert stream.dropped == {'stamp_jump': 3 * n_jump}


def test_a_step_of_exactly_max_stamp_jump_at_epoch_stamps_is_no_jump(fourbar, trial):
    """1.7e9 s in float seconds resolves 0.24 us: a 1 s step must not round into a jump."""
    t, m = trial
    epoch = 1_700_000_000.0
    stamps = [epoch + 0.01 * k for k in range(10)]
    stamps += [stamps[-1] + 1.0 + 0.01 * k for k in range(10)]
    stream = Stream(Pipeline(fourbar, params()))
    out, drops, _ = run(stream, stamps, m[:20])
    assert drops == [] and len(out) == 20


def test_the_limits_are_the_input_parameters(fourbar, trial):
    t, m = trial
    stream = Stream(Pipeline(fourbar, params({'input.max_stamp_jump': 0.05,
                                              'input.stamp_jump_frames': 2})))
    stamps = np.concatenate([t[:10], t[10:] + 0.1])     # a 0.11 s step at frame 10
    out, drops, resets = run(stream, stamps, m)
    assert [(d.reason, d.tag) for d in drops] == [('stamp_jump', 10), ('stamp_jump', 11)]
    assert resets[11] == 0 and resets[12] == 1 and len(out) == len(t) - 2


def test_a_restart_starts_the_stamp_check_again_with_the_new_parameters(fourbar, trial):
    t, m = trial
    stream = Stream(Pipeline(fourbar, params()))
    for k in range(10):
        stream.push(t[k], m[k], tag=k)
    stream.restart(Pipeline(fourbar, params({'input.max_stamp_jump': 0.001})))
    assert len(stream.push(t[9] + DAY, m[10], tag='new').outputs) == 1   # a new stream
    assert [d.reason for d in stream.push(t[9] + DAY + 0.5, m[11]).drops] == ['stamp_jump']


def test_guard_alone():
    guard = StampGuard(1.0, 2)
    assert guard.check(5.0) is False          # no clock yet: anything goes
    guard.accepted(5.0)
    assert guard.check(5.5) is False and guard.check(float('nan')) is False
    assert guard.check('not a time') is False
    for t in (100.0, 100.5):
        with pytest.raises(FrameError, match='beyond input.max_stamp_jump 1 s') as info:
            guard.check(t)
        assert info.value.reason == 'stamp_jump'
    assert guard.run == 2 and guard.last == 5.0
    assert guard.check(100.6) is True         # the third that agrees: restart here
    with pytest.raises(FrameError):
        guard.check(100.6 - 50.0)             # agrees with nothing: a new run of one
    assert guard.run == 1
    assert guard.check(5.9) is False and guard.run == 0   # back near the clock: run over


def test_a_step_that_frames_lost_in_transport_explain_is_no_jump(fourbar, trial):
    """A live queue discarded a second of frames: the sequence numbers say so."""
    t, m = trial
    keep = list(range(30)) + list(range(131, len(t)))   # 1.02 s from frame 29 to 131
    with_seq, without = (Stream(Pipeline(fourbar, params())) for _ in range(2))
    drops = {id(with_seq): [], id(without): []}
    for k in keep:
        with_seq.stats.sequence(1000 + k)                # as the node does, before the push
        for stream in (with_seq, without):
            drops[id(stream)] += stream.push(t[k], m[k], tag=k).drops
    assert drops[id(with_seq)] == [] and with_seq.stats.missed == 101
    assert with_seq.frames_out == len(keep) and with_seq.stamp_restarts == 0
    n_jump = params()['input.stamp_jump_frames']
    assert [d.tag for d in drops[id(without)]] == keep[30:30 + n_jump]   # no numbers: jumps
    # a frame a day ahead after a gap of two numbers is no frame the gap explains
    with_seq.stats.sequence(1000 + len(t) + 2)
    assert [d.reason for d in with_seq.push(t[-1] + DAY, m[-1]).drops] == ['stamp_jump']


def test_sequence_numbers_only_explain_a_gap_where_the_stamps_agree():
    guard = StampGuard(1.0, 10)
    for k in range(3):
        assert guard.check(0.01 * k, seq=k) is False
        guard.accepted(0.01 * k, seq=k)
    assert guard.check(0.02 + 0.01 * 300, seq=302) is False      # 300 numbers, 3 s
    with pytest.raises(FrameError):
        guard.check(0.02 + 3.0, seq=3)                           # no numbers missing
    with pytest.raises(FrameError):
        guard.check(0.02 + 10.0, seq=302)                        # 7 s off what they say
    with pytest.raises(FrameError):
        guard.check(0.02 + 3.0, seq=1)                           # numbers went back
