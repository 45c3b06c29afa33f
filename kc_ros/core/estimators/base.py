"""The interface of the pipeline's estimators, and the stream's last output (`Track`)."""

import numpy as np

from kc_ros.core.frames import time_step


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

    A warm start is only as good as the frame it comes from: one of a frame that did not
    converge, is not finite, or whose determined markers lie farther from this frame's
    markers than the model's length is replaced by the first guess of this frame's
    markers; and the points the last frame left undetermined (a body not seen) start
    from this frame's guess, where its markers place them. Without that a stream whose
    first frame sees one marker started every later frame from that frame's guess and
    never converged again.

    Parameters
    ----------
    first_guess : callable
        ``first_guess(q_star, seen, placed=False) -> q`` (and, with ``placed``, which
        coordinates the markers determine): start values without a previous frame
        (`kc_ros.core.frames.FrameBuilder.first_guess`).
    model : Model, optional
        For the distance check and the angles of replaced points (without it, only the
        convergence and finiteness of the last frame are checked).
    angles : callable, optional
        ``angles(q)``: the angle values of the points of q.

    Attributes
    ----------
    t : float or None
        Time of the last output frame.
    q, qd, qdd : ndarray or None
        Its consistent values.
    converged : bool
        Whether its projection converged.
    free : ndarray of bool or None
        Its coordinates the constraints left undetermined.
    replaced : int
        Warm starts replaced by a first guess (all of it, or the points of a body seen
        again).
    placed : dict
        Seen pattern (``seen.tobytes()``) -> the coordinates a frame of that pattern placed
        (`first_guess` with ``placed``), as met by `warm_start`: the compiled frame path
        takes a frame after undetermined points where none of them is placed again.

    """

    def __init__(self, first_guess, model=None, angles=None):
        self._first_guess = first_guess
        self._model = model
        self._angles = angles
        self.replaced = 0
        self.placed = {}     # seen pattern (bytes) -> coordinates its markers place
        self.reset()

    def reset(self):
        """Forget the stream."""
        self.t = None
        self.q = self.qd = self.qdd = None
        self.converged, self.free = True, None

    def forget(self):
        """The last state is no start any more: the next start is the markers' own guess."""
        self.q = None

    def store(self, t, q, qd, qdd, converged=True, free=None):
        """Keep a frame's output as the start of the next."""
        self.t = t
        self.q, self.qd, self.qdd = q.copy(), qd.copy(), qdd.copy()
        self.converged = bool(converged)
        self.free = None if free is None or not np.any(free) else np.array(free, bool)

    def _finite(self):
        return bool(np.isfinite(self.q).all() and np.isfinite(self.qd).all()
                    and np.isfinite(self.qdd).all())

    def first_guess(self, frame):
        """The frame's first guess (the stream's first frame carries it)."""
        return frame.guess if frame.guess is not None else self._first_guess(
            frame.q_star, frame.seen)

    def reference(self):
        """The last output's markers, (n_markers, dim), NaN where undetermined (or None)."""
        model = self._model
        if self.q is None or model is None:
            return None
        P = self.q[:model.n_markers * model.dimension].reshape(-1, model.dimension)
        if self.free is not None:
            free = self.free[:P.size].reshape(P.shape).any(axis=1)
            P = np.where(free[:, None], np.nan, P)
        return P

    def first_guess_placed(self, frame):
        """The frame's first guess and which coordinates its markers determine."""
        return self._first_guess(frame.q_star, frame.seen, placed=True)

    def _advanced(self, frame):
        if frame.restart or self.t is None:
            return self.q.copy()
        h = time_step(frame.t, self.t)
        return self.q + h * self.qd + (0.5 * h * h) * self.qdd

    def _near(self, frame, q):
        """Whether the determined markers of q lie within the model's length of the frame's."""
        model = self._model
        if model is None:
            return True
        dim = model.dimension
        P = q[:model.n_markers * dim].reshape(-1, dim)
        use = frame.seen.copy()
        if self.free is not None:
            use &= ~self.free[:model.n_markers * dim].reshape(-1, dim).any(axis=1)
        if not use.any():
            return True
        return bool(np.linalg.norm(P[use] - frame.X[use], axis=1).max()
                    <= model.length_scale)

    def warm_start(self, frame):
        """Start values of what is not measured: the last output, advanced to this frame."""
        if self.q is None:
            return self.first_guess(frame)
        q = self._advanced(frame)
        if not (self.converged and self._finite() and np.isfinite(q).all()
                and self._near(frame, q)):
            self.replaced += 1
            return self.first_guess(frame)
        if self.free is not None and self._model is not None:
            q = self._reseat(frame, q)
        return q

    def _reseat(self, frame, q):
        """Points undetermined in the last frame that this frame's markers place: its guess."""
        model = self._model
        n_pc = model.n_points * model.dimension
        key = frame.seen.tobytes()
        placed = self.placed.get(key)
        if placed is not None and not (self.free[:n_pc] & placed[:n_pc]).any():
            return q          # nothing to take (the pattern places what it placed before)
        guess, placed = self._first_guess(frame.q_star, frame.seen, placed=True)
        if len(self.placed) < 256:
            self.placed.setdefault(key, placed)
        take = self.free & placed
        take[n_pc:] = False
        if not take.any():
            return q
        self.replaced += 1
        out = np.where(take, guess, q)
        if model.n_angles and self._angles is not None:
            # Angles follow their points: continuous where they were determined, the
            # guess's value where they were free (no branch to continue).
            before, after = self._angles(q), self._angles(out)
            th = q[n_pc:]
            moved = np.isfinite(after) & np.isfinite(before)
            new = np.where(self.free[n_pc:], after, th + (after - before))
            out[n_pc:] = np.where(moved, new, th)
        return out
