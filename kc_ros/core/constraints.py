"""
Kinematic constraint equations of a model in mixed coordinates.

The method is that of the seed paper (an integrated differentiation-projection
approach to kinematic data consistency): generalized coordinates are the
Cartesian coordinates of the model points (natural coordinates) followed by
angle coordinates, and the constraints are

* distances: ``|p_i - p_j|^2 - L^2 = 0`` for links and for every pair of
  points of a rigid body (fixed points enter as constants);
* angles: one equation per angle coordinate theta,
  ``S cos(theta) - C sin(theta) = 0`` with ``S = |r_perp||u_perp| sin(phi)``
  and ``C = |r_perp||u_perp| cos(phi)``, where ``u`` is the angle's vector,
  ``r`` its reference (the x axis when absent, in 2D), ``a`` the axis (the z
  axis in 2D) and ``phi`` the signed angle from ``r`` to ``u`` about ``a``:
  ``S = a.(r x u) / |a|``, ``C = r.u - (r.a)(u.a) / |a|^2``.

A 2D model is embedded in 3D (z = 0, axis e_z), so one vectorised code path
serves both. For every kind this module gives Phi(q), the Jacobian Phi_q and
the convective term Phidot_q qdot, all analytic. Because Phi does not depend
on time, Phidot_q qdot is the second directional derivative
``d^2/ds^2 Phi(q + s qdot)`` at s = 0, which is what is computed.
"""

import numpy as np

# Pseudo-points appended after the model's points: constants that define the
# default reference direction and the planar axis.
_ORIGIN, _EX, _EZ = 0, 1, 2


def _dot(x, y):
    return np.einsum('ij,ij->i', x, y)


