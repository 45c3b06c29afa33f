"""
Side-by-side of kc_ros and biorbd's marker Kalman filter on the planar leg of
kc_ros.studies.openchain.

For each seed, a noisy trial of the open chain (pelvis x, y, tilt; hip; knee) goes
through the kc_ros runs (kcp with the Newmark defaults and with cut-off frequencies) and
through ``biorbd.KalmanReconsMarkers`` at a sweep of noise factors, of which the best is
shown. Scores are eta (percent, kc_ros.core.metrics) per joint coordinate, averaged over the
five, after the first 0.5 s; lags are effective lags; times are wall clock per frame.

Under each table: the time per frame of each extra method (ekf by default) beside
biorbd's, on the same frames, and their ratio.

    python bench/peer_biorbd.py [--seeds 0 1] [--sigma 0.005] [--methods ekf] [--sweep]
"""

import argparse
from pathlib import Path
import sys

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kc_ros import KcError, load_params  # noqa: E402
from kc_ros.core.metrics import format_eta_table  # noqa: E402
from kc_ros.studies.openchain import compare_with_biorbd, PEER_COLUMNS  # noqa: E402


def kc_runs(cutoffs, methods):
    """The kc_ros runs: kcp Newmark 3.5/40, kcp at each cut-off, then each extra method."""
    runs = [('kcp newmark 3.5/40', {'method': 'kcp', 'smoother.gamma': 3.5,
                                    'smoother.beta': 40.0})]
    runs += [(f'kcp {c:g} Hz', {'method': 'kcp', 'smoother.cutoff_hz': c}) for c in cutoffs]
    runs += [(m, {'method': m}) for m in methods]
    return runs


def table(rows):
    return format_eta_table([(r.label, r[1:]) for r in rows], PEER_COLUMNS)


def timing(rows, runs):
    """
    Time per frame of each extra method beside biorbd's filter, and the ratio.

    ``rows`` as `compare_with_biorbd` returns them: the runs in order, then biorbd's best.
    """
    peer = rows[len(runs)]
    lines = []
    for (label, overrides), row in zip(runs, rows):
        if label != overrides.get('method'):
            continue     # the kcp rows: no counterpart in biorbd
        ratio = row.ms_per_frame / peer.ms_per_frame
        lines.append(f'time per frame: kc_ros {label} {row.ms_per_frame:.3f} ms, biorbd EKF '
                     f'{peer.ms_per_frame:.3f} ms, ratio {ratio:.2f}')
    return '\n'.join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--seeds', type=int, nargs='+', default=[0, 1])
    ap.add_argument('--sigma', type=float, default=0.005, help='marker noise, metres')
    ap.add_argument('--duration', type=float, default=4.0, help='seconds at 100 Hz')
    ap.add_argument('--cutoffs', type=float, nargs='*', default=[6.0, 3.0],
                    help='kcp cut-off frequencies, Hz')
    ap.add_argument('--methods', nargs='*', default=['ekf'],
                    help='extra kc_ros methods, run with their default parameters '
                         '(default: ekf; its time per frame is compared with biorbd\'s)')
    ap.add_argument('--angle-weight', type=float, default=1.0,
                    help='weight of the raw angles in the kc_ros model (1 = file default)')
    ap.add_argument('--sweep', action='store_true', help="also print biorbd's noise sweep")
    args = ap.parse_args(argv)
    runs = kc_runs(args.cutoffs, args.methods)
    for label, overrides in runs:
        try:
            load_params(None, overrides)
        except KcError as exc:
            ap.error(f'run {label!r}: {exc}')

    print(f'planar leg, 5 joint coordinates, 9 markers, 100 Hz, {args.duration:g} s, '
          f'sigma {args.sigma * 1e3:g} mm, angle weight {args.angle_weight:g}, '
          f'scores after 0.5 s\n')
    all_rows = []
    for seed in args.seeds:
        rows = compare_with_biorbd(runs, seed=seed, sigma=args.sigma, duration=args.duration,
                                   angle_weight=args.angle_weight, biorbd_sweep=args.sweep)
        all_rows.append(rows)
        print(f'seed {seed}')
        print(table(rows))
        print(timing(rows, runs))
        print()
    if len(all_rows) > 1:
        # The biorbd row's noise factor may differ between seeds: label it generically.
        n = len(runs) + 1
        mean = [(r.label if i < len(runs) else 'biorbd EKF, best noise factor per seed',
                 np.mean([rows[i][1:] for rows in all_rows], axis=0))
                for i, r in enumerate(all_rows[0][:n])]
        print(f'mean over seeds {", ".join(map(str, args.seeds))}')
        print(format_eta_table(mean, PEER_COLUMNS))


if __name__ == '__main__':
    main()
