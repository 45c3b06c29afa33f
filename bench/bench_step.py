"""
Speed of one Pipeline.step and of the offline batch loop.

Prints the median and 99th percentile of the time of one `Pipeline.step` for
the four-bar and for the synthetic 3D chain of 40 markers on 8 bodies (methods
kcp, kc, and ekf with fixed noise values: config/fourbar_ekf.yaml's for the
four-bar, the chain's 2 mm and a 4 Hz jerk level for the chain), and the
batch throughput (`Pipeline.run`) in frames per second. Times are wall-clock
on this machine; compare the figures of one run with each other.

    python bench/bench_step.py [--frames N]
"""

import argparse
from pathlib import Path
import sys
import time

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kc_ros import config_path, load_model, load_params, Pipeline  # noqa: E402
from kc_ros.studies.benchmark import make_fourbar_trial  # noqa: E402
from kc_ros.core.kalman import process_noise_from_cutoff  # noqa: E402
from kc_ros.studies.synthetic import chain_model, chain_trial  # noqa: E402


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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--repeats', type=int, default=5)
    args = ap.parse_args(argv)
    fourbar = load_model(config_path('fourbar.yaml'))
    truth, fb_markers = make_fourbar_trial('gaussian', seed=0)
    chain = chain_model()
    ct, c_markers = chain_trial(duration=2.0, rate=100.0, noise=0.002)
    print(f'{"model":<28}{"method":>7}{"median us":>11}{"p99 us":>10}{"iters":>7}'
          f'{"conv %":>8}{"batch fps":>11}')
    chain_jerk = float(np.sqrt(process_noise_from_cutoff(4.0, 0.002, 0.01)))
    ekf = {'fourbar': {'method': 'ekf', 'kalman.measurement_noise': 0.05,
                       'kalman.process_noise': 1.2},
           'chain': {'method': 'ekf', 'kalman.measurement_noise': 0.002,
                     'kalman.process_noise': chain_jerk}}
    for label, key, model, t, markers in (
            ('fourbar (2 markers)', 'fourbar', fourbar, truth.t, fb_markers),
            ('chain40 (40 markers, 8 bodies)', 'chain', chain, ct, c_markers)):
        for method in ('kcp', 'kc', 'ekf'):
            params = load_params(None, ekf[key] if method == 'ekf' else {'method': method})
            reps = args.repeats if model is fourbar else 1
            times, its, conv = time_steps(model, params, t, markers, reps)
            pipe = Pipeline(model, params)
            t0 = time.perf_counter()
            pipe.run(t, markers)
            fps = len(t) / (time.perf_counter() - t0)
            print(f'{label:<28}{method:>7}{np.median(times) * 1e6:11.0f}'
                  f'{np.percentile(times, 99) * 1e6:10.0f}{its:7.1f}{100 * conv:8.1f}{fps:11.0f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
