"""
`Stream.push_batch`: many frames through a `kc_ros.core.stream.Stream`, in runs.

A run is a stretch of frames that the stream's per-frame loop would treat alike: the
pipeline answers each frame at once (lag 0, no 'auto' value, calibrated), each stamp is
finite and within ``input.max_stamp_jump`` of the one before (the stamp check passes, no
restart), no sequence number is pending and no /diagnostics fall due inside the run. A run
goes through `Pipeline.push_batch`'s loop (`kc_ros.core.trial.push_rows`: its ordinary
frames compiled), up to and including its first frame refused; then its bookkeeping
(`FrameStats`, the stamp check's clock, the worst residual, the /diagnostics due after its
last estimate) is done at once. Any other frame goes through `Stream.push`. The outputs,
drops and diagnostics are those of the per-frame loop (`Stream.push_each`); the compute
times (``ms``) of a run's estimates are the run's mean.
"""

from collections import namedtuple
import math
import time

import numpy as np

from kc_ros.core.estimates import DOWNWEIGHTED, RECONSTRUCTED, Trajectory, UNRECOVERABLE
from kc_ros.core.stamps import SLACK_S
from kc_ros.core.trial import _arrays, push_rows, put_estimates

BatchStep = namedtuple('BatchStep', 'outputs tags ms drops diagnostics')
BatchStep.__doc__ = """
What one `Stream.push_batch` gave: the `Step` of each frame, joined, as arrays.

Attributes
----------
outputs : Trajectory or None
    The estimates out, one row each, in output order (None when none came out).
tags : list
    The tag of each row.
ms : ndarray, shape (n_rows,)
    `Output.ms` of each row.
drops : list of Drop
    In the order they happened.
diagnostics : list of (int, dict)
    /diagnostics key-values due right after the row given (`Output.diagnostics`).
"""


class _Out:
    """The rows, tags, ms, drops and diagnostics gathered so far."""

    def __init__(self):
        self.rows, self.r, self.tags, self.ms = None, 0, [], []
        self.drops, self.diagnostics = [], []

    def step(self, stream, step):
        """Add what one `Stream.push` gave."""
        holder = [self.rows]
        for out in step.outputs:
            if out.diagnostics is not None:
                self.diagnostics.append((self.r, out.diagnostics))
            self.r = put_estimates(stream.pipeline, holder, self.r, [out.estimate])
            self.tags.append(out.estimate.tag)
            self.ms.append(out.ms)
        self.rows = holder[0]
        self.drops += step.drops


def _run_length(stream, T, k, n):
    """Frames from k on that form a run (0: frame k goes through `Stream.push`)."""
    pipe, guard = stream.pipeline, stream._guard
    if not pipe.immediate or pipe.projector is None or stream._pending \
            or stream.stats.next_seq is not None or guard.last is None or T is None:
        return 0
    tt = T[k:n]
    prev = np.concatenate(([guard.last], tt[:-1]))
    with np.errstate(invalid='ignore'):
        ok = np.isfinite(tt) & (np.abs(tt - prev) <= guard.max_jump + SLACK_S)
    return int(np.argmin(ok)) if not ok.all() else n - k


def _due_cut(stream, tags, k, e):
    """The run k..e cut after the first frame whose estimate /diagnostics fall due after."""
    if stream.clock is None:
        return e, None
    now = np.array([stream.clock(tag) for tag in tags[k:e]], np.int64)
    at = stream._diag_at
    start = 0
    if at is None:
        at, start = int(now[0]), 1
    period = int(round(stream.pipeline.params['diagnostics_period'] * 1e9))
    due = np.flatnonzero(now[start:] - at >= period)
    return (k + start + int(due[0]) + 1, now) if due.size else (e, now)


