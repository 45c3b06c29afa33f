"""
The per-frame driver of one marker stream, shared by the live node and ``kc_bag process``.

A `Stream` holds the `Pipeline` and the `FrameStats` of one stream. Frames go in as
arrays (`Stream.push`) or as messages with a conversion (`Stream.push_message`); each call
returns a `Step`: the estimates that are ready, with their compute time, and the frames
refused, late drops of held frames included. Refusals follow one rule everywhere: a
`FrameError` is dropped with its reason, any other exception is an internal error (a bug
must not stop the stream). No ROS import: the caller converts messages and encodes outputs.
"""

from collections import namedtuple
import math
import time

from kc_ros.core.errors import FrameError
from kc_ros.core.stats import frame_reason, FrameStats, recovery_report, tuning_report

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
    clock : callable, optional
        ``clock(tag) -> int``, the stream time of a frame in nanoseconds (a bag's stamps).
        With it, /diagnostics key-values come with the first estimate at least
        ``diagnostics_period`` after the last ones (`Output.diagnostics`), and `flush`
        closes with them. Without it (the node, on a timer), call `diagnostics`.

    Attributes
    ----------
    pipeline : Pipeline
    stats : FrameStats
        Counters since the stream started (kept across `restart`).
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

    def push_message(self, msg, convert, tag=None):
        """
        Take one frame as a message; return the `Step`.

        ``convert(msg) -> (t, markers)`` runs inside the frame's compute time, and its
        errors are counted by the same rule as the pipeline's (`FrameError`: its reason;
        any other exception: 'internal_error').
        """
        self.stats.received += 1
        self._newest_tag = tag
        try:
            start = time.perf_counter()
            t, markers = convert(msg)
            ests = self.pipeline.push(t, markers, tag=tag)
            ms = 1e3 * (time.perf_counter() - start)
        except Exception as exc:   # a FrameError, or a bug that must not stop the stream
            return self._step([], 0.0, [self._refused(exc, tag)])
        return self._step(ests, ms / max(len(ests), 1))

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

        An exception of `Pipeline.flush` is counted as one 'internal_error' drop. With a
        ``clock``, `Step.diagnostics` closes the stream.
        """
        try:
            ests, drops = self.pipeline.flush(), []
        except Exception as exc:   # a bug must not lose what came out before
            ests = []
            drops = [self._drop('internal_error', repr(exc), self._fault_tag())]
        step = self._step(ests, 0.0, drops)
        if self.clock is not None and self._since:
            step = step._replace(diagnostics=self.diagnostics())
        return step

    def restart(self, pipeline):
        """Go on with a new pipeline (new parameters); the counters stay, a change counted."""
        self.pipeline = pipeline
        self.stats.changes += 1

    # -- /diagnostics -----------------------------------------------------------------
    def diagnostics(self):
        """The /diagnostics key-values now: statistics, model, method, lag, 'auto', recovery."""
        pipe = self.pipeline
        self._since = 0
        stats = self.stats.report(pipe.params['diagnostics_period'])
        stats.update(model=pipe.model.name, method=pipe.params['method'])
        stats.update(tuning_report(pipe))
        stats.update(recovery_report(pipe))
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
            drops.append(self._drop(frame_reason(exc), str(exc), tag))
        return Step([self._output(est, ms) for est in ests], drops, None)

    def _output(self, est, ms):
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
