"""
No result hangs on rounding: the last bit of a time stamp, the number of BLAS threads, or
compiled against interpreted kernels.

Stamps reach the pipeline as float seconds converted one way or another (``ns * 1e-9``,
``sec + nanosec / 1e9``, or a trial's own ``k / rate``); the pipeline rounds its steps to
the nanosecond (`kc_ros.core.frames.time_step`), so every conversion gives the same run.
A run of the EKF on the measured c3d walk with stamps an ulp apart takes the same decisions.
"""

import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from kc_ros.core.frames import time_step
from kc_ros.core.model import load_model
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import Pipeline
from kc_ros.studies.benchmark import make_fourbar_trial
from kc_ros.studies.synthetic import chain_model, chain_states, chain_trial

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / 'config'
DATA = ROOT.parent / 'shared' / 'data'
MICRON = 1e-6
# fixed noise levels: 'auto' would search (slow), and its choice is tested elsewhere
NOISE = {'kalman.measurement_noise': 0.002, 'kalman.process_noise': 20.0}
METHODS = ('kcp', 'kc', 'raw', 'ekf')
LAGS = ((0, False), (5, False), (0, True))      # causal, fixed-lag, zero-lag


def stamp_variants(t):
    """The same stamps converted four ways: as given, an ulp later, from integer ns."""
    ns = np.round(np.asarray(t) * 1e9).astype(np.int64)
    return {'as given': np.asarray(t, float),
            'an ulp later': np.nextafter(t, np.inf),
            'ns * 1e-9': ns * 1e-9,
            'sec + nanosec / 1e9': np.array([int(n) // 10**9 + (int(n) % 10**9) / 1e9
                                             for n in ns])}


def run(model, overrides, t, markers, zero_lag=False):
    """Estimates by frame index, and the estimator's event counters."""
    pipe = Pipeline(model, load_params(None, dict(NOISE, **overrides)), zero_lag=zero_lag)
    out = []
    for k in range(len(t)):
        out += pipe.push(t[k], markers[k], tag=k)
    out += pipe.flush()
    return {e.tag: e for e in out}, pipe.estimator.report()


def largest_difference(a, b):
    """The largest difference of positions, velocities, accelerations (inf: NaN or converged
    differ somewhere, or a frame is missing)."""
    if sorted(a) != sorted(b):
        return np.inf
    worst = 0.0
    for k in a:
        if a[k].converged != b[k].converged:
            return np.inf
        for name in ('points', 'point_velocities', 'point_accelerations'):
            x, y = getattr(a[k], name), getattr(b[k], name)
            if not np.array_equal(np.isnan(x), np.isnan(y)):
                return np.inf
            worst = max(worst, float(np.nanmax(np.abs(x - y), initial=0.0)))
    return worst


def test_time_step_rounds_to_the_nanosecond():
    assert time_step(0.004 + 1e-18, 0.0) == 0.004
    # any conversion of the same ns gives the same step
    for n in (4_000_000, 8_333_333, 10_000_000):
        for k in (1, 17, 1000, 123456):
            a, b = (k * n) * 1e-9, ((k + 1) * n) * 1e-9
            c, d = (k * n) / 1e9, ((k + 1) * n) / 1e9
            assert time_step(b, a) == time_step(d, c) == n / 1e9
            assert time_step(np.nextafter(b, np.inf), np.nextafter(a, -np.inf)) == n / 1e9
    # a step under half a nanosecond is not rounded to 0
    assert time_step(1.0 + 2e-10, 1.0) > 0.0


@pytest.fixture(scope='module')
def fourbar_trial():
    model = load_model(CONFIG / 'fourbar.yaml')
    truth, markers = make_fourbar_trial('gaussian', seed=3, duration=1.0)
    return model, truth, markers


@pytest.mark.parametrize('method', METHODS)
@pytest.mark.parametrize('lag, zero_lag', LAGS)
def test_fourbar_outputs_do_not_depend_on_the_last_bit_of_the_stamps(fourbar_trial, method,
                                                                     lag, zero_lag):
    model, truth, markers = fourbar_trial
    over = {'method': method, 'smoother.lag_frames': lag}
    runs = {name: run(model, over, t, markers, zero_lag)
            for name, t in stamp_variants(truth.t).items()}
    base, counts = runs.pop('as given')
    assert all(e.converged for e in base.values())
    # the outputs follow the exact truth about as near as the markers do (a run that went
    # wrong everywhere alike fails here)
    p = np.array([base[k].points[:model.n_markers, :2] for k in sorted(base)])
    noise = np.sqrt(np.mean((markers - truth.markers) ** 2))
    assert np.sqrt(np.mean((p - truth.markers[:len(p)]) ** 2)) < 1.5 * noise
    for name, (other, other_counts) in runs.items():
        assert other_counts == counts, name
        assert largest_difference(base, other) <= MICRON, name


