"""
Projection of positions, velocities and accelerations onto the constraint manifolds.

KCP (seed paper, eqs. 9-12): minimise (1/2)(q - q*)^T W (q - q*) subject to
Phi(q) = 0 by the augmented Lagrangian iteration

    [W + alpha Phi_q^T Phi_q] dq = -W (q - q*) - Phi_q^T (alpha Phi + lambda)    eq. (10)
    lambda <- lambda + alpha Phi(q + dq)

(eq. (10) as printed omits lambda, which leaves Phi ~ |q - q*| / alpha; the
multiplier update drives Phi to round-off at any alpha). From the second
iteration on, the curvature of the distance constraints, sum lambda_k
Hess(Phi_k), is added to the matrix when it stays positive definite, and the
multiplier is then updated with the linearised value,
lambda <- lambda + alpha (Phi + Phi_q dq): a penalty-regularised SQP step.
Eq. (10) alone (Gauss-Newton) converges linearly, at a rate that grows with
the size of the correction relative to the bodies, and stalls on bodies that
deform by millimetres (a foot at heel strike). Every step is backtracked on
the augmented Lagrangian, of which it is a descent direction. Velocities and
accelerations use the same matrix (eqs. 11-12), each refined by the same
multiplier update so that Phi_q qdot = 0 and Phi_q qddot + Phidot_q qdot = 0
hold to round-off too.

KC (Silva and Ambrosio, eqs. 7-8): the driver angles are held at their
measured values, Phi(q) = 0 is solved for the other coordinates by
Newton-Raphson from the raw positions, then the velocity and acceleration
equations are solved with the drivers' derivatives.

A coordinate of weight 0 (an occluded marker, an unmeasured point, an angle
without a raw value) is set by the constraints alone. Its diagonal of the
matrix gets a small damping eps (not of the right-hand side, so it biases
nothing at convergence; in the linear solves it pulls towards the previous
iterate), which keeps the system solvable where the constraints do not
determine the coordinate; such a coordinate is reported as unrecoverable.
"""

from dataclasses import dataclass

import numpy as np

from kc_ros.core.held import body_point_rows, project_determined

METHODS = ('kcp', 'kc', 'raw')
_EPS_WEIGHT = 1e-3     # damping of weight-0 coordinates (in the matrix only: no bias)
_NULL_TOL = 1e-8       # relative singular value below which a direction is free


