"""
``method: ekf``: the EKF on the model's independent coordinates (`kc_ros.core.ekf.ModelEKF`),
causal, fixed-lag or zero-lag.

A (re)start projects the frame as by KCP, at rest. Each later frame goes through an
innovation gate against gross errors (a mislabelled or ghost marker), the optional test of
the markers the model cannot fit (``outliers.threshold``), the update, and the points the
covariance no longer determines (long occlusions) are reported unrecoverable. A filter
that loses the subject (most markers outside the gate, or no consistent update) starts
again from the frame's markers, counted in ``restarts``. A smoothed frame with no
consistent configuration near its state keeps its filtered estimate, counted in
``smoothing_fallbacks``.
"""

import numpy as np

from kc_ros.core.ekf import ModelEKF
from kc_ros.core.estimates import build_estimate
from kc_ros.core.estimators.base import LaggedEstimator
from kc_ros.core.estimators.projection import outlier_factors
from kc_ros.core.frames import time_step

# Innovation gate of the EKF without an outlier threshold (see EkfPath._gate), in
# standard deviations: a marker is down-weighted beyond it and skipped beyond three times.
_EKF_GATE = 6.0
_LOST = 'lost'     # what _gate returns when most markers fail it

# A filtered frame that moves a marker this many model length scales in one step is a
# poisoned state (`EkfPath._absurd`).
_ABSURD = 1.0


