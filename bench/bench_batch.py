"""
Many trials: ``kc_bag process IN... -o DIR`` serial, with ``--jobs N`` and on a dask
LocalCluster, on generated four-bar trials; prints the wall times (the best of
``--repeats`` runs of each: a batch of 8 short trials takes a few tenths of a second, and
one run of it varies by 30 % on a shared machine) and the speed-up, and checks that the
outputs are the same (every /consistent message byte for byte; the /diagnostics messages
carry wall-clock step times and differ from run to run).

    python bench/bench_batch.py [--trials 8] [--duration 20] [--jobs 2] [--repeats 3]
"""

import argparse
from pathlib import Path
import sys
import tempfile
import time

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kc_ros.bag.batch import expand_inputs, run_batch  # noqa: E402
from kc_ros.bag.cli import main as kc_bag  # noqa: E402
from kc_ros.io.bagio import BagReader  # noqa: E402


def consistent(path):
    """The /consistent messages of a processed bag: (topic, log time, bytes)."""
    return [(t, log, bytes(d)) for t, d, log, _ in BagReader(path).messages(decode=False)
            if t.startswith('/consistent')]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--trials', type=int, default=8)
    ap.add_argument('--duration', type=float, default=20.0, help='seconds per trial')
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--no-dask', action='store_true')
    ap.add_argument('--repeats', type=int, default=3, help='runs of each; the best is shown')
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / 'in').mkdir()
        for k in range(args.trials):
            assert kc_bag(['fourbar', str(tmp / 'in' / f'trial{k}.mcap'), '--noise',
                           'gaussian', '--seed', str(k), '--duration',
                           str(args.duration)]) == 0
        inputs = expand_inputs([str(tmp / 'in')])
        run_batch(inputs[:1], tmp / 'warm', {})        # kernels compiled and cached
        rows = []
        runs = [('serial', 1, None), (f'--jobs {args.jobs}', args.jobs, None)]
        if not args.no_dask:
            runs.append((f'LocalCluster x{args.jobs}', args.jobs, 'local'))
        for label, jobs, scheduler in runs:
            walls = []
            for r in range(max(1, args.repeats)):
                out = tmp / f'{label.replace(" ", "_")}_{r}'
                t0 = time.perf_counter()
                got = run_batch(inputs, out, {}, jobs=jobs, scheduler=scheduler)
                walls.append(time.perf_counter() - t0)
                assert all(o.ok for o in got), [o.error for o in got]
            frames = sum(o.frames_in for o in got)
            rows.append((label, min(walls), frames, out))
        base = rows[0][1]
        print(f'{args.trials} four-bar trials of {args.duration:g} s '
              f'({rows[0][2]} frames in all); best of {max(1, args.repeats)} runs each')
        print(f'{"run":<18} {"wall s":>8} {"frames/s":>10} {"speed-up":>9} same files')
        for label, wall, frames, out in rows:
            same = all(consistent(rows[0][3] / p.name) == consistent(out / p.name)
                       for p in inputs)
            print(f'{label:<18} {wall:8.2f} {frames / wall:10.0f} {base / wall:9.2f} {same}')


if __name__ == '__main__':
    main()
