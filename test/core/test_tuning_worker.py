"""The 'auto' search in a worker process (`kc_ros.core.tuning_worker`): as the thread's."""

import os
import signal
import time

import numpy as np
import pytest

from kc_ros.core import tuning_worker
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import Pipeline
from kc_ros.studies.benchmark import make_fourbar_trial


def planar(markers):
    return np.asarray(markers)[:, :, :2]


@pytest.fixture(scope='module', autouse=True)
def worker():
    yield
    tuning_worker.shutdown()


def _push_all(pipe, t, m, pause=0.0):
    out = []
    for k, (tk, mk) in enumerate(zip(t, m)):
        out += pipe.push(tk, mk, tag=k)
        if pause and pipe.searching:
            time.sleep(pause)
    return out + pipe.flush()


@pytest.mark.parametrize('overrides', [{'smoother.cutoff_hz': 'auto', 'tuning.frames': 40},
                                       {'method': 'ekf', 'tuning.frames': 40}])
def test_the_worker_chooses_what_the_thread_chooses(fourbar, overrides):
    truth, markers = make_fourbar_trial('gaussian', 0, duration=0.8)
    m = planar(markers)
    p = load_params(None, overrides=overrides)
    thread = Pipeline(fourbar, p, background_tuning=True)
    process = Pipeline(fourbar, p, background_tuning='process')
    by_thread, by_process = _push_all(thread, truth.t, m), _push_all(process, truth.t, m, 0.01)
    assert process.tuned == thread.tuned and set(thread.tuned) >= {'frames'}
    assert any(k in thread.tuned for k in ('smoother.cutoff_hz', 'kalman.process_noise'))
    assert [e.tag for e in by_process] == list(range(len(truth.t)))
    np.testing.assert_array_equal(np.array([e.qd for e in by_process]),
                                  np.array([e.qd for e in by_thread]))
    assert process.take_late_drops() == []


def test_a_killed_worker_is_a_reported_failure(fourbar):
    """The held frames come back as internal_error drops; the next search works again."""
    truth, markers = make_fourbar_trial('gaussian', 0, duration=0.8)
    m = planar(markers)
    p = load_params(None, overrides={'smoother.cutoff_hz': 'auto', 'tuning.frames': 30})
    tuning_worker.start(Pipeline(fourbar, p)).join(120.0)   # a live worker, kernels loaded
    pipe = Pipeline(fourbar, p, background_tuning='process')
    out = [e for k in range(29) for e in pipe.push(truth.t[k], m[k], tag=k)]
    processes = list(tuning_worker._executor()._processes.values())
    assert len(processes) == 1 and processes[0].is_alive()
    os.kill(processes[0].pid, signal.SIGSTOP)   # the search cannot end before the kill
    out += pipe.push(truth.t[29], m[29], tag=29)
    assert pipe.searching
    os.kill(processes[0].pid, signal.SIGKILL)
    deadline = time.monotonic() + 30.0
    while pipe.searching and time.monotonic() < deadline:
        time.sleep(0.01)
    out += pipe.collect()
    drops = pipe.take_late_drops()
    assert out == [] and [tag for tag, _ in drops] == list(range(30))
    assert all(exc.reason == 'internal_error' and 'worker' in str(exc) for _, exc in drops)
    # the stream goes on: held again, searched in a new worker, released
    later = _push_all(pipe, truth.t[30:], m[30:], 0.01)
    assert [e.tag for e in later] == list(range(len(truth.t) - 30))
    assert 'smoother.cutoff_hz' in pipe.tuned


def test_a_search_that_raises_in_the_worker_is_reported(fourbar, monkeypatch):
    truth, markers = make_fourbar_trial('gaussian', 0, duration=0.5)
    m = planar(markers)
    p = load_params(None, overrides={'smoother.cutoff_hz': 'auto', 'tuning.frames': 30})
    pipe = Pipeline(fourbar, p, background_tuning='process')
    pipe.auto = ('kalman.process_noise',)   # the worker's pipeline would choose other names
    out = [e for k in range(30) for e in pipe.push(truth.t[k], m[k], tag=k)]
    pipe._tuner.join(120.0)
    out += pipe.collect()
    drops = pipe.take_late_drops()
    assert out == [] and len(drops) == 30
    assert 'the worker would choose' in str(drops[0][1])
