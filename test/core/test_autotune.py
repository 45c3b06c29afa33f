"""
Tests of kc_ros.core.autotune ('auto' parameter values) and of their parameters.

Oracles: the known corruption of the benchmark trials (gaussian: sigma 0.1 m), the
sampling theorem (a cut-off must lie below Nyquist), the same pipeline run with the
chosen values given as numbers, and the messages of kc_ros.core.params.validate.
"""

from pathlib import Path
import re
import time

import numpy as np
import pytest

from kc_ros.core.autotune import chosen_parameters, PRIOR_PREDICTS
from kc_ros.core.ekf import _BURN_IN
from kc_ros.core.errors import ParamError
from kc_ros.core.model import load_model
from kc_ros.core.params import AUTO, MIN_TUNING_FRAMES, load_params
from kc_ros.core.pipeline import Pipeline
from kc_ros.core.tuning import MIN_SAMPLES
from kc_ros.studies.benchmark import GAUSSIAN_SIGMA, make_fourbar_trial

CONFIG = Path(__file__).resolve().parents[2] / 'config'
H = 0.01
NYQUIST = 0.5 / H


@pytest.fixture(scope='module')
def fourbar():
    return load_model(CONFIG / 'fourbar.yaml')


def planar(markers):
    """(n, 2, 2) marker arrays to the (n, 2, 3) of the API."""
    return np.concatenate([markers, np.zeros(markers.shape[:-1] + (1,))], axis=-1)


def params(overrides=None):
    return load_params(None, overrides=overrides)


def push_counts(pipe, t, markers):
    """Number of estimates out of each push, and all of them (tags = input indices)."""
    outs = [pipe.push(tk, mk, tag=k) for k, (tk, mk) in enumerate(zip(t, markers))]
    return [len(o) for o in outs], [e for o in outs for e in o] + pipe.flush()


# -- smoother.cutoff_hz: auto ----------------------------------------------------------------
@pytest.mark.parametrize('pattern', ['none', 'gaussian', 'sinusoidal', 'nonstationary'])
@pytest.mark.parametrize('frames', [30, 100])
def test_cutoff_auto_holds_the_tuning_frames_then_releases_them(fourbar, pattern, frames):
    truth, markers = make_fourbar_trial(pattern, 0)
    n = len(truth.t)
    pipe = Pipeline(fourbar, params({'smoother.cutoff_hz': 'auto', 'tuning.frames': frames}))
    assert not pipe.immediate
    counts, estimates = push_counts(pipe, truth.t, planar(markers))
    assert counts == [0] * (frames - 1) + [frames] + [1] * (n - frames)
    assert [e.tag for e in estimates] == list(range(n))
    fc = pipe.tuned['smoother.cutoff_hz']
    assert pipe.tuned['frames'] == frames
    assert np.isfinite(fc) and 0.0 < fc < NYQUIST
    assert pipe.smoother.cutoff_hz == fc
    assert all(e.converged for e in estimates)


@pytest.mark.parametrize('seed', range(5))
def test_cutoff_auto_on_the_gaussian_fourbar(fourbar, seed):
    truth, markers = make_fourbar_trial('gaussian', seed)
    pipe = Pipeline(fourbar, params({'smoother.cutoff_hz': 'auto'}))
    pipe.run(truth.t, planar(markers))
    # measured over seeds 0-4 (100 frames of a 1 Hz crank, sigma 0.1 m): 1 Hz, damping 1,
    # the best of the grid by the truth too; the residual analysis says 2.2 to 4.1 Hz
    # (the best zero-lag cut-off) and finds the noise level 0.085 to 0.107 m
    assert 0.7 <= pipe.tuned['smoother.cutoff_hz'] <= 1.5
    assert pipe.tuned['smoother.damping'] == 1.0
    assert 2.0 < pipe.tuned['residual_cutoff_hz'] < 4.5
    assert pipe.tuned['residual_noise'] == pytest.approx(GAUSSIAN_SIGMA, rel=0.2)
    assert np.isfinite(pipe.tuned['prediction_error'])


