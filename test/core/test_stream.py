"""
Tests of kc_ros.core.stream: the per-frame driver of the node and of ``kc_bag process``.

Oracles: `Pipeline.push` called directly on the same frames (the driver must give the
same estimates), the counts of frames pushed and refused, and the keys of
`FrameStats.report` and `tuning_report`.
"""

import time

import numpy as np
import pytest

from kc_ros import FrameError, load_params, Pipeline
from kc_ros.core.params import config_path
from kc_ros.core.stats import FrameStats, recovery_report, tuning_report
from kc_ros.core.stream import Stream

FIELDS = ('t', 'q', 'qd', 'qdd', 'points', 'point_velocities', 'point_accelerations',
          'residual', 'iterations', 'converged', 'point_status')
NOISES = {'kalman.measurement_noise': 1e-3, 'kalman.process_noise': 10.0}


def params(overrides=None):
    return load_params(config_path('kc_node.yaml'), overrides)


def run(stream, t, m, tags=None):
    """Push every frame, then flush; the steps' outputs and drops."""
    outputs, drops = [], []
    for k, (tk, mk) in enumerate(zip(t, m)):
        step = stream.push(tk, mk, tag=k if tags is None else tags[k])
        outputs += step.outputs
        drops += step.drops
    step = stream.flush()
    return outputs + step.outputs, drops + step.drops


def assert_same(a, b):
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


@pytest.mark.parametrize('overrides', [{}, {'smoother.lag_frames': 3},
                                       {'method': 'ekf', **NOISES},
                                       {'smoother.cutoff_hz': 'auto', 'tuning.frames': 30}])
def test_a_stream_gives_the_estimates_of_pipeline_push(fourbar, trial, overrides):
    t, m = trial
    direct = Pipeline(fourbar, params(overrides))
    want = [e for tk, mk in zip(t, m) for e in direct.push(tk, mk)] + direct.flush()
    stream = Stream(Pipeline(fourbar, params(overrides)))
    outputs, drops = run(stream, t, m)
    assert drops == [] and len(outputs) == len(want) == len(t)
    assert [o.estimate.tag for o in outputs] == list(range(len(t)))
    for out, est in zip(outputs, want):
        assert_same(out.estimate, est)
        assert out.ms >= 0.0 and out.diagnostics is None
    assert stream.frames_in == stream.frames_out == len(t) and stream.dropped == {}
    assert stream.not_converged == sum(not e.converged for e in want)
    k = int(np.argmax([e.residual for e in want]))
    assert stream.worst == (want[k].residual, k) and stream.last_tag == len(t) - 1


def test_refused_frames_are_counted_by_reason(fourbar, trial):
    t, m = trial
    stream = Stream(Pipeline(fourbar, params()))
    assert len(stream.push(t[0], m[0], tag='a').outputs) == 1
    bad = {'stamp_order': (t[0], m[0]), 'shape': (t[1], m[1][:1]),
           'all_missing': (t[1], np.full_like(m[1], np.nan)), 'time': (np.nan, m[1])}
    for reason, (tk, mk) in bad.items():
        step = stream.push(tk, mk, tag=reason)
        assert step.outputs == [] and [(d.reason, d.tag) for d in step.drops] == [(reason, reason)]
    again = stream.push(t[0], m[0], tag='again')
    assert [d.reason for d in again.drops] == ['stamp_order']
    assert len(stream.push(t[1], m[1], tag='b').outputs) == 1    # the stream goes on
    assert stream.frames_in == 7 and stream.frames_out == 2
    assert stream.dropped == {'stamp_order': 2, 'shape': 1, 'all_missing': 1, 'time': 1}
    tag, message = stream.first_drops['stamp_order']
    assert tag == 'stamp_order' and 'not after the previous frame' in message
    values = stream.diagnostics()
    assert values['level'] == 'WARN' and values['frames_dropped'] == 5
    assert values['dropped.stamp_order'] == 2 and values['frames_received'] == 7


