"""
A constant-acceleration Kalman smoother per coordinate, then the projection (kcp, kc and
raw with ``smoother.lag_frames`` > 0, or zero-lag).

Every raw generalized coordinate is filtered on its own (`kc_ros.core.kalman`); the
estimate of frame n - lag given the frames up to n (a fixed-lag RTS pass), or of every
frame given the whole trial, is projected onto the constraint manifolds.

A coordinate starts its filter again when it is measured after the filter has not seen
it (since the start, or for longer than ``smoother.max_gap``): it was predicted from a
guess or from a past long gone, and a filter that believes either pulls the measurement
towards it for the filter's memory. A filter state that is not finite or is beyond the
plausible range restarts the filter at that frame (counted as ``resets``).
"""

import numpy as np

from kc_ros.core.estimates import build_estimate
from kc_ros.core.estimators.base import LaggedEstimator
from kc_ros.core.frames import ABSOLUTE_BOUND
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

    def __init__(self, model, lag, noise, track, projection, max_gap=0.2):
        self.model = model
        self.lag = lag
        self.noise = noise
        self.track = track
        self.projection = projection
        self.max_gap = max_gap
        self.resets = 0
        self.reset()

    def report(self):
        """``resets``: frames at which the filter state was unusable and restarted."""
        return {'resets': self.resets}

    def reset(self):
        """A fresh filter; its noise is scaled again on the next frame."""
        sd, jerk = self.noise
        keep = None if self.lag is None else self.lag + 1
        self.kalman = CoordinateKalman(self.model.n_coords, jerk ** 2, sd, keep=keep)
        self._scaled = None         # angles whose noise is scaled (None: none yet)
        self._emitted = -1
        self._seen_at = np.full(self.model.n_coords, -np.inf)   # last time measured

    def _lagged(self):
        return self.kalman.lag

    def advance(self, frame):
        """The estimate of the frame ``lag`` back once there is one (none offline)."""
        kal = self.kalman
        measured = frame.measured
        if self._scaled is None or not self._scaled.all():
            self._scale(frame)
        z = np.where(measured, frame.q_star, np.nan)
        if frame.restart or kal.x is None:
            self._start(frame)
        else:
            fresh = measured & (frame.t - self._seen_at > self.max_gap)
            kal.step(frame.h, z, tag=frame, fresh=fresh if fresh.any() else None)
            if not kal.healthy(ABSOLUTE_BOUND):
                # This frame starts the filter again, as a stream starting here would.
                if kal.lag is not None:
                    kal.lag.pop()
                self.resets += 1
                self.track.forget()
                self._start(frame)
        self._seen_at[measured] = frame.t
        got = kal.lag.smooth(self.lag) if self.lag is not None else None
        return [] if got is None else [self._smoothed_estimate(*got)]

    def _start(self, frame):
        """(Re)start the filter at this frame: measurements, else the warm start."""
        start = self.track.warm_start(frame)
        self.kalman.start(np.where(frame.measured, frame.q_star, start), tag=frame)
        self._seen_at[:] = -np.inf

    def _scale(self, frame):
        """
        Angles get the marker noise divided by their vector's length (rad).

        The length is taken from the first frame whose markers place the vector's points
        (until then an angle has no measurement and keeps the marker noise).
        """
        model, kal, cons = self.model, self.kalman, self.model.constraints
        if self._scaled is None:
            n, sd0, q0 = model.n_coords, np.sqrt(kal.r[0]), kal.q[0]
            kal.r, kal.q = np.full(n, sd0 ** 2), np.full(n, q0)
            self._base = (sd0, q0)
            self._scaled = np.zeros(model.n_angles, bool)
        if not model.n_angles:
            return
        start, placed = self.track.first_guess_placed(frame)
        n_pc = model.n_points * model.dimension
        P = cons.extended(np.nan_to_num(start))
        ok = np.ones(len(P), bool)
        ok[:model.n_points] = placed[:n_pc].reshape(-1, model.dimension).all(axis=1)
        ua, ub = cons.angle_points[:, 0], cons.angle_points[:, 1]
        r = np.linalg.norm(P[ub] - P[ua], axis=1)
        new = ~self._scaled & ok[ua] & ok[ub]
        r = np.where(np.isfinite(r) & (r > 0), r, model.length_scale)
        sd0, q0 = self._base
        kal.r[n_pc:] = np.where(new, (sd0 / r) ** 2, kal.r[n_pc:])
        kal.q[n_pc:] = np.where(new, q0 / r ** 2, kal.q[n_pc:])
        self._scaled |= new

    def _smoothed_estimate(self, x, frame, ind=None):
        """Project a smoothed state of a held frame; the stream's output state moves on."""
        self._emitted = frame.index
        n = self.model.n_coords
        zs, zds, zdds = x[:n], x[n:2 * n], x[2 * n:]
        q_start = self.track.warm_start(frame)
        measured = frame.measured.copy()
        q_in = np.where(measured, zs, q_start)
        q, qd, qdd, proj, weights = self.projection.project(frame, q_in, zds, zdds, measured,
                                                            self.track)
        if self.projection.method == 'raw':
            self.track.store(frame.t, np.where(measured, q, q_in),
                             np.where(measured, qd, 0.0), np.where(measured, qdd, 0.0))
        else:
            self.track.store(frame.t, q, qd, qdd, proj.converged, proj.free)
        return build_estimate(self.model, frame, q, qd, qdd, proj, weights)