@pytest.mark.parametrize('pattern', ['gaussian', 'sinusoidal', 'nonstationary'])
def test_cutoff_auto_is_near_the_grid_oracle(fourbar, pattern):
    from kc_ros.studies.comparison import _scores, grid_oracle, PAPER
    truth, markers = make_fourbar_trial(pattern, 0)
    m = planar(markers)
    pipe = Pipeline(fourbar, params({'smoother.cutoff_hz': 'auto'}))
    auto = pipe.run(truth.t, m)
    paper = Pipeline(fourbar, params(PAPER)).run(truth.t, m)
    states = (truth.q, truth.qd, truth.qdd)
    got = _scores(states, (auto.q, auto.qd, auto.qdd), truth.t)
    ref = _scores(states, (paper.q, paper.qd, paper.qdd), truth.t)
    # measured (qd, qdd, seed 0): gaussian 14.09/52.87 (the oracle's own choice, 1 Hz and
    # damping 1, on both), nonstationary 2.95/19.95 (oracle 2.85/18.97); sinusoidal: a
    # coloured corruption that the paper's pair predicts within PRIOR_PREDICTS of its
    # variance, so the prior is kept (the cross-validation's 30 Hz, 10.06/42.21, was the
    # oracle's here, but in the generated family the same signs came with 1.1-6x the
    # paper's error)
    for i in (1, 2):
        assert got[i] <= 1.1 * ref[i], (i, got[i], ref[i])
    if pattern == 'sinusoidal':
        assert "the paper's Newmark pair" in pipe.tuned['fallback']
        assert pipe.tuned['prior_prediction_error'] < PRIOR_PREDICTS * 2 * \
            pipe.tuned['constraint_noise'] ** 2
        return
    assert 'fallback' not in pipe.tuned
    best = grid_oracle(fourbar, truth, m)          # the same grid, searched with the truth
    for i in (1, 2):
        assert got[i] <= 1.15 * best[i][0], (i, got[i], best[i][:3])


def test_cutoff_auto_is_the_chosen_cutoff_given_as_a_number(fourbar):
    truth, markers = make_fourbar_trial('gaussian', 0)
    auto = Pipeline(fourbar, params({'smoother.cutoff_hz': 'auto'}))
    a = auto.run(truth.t, planar(markers))
    chosen = chosen_parameters(auto.tuned)
    assert set(chosen) == {'smoother.cutoff_hz', 'smoother.damping'}
    fixed = Pipeline(fourbar, params(chosen))
    assert fixed.immediate
    b = fixed.run(truth.t, planar(markers))
    for field in ('t', 'q', 'qd', 'qdd'):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_flush_tunes_on_fewer_frames_than_asked(fourbar):
    truth, markers = make_fourbar_trial('gaussian', 0)
    pipe = Pipeline(fourbar, params({'smoother.cutoff_hz': 'auto'}))
    m = planar(markers)
    for k in range(40):
        assert pipe.push(truth.t[k], m[k], tag=k) == []
    out = pipe.flush()
    assert [e.tag for e in out] == list(range(40))
    assert pipe.tuned['frames'] == 40
    assert 0.0 < pipe.tuned['smoother.cutoff_hz'] < NYQUIST


# -- kalman.*: auto with ekf -----------------------------------------------------------------
@pytest.mark.parametrize('seed', [0, 1])
def test_ekf_auto_finds_the_marker_noise(fourbar, seed):
    truth, markers = make_fourbar_trial('gaussian', seed)
    pipe = Pipeline(fourbar, params({'method': 'ekf'}))      # kalman.* default to 'auto'
    assert pipe.auto == ('kalman.measurement_noise', 'kalman.process_noise')
    counts, estimates = push_counts(pipe, truth.t, planar(markers))
    assert counts[:100] == [0] * 99 + [100]
    assert [e.tag for e in estimates] == list(range(len(truth.t)))
    tuned = pipe.tuned
    # measured over seeds 0-9: 0.085 to 0.107 m (the grid's noise factor 1 always wins)
    assert GAUSSIAN_SIGMA / 3.0 < tuned['kalman.measurement_noise'] < 3.0 * GAUSSIAN_SIGMA
    assert np.isfinite(tuned['kalman.process_noise']) and tuned['kalman.process_noise'] > 0
    assert 0.0 < tuned['kalman.cutoff_hz'] < NYQUIST
    assert np.isfinite(tuned['likelihood'])
    # the chosen values, given as numbers, give the same trial
    fixed = Pipeline(fourbar, params({
        'method': 'ekf', 'kalman.measurement_noise': tuned['kalman.measurement_noise'],
        'kalman.process_noise': tuned['kalman.process_noise']}))
    b = fixed.run(truth.t, planar(markers))
    np.testing.assert_array_equal(np.array([e.qd for e in estimates]), b.qd)