class EkfPath(LaggedEstimator):
    """
    The EKF, its gate, restarts and smoothed outputs.

    Parameters
    ----------
    model : Model
    projector : Projector
        A 'kcp' projector of the model (`ModelEKF`).
    lag : int or None
        Frames of lag: 0 = the filter alone, None = the whole trial (by `flush`).
    noise : (float, float)
        Marker noise SD (m) and jerk spectral density (m s^-2.5) of the markers.
    track : Track
    projection : FrameProjection
        Projects the (re)start frames and tests the markers against the model.

    """

    def __init__(self, model, projector, lag, noise, track, projection):
        self.model = model
        self.projector = projector
        self.lag = lag
        self.noise = noise
        self.track = track
        self.projection = projection
        self._marker_cols = model.n_markers * model.dimension
        self.reset()

    def reset(self):
        """A fresh filter, counters at 0."""
        sd, jerk = self.noise
        keep = None if self.lag is None else self.lag + 1
        self.ekf = ModelEKF(self.model, self.projector, jerk ** 2, sd,
                            keep=0 if self.lag == 0 else keep)
        self.restarts = 0              # frames that found no consistent update and restarted
        self.smoothing_fallbacks = 0   # smoothed frames that kept the filtered estimate
        self._emitted = -1
        self._alone = None   # the last frame's projection of its markers alone

    def report(self):
        """Restarts, smoothing fallbacks, repartitions and projected updates."""
        return {'restarts': self.restarts, 'smoothing_fallbacks': self.smoothing_fallbacks,
                'repartitions': self.ekf.repartitions,
                'projected_updates': self.ekf.nearest_frames}

    def _lagged(self):
        return self.ekf.lag

    def advance(self, frame):
        """The frame's estimate (lag 0), else the smoothed one of the frame ``lag`` back."""
        ekf, track = self.ekf, self.track
        if frame.restart or ekf.ind is None:
            # A (re)start: the first frame projected as by KCP, at rest.
            q_start = track.warm_start(frame)
            measured = frame.measured.copy()
            q_in = np.where(measured, frame.q_star, q_start)
            zeros = np.zeros_like(q_in)
            q, qd, qdd, proj, weights = self.projection.project(frame, q_in, zeros, zeros,
                                                                measured)
            if not proj.converged and track.q is not None:
                # the last state is no start for what the markers do not show: the
                # markers' own first guess instead
                track.forget()
                measured = frame.measured.copy()
                q_in = np.where(measured, frame.q_star, track.warm_start(frame))
                q, qd, qdd, proj, weights = self.projection.project(frame, q_in, zeros, zeros,
                                                                    measured)
            frame.q_out = (q.copy(), None, None, None, None)
            ekf.start(q, tag=frame)
            unknown = None
        else:
            given = np.ones(self.model.n_markers) if frame.weights is None \
                else np.clip(frame.weights, 0.0, None)
            given = np.where(frame.seen, given, 0.0)
            factors = given
            down = self._gate(frame, factors)
            if down is _LOST:
                # Most markers far outside the prediction: the filter has lost the subject
                # (not the markers): start again from this frame's markers.
                return self._restart_lost(frame)
            if down is not None:
                factors = factors * down
            down = self._inconsistent_markers(frame)
            if down is not None:
                factors = factors * down
            try:
                proj = ekf.step(frame.h, frame.X, factors, tag=frame)
            except np.linalg.LinAlgError:    # a covariance gone bad: the state is lost
                return self._restart_lost(frame)
            weights = frame.weights
            cut = np.where(given > 0, ekf.factors / np.where(given > 0, given, 1.0), 1.0)
            if (cut < 1.0).any():
                weights = cut if weights is None else weights * cut
            if not proj.converged or self._absurd(frame, proj):
                # Lost (no consistent configuration near the update, or a poisoned state):
                # start again from this frame's markers, as after a gap.
                return self._restart_lost(frame)
            q, qd, qdd = proj.q, proj.qd, proj.qdd
            unknown = self._unknown(ekf.factors > 0)
        frame.weights = weights
        # what the smoothed frame needs: the filtered frame and its independents
        frame.q_out = (q.copy(), ekf.ind.copy(), unknown, qd.copy(), qdd.copy())
        track.store(frame.t, q, qd, qdd)
        if self.lag == 0:
            return [build_estimate(self.model, frame, q, qd, qdd, proj, weights, unknown)]
        got = ekf.lag.smooth(self.lag) if self.lag is not None else None
        return [] if got is None else [self._smoothed_estimate(got[0], *got[1])]

    def _absurd(self, frame, proj):
        """
        Whether a filtered frame is a poisoned state: not finite, or racing.

        Racing: a marker's move in one step at the frame's velocity or acceleration
        (|v| h, |a| h^2 / 2) passes `_ABSURD` model length scales; a body moves a few
        centimetres a frame, a poisoned update metres.

        """
        if not all(np.isfinite(x).all() for x in (proj.q, proj.qd, proj.qdd)):
            return True
        cols, h = self._marker_cols, frame.h
        move = max(np.abs(proj.qd[:cols]).max(initial=0.0) * h,
                   0.5 * np.abs(proj.qdd[:cols]).max(initial=0.0) * h * h)
        return move > _ABSURD * self.model.length_scale

    def _restart_lost(self, frame):
        """Start the EKF again at this frame, from its markers alone (the state is lost)."""
        lag = self.ekf.lag
        if lag is not None and len(lag) and lag.newest_tag()[0] is frame:
            lag.pop()           # the failed update: the restart's state replaces it
        self.restarts += 1
        frame.restart = True
        return self.advance(frame)

    def _smoothed_estimate(self, x, frame, ind=None):
        """
        The consistent frame of a smoothed state of a held frame.

        ``ind``: the EKF's independent coordinates of that state (kept with it).
        """
        self._emitted = frame.index
        proj = self.ekf.solve_state(x, ind, frame.q_out[0])
        if not proj.converged:
            # No consistent frame near the smoothed state (the filter was about to
            # lose the subject): the frame keeps its filtered estimate, counted.
            q, qd, qdd = frame.q_out[0], frame.q_out[3], frame.q_out[4]
            proj = self.ekf.solve(q[ind], qd[ind], qdd[ind], q, ind)
            self.smoothing_fallbacks += 1
        q, qd, qdd = proj.q, proj.qd, proj.qdd
        return build_estimate(self.model, frame, q, qd, qdd, proj, frame.weights,
                              frame.q_out[2])

    def _gate(self, frame, factors):
        """
        Outlier factors of gross errors (a mislabelled or ghost marker) from the innovation.

        A marker is down-weighted beyond half the model's length scale plus _EKF_GATE
        standard deviations of its innovation. A tighter gate on the innovation would lock
        out a marker the filter lags behind (fast motion under a low process noise) for
        good; ``outliers.threshold`` is applied after the update instead
        (`_inconsistent_markers`).
        """
        h = time_step(frame.t, self.track.t)   # as the frames' steps: no last-bit flips
        ekf = self.ekf
        pred = ekf.prediction(h)[:self._marker_cols].reshape(frame.X.shape)
        sd = ekf.predicted_marker_sd(h)
        c = (_EKF_GATE * np.sqrt(sd ** 2 + self.model.dimension * ekf.r)
             + 0.5 * self.model.length_scale)
        r = np.linalg.norm(frame.X - pred, axis=1)
        seen = factors > 0
        new = outlier_factors(r, c, seen)
        if (new[seen] == 0.0).sum() > 0.5 * seen.sum():
            return _LOST     # most markers "outliers": the filter is lost, not the markers
        return None if (new >= 1.0).all() else new

    def _inconsistent_markers(self, frame):
        """
        With ``outliers.threshold`` > 0: factors of the markers the model cannot fit, or None.

        The frame's raw markers are projected alone as by KCP and reweighted
        (`FrameProjection.reweight`): a marker farther than the threshold from the
        consistent frame is down-weighted. The test is on the frame alone: after the EKF's
        update the distances would also hold the filter's lag behind fast motion (a foot at
        50 Hz is 20-40 mm behind), which is no marker error.
        """
        if self.projection.threshold <= 0:
            return None
        # Started from the last frame's projection of its markers alone (the filter's own
        # points, a joint centre centimetres off, lead it to a far minimum or none), else
        # from this frame's first guess.
        zeros = np.zeros(self.model.n_coords)
        proj = None
        if not frame.restart and self._alone is not None:
            q_in = np.where(frame.measured, frame.q_star, self._alone)
            proj = self.projector.project(q_in, zeros, zeros, frame.w, q_start=q_in)
        if proj is None or not proj.converged:
            q_in = np.where(frame.measured, frame.q_star, self.track.first_guess(frame))
            proj = self.projector.project(q_in, zeros, zeros, frame.w, q_start=q_in)
        self._alone = proj.q.copy() if proj.converged else None
        if not np.isfinite(proj.q).all():
            return None
        return self.projection.reweight(proj, frame.X, frame.seen, q_in, zeros, zeros,
                                        frame.w)[1]

    def _unknown(self, used):
        """
        Points whose position SD exceeds ten marker noises (long occlusions): NaN.

        Markers used in the frame's update (``used``) are measured, whatever the linearised
        covariance says (near a partition change it can overstate their spread).
        """
        ekf = self.ekf
        k = ekf.ind.size
        Tp = ekf.T[:self.model.n_points * self.model.dimension]
        var = ((Tp @ ekf.P[:k, :k]) * Tp).sum(axis=1).reshape(self.model.n_points, -1)
        limit = 10.0 * np.sqrt(ekf.r)
        bad = np.sqrt(np.maximum(var.sum(axis=1), 0.0)) > limit
        bad[:self.model.n_markers] &= ~used
        return bad if bad.any() else None
