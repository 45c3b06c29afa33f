"""
Per-frame time of ``kcp``, ``kc`` and ``ekf`` side by side, with the ratios to ``kcp``.

Three models: the four-bar (config/fourbar_ekf.yaml's noise values for ekf), the
synthetic 3D chain of 40 markers on 8 bodies (2 mm noise, a 4 Hz jerk level for ekf) and
the 22-marker walking5 cluster model on its 250 Hz trial from ../shared/data (its
parameters file; ekf with the noise values its 'auto' search chooses on the trial, fixed
for the timing). Each `Pipeline.step` is timed wall-clock after a warm-up pass; the
median and 99th percentile are printed, the ratio of the medians to kcp's, and for the
walk model whether the p99 is within the frame period (4 ms).

    python bench/bench_methods.py [--repeats N] [--models fourbar chain40 walk]
"""

import argparse
from pathlib import Path
import sys
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kc_ros import config_path, FrameError, load_model, load_params, Pipeline  # noqa: E402
from kc_ros.core.autotune import chosen_parameters  # noqa: E402
from kc_ros.core.kalman import process_noise_from_cutoff  # noqa: E402
from kc_ros.studies.benchmark import make_fourbar_trial  # noqa: E402
from kc_ros.studies.synthetic import chain_model, chain_trial  # noqa: E402

DATA = ROOT.parent / 'shared' / 'data'
METHODS = ('kcp', 'kc', 'ekf')


def time_steps(model, params, t, markers, repeats):
    """Per-step wall times (s) over ``repeats`` passes, after one warm-up pass."""
    pipe = Pipeline(model, params)
    pipe.run(t, markers)
    times = []
    for _ in range(repeats):
        pipe.reset()
        for k in range(len(t)):
            t0 = time.perf_counter()
            try:
                pipe.step(t[k], markers[k])
            except FrameError:      # a frame that sees no marker: dropped, not timed
                continue
            times.append(time.perf_counter() - t0)
    return np.array(times)


def fourbar_case():
    model = load_model(config_path('fourbar.yaml'))
    truth, markers = make_fourbar_trial('gaussian', seed=0)
    ekf = {'method': 'ekf', 'kalman.measurement_noise': 0.05, 'kalman.process_noise': 1.2}
    return model, truth.t, markers, lambda m: ekf if m == 'ekf' else {'method': m}, None


def chain_case():
    model = chain_model()
    t, markers = chain_trial(duration=2.0, rate=100.0, noise=0.002)
    jerk = float(np.sqrt(process_noise_from_cutoff(4.0, 0.002, 0.01)))
    ekf = {'method': 'ekf', 'kalman.measurement_noise': 0.002, 'kalman.process_noise': jerk}
    return model, t, markers, lambda m: ekf if m == 'ekf' else {'method': m}, None


def walk_case(seconds):
    """walking5: the first ``seconds`` of the trial, its parameters file, fixed ekf noise."""
    from kc_ros.io.mocap_files import read_mocap
    path = DATA / 'opensim_walking5.c3d'
    if not path.exists():
        return None
    model = load_model(config_path('walking5_clusters_calibrated.yaml'))
    trial = read_mocap(path).select(model.marker_names)
    keep = trial.t <= trial.t[0] + seconds
    t, markers = trial.t[keep], trial.markers[keep]
    file = config_path('walking5_node.yaml')
    tune = Pipeline(model, load_params(file, {'method': 'ekf'}))
    tune.run(t, markers)
    ekf = {'method': 'ekf', **chosen_parameters(tune.tuned)}
    return (model, t, markers, lambda m: load_params(file, ekf if m == 'ekf' else {'method': m}),
            float(np.median(np.diff(t))))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--repeats', type=int, default=2)
    ap.add_argument('--models', nargs='+', default=['fourbar', 'chain40', 'walk'])
    ap.add_argument('--walk-seconds', type=float, default=4.0)
    args = ap.parse_args(argv)
    print(f'{"model":<10}{"method":>7}{"median us":>11}{"p99 us":>10}{"/ kcp":>8}')
    for name in args.models:
        case = {'fourbar': fourbar_case, 'chain40': chain_case,
                'walk': lambda: walk_case(args.walk_seconds)}[name]()
        if case is None:
            print(f'{name:<10} skipped: {DATA} has no opensim_walking5.c3d')
            continue
        model, t, markers, overrides, period = case
        base = None
        for method in METHODS:
            p = overrides(method)
            params = p if not isinstance(p, dict) else load_params(None, p)
            times = time_steps(model, params, t, markers, args.repeats)
            med, p99 = np.median(times), np.percentile(times, 99)
            base = med if method == 'kcp' else base
            line = f'{name:<10}{method:>7}{med * 1e6:11.0f}{p99 * 1e6:10.0f}{med / base:8.2f}'
            if period is not None:
                line += (f'   p99 {"within" if p99 < period else "over"} the '
                         f'{period * 1e3:.0f} ms frame period')
            print(line, flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