def test_ekf_auto_with_the_fewest_tuning_frames_allowed(fourbar):
    truth, markers = make_fourbar_trial('gaussian', 0)
    assert MIN_TUNING_FRAMES >= MIN_SAMPLES + _BURN_IN
    pipe = Pipeline(fourbar, params({'method': 'ekf', 'tuning.frames': MIN_TUNING_FRAMES}))
    pipe.run(truth.t, planar(markers))
    assert np.isfinite(pipe.tuned['likelihood'])
    assert GAUSSIAN_SIGMA / 3.0 < pipe.tuned['kalman.measurement_noise'] \
        < 3.0 * GAUSSIAN_SIGMA


# -- the parameters ----------------------------------------------------------------------
@pytest.mark.parametrize('name', AUTO)
def test_auto_is_accepted_for_the_three_names(name):
    assert set(AUTO) == {'smoother.cutoff_hz', 'kalman.measurement_noise',
                         'kalman.process_noise'}
    assert params({name: 'auto'})[name] == 'auto'
    assert params({name: 0.5})[name] == 0.5


@pytest.mark.parametrize('name', AUTO)
@pytest.mark.parametrize('value', ['Auto', 'fast', '', '0.5'])
def test_other_strings_are_refused_for_the_three_names(name, value):
    with pytest.raises(ParamError, match=re.escape(f"{name}: must be a number or 'auto', "
                                                   f'got {value!r}')):
        params({name: value})


@pytest.mark.parametrize('name', ['smoother.gamma', 'smoother.max_gap', 'tuning.frames'])
def test_auto_is_refused_elsewhere(name):
    with pytest.raises(ParamError, match=re.escape(f"{name}: must be a finite number, "
                                                   f"got 'auto'")):
        params({name: 'auto'})


@pytest.mark.parametrize('low', [29, 10, 0, -3])
def test_tuning_frames_must_be_at_least_thirty(low):
    assert params({'tuning.frames': 30})['tuning.frames'] == 30
    assert params()['tuning.frames'] == 100
    with pytest.raises(ParamError, match=re.escape('tuning.frames: must be an integer in '
                                                   f'[30, 100000], got {low}')):
        params({'tuning.frames': low})
    with pytest.raises(ParamError, match=re.escape('tuning.frames: must be an integer')):
        params({'tuning.frames': 30.5})


@pytest.mark.parametrize('value', [-1, -5, 2.5])
def test_lag_frames_must_be_a_non_negative_integer(value):
    with pytest.raises(ParamError, match=re.escape('smoother.lag_frames: must be an integer '
                                                   f'in [0, 1000], got {value!r}')):
        params({'smoother.lag_frames': value})
    assert params({'smoother.lag_frames': 0})['smoother.lag_frames'] == 0
    assert params({'smoother.lag_frames': 5.0})['smoother.lag_frames'] == 5


@pytest.mark.parametrize('name', ['kalman.measurement_noise', 'kalman.process_noise'])
@pytest.mark.parametrize('value', [0, 0.0, -0.1])
def test_kalman_noises_must_be_positive(name, value):
    with pytest.raises(ParamError, match=re.escape(f"{name}: must be in (0, ") + r'.*'
                       + re.escape(f"] or 'auto', got {float(value)!r}")):
        params({name: value})
    assert params({name: 1e-6})[name] == 1e-6