@dataclass(frozen=True)
class Projection:
    """
    The result of projecting one frame.

    Attributes
    ----------
    q, qd, qdd : ndarray, shape (n_coords,)
    multipliers : ndarray, shape (n_constraints,)
        Lagrange multipliers of the position problem (warm start of the next frame).
    residual : float
        ||Phi(q)||.
    velocity_residual, acceleration_residual : float
        ||Phi_q qd|| and ||Phi_q qdd + Phidot_q qd||.
    iterations : int
    converged : bool
    free : ndarray of bool, shape (n_coords,)
        Coordinates of weight 0 that the constraints leave undetermined.

    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    multipliers: np.ndarray
    residual: float
    velocity_residual: float
    acceleration_residual: float
    iterations: int
    converged: bool
    free: np.ndarray


class Projector:
    """
    Projection of one frame with a given method.

    Parameters
    ----------
    model : Model
    method : str
        'kcp', 'kc' or 'raw'.
    penalty : float
        alpha of eqs. (10)-(12).
    tolerance : float
        Convergence: ||dq||_inf <= tolerance * L and ||Phi||_inf <= tolerance * L^2,
        with L the model's length scale.
    max_iterations : int
    refinements : int
        Multiplier updates of the velocity and acceleration solves.

    """

    def __init__(self, model, method='kcp', penalty=1e6, tolerance=1e-10, max_iterations=20,
                 refinements=3, compiled=True):
        if method not in METHODS:
            raise ValueError(f'method must be one of {METHODS}, got {method!r}')
        self.model = model
        self.cons = model.constraints
        self.method = method
        self.alpha = float(penalty)
        self.max_iterations = int(max_iterations)
        self.refinements = int(refinements)
        scale = model.length_scale
        self.dq_tol = tolerance * scale
        self.phi_tol = tolerance * scale * scale
        self._free_cache = {}
        self._sub_cache = {}
        self.unconverged, self.unconverged_version = {}, 0   # see _note_unconverged
        self._body_point_rows = body_point_rows(model)
        self._drivers = model.driver_index
        not_driver = np.ones(model.n_coords, bool)
        not_driver[self._drivers] = False
        self._kc_free = np.flatnonzero(not_driver)
        self._kernel = _compiled_kcp() if compiled else None
        cons = self.cons
        self._kargs = (cons.dimension, cons.n_points, np.array(cons.pairs),
                       np.array(cons.squared_lengths), np.array(cons.angle_points),
                       np.array(cons.constant_points))

    @property
    def compiled(self):
        """True where the numba kernels are used (numba installed and ``compiled``)."""
        return self._kernel is not None

    def sparse_work(self):
        """
        (rowptr, cols, workspace) of the compiled kernels on this projector's constraints:
        the Jacobian pattern and the work arrays `kcp_solve.SparseKcp` projects with (the
        frame kernel and the EKF's solver use the same ones), or None without numba.
        """
        if self._kernel is None:
            return None
        dim, n_pts, pairs, _, angp, _ = self._kargs
        return self._kernel.work(self.cons.n_coords, dim, n_pts, pairs, angp)

    @property
    def kernel_args(self):
        """
        The model's arrays as the compiled kernels take them.

        (dimension, n_points, pairs, squared lengths, angle points, constant points).
        """
        return self._kargs

    def project(self, q_star, qd_star, qdd_star, weights, q_start=None, multipliers=None):
        """
        Project one frame.

        Parameters
        ----------
        q_star, qd_star, qdd_star : ndarray, shape (n_coords,)
            Raw positions and smoothed derivatives; entries of weight 0 are not read
            except as start values.
        weights : ndarray, shape (n_coords,)
            Diagonal of W for this frame (0 = not measured).
        q_start : ndarray, optional
            Start of the iteration (default q_star); the warm start of weight-0 entries.
        multipliers : ndarray, optional
            Start multipliers (the previous frame's).

        Returns
        -------
        Projection

        """
        if self.method == 'kc':
            return self._kc(q_star, qd_star, qdd_star, weights, q_start)
        if self.method == 'raw':
            return self._raw(q_star, qd_star, qdd_star)
        zero = np.asarray(weights) <= 0.0
        key = zero.tobytes() if zero.any() else None
        first = key in self.unconverged   # the last full projection of it failed
        if first:
            again = project_determined(self, q_star, qd_star, qdd_star, weights, q_start)
            if again is not None:
                return again
            self._note_unconverged(key, False)      # nor did its determined part converge
        proj = self._kcp(q_star, qd_star, qdd_star, weights, q_start, multipliers)
        if proj.converged or key is None:
            if key is not None:
                self._note_unconverged(key, False)
            return proj
        again = None if first else project_determined(self, q_star, qd_star, qdd_star,
                                                      weights, q_start)
        if again is None:
            return proj
        self._note_unconverged(key, True)
        return again

    def full_failed(self, zero):
        """A full projection with weight-0 pattern ``zero`` just failed (the frame kernel's)."""
        self._note_unconverged(np.asarray(zero, bool).tobytes(), True)

    def forget(self):
        """Forget the patterns met (a new stream: its results must not depend on them)."""
        self.unconverged.clear()
        self.unconverged_version += 1

    def _note_unconverged(self, key, failed):
        """Patterns (weight 0) whose full projection failed and determined part converged."""
        known = key in self.unconverged
        if failed and not known and len(self.unconverged) < 256:
            self.unconverged[key] = None
            self.unconverged_version += 1
        elif known and not failed:
            del self.unconverged[key]
            self.unconverged_version += 1

    # -- KCP ----------------------------------------------------------------------------
    def _kcp(self, q_star, qd_star, qdd_star, weights, q_start, lam):
        if self._kernel is not None:
            return self._kcp_compiled(q_star, qd_star, qdd_star, weights, q_start, lam)
        cons, alpha = self.cons, self.alpha
        nd, na, n = cons.n_dist, cons.n_angles, cons.n_coords
        w = np.asarray(weights, float)
        zero = w <= 0.0
        w_eff = np.where(zero, _EPS_WEIGHT, w)
        w_meas = np.where(zero, 0.0, w)
        target = w_meas * np.where(zero, 0.0, q_star)
        # Angles without a raw value are dependent: theta = phi(points), their equation
        # dropped from the projection (it constrains nothing while theta is free).
        dep = zero[n - na:]
        rows = np.concatenate((np.ones(nd, bool), ~dep))
        q = np.array(q_star if q_start is None else q_start, float)
        lam = np.zeros(cons.n_constraints) if lam is None else np.array(lam, float)

        def set_dependent(q):
            th = q[n - na:]
            q[n - na:] = np.where(dep, th + _wrap(cons.angle_values(q) - th), th)

        def masked(q):
            phi, J = cons.evaluate(q)
            return phi * rows, J * rows[:, None]

        def merit(q, phi, lam):
            return (0.5 * np.sum(w_meas * (q - np.where(zero, q, q_star)) ** 2)
                    + phi @ (lam + 0.5 * alpha * phi))

        converged = False
        iterations = 0
        set_dependent(q)
        phi, J = masked(q)
        for iterations in range(1, self.max_iterations + 1):
            M = alpha * (J.T @ J) + np.diag(w_eff)
            rhs = target - w_meas * q - J.T @ (alpha * phi + lam)         # eq. (10)
            newton = False
            if iterations > 1:
                # SQP step with the distance constraints' curvature (see _kernels.kcp).
                M2 = M + self._distance_hessian(lam)
                try:
                    np.linalg.cholesky(M2)
                    M, newton = M2, True
                except np.linalg.LinAlgError:
                    pass
            dq = np.linalg.solve(M, rhs)
            # Backtracking on the augmented Lagrangian (see _kernels.kcp).
            f0 = merit(q, phi, lam)
            step = 1.0
            q_try = q + dq
            for _ in range(8 if np.abs(dq).max() > 1e4 * self.dq_tol else 0):
                q_try = q + step * dq
                if merit(q_try, cons.phi(q_try) * rows, lam) <= f0:
                    break
                step *= 0.5
            dq = dq * step
            if newton:
                lam = lam + alpha * (phi + J @ dq)            # lambda += alpha Phi, linearised
            q = q + dq
            set_dependent(q)
            phi, J = masked(q)
            if not newton:
                lam = lam + alpha * phi                                     # lambda += alpha Phi
            if (np.abs(dq).max(initial=0) <= self.dq_tol
                    and np.abs(phi).max(initial=0) <= self.phi_tol):
                converged = True
                break
        if not np.all(np.isfinite(q)):
            converged = False
        M = alpha * (J.T @ J) + np.diag(w_eff)
        phi_full, J_full = cons.evaluate(q)
        zeros = np.zeros(cons.n_constraints)
        xv = np.where(zero, 0.0, np.nan_to_num(qd_star))
        qd = self._refined_solve(M, J, w_meas, xv, zeros)                  # eq. (11)
        self._dependent_rates(J_full, qd, zeros, dep)
        conv = cons.convective(q, qd)
        xa = np.where(zero, 0.0, np.nan_to_num(qdd_star))
        qdd = self._refined_solve(M, J, w_meas, xa, conv * rows)           # eq. (12)
        self._dependent_rates(J_full, qdd, conv, dep)
        free = self._free(J_full, zero)
        return Projection(q, qd, qdd, lam, float(np.linalg.norm(phi_full)),
                          float(np.linalg.norm(J_full @ qd)),
                          float(np.linalg.norm(J_full @ qdd + conv)), iterations, converged, free)

    def _distance_hessian(self, lam):
        """sum_k lam_k Hess(|p_i - p_j|^2 - L^2) over the distance constraints."""
        cons = self.cons
        H = np.zeros((cons.n_coords, cons.n_coords))
        dim, n_pts = cons.dimension, cons.n_points
        for k, (i, j) in enumerate(cons.pairs):
            for a, b, sign in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
                if a < n_pts and b < n_pts:
                    for c in range(dim):
                        H[a * dim + c, b * dim + c] += 2.0 * sign * lam[k]
        return H

    def _dependent_rates(self, J, x, c, dep):
        """theta' of dependent angles from their own equation: g_theta theta' = -(g_p p' + c)."""
        nd, n, na = self.cons.n_dist, self.cons.n_coords, self.cons.n_angles
        for j in np.flatnonzero(dep):
            row, col = nd + j, n - na + j
            x[col] = 0.0
            x[col] = -(J[row] @ x + c[row]) / J[row, col]

    def _kcp_compiled(self, q_star, qd_star, qdd_star, weights, q_start, lam):
        n, m = self.cons.n_coords, self.cons.n_constraints
        w = np.asarray(weights, float)
        q0 = np.asarray(q_star if q_start is None else q_start, float)
        lam = np.zeros(m) if lam is None else np.asarray(lam, float)
        try:
            q, qd, qdd, lam, J, res, vres, ares, it, conv = self._kernel(
                np.asarray(q_star, float), np.asarray(qd_star, float),
                np.asarray(qdd_star, float), w,
                q0, lam, self.alpha, self.dq_tol, self.phi_tol, self.max_iterations,
                self.refinements, _EPS_WEIGHT, *self._kargs)
        except (np.linalg.LinAlgError, ZeroDivisionError):   # a degenerate start
            nan = np.full(n, np.nan)
            return Projection(nan, nan, nan, np.zeros(m), np.nan, np.nan, np.nan,
                              self.max_iterations, False, w <= 0)
        conv = conv and bool(np.isfinite(q).all())
        return Projection(q, qd, qdd, lam, res, vres, ares, it, conv, self._free(J, w <= 0))

    def _refined_solve(self, M, J, w, x_star, c):
        """min (x - x*)^T W (x - x*) s.t. J x + c = 0, in correction form (see _kernels)."""
        alpha = self.alpha
        sigma = np.zeros(J.shape[0])
        x = np.array(x_star, float)
        for _ in range(self.refinements + 1):
            x -= np.linalg.solve(M, w * (x - x_star) + J.T @ (sigma + alpha * (J @ x + c)))
            sigma += alpha * (J @ x + c)
        return x

    def _free_at(self, q, zero):
        """`_free` at configuration q, Phi_q evaluated only for a pattern not cached yet."""
        if not zero.any():
            return zero
        hit = self._free_cache.get(zero.tobytes())
        return hit if hit is not None else self._free(self.cons.evaluate(q)[1], zero)

    def _free(self, J, zero):
        """Weight-0 coordinates left undetermined by the constraints (cached per pattern)."""
        if not zero.any():
            return zero
        key = zero.tobytes()
        hit = self._free_cache.get(key)
        if hit is not None:
            return hit
        cols = np.flatnonzero(zero)
        Jz = J[:, cols]
        free = np.zeros_like(zero)
        if Jz.shape[0] == 0:
            free[cols] = True
        else:
            _, s, vt = np.linalg.svd(Jz, full_matrices=True)
            smax = s[0] if s.size and s[0] > 0 else 1.0
            rank = int(np.sum(s > _NULL_TOL * smax))
            null = vt[rank:]
            if null.size:
                free[cols[np.abs(null).max(axis=0) > 1e-6]] = True
        if len(self._free_cache) < 256:
            self._free_cache[key] = free
        return free

    # -- KC -----------------------------------------------------------------------------
    def _kc(self, q_star, qd_star, qdd_star, weights, q_start):
        cons = self.cons
        zero = np.asarray(weights) <= 0.0
        q = np.array(q_star if q_start is None else q_start, float)
        d = self._drivers
        q[d] = q_star[d]                                        # drivers held at measured values
        u = self._kc_free
        converged = False
        iterations = 0
        phi, J = cons.evaluate(q)
        for iterations in range(1, self.max_iterations + 1):
            dq = -np.linalg.lstsq(J[:, u], phi, rcond=None)[0]  # eq. (7), least norm
            q[u] += dq
            phi, J = cons.evaluate(q)
            if np.abs(dq).max() <= self.dq_tol and np.abs(phi).max() <= self.phi_tol:
                converged = True
                break
        Ju, Jd = J[:, u], J[:, d]
        qd = np.zeros(cons.n_coords)
        qd[d] = qd_star[d]
        qd[u] = np.linalg.lstsq(Ju, -Jd @ qd[d], rcond=None)[0]               # eq. (8)
        conv = cons.convective(q, qd)
        qdd = np.zeros(cons.n_coords)
        qdd[d] = qdd_star[d]
        qdd[u] = np.linalg.lstsq(Ju, -conv - Jd @ qdd[d], rcond=None)[0]      # eq. (8)
        free = np.zeros(cons.n_coords, bool)
        free[u] = self._free(Ju, np.ones(len(u), bool))
        free &= zero | np.isin(np.arange(cons.n_coords), u)
        return Projection(q, qd, qdd, np.zeros(cons.n_constraints), float(np.linalg.norm(phi)),
                          float(np.linalg.norm(J @ qd)), float(np.linalg.norm(J @ qdd + conv)),
                          iterations, converged, free)

    # -- raw ----------------------------------------------------------------------------
    def _raw(self, q_star, qd_star, qdd_star):
        cons = self.cons
        q = np.array(q_star, float)
        qd = np.array(qd_star, float)
        qdd = np.array(qdd_star, float)
        if np.all(np.isfinite(q)):
            phi, J = cons.evaluate(q)
            res = (float(np.linalg.norm(phi)), float(np.linalg.norm(J @ qd)),
                   float(np.linalg.norm(J @ qdd + cons.convective(q, qd))))
        else:
            res = (np.nan, np.nan, np.nan)
        return Projection(q, qd, qdd, np.zeros(cons.n_constraints), *res, 0, True,
                          ~np.isfinite(q))


def _wrap(x):
    return (x + np.pi) % (2.0 * np.pi) - np.pi


def _compiled_kcp():
    """
    The numba kernel of KCP (`kc_ros.core.kcp_solve.SparseKcp`: `_kernels.kcp`'s numbers
    by the nonzeros), or None where numba is not installed.
    """
    try:
        from kc_ros.core.kcp_solve import SparseKcp
    except ImportError:
        return None
    return SparseKcp()


def angle_function(model, compiled=True):
    """Return f(q) -> raw angle values (NaN where a point is NaN), compiled where possible."""
    cons = model.constraints
    if compiled:
        try:
            from kc_ros.core._kernels import angle_values
        except ImportError:
            angle_values = None
        if angle_values is not None:
            args = (cons.dimension, cons.n_points, np.array(cons.angle_points),
                    np.array(cons.constant_points))

            def f(q):
                out = np.empty(cons.n_angles)
                angle_values(q, *args, out)
                return out
            return f
    return cons.angle_values
