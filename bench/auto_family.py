"""
The 'auto' values on a generated family of trials (`kc_ros.studies.family`).

Each member (four-bars and open chains of random sizes, crank speeds, corruption types,
levels and lengths, exact truth) runs with the paper's KCP-Newmark(3.5, 40), with
``smoother.cutoff_hz: auto`` (kcp) and with ``method: ekf`` and its 'auto' noise values;
eta (the mean over the coordinates, after the smoother's warm-up) on q, qd and qdd is
printed as ratios to the paper's, then the family's worst member, the median and the share
meeting each target (`kc_ros.studies.family.TARGETS`: ekf <= 1.0 on q and <= 0.5 on qd, qdd;
kcp <= 1.1 on all three).

    python bench/auto_family.py [--members 24] [--seed 0] [--max-duration 30]
"""

import argparse
from pathlib import Path
import sys
import time

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kc_ros.studies.family import (DURATION_RANGE, evaluate, family, meets,  # noqa: E402
                                   ratios, TARGETS)


def _fmt(r):
    return ' '.join(f'{x:5.2f}' for x in r)


def _choice(tuned):
    if 'smoother.cutoff_hz' in tuned:
        text = f"fc {tuned['smoother.cutoff_hz']:g} Hz z {tuned['smoother.damping']:g}"
    elif 'kalman.measurement_noise' in tuned:
        text = (f"sd {tuned['kalman.measurement_noise']:.3g} m fc "
                f"{tuned['kalman.cutoff_hz']:.2g} Hz")
    else:
        return ''
    return text + (f" [fallback: {tuned['fallback']}]" if 'fallback' in tuned else '')


def main(argv=None):
    """Command line: run the family and print the ratios and the summary."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--members', type=int, default=24, help='members (default 24)')
    ap.add_argument('--seed', type=int, default=0, help='seed of the family (default 0)')
    ap.add_argument('--seeds', type=int, default=1,
                    help='families of consecutive seeds from --seed (default 1)')
    ap.add_argument('--min-duration', type=float, default=DURATION_RANGE[0])
    ap.add_argument('--max-duration', type=float, default=DURATION_RANGE[1])
    args = ap.parse_args(argv)
    names = tuple(TARGETS)
    rows = {n: [] for n in names}
    labels = []
    start = time.perf_counter()
    print(f'ratios to KCP-Newmark(3.5, 40) of eta on q qd qdd; {args.members} members x '
          f'{args.seeds} seed(s) from {args.seed}, trials '
          f'{args.min_duration:g}-{args.max_duration:g} s')
    for seed in range(args.seed, args.seed + args.seeds):
        for member in family(args.members, seed, (args.min_duration, args.max_duration)):
            scores = evaluate(member)
            r = ratios(scores)
            labels.append(f's{seed} {member.label}')
            print(labels[-1])
            print(f"    paper eta {_fmt(scores['paper']['eta'])} %")
            for n in names:
                rows[n].append(r[n])
                flag = 'ok  ' if meets(n, r[n]) else 'MISS'
                print(f'    {n:<9} {_fmt(r[n])}  {flag} {_choice(scores[n]["tuned"])}')
            sys.stdout.flush()
    print(f'\nfamily summary ({len(labels)} members, {time.perf_counter() - start:.0f} s)')
    for n in names:
        R = np.array(rows[n])
        worst = int(np.argmax(np.max(R / np.array(TARGETS[n]), axis=1)))
        share = np.mean([meets(n, r) for r in R])
        levels = np.mean(R <= np.array(TARGETS[n]), axis=0)
        print(f'{n:<9} target {_fmt(TARGETS[n])}  median {_fmt(np.median(R, axis=0))}  '
              f'worst {_fmt(R[worst])} ({labels[worst].split()[1]})  meeting all '
              f'{100 * share:3.0f} % (q qd qdd: {_fmt(100 * levels)} %)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