def test_conversion_errors_are_counted_by_the_same_rule(fourbar, trial):
    t, m = trial
    stream = Stream(Pipeline(fourbar, params()))

    def convert(msg):
        if msg == 'bad fields':
            raise FrameError('no z field', 'fields')
        if msg == 'bug':
            raise ValueError('a bug')
        return t[msg], m[msg]
    assert len(stream.push_message(0, convert, tag=0).outputs) == 1
    fields, = stream.push_message('bad fields', convert, tag=1).drops
    bug, = stream.push_message('bug', convert, tag=2).drops
    undecodable, = stream.refuse('undecodable', 'cannot deserialize', tag=3).drops
    assert (fields.reason, fields.message, fields.tag) == ('fields', 'no z field', 1)
    assert (bug.reason, bug.message, bug.tag) == ('internal_error', "ValueError('a bug')", 2)
    assert (undecodable.reason, undecodable.tag) == ('undecodable', 3)
    assert len(stream.push_message(1, convert, tag=4).outputs) == 1
    assert stream.frames_in == 5 and stream.frames_out == 2
    assert stream.dropped == {'fields': 1, 'internal_error': 1, 'undecodable': 1}
    values = stream.diagnostics()
    assert values['level'] == 'ERROR' and values['dropped.undecodable'] == 1


def test_an_internal_error_is_caught_and_counted(fourbar, trial, monkeypatch):
    t, m = trial
    pipe = Pipeline(fourbar, params())
    stream = Stream(pipe)
    push = pipe.push

    def broken(tk, mk, tag=None):
        if tag == 1:
            raise ZeroDivisionError('oops')
        return push(tk, mk, tag=tag)
    monkeypatch.setattr(pipe, 'push', broken)
    outputs, drops = run(stream, t[:5], m[:5])
    assert [o.estimate.tag for o in outputs] == [0, 2, 3, 4]
    assert [(d.reason, d.message, d.tag) for d in drops] == [
        ('internal_error', "ZeroDivisionError('oops')", 1)]
    assert stream.dropped == {'internal_error': 1} and stream.frames_in == 5
    assert stream.diagnostics()['level'] == 'ERROR'


def test_held_frames_that_fail_later_are_late_drops(fourbar, trial):
    t, m = trial
    pipe = Pipeline(fourbar, params({'smoother.cutoff_hz': 'auto', 'tuning.frames': 30}))

    def broken(held):
        raise RuntimeError('no search today')
    pipe._choose = broken
    stream = Stream(pipe)
    steps = [stream.push(t[k], m[k], tag=k) for k in range(30)]
    assert all(s.outputs == [] and s.drops == [] for s in steps[:29])
    drops = steps[29].drops
    assert [d.tag for d in drops] == list(range(30))
    assert all(d.reason == 'internal_error' and 'no search today' in d.message for d in drops)
    assert stream.frames_in == 30 and stream.dropped == {'internal_error': 30}
    assert stream.first_drops['internal_error'][0] == 0


def test_collect_releases_the_frames_held_by_a_background_search(fourbar, trial):
    t, m = trial
    overrides = {'smoother.cutoff_hz': 'auto', 'tuning.frames': 30}
    stream = Stream(Pipeline(fourbar, params(overrides), background_tuning=True))
    assert all(stream.push(t[k], m[k], tag=k).outputs == [] for k in range(30))
    assert stream.pipeline.searching
    outputs, deadline = [], time.monotonic() + 60.0
    while len(outputs) < 30 and time.monotonic() < deadline:
        outputs += stream.collect().outputs
        time.sleep(0.01)
    assert [o.estimate.tag for o in outputs] == list(range(30))
    assert all(o.ms == 0.0 for o in outputs) and stream.frames_out == 30
    direct = Pipeline(fourbar, params(overrides))
    want = [e for k in range(30) for e in direct.push(t[k], m[k])]
    for out, est in zip(outputs, want):
        assert_same(out.estimate, est)
    assert tuning_report(stream.pipeline)['auto.state'] == 'chosen'


