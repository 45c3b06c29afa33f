"""
The Kalman paths of the pipeline (`Pipeline` inherits them from `FilterPaths`).

* ``method: ekf``: the EKF on the model's independent coordinates
  (`kc_ros.core.ekf.ModelEKF`), its innovation gate, its restarts, and the points its
  covariance no longer determines;
* ``smoother.lag_frames`` > 0 with kcp, kc or raw: a per-coordinate Kalman smoother
  (`kc_ros.core.kalman.CoordinateKalman`) instead of Newmark, then the projection;
* the fixed-lag and whole-trial (RTS) outputs of both, and the choice of the 'auto'
  values on the held frames (`kc_ros.core.autotune`).
"""

import numpy as np

from kc_ros.core.autotune import choose, DEFAULT_NOISE
from kc_ros.core.ekf import ModelEKF
from kc_ros.core.kalman import CoordinateKalman

# Innovation gate of the EKF without an outlier threshold (see FilterPaths._gate), in
# standard deviations: a marker is down-weighted beyond it and skipped beyond three times.
_EKF_GATE = 6.0
_LOST = 'lost'     # what _gate returns when most markers fail it


def outlier_factors(r, c, seen):
    """
    Weight factors of markers at distances r from the model: (c / r)^2 beyond c, 0 beyond 3 c.

    Markers not seen keep 1 (they carry no weight anyway); c may be one threshold or one
    per marker.
    """
    new = np.where(r > c, (c / np.where(r > 0, r, 1.0)) ** 2, 1.0)
    return np.where(seen & (r <= 3.0 * c), new, np.where(seen, 0.0, 1.0))


