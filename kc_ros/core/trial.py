"""
Many frames through a `kc_ros.core.pipeline.Pipeline` at once: `Pipeline.push_batch` and
`Pipeline.run`.

Runs of ordinary frames go the compiled way (`kc_ros.core.frame_path`), straight into
preallocated output rows (no `Estimate` per frame); every other frame goes through
`Pipeline.push`, on the same state, and its estimates are copied into the rows. The
results are those of pushing the frames one by one.
"""

from collections import namedtuple

import numpy as np

from kc_ros.core.errors import FrameError
from kc_ros.core.estimates import Trajectory
from kc_ros.core.frame_path import FramePath, Rows

BatchOut = namedtuple('BatchOut', 'outputs tags dropped')
BatchOut.__doc__ = """
What `Pipeline.push_batch` gave.

Attributes
----------
outputs : Trajectory or None
    The estimates that came out, in output order (None when none did); its ``dropped``
    is empty.
tags : list
    The tag of each row.
dropped : list of (tag, FrameError)
    The frames refused, in input order.
"""


def _arrays(model, t, markers):
    """(t, markers) as float arrays the kernel takes, or (None, None)."""
    try:
        T = np.ascontiguousarray(t, float)
        M = np.ascontiguousarray(markers, float)
    except (TypeError, ValueError, OverflowError):
        return None, None
    if T.ndim != 1 or M.ndim != 3 or M.shape[0] != T.size or M.shape[1] != model.n_markers \
            or M.shape[2] not in (model.dimension, 3):
        return None, None
    return T, M


def push_rows(pipe, t, markers, tags, k0=0, k1=None, rows=None, r=0, arrays=None,
              stop_at_drop=False, catch=FrameError):
    """
    Push frames k0..k1 of a batch; return (rows, number of rows, their tags,
    [(index, exception)], frames taken).

    ``rows``, ``r``: the rows to go on from (made or grown as needed); ``arrays``: (t,
    markers) as `_arrays` gives them, if known. ``stop_at_drop``: return after the first
    frame refused (``catch``: the exceptions that refuse a frame; others propagate).
    """
    k1 = len(t) if k1 is None else k1
    T, M = arrays if arrays is not None else (
        _arrays(pipe.model, t, markers) if k1 > k0 else (None, None))
    out_tags, dropped = [], []
    k = k0
    while k < k1:
        # a labelled frame goes through push (labels first, then the compiled step)
        path = FramePath.of(pipe) if T is not None and pipe.labeller is None else None
        if path is not None:
            if rows is None or len(rows) < r + k1 - k:
                size = max(r + k1 - k, 2 * r)
                rows = Rows(pipe.model, size) if rows is None else rows.grown(pipe.model, size)
            done = path.run(pipe, T[:k1], M[:k1], k, rows, r)
            out_tags.extend(tags[k:k + done])
            k, r = k + done, r + done
            if k >= k1:
                break
        try:
            ests = pipe.push(t[k], markers[k], tag=tags[k])
        except catch as exc:
            dropped.append((k, exc))
            k += 1
            if stop_at_drop:
                break
            continue
        k += 1
        holder = [rows]
        r = put_estimates(pipe, holder, r, ests, k1 - k)
        rows = holder[0]
        out_tags.extend(e.tag for e in ests)
    return rows, r, out_tags, dropped, k - k0


def put_estimates(pipe, holder, r, ests, more=0):
    """Copy estimates into ``holder[0]`` (rows, made or grown as needed) from row r."""
    rows = holder[0]
    need = r + len(ests)
    if ests and (rows is None or len(rows) < need):
        size = max(need + more, 2 * need)
        rows = Rows(pipe.model, size) if rows is None else rows.grown(pipe.model, size)
        holder[0] = rows
    for est in ests:
        rows.put(r, est)
        r += 1
    return r


def push_batch(pipe, t, markers, tags=None):
    """`Pipeline.push_batch`: a `BatchOut`."""
    tags = [None] * len(t) if tags is None else list(tags)
    rows, r, out_tags, dropped, _ = push_rows(pipe, t, markers, tags)
    outputs = Trajectory(**rows.fields(r), dropped=[]) if r else None
    return BatchOut(outputs, out_tags, [(tags[k], exc) for k, exc in dropped])


def run_trial(pipe, t, markers):
    """`Pipeline.run` without weights (the pipeline reset already)."""
    rows, r, _, dropped, _ = push_rows(pipe, t, markers, list(range(len(t))))
    holder = [rows]
    r = put_estimates(pipe, holder, r, pipe.flush())
    if not r:
        raise FrameError('no usable frame in the trial')
    dropped = [(k, str(exc)) for k, exc in dropped]
    dropped += [(tag, str(exc)) for tag, exc in pipe.take_late_drops()]
    return Trajectory(**holder[0].fields(r), dropped=sorted(dropped))


def compiled_step(pipe, t, markers, tag=None):
    """`Pipeline.push` of an ordinary frame the compiled way; None: go the Python way."""
    path = FramePath.of(pipe)
    if path is None:
        return None
    t, m = pipe.check_frame(t, markers)
    return path.step(pipe, t, m, tag)
