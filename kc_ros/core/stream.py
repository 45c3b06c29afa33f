"""
The per-frame driver of one marker stream, shared by the live node and ``kc_bag process``.

A `Stream` holds the `Pipeline` and the `FrameStats` of one stream. Frames go in as
arrays (`Stream.push`) or as messages with a conversion (`Stream.push_message`); each call
returns a `Step`: the estimates that are ready, with their compute time, and the frames
refused, late drops of held frames included. Refusals follow one rule everywhere: a
`FrameError` is dropped with its reason, any other exception is an internal error (a bug
must not stop the stream). No ROS import: the caller converts messages and encodes outputs.

Every frame received is accounted for, once: an estimate out, or a drop with its reason
(but a bug in `Pipeline.flush` is one 'internal_error' for all the frames it held).
Two events restart the stream. A run of frames whose stamps jump to a new time
(`kc_ros.core.stamps.StampGuard`) restarts it at the first frame after the run: the frames
the old stream still holds come out first (as at its end, `Pipeline.flush`), then the
pipeline starts again as at the stream's start (counted in the ``resets`` of
/diagnostics, a warning logged). A parameter change (`restart`) goes on with a new
pipeline: the frames the old one still held (the lag, the frames held for 'auto' values)
are dropped as ``restart``, not computed with the parameters just replaced.
"""

from collections import deque, namedtuple
import logging
import math
import time

import numpy as np

from kc_ros.core import stream_batch
from kc_ros.core.stream_batch import BatchStep  # noqa: F401  (of this interface)
from kc_ros.core.errors import FrameError
from kc_ros.core.estimates import Trajectory
from kc_ros.core.stamps import StampGuard
from kc_ros.core.stats import frame_reason, FrameStats, recovery_report, tuning_report

_log = logging.getLogger(__name__)

Output = namedtuple('Output', 'estimate ms diagnostics')
Output.__doc__ = """
One estimate ready for output.

Attributes
----------
estimate : Estimate
    Its ``tag`` is the tag its frame was pushed with.
ms : float
    Compute time of its frame, milliseconds (shared out when one frame releases several;
    0 for estimates of `Stream.collect` and `Stream.flush`).
diagnostics : dict or None
    The /diagnostics key-values due right after this estimate (`Stream` with a ``clock``).
"""

Drop = namedtuple('Drop', 'reason message tag')
Drop.__doc__ = """
One frame refused.

Attributes
----------
reason : str
    ``FrameError.reason``, 'internal_error', or the reason given to `Stream.refuse`.
message : str
    What went wrong (``repr`` of the exception for an internal error).
tag : object
    The frame's tag; for an internal error of `collect` or `flush`, the tag of the last
    estimate out (else of the last frame pushed; None before any).
"""

Step = namedtuple('Step', 'outputs drops diagnostics')
Step.__doc__ = """
What one call of a `Stream` gave.

Attributes
----------
outputs : list of Output
    In input order.
drops : list of Drop
    The frame pushed, if refused, then the held frames that failed meanwhile (late drops).
diagnostics : dict or None
    `Stream.flush` with a ``clock``: the closing /diagnostics key-values, if estimates
    came out since the last ones.
"""


