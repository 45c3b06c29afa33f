"""The interface of the pipeline's estimators, and the stream's last output (`Track`)."""


class Estimator:
    """
    What the pipeline asks of an estimator (`kc_ros.core.estimators`).

    An estimator owns its filter state; it is given each `kc_ros.core.frames.Frame` in
    input order and returns the estimates that are ready, in input order.

    Attributes
    ----------
    ekf : ModelEKF or None
        The EKF of ``method: ekf`` (None for the others).

    """

    ekf = None

    def advance(self, frame):
        """Take one frame; return the list of `Estimate` that are ready."""
        raise NotImplementedError

    def flush(self):
        """The estimates of the frames still held (the last ones of a lag, or all)."""
        return []

    def reset(self):
        """Forget the stream, as if just made (the noise values stay)."""
        raise NotImplementedError

    def report(self):
        """Event counters and diagnostic values, by name (str -> int or float)."""
        return {}


class LaggedEstimator(Estimator):
    """An estimator whose frames come out of a fixed-lag or whole-trial smoother."""

    def _lagged(self):
        """The `kc_ros.core.kalman.FixedLag` of the frames held, or None."""
        raise NotImplementedError

    def _smoothed_estimate(self, x, frame, ind=None):
        raise NotImplementedError

    def flush(self):
        """The whole-trial (RTS) estimates of the frames not yet returned."""
        lagged = self._lagged()
        if lagged is None:
            return []
        out = []
        for x, tag in lagged.smooth_all():
            frame, ind = tag if isinstance(tag, tuple) else (tag, None)
            if frame.index > self._emitted:
                out.append(self._smoothed_estimate(x, frame, ind))
        return out


class Track:
    """
    The stream's last output frame, and the warm starts it gives the next frames.

    The projection is warm-started with the previous frame's consistent values (advanced
    to the frame's time) for the coordinates that are not measured; its multipliers
    start from zero in every frame (carrying them over made 3D models with unmeasured
    joint centres drift away from convergence when a frame ended unconverged).

    Parameters
    ----------
    first_guess : callable
        ``first_guess(q_star, seen) -> q``: start values without a previous frame
        (`kc_ros.core.frames.FrameBuilder.first_guess`).

    Attributes
    ----------
    t : float or None
        Time of the last output frame.
    q, qd, qdd : ndarray or None
        Its consistent values.

    """

    def __init__(self, first_guess):
        self._first_guess = first_guess
        self.reset()

    def reset(self):
        """Forget the stream."""
        self.t = None
        self.q = self.qd = self.qdd = None

    def forget(self):
        """The last state is no start any more: the next start is the markers' own guess."""
        self.q = None

    def store(self, t, q, qd, qdd):
        """Keep a frame's output as the start of the next."""
        self.t = t
        self.q, self.qd, self.qdd = q.copy(), qd.copy(), qdd.copy()

    def first_guess(self, frame):
        """The frame's first guess (the stream's first frame carries it)."""
        return frame.guess if frame.guess is not None else self._first_guess(
            frame.q_star, frame.seen)

    def warm_start(self, frame):
        """Start values of what is not measured: the last output, advanced to this frame."""
        if self.q is None:
            return self.first_guess(frame)
        if frame.restart or self.t is None:
            return self.q.copy()
        h = frame.t - self.t
        return self.q + h * self.qd + (0.5 * h * h) * self.qdd
