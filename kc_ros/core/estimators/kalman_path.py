"""
A constant-acceleration Kalman smoother per coordinate, then the projection (kcp, kc and
raw with ``smoother.lag_frames`` > 0, or zero-lag).

Every raw generalized coordinate is filtered on its own (`kc_ros.core.kalman`); the
estimate of frame n - lag given the frames up to n (a fixed-lag RTS pass), or of every
frame given the whole trial, is projected onto the constraint manifolds.
"""

import numpy as np

from kc_ros.core.estimates import build_estimate
from kc_ros.core.estimators.base import LaggedEstimator
from kc_ros.core.kalman import CoordinateKalman


class KalmanPath(LaggedEstimator):
    """
    The per-coordinate Kalman smoother of a lag, then the projection.

    Parameters
    ----------
    model : Model
    lag : int or None
        Frames of lag (None: the whole trial, returned by `flush`).
    noise : (float, float)
        Marker noise SD (m) and jerk spectral density (m s^-2.5) of the markers.
    track : Track
    projection : FrameProjection

    """

    def __init__(self, model, lag, noise, track, projection):
        self.model = model
        self.lag = lag
        self.noise = noise
        self.track = track
        self.projection = projection
        self.reset()

    def reset(self):
        """A fresh filter; its noise is scaled again on the next frame."""
        sd, jerk = self.noise
        keep = None if self.lag is None else self.lag + 1
        self.kalman = CoordinateKalman(self.model.n_coords, jerk ** 2, sd, keep=keep)
        self._scaled = False
        self._emitted = -1

    def _lagged(self):
        return self.kalman.lag

    def advance(self, frame):
        """The estimate of the frame ``lag`` back once there is one (none offline)."""
        kal = self.kalman
        if not self._scaled:
            self._scale(frame)
        z = np.where(frame.measured, frame.q_star, np.nan)
        if frame.restart or kal.x is None:
            start = self.track.warm_start(frame)
            kal.start(np.where(frame.measured, frame.q_star, start), tag=frame)
        else:
            kal.step(frame.h, z, tag=frame)
        got = kal.lag.smooth(self.lag) if self.lag is not None else None
        return [] if got is None else [self._smoothed_estimate(*got)]

    def _scale(self, frame):
        """Angles get the marker noise divided by their vector's length (rad)."""
        kal, cons = self.kalman, self.model.constraints
        start = self.track.first_guess(frame)
        sd = np.full(self.model.n_coords, np.sqrt(kal.r[0]))
        q = np.full(self.model.n_coords, kal.q[0])
        if self.model.n_angles:
            angles = slice(self.model.n_points * self.model.dimension, self.model.n_coords)
            P = cons.extended(np.nan_to_num(start))
            ua, ub = cons.angle_points[:, 0], cons.angle_points[:, 1]
            r = np.linalg.norm(P[ub] - P[ua], axis=1)
            r = np.where(np.isfinite(r) & (r > 0), r, self.model.length_scale)
            sd[angles] /= r
            q[angles] /= r ** 2
        kal.r, kal.q = sd ** 2, q
        self._scaled = True

    def _smoothed_estimate(self, x, frame, ind=None):
        """Project a smoothed state of a held frame; the stream's output state moves on."""
        self._emitted = frame.index
        n = self.model.n_coords
        zs, zds, zdds = x[:n], x[n:2 * n], x[2 * n:]
        q_start = self.track.warm_start(frame)
        measured = frame.measured.copy()
        q_in = np.where(measured, zs, q_start)
        q, qd, qdd, proj, weights = self.projection.project(frame, q_in, zds, zdds, measured)
        if self.projection.method == 'raw':
            self.track.store(frame.t, np.where(measured, q, q_in),
                             np.where(measured, qd, 0.0), np.where(measured, qdd, 0.0))
        else:
            self.track.store(frame.t, q, qd, qdd)
        return build_estimate(self.model, frame, q, qd, qdd, proj, weights)
