"""
The causal Newmark smoother, then the projection (the seed paper; kcp, kc and raw with
``smoother.lag_frames`` 0).

The raw generalized coordinates go through the Newmark smoother-differentiator
(`kc_ros.core.smoother`), then positions, velocities and accelerations are projected onto
the constraint manifolds (`kc_ros.core.projector`). A coordinate without a measurement
is fed to the smoother as its warm-start prediction and the smoother's state is then
overwritten with the consistent values, so a marker that reappears continues smoothly;
one that the model could not place meanwhile (its body unseen) starts again, as in a
stream starting there. A state that is not finite or is beyond the plausible range
restarts the smoother and the warm start (counted as ``resets``).
"""

import numpy as np

from kc_ros.core.errors import FrameError, ParamError
from kc_ros.core.estimates import build_estimate
from kc_ros.core.estimators.base import Estimator
from kc_ros.core.frames import ABSOLUTE_BOUND


class NewmarkPath(Estimator):
    """
    One estimate per frame: Newmark smoothing, then the projection.

    Parameters
    ----------
    model : Model
    smoother : NewmarkSmoother
        The pipeline's smoother (its cut-off may be an 'auto' choice).
    track : Track
        The stream's last output (warm starts).
    projection : FrameProjection

    """

    def __init__(self, model, smoother, track, projection):
        self.model = model
        self.smoother = smoother
        self.track = track
        self.projection = projection
        self.resets = 0
        self.reset()

    def reset(self):
        """Forget the stream (the smoother starts again)."""
        self.smoother.reset()
        # Coordinates whose smoother state came from a projection that did not determine
        # them (undetermined, or the frame did not converge): not their own any more.
        self._doubtful = None

    def report(self):
        """``resets``: frames after which the smoother state was unusable and restarted."""
        return {'resets': self.resets}

    def advance(self, frame):
        """The frame's estimate (a list of one)."""
        track, smoother = self.track, self.smoother
        q_start = track.warm_start(frame)
        measured = frame.measured.copy()
        q_in = np.where(measured, frame.q_star, q_start)
        kept = smoother._count.copy()  # a refused frame must leave the smoother as it was
        if frame.restart:
            smoother.reset()
        elif self._doubtful is not None:
            smoother.restart(measured & self._doubtful)
        try:
            v, a = smoother.step(frame.h, q_in)
        except ParamError as exc:      # e.g. a cut-off above this frame interval's Nyquist
            smoother._count[:] = kept  # the only state changed before step raises
            raise FrameError(str(exc), 'smoother') from None
        q, qd, qdd, proj, weights = self.projection.project(frame, q_in, v.copy(), a.copy(),
                                                            measured, track)
        if self.projection.method == 'raw':
            keep_q = np.where(measured, q, q_in)
            smoother.set_state(~measured, keep_q, qd, qdd)
            track.store(frame.t, keep_q, np.where(measured, qd, 0.0),
                        np.where(measured, qdd, 0.0))
        else:
            smoother.set_state(~measured, q, qd, qdd)
            track.store(frame.t, q, qd, qdd, proj.converged, proj.free)
        doubtful = ~measured & (proj.free | (not proj.converged))
        self._doubtful = doubtful if doubtful.any() else None
        if not smoother.healthy(ABSOLUTE_BOUND):
            # Whatever the frame held, the next ones start as a new stream would.
            smoother.reset()
            track.forget()
            self.resets += 1
        return [build_estimate(self.model, frame, q, qd, qdd, proj, weights)]