def test_flush_gives_the_held_frames_and_counts_its_internal_error(fourbar, trial, monkeypatch):
    t, m = trial
    stream = Stream(Pipeline(fourbar, params({'smoother.lag_frames': 3, **NOISES})))
    out = [o for k in range(10) for o in stream.push(t[k], m[k], tag=k).outputs]
    assert [o.estimate.tag for o in out] == list(range(7))
    step = stream.flush()
    assert [o.estimate.tag for o in step.outputs] == [7, 8, 9] and step.drops == []
    assert step.diagnostics is None        # no clock: no closing /diagnostics

    stream = Stream(Pipeline(fourbar, params({'smoother.lag_frames': 3, **NOISES})))
    for k in range(10):
        stream.push(t[k], m[k], tag=k)

    def broken():
        raise RuntimeError('flush failed')
    monkeypatch.setattr(stream.pipeline, 'flush', broken)
    step = stream.flush()
    assert step.outputs == [] and [(d.reason, d.tag) for d in step.drops] == [
        ('internal_error', 6)]             # the last frame out
    assert "RuntimeError('flush failed')" in step.drops[0].message
    assert stream.dropped == {'internal_error': 1}


def test_diagnostics_keys_and_values(fourbar, trial):
    t, m = trial
    pipe = Pipeline(fourbar, params({'smoother.cutoff_hz': 'auto', 'tuning.frames': 30}))
    stream = Stream(pipe)
    for k in range(5):
        stream.push(t[k], m[k], tag=k)
    values = stream.diagnostics()
    want = (list(FrameStats().report(1.0)) + ['model', 'method'] + list(tuning_report(pipe))
            + list(recovery_report(pipe)))
    assert list(values) == want
    assert values['model'] == 'fourbar' and values['method'] == 'kcp'
    assert values['frames_received'] == 5 and values['frames_published'] == 0
    assert values['auto.state'] == 'holding frames (5 of 30)'
    stream.restart(Pipeline(fourbar, params()))
    values = stream.diagnostics()
    assert values['parameter_changes'] == 1 and values['frames_received'] == 5
    assert values['lag_frames'] == '0' and 'auto' not in values


@pytest.mark.parametrize('n_frames, n_due', [(201, 20), (195, 19)])
def test_a_clock_gives_diagnostics_by_stream_time(fourbar, trial, n_frames, n_due):
    t, m = trial
    stamps = [round(tk * 1e9) for tk in t[:n_frames]]     # 10 ms apart
    stream = Stream(Pipeline(fourbar, params({'diagnostics_period': 0.1})), clock=int)
    outputs, _ = run(stream, t[:n_frames], m[:n_frames], tags=stamps)
    due = [o.estimate.tag for o in outputs if o.diagnostics is not None]
    assert due == stamps[10::10][:n_due]
    first = next(o.diagnostics for o in outputs if o.diagnostics is not None)
    assert first['frames_published'] == 11


def test_flush_closes_with_diagnostics_when_estimates_came_out_since(fourbar, trial):
    t, m = trial
    stamps = [round(tk * 1e9) for tk in t]
    for n, closes in ((195, True), (201, False)):
        stream = Stream(Pipeline(fourbar, params({'diagnostics_period': 0.1})), clock=int)
        for k in range(n):
            stream.push(t[k], m[k], tag=stamps[k])
        closing = stream.flush().diagnostics
        assert (closing is not None) == closes
        if closes:
            assert closing['frames_published'] == n


def test_diagnostics_report_what_kept_the_stream_sound(fourbar, trial):
    t, m = trial
    m = m.copy()
    m[40, 0] = 1e300                     # a finite absurd sample: treated as missing
    stream = Stream(Pipeline(fourbar, params()))
    outputs, drops = run(stream, t, m)
    assert not drops and len(outputs) == len(t)
    assert all(np.isfinite(o.estimate.qd).all() for o in outputs[41:])
    diag = stream.diagnostics()
    assert int(diag['markers.implausible']) >= 1
    assert {'resets', 'warm_starts.replaced'} <= set(diag)