class FilterPaths:
    """The EKF and Kalman-smoother methods of `kc_ros.core.pipeline.Pipeline`."""

    def _make_filters(self):
        """The EKF or the per-coordinate Kalman smoother, with the current noise values."""
        self.ekf = self.kalman = None
        sd, jerk = self._noise['kalman.measurement_noise'], self._noise['kalman.process_noise']
        if sd is None or jerk is None:
            sd, jerk = DEFAULT_NOISE        # provisional: replaced when the tuning is done
        keep = None if self.lag is None else self.lag + 1
        if self.method == 'ekf':
            self.ekf = ModelEKF(self.model, self.projector, jerk ** 2, sd,
                                keep=0 if self.lag == 0 else keep)
        elif self.kalman_smoother:
            self.kalman = CoordinateKalman(self.model.n_coords, jerk ** 2, sd, keep=keep)
            self._kalman_scaled = False

    # -- per-coordinate Kalman smoother + projection (kcp, kc, raw with a lag) -------------
    def _advance_kalman(self, frame):
        kal = self.kalman
        if not self._kalman_scaled:
            self._scale_kalman(frame)
        z = np.where(frame.measured, frame.q_star, np.nan)
        if frame.restart or kal.x is None:
            start = self._warm_start(frame)
            kal.start(np.where(frame.measured, frame.q_star, start), tag=frame)
        else:
            kal.step(frame.h, z, tag=frame)
        got = kal.lag.smooth(self.lag) if self.lag is not None else None
        return [] if got is None else [self._smoothed_estimate(*got)]

    def _scale_kalman(self, frame):
        """Angles get the marker noise divided by their vector's length (rad)."""
        kal, cons = self.kalman, self._cons
        start = frame.guess if frame.guess is not None else self._first_guess(
            frame.q_star, frame.seen)
        sd = np.full(self.model.n_coords, np.sqrt(kal.r[0]))
        q = np.full(self.model.n_coords, kal.q[0])
        if self.model.n_angles:
            P = cons.extended(np.nan_to_num(start))
            ua, ub = cons.angle_points[:, 0], cons.angle_points[:, 1]
            r = np.linalg.norm(P[ub] - P[ua], axis=1)
            r = np.where(np.isfinite(r) & (r > 0), r, self.model.length_scale)
            sd[self._angle_slice] /= r
            q[self._angle_slice] /= r ** 2
        kal.r, kal.q = sd ** 2, q
        self._kalman_scaled = True

    def _smoothed_estimate(self, x, frame, ind=None):
        """
        Project a smoothed state of a held frame; the stream's output state moves on.

        ``ind``: the EKF's independent coordinates of that state (kept with it).
        """
        self._emitted = frame.index
        if self.ekf is not None:
            proj = self.ekf.solve_state(x, ind, frame.q_out[0])
            if not proj.converged:
                # No consistent frame near the smoothed state (the filter was about to
                # lose the subject): the frame keeps its filtered estimate, counted.
                q, qd, qdd = frame.q_out[0], frame.q_out[3], frame.q_out[4]
                proj = self.ekf.solve(q[ind], qd[ind], qdd[ind], q, ind)
                self.smoothing_fallbacks += 1
            q, qd, qdd = proj.q, proj.qd, proj.qdd
            return self._estimate(frame, q, qd, qdd, proj, frame.weights,
                                  frame.q_out[2])
        n = self.model.n_coords
        zs, zds, zdds = x[:n], x[n:2 * n], x[2 * n:]
        q_start = self._warm_start(frame)
        measured = frame.measured.copy()
        q_in = np.where(measured, zs, q_start)
        q, qd, qdd, proj, weights = self._project(frame, q_in, zds, zdds, measured)
        if self.projector.method == 'raw':
            self._store(frame.t, np.where(measured, q, q_in), np.where(measured, qd, 0.0),
                        np.where(measured, qdd, 0.0))
        else:
            self._store(frame.t, q, qd, qdd)
        return self._estimate(frame, q, qd, qdd, proj, weights)

    # -- EKF on the independent coordinates -------------------------------------------
    def _advance_ekf(self, frame):
        ekf = self.ekf
        if frame.restart or ekf.ind is None:
            # A (re)start: the first frame projected as by KCP, at rest.
            q_start = self._warm_start(frame)
            measured = frame.measured.copy()
            q_in = np.where(measured, frame.q_star, q_start)
            zeros = np.zeros_like(q_in)
            q, qd, qdd, proj, weights = self._project(frame, q_in, zeros, zeros, measured)
            if not proj.converged and self._q is not None:
                # the last state is no start for what the markers do not show: the
                # markers' own first guess instead
                self._q = None
                measured = frame.measured.copy()
                q_in = np.where(measured, frame.q_star, self._warm_start(frame))
                q, qd, qdd, proj, weights = self._project(frame, q_in, zeros, zeros, measured)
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
            proj = ekf.step(frame.h, frame.X, factors, tag=frame)
            weights = frame.weights
            cut = np.where(given > 0, ekf.factors / np.where(given > 0, given, 1.0), 1.0)
            if (cut < 1.0).any():
                weights = cut if weights is None else weights * cut
            if not proj.converged:
                # Lost (no consistent configuration near the update): start again from
                # this frame's markers, as after a gap.
                return self._restart_lost(frame)
            q, qd, qdd = proj.q, proj.qd, proj.qdd
            unknown = self._ekf_unknown(ekf.factors > 0)
        frame.weights = weights
        # what the smoothed frame needs: the filtered frame and its independents
        frame.q_out = (q.copy(), ekf.ind.copy(), unknown, qd.copy(), qdd.copy())
        self._store(frame.t, q, qd, qdd)
        if self.lag == 0:
            return [self._estimate(frame, q, qd, qdd, proj, weights, unknown)]
        got = ekf.lag.smooth(self.lag) if self.lag is not None else None
        return [] if got is None else [self._smoothed_estimate(got[0], *got[1])]

    def _restart_lost(self, frame):
        """Start the EKF again at this frame, from its markers alone (the state is lost)."""
        lag = self.ekf.lag
        if lag is not None and len(lag) and lag.newest_tag()[0] is frame:
            lag.pop()           # the failed update: the restart's state replaces it
        self.ekf_restarts += 1
        frame.restart = True
        return self._advance_ekf(frame)

    def _gate(self, frame, factors):
        """
        Outlier factors of gross errors (a mislabelled or ghost marker) from the innovation.

        A marker is down-weighted beyond half the model's length scale plus _EKF_GATE
        standard deviations of its innovation. A tighter gate on the innovation would lock
        out a marker the filter lags behind (fast motion under a low process noise) for
        good; ``outliers.threshold`` is applied after the update instead
        (`_posterior_reweight`).
        """
        h = frame.t - self._t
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

        The frame's raw markers are projected as by KCP and reweighted (`Pipeline._reweight`):
        a marker farther than the threshold from the consistent frame is down-weighted. The
        test is on the frame alone: after the EKF's update the distances would also hold
        the filter's lag behind fast motion (a foot at 50 Hz is 20-40 mm behind), which is
        no marker error.
        """
        if self.outlier_threshold <= 0:
            return None
        q_in = np.where(frame.measured, frame.q_star, self._warm_start(frame))
        zeros = np.zeros_like(q_in)
        proj = self.projector.project(q_in, zeros, zeros, frame.w, q_start=q_in)
        if not np.isfinite(proj.q).all():
            return None
        return self._reweight(proj, frame.X, frame.seen, q_in, zeros, zeros, frame.w)[1]

    def _ekf_unknown(self, used):
        """
        Points whose position SD exceeds ten marker noises (long occlusions): NaN.

        Markers used in the frame's update (``used``) are measured, whatever the linearised
        covariance says (near a partition change it can overstate their spread).
        """
        ekf = self.ekf
        k = ekf.ind.size
        Tp = ekf.T[:self._n_pc]
        var = ((Tp @ ekf.P[:k, :k]) * Tp).sum(axis=1).reshape(self.model.n_points, -1)
        limit = 10.0 * np.sqrt(ekf.r)
        bad = np.sqrt(np.maximum(var.sum(axis=1), 0.0)) > limit
        bad[:self.model.n_markers] &= ~used
        return bad if bad.any() else None

    # -- tuning -------------------------------------------------------------------------
    def _choose(self, held):
        """The 'auto' values chosen from the held frames (`kc_ros.core.autotune`)."""
        def make(overrides):
            return type(self)(self.model, self.params.replace(dict(overrides, **{
                'smoother.lag_frames': 0, 'outliers.threshold': 0.0})))

        return choose(self.model, self.params, self.auto, held, make)

    def _apply_tuned(self, tuned):
        """Use chosen 'auto' values from now on."""
        self.tuned = tuned
        if 'smoother.cutoff_hz' in tuned:
            self.smoother.cutoff_hz = tuned['smoother.cutoff_hz']
            self.smoother.damping = tuned['smoother.damping']
            self.smoother._h_map = None
        for name in ('kalman.measurement_noise', 'kalman.process_noise'):
            if name in tuned:
                self._noise[name] = tuned[name]
        self._make_filters()
