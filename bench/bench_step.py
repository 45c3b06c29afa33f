"""
Speed of one Pipeline.step and of whole trials (Pipeline.run, Pipeline.push_batch).

Prints the median and 99th percentile of the time of one `Pipeline.step` for the
four-bar and for the synthetic 3D chain of 40 markers on 8 bodies (methods kcp, kc, and
ekf with fixed noise values: config/fourbar_ekf.yaml's for the four-bar, the chain's 2 mm
and a 4 Hz jerk level for the chain), the whole-trial throughput (`Pipeline.run`, whose
ordinary kcp frames go the compiled way, `kc_ros.core.frame_path`) in frames per second,
the share of frames that went the compiled way, and the throughput of the same trial
all the Python way (`Pipeline.run` with unit weights: the same numbers). With the measured walk of
../shared/data (opensim_walking5.c3d, 22 markers) beside the project, its throughput too
(outliers off, so that its frames can go the compiled way, and as configured). The
targets are printed beside the figures, with measured / target (below 1 is better for
times, above 1 for rates). Times are wall-clock on this machine; compare the figures of
one run with each other.

    python bench/bench_step.py [--repeats N] [--no-walk] [--methods kcp,kc,ekf]
"""

import argparse
from pathlib import Path
import sys
import time

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kc_ros import config_path, load_model, load_params, Pipeline  # noqa: E402
from kc_ros.core.errors import FrameError  # noqa: E402
from kc_ros.core.frame_path import FramePath  # noqa: E402
from kc_ros.core.kalman import process_noise_from_cutoff  # noqa: E402
from kc_ros.studies.benchmark import make_fourbar_trial  # noqa: E402
from kc_ros.studies.synthetic import chain_model, chain_trial  # noqa: E402

WALK = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'opensim_walking5.c3d'
# Targets: step median (us) and whole-trial frames per second, by (model, method).
STEP_TARGET = {('fourbar', 'kcp'): 30.0, ('chain', 'kcp'): 500.0}
FPS_TARGET = {('fourbar', 'kcp'): 20000.0, ('chain', 'kcp'): 5000.0, ('walk', 'kcp'): 5000.0}


def time_steps(model, params, t, markers, repeats):
    """Per-step wall times (s) over `repeats` passes of the trial, after one warm-up pass."""
    pipe = Pipeline(model, params)
    pipe.run(t, markers)
    times, its, conv = [], [], []
    for _ in range(repeats):
        pipe.reset()
        for k in range(len(t)):
            t0 = time.perf_counter()
            est = pipe.step(t[k], markers[k])
            times.append(time.perf_counter() - t0)
            its.append(est.iterations)
            conv.append(est.converged)
    return np.array(times), np.mean(its), np.mean(conv)


def trial_rate(model, params, t, markers, repeats=2):
    """
    Best frames per second of `Pipeline.run` (after a warm-up), the share of its frames that
    went the compiled way, and the frames per second of the Python way (unit weights).
    """
    pipe = Pipeline(model, params)
    try:
        pipe.run(t[:10], markers[:10])   # compiles or loads the kernels
    except FrameError:
        pass                             # the first frames may have no marker at all
    best, python = 0.0, 0.0
    ones = np.ones(np.shape(markers)[:2])
    for _ in range(repeats):
        t0 = time.perf_counter()
        pipe.run(t, markers)
        t1 = time.perf_counter()
        pipe.run(t, markers, weights=ones)   # the same numbers, all frames the Python way
        t2 = time.perf_counter()
        best = max(best, len(t) / (t1 - t0))
        python = max(python, len(t) / (t2 - t1))
    path = FramePath.of(pipe)
    share = 0.0 if path is None else path.compiled_frames / (repeats * len(t) + 10)
    return best, share, python


def _ratio(value, target):
    return f'{value / target:6.2f}' if target else '      '


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--repeats', type=int, default=5)
    ap.add_argument('--no-walk', action='store_true', help='leave out the measured walk')
    ap.add_argument('--methods', default='kcp,kc,ekf', help='comma-separated (kcp,kc,ekf)')
    args = ap.parse_args(argv)
    fourbar = load_model(config_path('fourbar.yaml'))
    truth, fb_markers = make_fourbar_trial('gaussian', seed=0)
    chain = chain_model()
    ct, c_markers = chain_trial(duration=2.0, rate=100.0, noise=0.002)
    print(f'{"model":<24}{"method":>7}{"median us":>10}{"p99 us":>9}{"target":>8}{"ratio":>7}'
          f'{"iters":>6}{"conv %":>7}{"run fps":>9}{"target":>8}{"ratio":>7}{"compiled":>9}')
    chain_jerk = float(np.sqrt(process_noise_from_cutoff(4.0, 0.002, 0.01)))
    ekf = {'fourbar': {'method': 'ekf', 'kalman.measurement_noise': 0.05,
                       'kalman.process_noise': 1.2},
           'chain': {'method': 'ekf', 'kalman.measurement_noise': 0.002,
                     'kalman.process_noise': chain_jerk}}
    for label, key, model, t, markers in (
            ('fourbar (2 markers)', 'fourbar', fourbar, truth.t, fb_markers),
            ('chain40 (40 mk, 8 bodies)', 'chain', chain, ct, c_markers)):
        for method in args.methods.split(','):
            params = load_params(None, ekf[key] if method == 'ekf' else {'method': method})
            reps = args.repeats if model is fourbar else 1
            times, its, conv = time_steps(model, params, t, markers, reps)
            fps, share, python = trial_rate(model, params, t, markers)
            med = np.median(times) * 1e6
            st, ft = STEP_TARGET.get((key, method)), FPS_TARGET.get((key, method))
            print(f'{label:<24}{method:>7}{med:10.0f}{np.percentile(times, 99) * 1e6:9.0f}'
                  f'{st or 0:8.0f}{_ratio(med, st):>7}{its:6.1f}{100 * conv:7.1f}'
                  f'{fps:9.0f}{ft or 0:8.0f}{_ratio(fps, ft):>7}{100 * share:8.0f}%'
                  f'{python:11.0f}')
    if not args.no_walk and WALK.is_file():
        from kc_ros.io.mocap_files import read_mocap
        model = load_model(config_path('walking5_clusters_calibrated.yaml'))
        trial = read_mocap(WALK).select(model.marker_names)
        seen = np.isfinite(trial.markers).all(axis=(1, 2))
        start = int(np.flatnonzero(seen)[0])
        for label, window in (('walk5 (22 mk), in view', slice(start, start + 400)),
                              ('walk5 (22 mk), all', slice(None))):
            for name, extra in (('kcp', {'outliers.threshold': 0.0}), ('kcp+out', {})):
                params = load_params(config_path('walking5_node.yaml'), extra)
                fps, share, python = trial_rate(model, params, trial.t[window],
                                                trial.markers[window], repeats=1)
                ft = FPS_TARGET[('walk', 'kcp')]
                print(f'{label:<24}{name:>7}{"":>10}{"":>9}{"":>8}{"":>7}{"":>6}{"":>7}'
                      f'{fps:9.0f}{ft:8.0f}{_ratio(fps, ft):>7}{100 * share:8.0f}%'
                      f'{python:11.0f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
