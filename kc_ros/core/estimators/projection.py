"""
The projection of one frame onto the model, with the iterative reweighting of markers far
from it (outliers), as the estimators use it.
"""

from dataclasses import replace

import numpy as np

from kc_ros.core.frames import ABSOLUTE_BOUND
from kc_ros.core.projector import Projection


def outlier_factors(r, c, seen):
    """
    Weight factors of markers at distances r from the model: (c / r)^2 beyond c, 0 beyond 3 c.

    Markers not seen keep 1 (they carry no weight anyway); c may be one threshold or one
    per marker.
    """
    new = np.where(r > c, (c / np.where(r > 0, r, 1.0)) ** 2, 1.0)
    return np.where(seen & (r <= 3.0 * c), new, np.where(seen, 0.0, 1.0))


class FrameProjection:
    """
    Projects frames with a `kc_ros.core.projector.Projector`, reweighting outliers.

    Parameters
    ----------
    model : Model
    projector : Projector
    threshold : float
        ``outliers.threshold`` (m; 0 = off).
    iterations : int
        ``outliers.iterations``: at most this many reweighted projections.

    """

    def __init__(self, model, projector, threshold, iterations):
        self.model = model
        self.projector = projector
        self.threshold = threshold
        self.iterations = iterations
        self._marker_cols = model.n_markers * model.dimension

    @property
    def method(self):
        """The projector's method: 'kcp', 'kc' or 'raw'."""
        return self.projector.method

    def project(self, frame, q_in, v, a, measured, track=None):
        """
        Project (and reweight outliers); return q, qd, qdd, the projection, the weights.

        ``measured`` loses the markers rejected in this frame (changed in place). With
        ``track`` (the stream's `Track`), a frame that does not converge from ``q_in`` (the
        warm start: the last output, advanced) is projected again from the frame's own
        first guess (`Track.first_guess`), as a new stream would start it, and that
        projection is taken where it converges (counted in ``track.replaced``): a noisy
        frame that the warm start leads to a far minimum (a knee folding the wrong way)
        does not come out with velocities of 1e8 m/s.
        """
        out = self._project(frame, q_in, v, a, measured.copy())
        if not (out[3].converged or track is None or self.projector.method == 'raw'):
            start = np.where(frame.measured, q_in, track.first_guess(frame))
            if not np.array_equal(start, q_in, equal_nan=True):
                again = self._project(frame, start, v, a, measured.copy())
                if again[3].converged:
                    track.replaced += 1
                    out = again
        measured[:] = out[5]
        return out[:5]

    def _project(self, frame, q_in, v, a, measured):
        w, weights = frame.w, frame.weights
        try:
            proj = self.projector.project(q_in if self.projector.method != 'raw' else
                                          np.where(measured, q_in, np.nan),
                                          v.copy(), a.copy(), w, q_start=q_in)
            if self.threshold > 0 and self.projector.method != 'raw' \
                    and np.isfinite(proj.q).all():
                proj, down = self.reweight(proj, frame.X, frame.seen, q_in, v, a, w)
                if down is not None:
                    measured[:self._marker_cols] &= np.repeat(down >= 1.0,
                                                              self.model.dimension)
                    weights = down if weights is None else weights * down
        except (np.linalg.LinAlgError, FloatingPointError, ZeroDivisionError, ValueError):
            # A degenerate start (e.g. the least squares of kc on values out of range).
            n = self.model.n_coords
            proj = Projection(np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan),
                              np.zeros(0), np.nan, np.nan, np.nan, 0, False, ~measured)
        q, qd, qdd = proj.q, proj.qd, proj.qdd
        if not (np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(qdd).all()
                and (np.abs(q) <= ABSOLUTE_BOUND).all()):
            # The projection broke down (e.g. a start far from any assembly): report it
            # and carry the unprojected frame, so that the next frame starts sanely.
            q, qd, qdd = q_in.copy(), v.copy(), a.copy()
            proj = replace(proj, q=q, qd=qd, qdd=qdd, converged=False, free=~measured)
        return q, qd, qdd, proj, weights, measured

    def reweight(self, proj, X, seen, q_in, v, a, w):
        """
        Down-weight markers far from the consistent model (iteratively reweighted projection).

        A marker whose distance r from its projected position exceeds the threshold c gets
        the weight (c / r)^2, and 0 beyond 3 c (rejected for this frame), and the frame is
        projected again, until the weights settle. The weight redescends (the pull w r =
        c^2 / r of a marker shrinks as it goes farther), so a spike no longer drags its
        body; Huber's c / r would keep a constant pull c, a few millimetres of drag per
        spike (measured on the synthetic chain: 3.6 mm for a 50 mm spike). Returns the
        projection and the per-marker factors (None when no marker was down-weighted).
        """
        dim, c = self.model.dimension, self.threshold
        factors = np.ones(self.model.n_markers)
        changed = False
        for _ in range(self.iterations):
            P = proj.q[:self._marker_cols].reshape(-1, dim)
            r = np.linalg.norm(P - X, axis=1)
            new = outlier_factors(r, c, seen)
            if np.allclose(new, factors, rtol=1e-3, atol=1e-6):
                break
            factors = new
            changed = True
            w2 = w.copy()
            w2[:self._marker_cols] *= np.repeat(factors, dim)
            proj = self.projector.project(q_in, v.copy(), a.copy(), w2, q_start=proj.q)
        if not changed or (factors >= 1.0).all():
            return proj, None
        return proj, factors
