"""
Stamps that jump: the check that keeps one bad stamp from locking a stream out.

The pipeline refuses a frame not stamped after the last one accepted (``stamp_order``).
Alone, that rule lets one frame stamped a day ahead refuse every later frame. A
`StampGuard` keeps the stream's clock where it was instead: a frame stamped more than
``input.max_stamp_jump`` away from the last frame accepted, ahead or back, is refused as
``stamp_jump`` and does not move the clock. When ``input.stamp_jump_frames`` such frames
in a row agree among themselves (each stamped after the previous one, within
``max_stamp_jump`` of it), the source has really moved to a new time (a restarted
publisher, a bag played in a loop): the next frame that agrees with them restarts the
stream there (`kc_ros.core.stream.Stream`), as a stream started at that frame would.

A step ahead that frames lost in transport explain is no jump: where the publication
sequence numbers are known (the live node), a frame that follows a gap in them and is
stamped where they put it (the last step per sequence number, times the numbers since the
last frame accepted, to within ``max_stamp_jump``) is accepted: a queue that discarded a
second of frames does not cost the frames after it.
"""

import math

from kc_ros.core.errors import FrameError

# Float seconds of epoch stamps (about 1.7e9 s) resolve a quarter of a microsecond: a step
# of exactly max_stamp_jump must not become a jump by rounding.
SLACK_S = 1.0e-6


class StampGuard:
    """
    The stamp check of one stream: refuse jumps, tell when a run of them restarts it.

    Parameters
    ----------
    max_jump : float
        ``input.max_stamp_jump``, seconds.
    run_frames : int
        ``input.stamp_jump_frames``: refused jumps in a row before the next restarts.

    Attributes
    ----------
    last : float or None
        Time of the last frame accepted (None: the stream has no clock yet).
    run : int
        Frames refused as ``stamp_jump`` in a row that agree among themselves.

    """

    def __init__(self, max_jump, run_frames):
        self.max_jump = float(max_jump)
        self.run_frames = int(run_frames)
        self.reset()

    @classmethod
    def from_params(cls, params):
        """The guard of the ``input.max_stamp_jump`` and ``input.stamp_jump_frames`` values."""
        return cls(params['input.max_stamp_jump'], params['input.stamp_jump_frames'])

    def reset(self):
        """Forget the clock and the run (a new stream)."""
        self.last = None
        self.run = 0
        self._run_last = None
        self._seq = self._period = None   # of the last frame accepted; s per number

    def accepted(self, t, seq=None):
        """The pipeline accepted a frame at ``t`` (s), sequence number ``seq``: the clock."""
        t = float(t)
        step = None if seq is None or self._seq is None else seq - self._seq
        self._period = (t - self.last) / step if step and step > 0 and t > self.last else None
        self.last, self._seq = t, seq

    def _explained(self, t, seq):
        """Whether frames lost in transport (a sequence number gap) account for ``t``."""
        if seq is None or self._seq is None or self._period is None or seq <= self._seq + 1:
            return False
        return abs(t - (self.last + (seq - self._seq) * self._period)) <= self.max_jump

    def check(self, t, seq=None):
        """
        Check the stamp of the next frame; True if the stream must restart at it.

        ``seq``: its publication sequence number, if known. A time that is not a finite
        number passes (the pipeline refuses it as ``time``).

        Raises
        ------
        FrameError
            Reason ``stamp_jump``: ``t`` is more than ``max_jump`` from the clock and the
            run of such frames is not yet long enough (the clock does not move).

        """
        try:
            t = float(t)
        except (TypeError, ValueError, OverflowError):
            return False
        if self.last is None or not math.isfinite(t):
            return False
        limit = self.max_jump + SLACK_S
        jump = t - self.last
        if abs(jump) <= limit or self._explained(t, seq):
            self.run, self._run_last = 0, None
            return False
        agrees = self._run_last is not None and 0.0 < t - self._run_last <= limit
        if agrees and self.run >= self.run_frames:
            return True
        self.run = self.run + 1 if agrees else 1
        self._run_last = t
        raise FrameError(f'stamp {t:.9f} s is {jump:+.9g} s from the last frame accepted '
                         f'({self.last:.9f} s), beyond input.max_stamp_jump '
                         f'{self.max_jump:g} s; after {self.run_frames} such frames in a row '
                         f'(this is {self.run}) the stream restarts at the next one',
                         'stamp_jump')