def push_batch(stream, t, markers, tags):
    """`Stream.push_batch` in runs; a `BatchStep`."""
    n = len(t)
    pipe = stream.pipeline
    T, M = _arrays(pipe.model, t, markers) if n else (None, None)
    out = _Out()
    k = 0
    while k < n:
        e = k + _run_length(stream, T, k, n)
        if e == k:
            out.step(stream, stream.push(t[k], markers[k], tags[k]))
            k += 1
            continue
        e, now = _due_cut(stream, tags, k, e)
        k += _run(stream, out, t, markers, tags, (T, M), k, e, now)
    outputs = Trajectory(**out.rows.fields(out.r), dropped=[]) if out.r else None
    return BatchStep(outputs, out.tags, np.array(out.ms, float), out.drops, out.diagnostics)


def _run(stream, out, t, markers, tags, arrays, k, e, now):
    """Frames k..e (a run) through the pipeline, the bookkeeping at once; frames taken."""
    pipe, stats, guard = stream.pipeline, stream.stats, stream._guard
    r0 = out.r
    start = time.perf_counter()
    rows, r, out_tags, dropped, taken = push_rows(
        pipe, t, markers, tags, k, e, out.rows, r0, arrays, stop_at_drop=True,
        catch=Exception)
    ms = 1e3 * (time.perf_counter() - start) / max(taken, 1)
    out.rows, out.r = rows, r
    stats.received += taken
    stream._newest_tag = tags[k + taken - 1]
    accepted = k + taken - (1 if dropped else 0)
    guard.run, guard._run_last = 0, None
    if accepted > k:
        guard.last, guard._seq, guard._period = float(arrays[0][accepted - 1]), None, None
    for _, exc in dropped:
        out.drops.append(stream._refused(exc, tags[k + taken - 1]))
    n_rows = r - r0
    if n_rows:
        _account(stream, rows, r0, r, out_tags, ms)
        out.tags += out_tags
        out.ms += [ms] * n_rows
    if n_rows and now is not None:
        sets = stream._diag_at is None   # the first estimate sets the clock
        if sets:
            stream._diag_at = int(now[0])
        last = int(now[n_rows - 1])
        period = int(round(pipe.params['diagnostics_period'] * 1e9))
        if (n_rows > 1 or not sets) and last - stream._diag_at >= period:
            stream._diag_at = last
            out.diagnostics.append((r - 1, stream.diagnostics()))
    return taken


def _account(stream, rows, r0, r, out_tags, ms):
    """`Stream._output` and `FrameStats.frame` of rows r0..r, at once."""
    stats = stream.stats
    n = r - r0
    res = rows.res[r0:r, :3]
    for c in range(3):
        col = res[:, c]
        fin = col[np.isfinite(col)]
        if fin.size:
            stats.res_max[c] = max(stats.res_max[c], float(fin.max()))
    status = rows.status[r0:r]
    last = status[-1]
    its = rows.res[r0:r, 3].astype(np.int64)
    stats.last = ((float(res[-1, 0]), float(res[-1, 1]), float(res[-1, 2])), int(its[-1]), ms,
                  int(np.sum(last == RECONSTRUCTED)), int(np.sum(last == UNRECOVERABLE)))
    stats.downweighted += int(np.sum(status == DOWNWEIGHTED))
    conv = rows.converged[r0:r]
    stats.n_ok += n
    stats.iterations_sum += int(its.sum())
    stats.not_converged += int(n - conv.sum())
    stats.restarts += int(rows.restarted[r0:r].sum())
    stats.ms_sum += ms * n
    stats.ms_max = max(stats.ms_max, ms)
    stats.window.converged += int(conv.sum())
    stats.window.ms.extend([float(ms)] * n)
    stats.published += n
    rc = res[:, 0]
    worst = stream.worst
    nan = np.flatnonzero(np.isnan(rc))
    if nan.size and (worst is None or not math.isnan(worst[0])):
        stream.worst = (float('nan'), out_tags[int(nan[0])])
    elif not nan.size:
        j = int(np.argmax(rc))
        if worst is None or rc[j] > worst[0]:
            stream.worst = (float(rc[j]), out_tags[j])
    stream.last_tag = out_tags[-1]
    stream._since += n