# -- background search (the node) --------------------------------------------------------
@pytest.mark.parametrize('overrides', [{'smoother.cutoff_hz': 'auto'}, {'method': 'ekf'}])
def test_background_search_gives_the_same_estimates(fourbar, overrides):
    truth, markers = make_fourbar_trial('gaussian', 0)
    m = planar(markers)
    inline = Pipeline(fourbar, params(overrides)).run(truth.t, m)
    pipe = Pipeline(fourbar, params(overrides), background_tuning=True)
    out, searching = [], []
    for k, (tk, mk) in enumerate(zip(truth.t, m)):
        out += pipe.push(tk, mk, tag=k)
        searching.append(pipe.searching)
        time.sleep(0.002)         # a stream's pace: the search runs meanwhile
    out += pipe.flush()
    # held while searching, then every frame once, in order, as the in-place search gives
    assert not any(searching[:99]) and searching[99]
    assert [e.tag for e in out] == list(range(len(truth.t)))
    np.testing.assert_array_equal(np.array([e.qd for e in out]), inline.qd)
    assert not pipe.searching


def test_diagnostics_while_searching(fourbar):
    import threading
    from kc_ros.core.stats import tuning_report
    truth, markers = make_fourbar_trial('gaussian', 0)
    m = planar(markers)
    pipe = Pipeline(fourbar, params({'method': 'ekf'}), background_tuning=True)
    go, search = threading.Event(), pipe._choose
    pipe._choose = lambda held: go.wait(30.0) and search(held)     # a search held back
    for k in range(101):
        assert pipe.push(truth.t[k], m[k], tag=k) == []
    assert pipe.searching
    assert tuning_report(pipe)['auto.state'] == 'choosing (101 frames held)'
    go.set()
    out = pipe.flush()                     # waits for the search, then releases every frame
    assert [e.tag for e in out] == list(range(101))
    assert tuning_report(pipe)['auto.state'] == 'chosen' and pipe.tuned['frames'] == 100


@pytest.mark.parametrize('background', [False, True])
def test_a_failing_search_reports_the_held_frames(fourbar, background):
    truth, markers = make_fourbar_trial('gaussian', 0)
    m = planar(markers)
    pipe = Pipeline(fourbar, params({'smoother.cutoff_hz': 'auto', 'tuning.frames': 30}),
                    background_tuning=background)

    def broken(held):
        raise RuntimeError('no search today')
    pipe._choose = broken
    out = [e for k in range(30) for e in pipe.push(truth.t[k], m[k], tag=k)]
    out += pipe.flush()
    drops = pipe.take_late_drops()
    assert out == [] and [tag for tag, _ in drops] == list(range(30))
    assert all(exc.reason == 'internal_error' and 'no search today' in str(exc)
               for _, exc in drops)
    pipe._choose = type(pipe)._choose.__get__(pipe)      # the next frames are held again
    assert pipe.push(truth.t[30], m[30], tag=30) == [] and pipe.held == 1


def test_release_after_a_background_search_is_sliced(fourbar, monkeypatch):
    """Held frames come out a slice per push (here one: a zero time budget), in order."""
    import kc_ros.core.pipeline_tuning as pipeline_module
    monkeypatch.setattr(pipeline_module, '_RELEASE_BUDGET_S', 0.0)
    truth, markers = make_fourbar_trial('gaussian', 0)
    m = planar(markers)
    overrides = {'smoother.cutoff_hz': 'auto'}
    inline = Pipeline(fourbar, params(overrides)).run(truth.t, m)
    pipe = Pipeline(fourbar, params(overrides), background_tuning=True)
    counts, out = [], []
    for k, (tk, mk) in enumerate(zip(truth.t, m)):
        got = pipe.push(tk, mk, tag=k)
        counts.append(len(got))
        out += got
        if k == 99:
            pipe._tuner.join()              # the search ends before the next frame
    assert counts[:100] == [0] * 100 and counts[100:] == [1] * (len(truth.t) - 100)
    assert pipe.held == 100                # still catching up: each push adds one
    out += pipe.flush()
    assert [e.tag for e in out] == list(range(len(truth.t)))
    np.testing.assert_array_equal(np.array([e.qd for e in out]), inline.qd)
