"""
An extended Kalman filter on the model's independent coordinates (``method: ekf``).

The state is a set of independent coordinates z of the model (as many as it
has degrees of freedom), with their velocities and accelerations, moving with
constant acceleration disturbed by white jerk (`kc_ros.kalman`). The markers
are the measurements; a missing or rejected marker is simply not part of the
frame's measurement vector. Everything else comes from the kinematic solver:
given z, zdot, zddot, the projection (`kc_ros.projector`, weights on z only)
solves Phi(q) = 0 for the dependent coordinates with q[z] held, then
Phi_q qdot = 0 and Phi_q qddot = -Phidot_q qdot with qdot[z] = zdot and
qddot[z] = zddot: the KC solve of Silva and Ambrosio with z as the drivers, so
the outputs satisfy the constraints at all three levels.

The independent coordinates are the model's ``drivers`` when they determine
the rest (the four-bar's crank), otherwise a coordinate partition
(Wehage and Haug, 1982): the columns of Phi_q that are not pivots of a
column-pivoted QR factorisation, point coordinates preferred over angles. A
partition degrades as the model moves (the dependent block of Phi_q becomes
ill-conditioned); the filter then changes to a fresh one and carries its state
and covariance over through the map dz' = T[z'] dz, T = dq/dz.

Per frame the prediction is q + h qdot + h^2/2 qddot of the last consistent
frame (on the manifold to O(h^3)), the measurement Jacobian dmarkers/dz the
marker rows of T at the last frame; one projection per frame.
"""

import math

import numpy as np
import scipy.linalg

from kc_ros.kalman import FixedLag, jerk_covariance, transition

# A partition is changed when |T| grows past this multiple of its size at the partition.
_REPARTITION_GROWTH = 10.0
# Frames after a (re)start whose innovations do not count in the likelihood.
_BURN_IN = 10
# Angle columns are scaled by this before the pivoted QR, so that angles become dependent.
_ANGLE_PREFERENCE = 1e3


def partition(J, angle_columns, drivers=(), tol=1e-9):
    """
    Choose independent coordinates: the drivers, then the non-pivot columns of Phi_q.

    Parameters
    ----------
    J : ndarray, shape (n_constraints, n_coords)
        Phi_q at a consistent configuration.
    angle_columns : ndarray of int
        Columns of the angle coordinates (made dependent where possible).
    drivers : sequence of int
        Columns that must be independent (used only if together with the chosen rest
        they are as many as the degrees of freedom).

    Returns
    -------
    ndarray of int
        Sorted independent columns; their count is n_coords - rank(J).

    """
    n = J.shape[1]
    scale = np.ones(n)
    scale[np.asarray(angle_columns, int)] = _ANGLE_PREFERENCE
    Js = J * scale

    def non_pivots(cols):
        if not len(cols):
            return np.array([], int)
        if J.shape[0] == 0:
            return np.asarray(cols, int)
        _, R, piv = scipy.linalg.qr(Js[:, cols], mode='economic', pivoting=True)
        d = np.abs(np.diag(R))
        rank = int(np.sum(d > tol * (d[0] if d.size and d[0] > 0 else 1.0)))
        return np.asarray(cols, int)[piv[rank:]]

    all_cols = np.arange(n)
    free = non_pivots(all_cols)
    drivers = np.asarray(drivers, int)
    if drivers.size:
        rest = np.setdiff1d(all_cols, drivers)
        extra = non_pivots(rest)
        if drivers.size + extra.size == free.size:
            return np.sort(np.concatenate((drivers, extra)))
    return np.sort(free)