class Stream:
    """
    The per-frame driver of one marker stream: pipeline, counters, /diagnostics.

    Parameters
    ----------
    pipeline : Pipeline
        Its parameters give the stamp check (``input.max_stamp_jump``,
        ``input.stamp_jump_frames``).
    clock : callable, optional
        ``clock(tag) -> int``, the stream time of a frame in nanoseconds (a bag's stamps).
        With it, /diagnostics key-values come with the first estimate at least
        ``diagnostics_period`` after the last ones (`Output.diagnostics`), and `flush`
        closes with them. Without it (the node, on a timer), call `diagnostics`.

    Attributes
    ----------
    pipeline : Pipeline
    stats : FrameStats
        Counters since the stream started (kept across restarts).
    first_drops : dict
        Reason -> (tag, message) of the first frame dropped for it.
    worst : tuple or None
        (residual, tag) of the estimate with the largest ||Phi(q)|| (NaN is the worst).
    last_tag : object
        Tag of the last estimate out (None before any).

    """

    def __init__(self, pipeline, clock=None):
        self.pipeline, self.clock = pipeline, clock
        self.stats = FrameStats()
        self.first_drops = {}
        self.worst = None
        self.last_tag = None
        self._newest_tag = None   # of the last frame pushed
        self._diag_at = None      # clock of the last /diagnostics (or of the first estimate)
        self._since = 0           # estimates out since the last /diagnostics
        self._guard = StampGuard.from_params(pipeline.params)
        self._pending = deque()   # tags of the frames the pipeline holds, in input order

    # -- counters ---------------------------------------------------------------------
    @property
    def frames_in(self):
        """Frames received (pushed or refused)."""
        return self.stats.received

    @property
    def frames_out(self):
        """Estimates out."""
        return self.stats.published

    @property
    def not_converged(self):
        """Estimates whose projection did not converge."""
        return self.stats.not_converged

    @property
    def dropped(self):
        """Reason -> count of the frames dropped, reasons that occurred only."""
        return {reason: n for reason, n in self.stats.dropped.items() if n}

    @property
    def worst_residual(self):
        """The largest ||Phi(q)|| of any estimate (0 before any)."""
        return 0.0 if self.worst is None else self.worst[0]

    # -- frames in --------------------------------------------------------------------
    def push(self, t, markers, tag=None):
        """
        Take one frame as arrays; return the `Step`.

        Parameters
        ----------
        t : float
            Capture time, seconds.
        markers : ndarray, shape (n_markers, 3)
        tag : object, optional
            Travels with the frame (`Estimate.tag`, `Drop.tag`).

        """
        return self.push_message((t, markers), _as_arrays, tag)

    def push_batch(self, t, markers, tags):
        """
        Take many frames as arrays; return one `BatchStep`, as `push` of each would.

        Parameters
        ----------
        t : ndarray, shape (n,)
        markers : ndarray, shape (n, n_markers, 3)
        tags : sequence of n tags

        Runs of frames that the stream treats alike go through `Pipeline.push_batch`'s
        loop (their ordinary frames compiled) with the bookkeeping done at once
        (`kc_ros.core.stream_batch`); the outputs, drops and diagnostics are those of
        `push_each` (the compute times of a run's estimates are its mean).
        """
        return stream_batch.push_batch(self, t, markers, tags)

    def push_each(self, t, markers, tags):
        """`push_batch` as a loop of `push` (the reference)."""
        ests, ms, drops, diagnostics = [], [], [], []
        for k in range(len(t)):
            step = self.push(t[k], markers[k], tags[k])
            for out in step.outputs:
                ests.append(out.estimate)
                ms.append(out.ms)
                if out.diagnostics is not None:
                    diagnostics.append((len(ests) - 1, out.diagnostics))
            drops += step.drops
        outputs = Trajectory.from_estimates(ests) if ests else None
        return BatchStep(outputs, [e.tag for e in ests], np.array(ms, float), drops,
                         diagnostics)

    def push_message(self, msg, convert, tag=None):
        """
        Take one frame as a message; return the `Step`.

        ``convert(msg) -> (t, markers)`` runs inside the frame's compute time, and its
        errors are counted by the same rule as the pipeline's (`FrameError`: its reason;
        any other exception: 'internal_error'). Then the stamp check (with the sequence
        number given to `FrameStats.sequence` just before, if any): a frame refused as
        ``stamp_jump`` never reaches the pipeline; the first after a run of them restarts
        the stream (the old stream's last estimates come first in the `Step`).
        """
        self.stats.received += 1
        self._newest_tag = tag
        before, t = None, None
        seq, self.stats.next_seq = self.stats.next_seq, None   # `FrameStats.sequence`
        try:
            start = time.perf_counter()
            t, markers = convert(msg)
            if self._guard.check(t, seq):
                before = self._restart_at(t)
                start = time.perf_counter()
            ests = self.pipeline.push(t, markers, tag=tag)
            ms = 1e3 * (time.perf_counter() - start)
        except Exception as exc:   # a FrameError, or a bug that must not stop the stream
            if getattr(exc, 'reason', None) == 'calibrating':
                self._guard.accepted(t, seq)     # held for calibration: the clock moved
            return self._joined(before, self._step([], 0.0, [self._refused(exc, tag)]))
        self._guard.accepted(t, seq)
        self._pending.append(tag)
        return self._joined(before, self._step(ests, ms / max(len(ests), 1)))

    def refuse(self, reason, message, tag=None):
        """Count a frame received that could not even be converted; return the `Step`."""
        self.stats.received += 1
        return Step([], [self._drop(reason, message, tag)], None)

    def collect(self):
        """Estimates of held frames once a background search has ended (`Pipeline.collect`)."""
        try:
            ests, drops = self.pipeline.collect(), []
        except Exception as exc:   # a bug must not stop the stream
            ests, drops = [], [self._refused(exc, self._fault_tag())]
        return self._step(ests, 0.0, drops)

    def flush(self):
        """
        The estimates still held (lag, zero lag, tuning) at the end of the stream.

        An exception of `Pipeline.flush` is counted as one 'internal_error' drop (and the
        frames still held are then lost with it). With a ``clock``, `Step.diagnostics`
        closes the stream.
        """
        step = self._flushed()
        if self.clock is not None and self._since:
            step = step._replace(diagnostics=self.diagnostics())
        return step

    def restart(self, pipeline):
        """
        Go on with a new pipeline (new parameters); return the `Step` of the old one.

        The frames the old pipeline still holds (the lag, frames held for 'auto' values)
        are dropped with reason 'restart'; the counters stay, a change is counted, and the
        stamp check starts again with the new parameters (the stream starts again).
        """
        late = self._step([], 0.0)
        drops = late.drops + [self._drop('restart', 'held by the pipeline when the '
                                         'parameters changed (the stream restarted)', tag)
                              for tag in self._pending]
        self._pending.clear()
        self.pipeline = pipeline
        self.stats.changes += 1
        self._guard = StampGuard.from_params(pipeline.params)
        return Step([], drops, None)

    @property
    def stamp_restarts(self):
        """Times a run of jumping stamps restarted the stream (in ``resets``)."""
        return self.stats.stamp_restarts

    # -- /diagnostics -----------------------------------------------------------------
    def diagnostics(self):
        """The /diagnostics key-values now: statistics, model, method, lag, 'auto', recovery."""
        pipe = self.pipeline
        self._since = 0
        stats = self.stats.report(pipe.params['diagnostics_period'],
                                  pipe.params['diagnostics.min_converged'],
                                  pipe.params['diagnostics.max_dropped'])
        stats.update(model=pipe.model.name, method=pipe.params['method'])
        stats.update(tuning_report(pipe))
        stats.update(recovery_report(pipe, self.stats.stamp_restarts))
        return stats

    # -- inside -----------------------------------------------------------------------
    def _fault_tag(self):
        return self.last_tag if self.last_tag is not None else self._newest_tag

    def _refused(self, exc, tag):
        if isinstance(exc, FrameError):   # CloudFormatError included
            return self._drop(frame_reason(exc), str(exc), tag)
        return self._drop('internal_error', repr(exc), tag)

    def _drop(self, reason, message, tag):
        dropped = self.stats.dropped
        dropped[reason] = dropped.get(reason, 0) + 1
        self.first_drops.setdefault(reason, (tag, message))
        return Drop(reason, message, tag)

    def _step(self, ests, ms, drops=()):
        """Count the late drops, then the estimates (in this order: /diagnostics see both)."""
        drops = list(drops)
        for tag, exc in self.pipeline.take_late_drops():
            self._settle(tag)
            drops.append(self._drop(frame_reason(exc), str(exc), tag))
        return Step([self._output(est, ms) for est in ests], drops, None)

    def _flushed(self):
        """`Pipeline.flush` as a `Step` (its exception: one 'internal_error' drop)."""
        try:
            ests, drops = self.pipeline.flush(), []
        except Exception as exc:   # a bug must not lose what came out before
            ests = []
            drops = [self._drop('internal_error', repr(exc), self._fault_tag())]
            self._pending.clear()
        return self._step(ests, 0.0, drops)

    def _restart_at(self, t):
        """The stamps moved to ``t`` for good: flush the stream, start it again there."""
        pipe = self.pipeline
        step = self._flushed()
        held = self._pending
        if held:    # a frame neither out nor dropped: count it, never lose it silently
            step.drops.extend(self._drop('restart', 'held when the stream restarted', tag)
                              for tag in held)
            held.clear()
        pipe.reset()
        last = self._guard.last
        self._guard.reset()
        self._diag_at = None       # /diagnostics by the new stamps
        self.stats.stamp_restarts += 1
        _log.warning(f'the stamps jumped from {last:.9f} s to {t:.9f} s for '
                     f'{self._guard.run_frames + 1} frames in a row: the stream restarts '
                     f'there (restart {self.stats.stamp_restarts})')
        return step

    @staticmethod
    def _joined(before, step):
        """``step`` after the `Step` of a restart (None: none)."""
        if before is None:
            return step
        return Step(before.outputs + step.outputs, step.drops + before.drops, None)

    def _settle(self, tag):
        """The frame of ``tag`` is out (or dropped late): no longer held."""
        held = self._pending
        for i, pending in enumerate(held):
            if pending is tag:
                del held[i]
                return

    def _output(self, est, ms):
        self._settle(est.tag)
        stats = self.stats
        stats.published += 1
        stats.frame(est, ms)
        res = float(est.residual)
        if self.worst is None or res > self.worst[0] or (
                math.isnan(res) and not math.isnan(self.worst[0])):
            self.worst = (res, est.tag)
        self.last_tag = est.tag
        self._since += 1
        return Output(est, ms, self._due(est.tag))

    def _due(self, tag):
        """The /diagnostics key-values if they are due after the estimate of ``tag``."""
        if self.clock is None:
            return None
        now = self.clock(tag)
        if self._diag_at is None:
            self._diag_at = now
        elif now - self._diag_at >= int(round(self.pipeline.params['diagnostics_period']
                                              * 1e9)):
            self._diag_at = now
            return self.diagnostics()
        return None


def _as_arrays(frame):
    return frame