@pytest.mark.parametrize('method', ('kcp', 'ekf'))
def test_chain_outputs_do_not_depend_on_the_last_bit_of_the_stamps(method):
    model = chain_model()
    t, markers = chain_trial(duration=0.3, noise=0.001)
    q_true = chain_states(model, t)[0]
    runs = {name: run(model, {'method': method}, tt, markers)
            for name, tt in stamp_variants(t).items()}
    base, counts = runs.pop('as given')
    q = np.array([base[k].q for k in sorted(base)])
    n_pc = model.n_markers * 3
    noise = np.sqrt(np.mean((markers.reshape(len(t), -1) - q_true[:, :n_pc]) ** 2))
    assert np.sqrt(np.mean((q[:, :n_pc] - q_true[:, :n_pc]) ** 2)) < 1.5 * noise
    for name, (other, other_counts) in runs.items():
        assert other_counts == counts, name
        assert largest_difference(base, other) <= MICRON, name


def c3d_walk(frames=250):
    """The c3d.org walk's first frames and its calibrated cluster model (skips without)."""
    walk = DATA / 'c3dorg_Sample01_Eb015pr.c3d'
    if not walk.is_file():
        pytest.skip(f'no measured data at {walk} (../shared/data next to the project)')
    pytest.importorskip('ezc3d', reason='reading C3D needs ezc3d')
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(CONFIG / 'c3d_sample01_clusters_calibrated.yaml')
    trial = read_mocap(walk).select(model.marker_names)
    return model, trial.t[:frames], trial.markers[:frames]


def test_c3d_ekf_takes_the_same_decisions_with_stamps_an_ulp_apart():
    # frames 0-249: the mis-tracked RSK1 (138-166) and PV3 (157-175) included
    model, t, markers = c3d_walk()
    over = {'method': 'ekf', 'outliers.threshold': 0.015}
    base, counts = run(model, over, t, markers)
    assert sum(e.converged for e in base.values()) >= 0.95 * len(t)
    other, other_counts = run(model, over, np.nextafter(t, np.inf), markers)
    assert other_counts == counts, (counts, other_counts)
    assert largest_difference(base, other) <= MICRON


# -- the same results with other BLAS threads and without the compiled kernels ----------
def _job(path):
    """What a subprocess computes: a short four-bar trial through kcp and ekf, saved."""
    model = load_model(CONFIG / 'fourbar.yaml')
    truth, markers = make_fourbar_trial('gaussian', seed=5, duration=0.4)
    arrays = {}
    for method in ('kcp', 'ekf'):
        out, counts = run(model, {'method': method}, truth.t, markers)
        arrays[method] = np.array([out[k].points for k in sorted(out)])
        arrays[method + '_converged'] = np.array([out[k].converged for k in sorted(out)])
        arrays[method + '_counts'] = np.array(sorted(counts.items()), dtype=object).astype(str)
    np.savez(path, **arrays)


ENVIRONMENTS = {'1 thread': {'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1'},
                '2 threads': {'OPENBLAS_NUM_THREADS': '2', 'OMP_NUM_THREADS': '2'},
                'no jit': {'NUMBA_DISABLE_JIT': '1', 'OPENBLAS_NUM_THREADS': '1',
                           'OMP_NUM_THREADS': '1'}}


def test_results_do_not_depend_on_threads_or_compiled_kernels(tmp_path):
    results = {}
    for name, env in ENVIRONMENTS.items():
        path = tmp_path / f'{name.replace(" ", "_")}.npz'
        done = subprocess.run([sys.executable, __file__, str(path)], cwd=ROOT,
                              env=dict(os.environ, **env), capture_output=True, text=True,
                              timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
        with np.load(path) as f:
            results[name] = {k: f[k] for k in f.files}
    base = results.pop('1 thread')
    assert base['kcp_converged'].all() and base['ekf_converged'].all()
    for name, got in results.items():
        for key, value in base.items():
            if value.dtype.kind in 'bU':
                np.testing.assert_array_equal(got[key], value, err_msg=f'{name}: {key}')
            else:
                np.testing.assert_allclose(got[key], value, rtol=0, atol=MICRON,
                                           err_msg=f'{name}: {key}')


def test_the_blas_runs_one_thread_whatever_was_imported_first():
    """numpy (and scipy) imported before kc_ros, with 2 threads asked: kc_ros sets 1."""
    code = ('import numpy, scipy.linalg, threadpoolctl\n'
            'before = [i["num_threads"] for i in threadpoolctl.threadpool_info()]\n'
            'import kc_ros\n'
            'after = [i["num_threads"] for i in threadpoolctl.threadpool_info()\n'
            '         if i["user_api"] == "blas"]\n'
            'print(max(before), len(after), max(after))\n')
    done = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, env=dict(
                              os.environ, OPENBLAS_NUM_THREADS='2', OMP_NUM_THREADS='2'))
    assert done.returncode == 0, done.stderr[-2000:]
    before, libraries, after = map(int, done.stdout.split())
    assert before == 2 and libraries >= 1 and after == 1


if __name__ == '__main__':
    _job(sys.argv[1])
