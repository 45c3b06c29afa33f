"""
``kc_bag process IN... -o DIR``: many trials through `kc_ros.bag.process.process`.

The inputs are bags, folders (their ``*.mcap``) or glob patterns; each output is
``DIR/<input name>``. ``--jobs N`` runs N trials at a time in a process pool on this
machine; ``--scheduler ADDRESS`` sends them to a ``dask.distributed`` cluster (``local``:
an embedded ``LocalCluster`` of N worker processes; the optional extra ``kc_ros[cluster]``).
Each trial is the same call as a serial run, so the output files are the same. A trial
that fails is reported with its error and the others go on; the exit status is then 1.
"""

from concurrent.futures import as_completed, ProcessPoolExecutor
import glob
import os
from pathlib import Path
import sys
import time
from typing import NamedTuple

from kc_ros.core.errors import BagError, KcError

GLOB_CHARS = '*?['


class Outcome(NamedTuple):
    """One trial of a batch: its input, output, and what became of it."""

    input: str
    output: str
    ok: bool
    frames_in: int
    frames_out: int
    not_converged: int
    dropped: int
    seconds: float
    error: str


def expand_inputs(paths):
    """Bags named, the ``*.mcap`` of folders, the matches of glob patterns; in order."""
    found = []
    for text in paths:
        path = Path(text)
        if path.is_dir():
            matches = sorted(path.glob('*.mcap'))
            if not matches:
                raise BagError(f'{path}: no .mcap file in the folder')
        elif any(c in text for c in GLOB_CHARS) and not path.exists():
            matches = sorted(Path(m) for m in glob.glob(text))
            if not matches:
                raise BagError(f'{text}: the pattern matches no file')
        else:
            matches = [path]
        found += matches
    unique, names = [], {}
    for path in found:
        key = path.resolve()
        if key in names.values():
            continue
        if path.name in names:
            raise BagError(f'{path} and {names[path.name]} would both be written as '
                           f'{path.name}: outputs are named after their input')
        names[path.name] = key
        unique.append(path)
    return unique


def run_one(in_path, out_path, options):
    """One trial (in a worker): process it and return its `Outcome`; never raises."""
    from kc_ros.bag.process import process
    from kc_ros.core.params import load_params, parse_override
    t0 = time.perf_counter()
    try:
        params = options.get('params')
        overrides = options.get('overrides') or ()
        if overrides:
            params = load_params(params, dict(parse_override(o) for o in overrides))
        s = process(in_path, out_path, params=params, model=options.get('model'),
                    input_topic=options.get('input_topic', '/markers'),
                    force=options.get('force', False), progress=False,
                    zero_lag=options.get('zero_lag', False), start=options.get('start'),
                    end=options.get('end'), views=options.get('views', False))
        internal = s.dropped.get('internal_error', 0)
        return Outcome(str(in_path), str(out_path), not internal, s.frames_in, s.frames_out,
                       s.not_converged, sum(s.dropped.values()),
                       time.perf_counter() - t0,
                       f'{internal} frames failed with an internal error' if internal else '')
    except (KcError, OSError) as exc:
        error = str(exc)
    except Exception as exc:   # a bug must not stop the batch: reported with the file
        error = f'internal error: {exc!r}'
    return Outcome(str(in_path), str(out_path), False, 0, 0, 0, 0,
                   time.perf_counter() - t0, error)


def run_batch(inputs, out_dir, options, jobs=1, scheduler=None, report=None):
    """
    Process every input into ``out_dir``; return the outcomes in input order.

    ``report(outcome, done, total)`` is called as each trial ends (any order).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise BagError(f'{out_dir}: not a folder (several inputs write one output each)')
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = [(str(p), str(out_dir / p.name)) for p in inputs]
    for src, dst in tasks:
        if Path(src).resolve() == Path(dst).resolve():
            raise BagError(f'{src}: the output folder holds the input itself')
    results = {}

    def done(outcome):
        results[outcome.input] = outcome
        if report:
            report(outcome, len(results), len(tasks))

    if scheduler:
        _run_dask(tasks, options, jobs, scheduler, done)
    elif jobs > 1 and len(tasks) > 1:
        with ProcessPoolExecutor(max_workers=min(jobs, len(tasks))) as pool:
            futures = [pool.submit(run_one, src, dst, options) for src, dst in tasks]
            for future in as_completed(futures):
                done(future.result())
    else:
        for src, dst in tasks:
            done(run_one(src, dst, options))
    return [results[src] for src, _ in tasks]


def _run_dask(tasks, options, jobs, scheduler, done):
    try:
        from dask.distributed import as_completed as dask_completed, Client, LocalCluster
    except ImportError:
        raise BagError('--scheduler needs dask.distributed: pip install "kc_ros[cluster]" '
                       '(or "dask[distributed]")') from None
    cluster = None
    try:
        if scheduler == 'local':
            cluster = LocalCluster(n_workers=max(1, jobs), threads_per_worker=1,
                                   processes=True, dashboard_address=None)
            client = Client(cluster)
        else:
            client = Client(scheduler, timeout=30)
    except (OSError, ValueError, TimeoutError) as exc:
        if cluster is not None:
            cluster.close()
        raise BagError(f'--scheduler {scheduler}: cannot connect: {exc}') from None
    try:
        futures = [client.submit(run_one, src, dst, options, pure=False)
                   for src, dst in tasks]
        for future in dask_completed(futures):
            done(future.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def format_table(outcomes):
    """The batch's summary table: one row per trial, then the totals."""
    rows = [('input', 'status', 'frames in', 'out', 'not converged', 'dropped', 's')]
    for o in outcomes:
        rows.append((Path(o.input).name, 'ok' if o.ok else 'FAILED', str(o.frames_in),
                     str(o.frames_out), str(o.not_converged), str(o.dropped),
                     f'{o.seconds:.1f}'))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ['  '.join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    failed = [o for o in outcomes if not o.ok]
    lines.append(f'{len(outcomes) - len(failed)} of {len(outcomes)} trials processed')
    lines += [f'  {Path(o.input).name}: {o.error}' for o in failed]
    return '\n'.join(lines)


def run(args):
    """``kc_bag process IN... -o DIR [--jobs N] [--scheduler ADDRESS]``."""
    inputs = expand_inputs(args.paths)
    options = {'params': args.params, 'overrides': list(args.param), 'model': args.model,
               'input_topic': args.input_topic, 'force': args.force,
               'zero_lag': args.zero_lag, 'start': args.start, 'end': args.end,
               'views': args.views}
    jobs = args.jobs or 1
    show = args.progress if args.progress is not None else sys.stderr.isatty()

    def report(outcome, done, total):
        if show or not outcome.ok:
            state = 'ok' if outcome.ok else f'FAILED: {outcome.error}'
            print(f'[{done}/{total}] {Path(outcome.input).name}: {state}', file=sys.stderr)

    outcomes = run_batch(inputs, args.output_dir, options, jobs=jobs,
                         scheduler=args.scheduler, report=report)
    print(format_table(outcomes))
    return 0 if all(o.ok for o in outcomes) else 1


def default_jobs():
    """The CPUs this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:   # not Linux
        return os.cpu_count() or 1