class Constraints:
    """
    Constraint equations of one model; immutable after construction.

    Parameters
    ----------
    dimension : int
        2 or 3.
    n_points : int
        Number of coordinate points (markers, then unmeasured points).
    fixed : ndarray, shape (n_fixed, 3)
        Positions of the fixed points (z = 0 in 2D), metres.
    pairs : ndarray of int, shape (n_dist, 2)
        Point indices of each distance constraint; indices >= n_points refer
        to the fixed points, in order.
    lengths : ndarray, shape (n_dist,)
        Distances, metres (NaN while not calibrated).
    angles : ndarray of int, shape (n_angles, 6)
        For each angle: vector (start, end), reference (start, end), axis
        (start, end) as point indices in the same numbering; -1, -2, -3 refer
        to the origin, e_x and e_z pseudo-points.

    """

    def __init__(self, dimension, n_points, fixed, pairs, lengths, angles):
        self.dimension = int(dimension)
        self.n_points = int(n_points)
        self.n_angles = len(angles)
        self.n_dist = len(pairs)
        self.n_coords = self.n_points * self.dimension + self.n_angles
        self.n_constraints = self.n_dist + self.n_angles
        n_fixed = len(fixed)
        # Extended point table: coordinate points, fixed points, pseudo-points.
        self._base = n_points + n_fixed
        self._const = np.zeros((n_fixed + 3, 3))
        self._const[:n_fixed] = np.asarray(fixed, float).reshape(n_fixed, 3)
        self._const[n_fixed + _EX] = (1.0, 0.0, 0.0)
        self._const[n_fixed + _EZ] = (0.0, 0.0, 1.0)
        self._const.flags.writeable = False

        def ext(idx):
            idx = np.asarray(idx, int)
            return np.where(idx < 0, self._base - 1 - idx, idx)

        self.pairs = np.asarray(pairs, int).reshape(-1, 2)
        self.lengths = np.asarray(lengths, float).reshape(-1)
        self._L2 = self.lengths ** 2
        self._pi, self._pj = self.pairs[:, 0], self.pairs[:, 1]
        ang = ext(np.asarray(angles, int).reshape(-1, 6))
        self.angle_points = ang
        self._ua, self._ub, self._ra, self._rb, self._aa, self._ab = ang.T
        self._scatter_index = self._build_scatter()
        for arr in (self.pairs, self.lengths, self._L2, self.angle_points):
            arr.flags.writeable = False

    def with_lengths(self, lengths):
        """Return a copy with other distance lengths (calibration)."""
        fixed = self._const[:self._base - self.n_points]
        angles = np.where(self.angle_points >= self._base,
                          self._base - 1 - self.angle_points, self.angle_points)
        return Constraints(self.dimension, self.n_points, fixed, self.pairs, lengths, angles)

    def subset(self, keep):
        """Return a copy with only the distance constraints ``keep`` (bool, n_dist)."""
        keep = np.asarray(keep, bool)
        fixed = self._const[:self._base - self.n_points]
        angles = np.where(self.angle_points >= self._base,
                          self._base - 1 - self.angle_points, self.angle_points)
        return Constraints(self.dimension, self.n_points, fixed, self.pairs[keep],
                           self.lengths[keep], angles)

    @property
    def constant_points(self):
        """
        The constant rows of the extended point table, read-only, shape (n_fixed + 3, 3).

        The fixed points, then the origin, e_x and e_z pseudo-points (as the compiled
        kernels take them).
        """
        return self._const

    @property
    def squared_lengths(self):
        """L^2 of each distance constraint, read-only, shape (n_dist,)."""
        return self._L2

    # -- helpers ---------------------------------------------------------------------------
    def _col(self, point):
        """Jacobian column of each component of each (extended) point; -1 if constant."""
        point = np.asarray(point)
        cols = point[:, None] * self.dimension + np.arange(3)[None, :]
        ok = (point[:, None] < self.n_points) & (np.arange(3)[None, :] < self.dimension)
        return np.where(ok, cols, -1)

    def _build_scatter(self):
        """Flat indices into Phi_q (m, n) for the gradient blocks, in evaluation order."""
        m, n = self.n_constraints, self.n_coords
        dump = m * n
        rows_d = np.arange(self.n_dist)[:, None]
        rows_a = self.n_dist + np.arange(self.n_angles)[:, None]
        blocks = []
        for rows, pts in ((rows_d, self._pi), (rows_d, self._pj),
                          (rows_a, self._ub), (rows_a, self._ua),
                          (rows_a, self._rb), (rows_a, self._ra),
                          (rows_a, self._ab), (rows_a, self._aa)):
            cols = self._col(pts)
            blocks.append(np.where(cols >= 0, rows * n + cols, dump).ravel())
        theta_cols = self.n_points * self.dimension + np.arange(self.n_angles)
        blocks.append(rows_a[:, 0] * n + theta_cols)
        return np.concatenate(blocks)

    def extended(self, q):
        """Positions of all points, shape (n_points + n_fixed + 3, 3), from q."""
        P = np.asarray(q[:self.n_points * self.dimension]).reshape(self.n_points, self.dimension)
        if self.dimension == 2:
            P = np.column_stack((P, np.zeros(self.n_points)))
        return np.concatenate((P, self._const))

    def _velocities(self, qd):
        V = np.asarray(qd[:self.n_points * self.dimension]).reshape(self.n_points, self.dimension)
        if self.dimension == 2:
            V = np.column_stack((V, np.zeros(self.n_points)))
        return np.concatenate((V, np.zeros_like(self._const)))

    def _angle_terms(self, X):
        u = X[self._ub] - X[self._ua]
        r = X[self._rb] - X[self._ra]
        a = X[self._ab] - X[self._aa]
        return u, r, a

    # -- evaluation ------------------------------------------------------------------------
    def angle_values(self, q_or_points):
        """
        Angles phi from the points alone (atan2 of S and C), wrapped to (-pi, pi].

        Parameters
        ----------
        q_or_points : ndarray
            Either q (n_coords,) or the extended point table of ``extended``.

        """
        X = q_or_points if np.ndim(q_or_points) == 2 else self.extended(q_or_points)
        u, r, a = self._angle_terms(X)
        n = np.sqrt(_dot(a, a))
        S = _dot(a, np.cross(r, u)) / n
        C = _dot(r, u) - _dot(r, a) * _dot(u, a) / n ** 2
        return np.arctan2(S, C)

    def phi(self, q):
        """Constraint values Phi(q), shape (n_constraints,)."""
        return self.evaluate(q, jacobian=False)[0]

    def evaluate(self, q, jacobian=True):
        """
        Return Phi(q) and, if asked, the dense Jacobian Phi_q.

        Returns
        -------
        phi : ndarray, shape (n_constraints,)
        jac : ndarray, shape (n_constraints, n_coords), or None

        """
        X = self.extended(q)
        d = X[self._pi] - X[self._pj]
        phi_d = _dot(d, d) - self._L2
        u, r, a = self._angle_terms(X)
        theta = np.asarray(q[self.n_coords - self.n_angles:])
        c, s = np.cos(theta), np.sin(theta)
        n2 = _dot(a, a)
        n = np.sqrt(n2)
        rxu = np.cross(r, u)
        S = _dot(a, rxu) / n
        ra, ua = _dot(r, a), _dot(u, a)
        C = _dot(r, u) - ra * ua / n2
        phi = np.concatenate((phi_d, S * c - C * s))
        if not jacobian:
            return phi, None
        # Gradients of S and C with respect to u, r and a (module docstring).
        gS_u = np.cross(a, r) / n[:, None]
        gS_r = np.cross(u, a) / n[:, None]
        gS_a = (rxu - (S / n)[:, None] * a) / n[:, None]
        gC_u = r - (ra / n2)[:, None] * a
        gC_r = u - (ua / n2)[:, None] * a
        gC_a = (-(ua[:, None] * r + ra[:, None] * u)
                + (2.0 * ra * ua / n2)[:, None] * a) / n2[:, None]
        cc, ss = c[:, None], s[:, None]
        g_u = gS_u * cc - gC_u * ss
        g_r = gS_r * cc - gC_r * ss
        g_a = gS_a * cc - gC_a * ss
        g_theta = -S * s - C * c
        vals = np.concatenate((
            (2.0 * d).ravel(), (-2.0 * d).ravel(),
            g_u.ravel(), (-g_u).ravel(), g_r.ravel(), (-g_r).ravel(),
            g_a.ravel(), (-g_a).ravel(), g_theta))
        m, nc = self.n_constraints, self.n_coords
        jac = np.bincount(self._scatter_index, weights=vals, minlength=m * nc + 1)
        return phi, jac[:m * nc].reshape(m, nc)

    def jacobian(self, q):
        """Dense Jacobian Phi_q, shape (n_constraints, n_coords)."""
        return self.evaluate(q)[1]

    def convective(self, q, qd):
        """
        Phidot_q qdot: the term of the acceleration equations, shape (n_constraints,).

        Computed as the second derivative of Phi(q + s qd) at s = 0.
        """
        X = self.extended(q)
        V = self._velocities(qd)
        dv = V[self._pi] - V[self._pj]
        out_d = 2.0 * _dot(dv, dv)
        u, r, a = self._angle_terms(X)
        u1, r1, a1 = self._angle_terms(V)
        theta = np.asarray(q[self.n_coords - self.n_angles:])
        w = np.asarray(qd[self.n_coords - self.n_angles:])
        # Triple product P = a.(r x u) and its derivatives along the line.
        rxu = np.cross(r, u)
        P0 = _dot(a, rxu)
        P1 = _dot(a1, rxu) + _dot(a, np.cross(r1, u)) + _dot(a, np.cross(r, u1))
        P2 = 2.0 * (_dot(a1, np.cross(r1, u)) + _dot(a1, np.cross(r, u1))
                    + _dot(a, np.cross(r1, u1)))
        m0 = _dot(a, a)
        m1 = 2.0 * _dot(a, a1)
        m2 = 2.0 * _dot(a1, a1)
        n0 = np.sqrt(m0)
        n1 = 0.5 * m1 / n0
        n2 = (0.5 * m2 - n1 ** 2) / n0
        S0 = P0 / n0
        S1 = (P1 - S0 * n1) / n0
        S2 = (P2 - 2.0 * S1 * n1 - S0 * n2) / n0
        D1 = _dot(r1, u) + _dot(r, u1)
        D2 = 2.0 * _dot(r1, u1)
        g0, k0 = _dot(r, a), _dot(u, a)
        g1 = _dot(r1, a) + _dot(r, a1)
        k1 = _dot(u1, a) + _dot(u, a1)
        g2 = 2.0 * _dot(r1, a1)
        k2 = 2.0 * _dot(u1, a1)
        E0 = g0 * k0
        E1 = g1 * k0 + g0 * k1
        E2 = g2 * k0 + 2.0 * g1 * k1 + g0 * k2
        F0 = E0 / m0
        F1 = (E1 - F0 * m1) / m0
        F2 = (E2 - 2.0 * F1 * m1 - F0 * m2) / m0
        C0 = _dot(r, u) - F0
        C1 = D1 - F1
        C2 = D2 - F2
        c, s = np.cos(theta), np.sin(theta)
        c1, s1 = -s * w, c * w
        c2, s2 = -c * w ** 2, -s * w ** 2
        out_a = (S2 * c + 2.0 * S1 * c1 + S0 * c2) - (C2 * s + 2.0 * C1 * s1 + C0 * s2)
        return np.concatenate((out_d, out_a))