class ModelEKF:
    """
    The filter of one stream: state, covariance and partition.

    Parameters
    ----------
    model : Model
    projector : Projector
        A 'kcp' projector of the model (the kinematic solver).
    process_noise : float
        Jerk spectral density of the markers' motion, m^2 / s^5; each independent
        coordinate gets it divided by the square of how far the markers move per unit of
        it (so an angle is scaled by a radius).
    measurement_sd : float
        Standard deviation of a marker coordinate, m.
    keep : int or None
        Frames kept for fixed-lag or whole-trial smoothing (0 = filter only).

    """

    def __init__(self, model, projector, process_noise, measurement_sd, keep=0):
        self.model = model
        self.projector = projector
        self.cons = model.constraints
        self.process_noise = float(process_noise)
        self.r = float(measurement_sd) ** 2
        self._marker_cols = model.n_markers * model.dimension
        self.lag = FixedLag(keep) if keep != 0 else None
        self.repartitions = 0
        self._dep_key = self._dep = None
        self._process_key = None
        try:
            from kc_ros._kernels import evaluate
            self._evaluate = evaluate if projector._kernel is not None else None
        except ImportError:
            self._evaluate = None
        self.loglik = 0.0         # log-likelihood of the innovations (after a burn-in)
        self.loglik_terms = 0
        self.reset()

    def reset(self):
        """Forget the stream."""
        self.ind = None
        self.x = None
        self.P = None
        self.T = None
        self.q = self.qd = self.qdd = None
        if self.lag is not None:
            self.lag.reset()

    # -- the kinematic solver -----------------------------------------------------------
    def _jacobian(self, q):
        if self._evaluate is None:
            return self.cons.evaluate(q)[1]
        cons = self.cons
        phi = np.empty(cons.n_constraints)
        J = np.empty((cons.n_constraints, cons.n_coords))
        self._evaluate(np.asarray(q, float), *self.projector._kargs, phi, J, True)
        return J

    def sensitivity(self, q, ind):
        """T = dq/dz at q, shape (n_coords, k): T[ind] = I, Phi_q T = 0."""
        J = self._jacobian(q)
        n = q.size
        key = ind.tobytes()
        if self._dep_key != key:
            self._dep_key, self._dep = key, np.setdiff1d(np.arange(n), ind)
        dep = self._dep
        T = np.zeros((n, ind.size))
        T[ind, np.arange(ind.size)] = 1.0
        if dep.size and J.shape[0]:
            T[dep] = -np.linalg.lstsq(J[:, dep], J[:, ind], rcond=None)[0]
        return T

    def solve(self, z, zd, zdd, q_start, ind=None):
        """Consistent q, qdot, qddot with the independents held at z, zdot, zddot."""
        ind = self.ind if ind is None else ind
        n = self.model.n_coords
        w = np.zeros(n)
        w[ind] = 1.0
        qs, qds, qdds = np.array(q_start, float), np.zeros(n), np.zeros(n)
        qs[ind], qds[ind], qdds[ind] = z, zd, zdd
        return self.projector.project(qs, qds, qdds, w, q_start=qs)

    def _scales(self, T):
        """How far the markers move per unit of each independent coordinate (>= tiny)."""
        dim = self.model.dimension
        Tm = T[:self._marker_cols].reshape(self.model.n_markers, dim, -1)
        g = np.sqrt((Tm ** 2).sum(axis=1)).max(axis=0)
        # A coordinate the markers hardly see (a free joint centre direction) gets a typical
        # scale: dividing by ~0 would blow its process noise, and the covariance, up.
        typical = float(np.median(g)) if g.size else 1.0
        return np.maximum(g, 0.1 * typical)

    # -- the filter ---------------------------------------------------------------------
    def start(self, q, tag=None, sd=(10.0, 100.0)):
        """
        (Re)start from one consistent configuration, at rest with broad priors.

        ``sd`` are the prior standard deviations of the markers' velocity (m/s) and
        acceleration (m/s^2).
        """
        ind = partition(self._jacobian(q), self.model.angle_index, self.model.driver_index)
        self.ind = ind
        self.T = self.sensitivity(q, ind)
        self._t_size = np.abs(self.T).max()
        k = ind.size
        g = self._scales(self.T)
        self._q_per = self.process_noise / g ** 2
        self.x = np.concatenate((q[ind], np.zeros(2 * k)))
        self.P = np.diag(np.concatenate((self.r / g ** 2, (sd[0] / g) ** 2, (sd[1] / g) ** 2)))
        self.q, self.qd, self.qdd = q.copy(), np.zeros_like(q), np.zeros_like(q)
        self._since_start = 0
        if self.lag is not None:
            self.lag.push(self.x, None, None, (tag, ind))

    def _process(self, h):
        key = (h, self.ind.tobytes(), self._q_per.tobytes())
        if self._process_key != key:       # mostly the same h and partition: keep them
            k = self.ind.size
            self._process_key = key
            self._FQ = (np.kron(transition(h), np.eye(k)),
                        np.kron(jerk_covariance(h), np.diag(self._q_per)))
        return self._FQ

    def prediction(self, h):
        """The predicted consistent-to-O(h^3) configuration of the next frame."""
        return self.q + h * self.qd + (0.5 * h * h) * self.qdd

    def predicted_marker_sd(self, h):
        """Standard deviation of each predicted marker position (m), shape (n_markers,)."""
        F, Q = self._process(h)
        k = self.ind.size
        Pp = (F @ self.P @ F.T + Q)[:k, :k]
        Tm = self.T[:self._marker_cols]
        var = np.einsum('ij,jk,ik->i', Tm, Pp, Tm).reshape(self.model.n_markers, -1).sum(1)
        return np.sqrt(np.maximum(var, 0.0))

    def step(self, h, markers, factors, tag=None):
        """
        One frame: predict, update with the seen markers, solve the model.

        Parameters
        ----------
        h : float
            Seconds since the last frame.
        markers : ndarray, shape (n_markers, dim)
            NaN = not seen.
        factors : ndarray, shape (n_markers,)
            Weight of each marker (0 = skip; below 1 inflates its measurement variance).

        Returns
        -------
        Projection
            The consistent frame (also kept as the next frame's linearisation point).

        """
        k = self.ind.size
        self._since_start += 1
        F, Q = self._process(h)
        xp = F @ self.x
        Pp = F @ self.P @ F.T + Q
        q_pred = self.prediction(h)
        dim = self.model.dimension
        use = (np.isfinite(markers).all(axis=1) & (factors > 0))
        rows = np.flatnonzero(np.repeat(use, dim))
        x, P = xp, Pp
        if rows.size:
            y = markers.reshape(-1)[rows] - q_pred[rows]            # innovation
            H = self.T[rows]                                       # dmarkers / dz
            R = self.r / np.repeat(factors, dim)[rows]
            PHt = Pp[:, :k] @ H.T
            S = H @ PHt[:k] + np.diag(R)
            try:
                cf = scipy.linalg.cho_factor(S, check_finite=False)
                K = scipy.linalg.cho_solve(cf, PHt.T, check_finite=False).T
                if self._since_start >= _BURN_IN:
                    # log N(y; 0, S), for the choice of the noise levels ('auto')
                    self.loglik -= 0.5 * (2.0 * np.log(np.diag(cf[0])).sum()
                                          + y @ scipy.linalg.cho_solve(cf, y)
                                          + y.size * math.log(2.0 * math.pi))
                    self.loglik_terms += 1
            except np.linalg.LinAlgError:
                K = PHt @ np.linalg.pinv(S)
            x = xp + K @ y
            P = Pp - K @ PHt.T
            P = 0.5 * (P + P.T)
        proj = self.solve(x[:k], x[k:2 * k], x[2 * k:], q_pred)
        gain_prev = None
        if self.lag is not None:
            gain_prev = scipy.linalg.solve(Pp, F @ self.P, assume_a='pos').T
        self.x, self.P = x, P
        maps = None
        if np.isfinite(proj.q).all() and np.isfinite(proj.qd).all() \
                and np.isfinite(proj.qdd).all():
            self.q, self.qd, self.qdd = proj.q.copy(), proj.qd.copy(), proj.qdd.copy()
            maps = self._update_partition()
        if self.lag is not None:
            if maps is None:
                self.lag.push(self.x, xp, gain_prev, (tag, self.ind))
            else:
                # Stored in the new coordinates; the backward pass maps them back.
                G, G_back = maps
                self.lag.push(self.x, G @ xp, gain_prev, (tag, self.ind), G_back)
        return proj

    def _update_partition(self):
        """
        Refresh T at the new frame; change the partition if it degrades.

        Returns None, or the maps (G, G_back) of the stacked state from the old
        independents to the new ones and back (the tangent maps, velocity-exact).
        """
        T = self.sensitivity(self.q, self.ind)
        if np.abs(T).max() <= _REPARTITION_GROWTH * max(self._t_size, 1.0):
            self.T = T
            return None
        new = partition(self._jacobian(self.q), self.model.angle_index,
                        self.model.driver_index)
        if np.array_equal(new, self.ind):
            self.T, self._t_size = T, np.abs(T).max()
            return None
        T_new = self.sensitivity(self.q, new)
        G = np.kron(np.eye(3), T[new])                 # dz_new = T_old[new] dz_old
        G_back = np.kron(np.eye(3), T_new[self.ind])   # dz_old = T_new[old] dz_new
        self.x = np.concatenate((self.q[new], self.qd[new], self.qdd[new]))
        self.P = G @ self.P @ G.T
        self.ind, self.T, self._t_size = new, T_new, np.abs(T_new).max()
        self._q_per = self.process_noise / self._scales(T_new) ** 2
        self.repartitions += 1
        return G, G_back

    def solve_state(self, x, ind, q_start):
        """`solve` for a stacked state (z, zdot, zddot) in the independents ``ind``."""
        k = ind.size
        return self.solve(x[:k], x[k:2 * k], x[2 * k:], q_start, ind)
