"""
Compiled kernels of the KCP projection (numba).

These are the same equations as `kc_ros.core.constraints.Constraints` and
`kc_ros.core.projector.Projector` (the NumPy reference, which the tests compare
them with), written as scalar loops so that one frame of a small model costs
microseconds rather than the overhead of hundreds of NumPy calls.
"""

import math

import numpy as np
from numba import njit


@njit(cache=True, inline='always')
def _pt(q, const, i, dim, n_pts, out):
    """Position of extended point i (coordinate point, fixed or pseudo-point) into out."""
    if i < n_pts:
        out[0] = q[i * dim]
        out[1] = q[i * dim + 1]
        out[2] = q[i * dim + 2] if dim == 3 else 0.0
    else:
        k = i - n_pts
        out[0] = const[k, 0]
        out[1] = const[k, 1]
        out[2] = const[k, 2]


@njit(cache=True, inline='always')
def _vel(qd, i, dim, n_pts, out):
    if i < n_pts:
        out[0] = qd[i * dim]
        out[1] = qd[i * dim + 1]
        out[2] = qd[i * dim + 2] if dim == 3 else 0.0
    else:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0


@njit(cache=True, inline='always')
def _add_grad(J, row, i, g, sign, dim, n_pts):
    if i < n_pts:
        for c in range(dim):
            J[row, i * dim + c] += sign * g[c]


@njit(cache=True, inline='always')
def _cross(x, y, out):
    out[0] = x[1] * y[2] - x[2] * y[1]
    out[1] = x[2] * y[0] - x[0] * y[2]
    out[2] = x[0] * y[1] - x[1] * y[0]


@njit(cache=True, inline='always')
def _dot3(x, y):
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


@njit(cache=True)
def evaluate(q, dim, n_pts, pairs, L2, angp, const, phi, J, want_jac):
    """Phi(q) into phi and, if want_jac, Phi_q into J (overwritten)."""
    nd = pairs.shape[0]
    na = angp.shape[0]
    n = q.size
    if want_jac:
        J[:, :] = 0.0
    pa = np.empty(3)
    pb = np.empty(3)
    d = np.empty(3)
    for k in range(nd):
        _pt(q, const, pairs[k, 0], dim, n_pts, pa)
        _pt(q, const, pairs[k, 1], dim, n_pts, pb)
        for c in range(3):
            d[c] = pa[c] - pb[c]
        phi[k] = _dot3(d, d) - L2[k]
        if want_jac:
            for c in range(3):
                d[c] *= 2.0
            _add_grad(J, k, pairs[k, 0], d, 1.0, dim, n_pts)
            _add_grad(J, k, pairs[k, 1], d, -1.0, dim, n_pts)
    u = np.empty(3)
    r = np.empty(3)
    a = np.empty(3)
    rxu = np.empty(3)
    tmp = np.empty(3)
    g = np.empty(3)
    for j in range(na):
        row = nd + j
        _pt(q, const, angp[j, 1], dim, n_pts, pb)
        _pt(q, const, angp[j, 0], dim, n_pts, pa)
        for c in range(3):
            u[c] = pb[c] - pa[c]
        _pt(q, const, angp[j, 3], dim, n_pts, pb)
        _pt(q, const, angp[j, 2], dim, n_pts, pa)
        for c in range(3):
            r[c] = pb[c] - pa[c]
        _pt(q, const, angp[j, 5], dim, n_pts, pb)
        _pt(q, const, angp[j, 4], dim, n_pts, pa)
        for c in range(3):
            a[c] = pb[c] - pa[c]
        theta = q[n - na + j]
        cs = math.cos(theta)
        sn = math.sin(theta)
        n2 = _dot3(a, a)
        nn = math.sqrt(n2)
        _cross(r, u, rxu)
        S = _dot3(a, rxu) / nn
        ra = _dot3(r, a)
        ua = _dot3(u, a)
        C = _dot3(r, u) - ra * ua / n2
        phi[row] = S * cs - C * sn
        if not want_jac:
            continue
        # d/du: gS_u = (a x r)/n, gC_u = r - (r.a) a / n^2
        _cross(a, r, tmp)
        for c in range(3):
            g[c] = tmp[c] / nn * cs - (r[c] - ra / n2 * a[c]) * sn
        _add_grad(J, row, angp[j, 1], g, 1.0, dim, n_pts)
        _add_grad(J, row, angp[j, 0], g, -1.0, dim, n_pts)
        # d/dr: gS_r = (u x a)/n, gC_r = u - (u.a) a / n^2
        _cross(u, a, tmp)
        for c in range(3):
            g[c] = tmp[c] / nn * cs - (u[c] - ua / n2 * a[c]) * sn
        _add_grad(J, row, angp[j, 3], g, 1.0, dim, n_pts)
        _add_grad(J, row, angp[j, 2], g, -1.0, dim, n_pts)
        # d/da: gS_a = (r x u - S a / n)/n, gC_a = (-(u.a) r - (r.a) u + 2 (r.a)(u.a) a / n^2)/n^2
        for c in range(3):
            gs = (rxu[c] - S / nn * a[c]) / nn
            gc = (-(ua * r[c] + ra * u[c]) + 2.0 * ra * ua / n2 * a[c]) / n2
            g[c] = gs * cs - gc * sn
        _add_grad(J, row, angp[j, 5], g, 1.0, dim, n_pts)
        _add_grad(J, row, angp[j, 4], g, -1.0, dim, n_pts)
        J[row, n - na + j] += -S * sn - C * cs


@njit(cache=True)
def convective(q, qd, dim, n_pts, pairs, angp, const, out):
    """Phidot_q qdot into out: the second derivative of Phi(q + s qd) at s = 0."""
    nd = pairs.shape[0]
    na = angp.shape[0]
    n = q.size
    va = np.empty(3)
    vb = np.empty(3)
    for k in range(nd):
        _vel(qd, pairs[k, 0], dim, n_pts, va)
        _vel(qd, pairs[k, 1], dim, n_pts, vb)
        s = 0.0
        for c in range(3):
            s += (va[c] - vb[c]) ** 2
        out[k] = 2.0 * s
    pa = np.empty(3)
    pb = np.empty(3)
    u = np.empty(3)
    r = np.empty(3)
    a = np.empty(3)
    u1 = np.empty(3)
    r1 = np.empty(3)
    a1 = np.empty(3)
    t1 = np.empty(3)
    for j in range(na):
        for vec, dv, i0 in ((u, u1, 0), (r, r1, 2), (a, a1, 4)):
            _pt(q, const, angp[j, i0 + 1], dim, n_pts, pb)
            _pt(q, const, angp[j, i0], dim, n_pts, pa)
            _vel(qd, angp[j, i0 + 1], dim, n_pts, vb)
            _vel(qd, angp[j, i0], dim, n_pts, va)
            for c in range(3):
                vec[c] = pb[c] - pa[c]
                dv[c] = vb[c] - va[c]
        theta = q[n - na + j]
        w = qd[n - na + j]
        _cross(r, u, t1)
        P0 = _dot3(a, t1)
        P1 = _dot3(a1, t1)
        _cross(r1, u, t1)
        P1 += _dot3(a, t1)
        P2 = _dot3(a1, t1)
        _cross(r, u1, t1)
        P1 += _dot3(a, t1)
        P2 += _dot3(a1, t1)
        _cross(r1, u1, t1)
        P2 = 2.0 * (P2 + _dot3(a, t1))
        m0 = _dot3(a, a)
        m1 = 2.0 * _dot3(a, a1)
        m2 = 2.0 * _dot3(a1, a1)
        n0 = math.sqrt(m0)
        n1 = 0.5 * m1 / n0
        n2 = (0.5 * m2 - n1 * n1) / n0
        S0 = P0 / n0
        S1 = (P1 - S0 * n1) / n0
        S2 = (P2 - 2.0 * S1 * n1 - S0 * n2) / n0
        D1 = _dot3(r1, u) + _dot3(r, u1)
        D2 = 2.0 * _dot3(r1, u1)
        g0 = _dot3(r, a)
        k0 = _dot3(u, a)
        g1 = _dot3(r1, a) + _dot3(r, a1)
        k1 = _dot3(u1, a) + _dot3(u, a1)
        g2 = 2.0 * _dot3(r1, a1)
        k2 = 2.0 * _dot3(u1, a1)
        E0 = g0 * k0
        E1 = g1 * k0 + g0 * k1
        E2 = g2 * k0 + 2.0 * g1 * k1 + g0 * k2
        F0 = E0 / m0
        F1 = (E1 - F0 * m1) / m0
        F2 = (E2 - 2.0 * F1 * m1 - F0 * m2) / m0
        C0 = _dot3(r, u) - F0
        C1 = D1 - F1
        C2 = D2 - F2
        cs = math.cos(theta)
        sn = math.sin(theta)
        c1 = -sn * w
        s1 = cs * w
        c2 = -cs * w * w
        s2 = -sn * w * w
        out[nd + j] = (S2 * cs + 2.0 * S1 * c1 + S0 * c2) - (C2 * sn + 2.0 * C1 * s1 + C0 * s2)


@njit(cache=True)
def _normal_matrix(J, w_eff, alpha, M):
    """M = W + alpha J^T J, accumulated row by row over the nonzeros of J (J is sparse)."""
    m, n = J.shape
    M[:, :] = 0.0
    idx = np.empty(n, np.int64)
    for r in range(m):
        nnz = 0
        for j in range(n):
            if J[r, j] != 0.0:
                idx[nnz] = j
                nnz += 1
        for a in range(nnz):
            ja = idx[a]
            ga = alpha * J[r, ja]
            for b in range(a + 1):
                jb = idx[b]
                M[ja, jb] += ga * J[r, jb]
    for i in range(n):
        M[i, i] += w_eff[i]
        for j in range(i):
            M[j, i] = M[i, j]


@njit(cache=True)
def _cholesky(M, L):
    """
    Lower Cholesky factor of the SPD matrix M into L, within the envelope of M.

    Row i of L is zero left of the first nonzero of row i of M, so only the envelope is
    computed: the models' matrices are block-sparse (bodies couple only their own points).
    """
    n = M.shape[0]
    first = np.empty(n, np.int64)
    for i in range(n):
        f = i
        for j in range(i):
            if M[i, j] != 0.0:
                f = j
                break
        first[i] = f
    L[:, :] = 0.0
    for i in range(n):
        fi = first[i]
        for j in range(fi, i + 1):
            k0 = max(fi, first[j])
            s = M[i, j]
            for k in range(k0, j):
                s -= L[i, k] * L[j, k]
            if j < i:
                L[i, j] = s / L[j, j]
            else:
                if s <= 0.0:
                    raise np.linalg.LinAlgError('matrix not positive definite')
                L[i, i] = math.sqrt(s)


@njit(cache=True)
def _chol_solve(L, b, x):
    """Solve L L^T x = b with L lower triangular."""
    n = b.size
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@njit(cache=True, inline='always')
def _jx(J, x):
    """J @ x as a loop: for the models' small matrices cheaper than a BLAS call."""
    m, n = J.shape
    out = np.zeros(m)
    for r in range(m):
        s = 0.0
        for j in range(n):
            s += J[r, j] * x[j]
        out[r] = s
    return out


@njit(cache=True, inline='always')
def _jtx(J, y):
    """J.T @ y as a loop (see _jx)."""
    m, n = J.shape
    out = np.zeros(n)
    for r in range(m):
        yr = y[r]
        if yr != 0.0:
            for j in range(n):
                out[j] += J[r, j] * yr
    return out


@njit(cache=True)
def _refined(L, J, w, x_star, c, alpha, refinements, x):
    """
    min (x - x*)^T W (x - x*) s.t. J x + c = 0, in correction form.

    Each pass is the exact Newton step of the augmented Lagrangian,
    x -= M^-1 [W (x - x*) + J^T (sigma + alpha (J x + c))], then sigma += alpha (J x + c);
    starting at x = x*, a consistent x* comes back unchanged to the last bit, and the
    round-off does not grow with alpha as solving M x = W x* for x itself does.
    """
    m = J.shape[0]
    sigma = np.zeros(m)
    dx = np.empty(x.size)
    x[:] = x_star
    for _ in range(refinements + 1):
        g = w * (x - x_star) + _jtx(J, sigma + alpha * (_jx(J, x) + c))
        _chol_solve(L, g, dx)
        x -= dx
        sigma += alpha * (_jx(J, x) + c)


@njit(cache=True)
def _mask_rows(phi, J, nd, dep):
    """Drop the equations of dependent angles (solved afterwards from the points)."""
    for j in range(dep.size):
        if dep[j]:
            phi[nd + j] = 0.0
            J[nd + j, :] = 0.0


@njit(cache=True)
def _add_distance_hessian(M, mu, pairs, dim, n_pts):
    """M += sum_k mu_k Hess(|p_i - p_j|^2) = 2 mu_k [[I, -I], [-I, I]] over the distances."""
    for k in range(pairs.shape[0]):
        i, j = pairs[k, 0], pairs[k, 1]
        v = 2.0 * mu[k]
        for c in range(dim):
            if i < n_pts:
                M[i * dim + c, i * dim + c] += v
            if j < n_pts:
                M[j * dim + c, j * dim + c] += v
            if i < n_pts and j < n_pts:
                M[i * dim + c, j * dim + c] -= v
                M[j * dim + c, i * dim + c] -= v


@njit(cache=True)
def _mask_rows_phi(phi, nd, dep):
    for j in range(dep.size):
        if dep[j]:
            phi[nd + j] = 0.0


@njit(cache=True)
def _merit(q, q_star, w_meas, phi, lam, alpha):
    """The augmented Lagrangian: (1/2)|q - q*|_W^2 + lambda.Phi + (alpha/2)|Phi|^2."""
    f = 0.0
    for i in range(q.size):
        if w_meas[i] > 0.0:
            f += 0.5 * w_meas[i] * (q[i] - q_star[i]) ** 2
    for k in range(phi.size):
        f += phi[k] * (lam[k] + 0.5 * alpha * phi[k])
    return f


@njit(cache=True)
def _set_dependent(q, dim, n_pts, angp, const, dep, phi_buf):
    """theta = phi(points), unwrapped next to the current theta, for the dependent angles."""
    na = dep.size
    n = q.size
    angle_values(q, dim, n_pts, angp, const, phi_buf)
    for j in range(na):
        if dep[j]:
            th = q[n - na + j]
            d = phi_buf[j] - th
            d = (d + math.pi) % (2.0 * math.pi) - math.pi
            q[n - na + j] = th + d


@njit(cache=True)
def _dependent_rates(J, x, c, nd, dep, n):
    """theta' from the dependent angles' own equations: g_theta theta' = -(g_p . p' + c)."""
    na = dep.size
    for j in range(na):
        if dep[j]:
            row = nd + j
            col = n - na + j
            s = c[row]
            for i in range(n):
                if i != col:
                    s += J[row, i] * x[i]
            x[col] = -s / J[row, col]


@njit(cache=True)
def kcp(q_star, qd_star, qdd_star, w, q_start, lam, alpha, dq_tol, phi_tol, max_iterations,
        refinements, eps_weight, dim, n_pts, pairs, L2, angp, const):
    """One KCP frame; see `kc_ros.core.projector` for the equations."""
    n = q_star.size
    nd = pairs.shape[0]
    na = angp.shape[0]
    m = nd + na
    w_eff = np.empty(n)
    w_meas = np.empty(n)
    target = np.empty(n)
    xv = np.empty(n)
    xa = np.empty(n)
    for i in range(n):
        if w[i] <= 0.0:
            w_eff[i] = eps_weight
            w_meas[i] = 0.0
            target[i] = 0.0
            xv[i] = 0.0
            xa[i] = 0.0
        else:
            w_eff[i] = w[i]
            w_meas[i] = w[i]
            target[i] = w[i] * q_star[i]
            xv[i] = qd_star[i]
            xa[i] = qdd_star[i]
    dep = np.zeros(na, np.bool_)
    for j in range(na):
        dep[j] = w[n - na + j] <= 0.0
    q = q_start.copy()
    lam = lam.copy()
    phi = np.zeros(m)
    phi_try = np.zeros(m)
    ang = np.empty(na)
    J = np.zeros((m, n))
    M = np.empty((n, n))
    L = np.empty((n, n))
    dq = np.empty(n)
    _set_dependent(q, dim, n_pts, angp, const, dep, ang)
    evaluate(q, dim, n_pts, pairs, L2, angp, const, phi, J, True)
    _mask_rows(phi, J, nd, dep)
    converged = False
    iterations = 0
    for it in range(max_iterations):
        iterations = it + 1
        _normal_matrix(J, w_eff, alpha, M)
        # eq. (10); weight-0 coordinates feel eps only in the matrix (a damping, no bias)
        mu = alpha * phi + lam
        rhs = target - w_meas * q - _jtx(J, mu)
        newton = False
        if it > 0:
            # Add the curvature of the distance constraints, sum lambda_k Hess(Phi_k):
            # with it and the multiplier update below this is a (penalty-regularised) SQP
            # step. Gauss-Newton alone converges only linearly, and not at all on bodies
            # that deform by millimetres (a foot at heel strike). Where the matrix is not
            # positive definite (far from the solution) the step stays Gauss-Newton.
            _add_distance_hessian(M, lam, pairs, dim, n_pts)
            try:
                _cholesky(M, L)
                newton = True
            except Exception:
                _normal_matrix(J, w_eff, alpha, M)
        if not newton:
            _cholesky(M, L)
        _chol_solve(L, rhs, dq)
        # Backtracking on the augmented Lagrangian (the step is a descent direction of it):
        # without it, large residuals (a deforming body, a spike) make the iteration
        # oscillate and diverge.
        f0 = _merit(q, q_star, w_meas, phi, lam, alpha)
        step = 1.0
        q_try = q + dq
        # Near convergence the merit changes at round-off level: take full steps there.
        tries = 8 if np.max(np.abs(dq)) > 1e4 * dq_tol else 0
        for _ in range(tries):
            q_try = q + step * dq
            evaluate(q_try, dim, n_pts, pairs, L2, angp, const, phi_try, J, False)
            _mask_rows_phi(phi_try, nd, dep)
            if _merit(q_try, q_star, w_meas, phi_try, lam, alpha) <= f0:
                break
            step *= 0.5
        dq *= step
        if newton:
            lam += alpha * (phi + _jx(J, dq))             # lambda += alpha Phi, linearised (SQP)
        q[:] = q + dq
        _set_dependent(q, dim, n_pts, angp, const, dep, ang)
        evaluate(q, dim, n_pts, pairs, L2, angp, const, phi, J, True)
        _mask_rows(phi, J, nd, dep)
        if not newton:
            lam += alpha * phi                            # lambda += alpha Phi
        size = np.max(np.abs(dq)) if n else 0.0
        worst = np.max(np.abs(phi)) if m else 0.0
        if size <= dq_tol and worst <= phi_tol:
            converged = True
            break
    _normal_matrix(J, w_eff, alpha, M)
    _cholesky(M, L)
    Jfull = np.zeros((m, n))
    phi_full = np.zeros(m)
    evaluate(q, dim, n_pts, pairs, L2, angp, const, phi_full, Jfull, True)
    zeros = np.zeros(m)
    qd = np.empty(n)
    _refined(L, J, w_meas, xv, zeros, alpha, refinements, qd)            # eq. (11)
    _dependent_rates(Jfull, qd, zeros, nd, dep, n)
    conv = np.empty(m)
    convective(q, qd, dim, n_pts, pairs, angp, const, conv)
    conv_masked = conv.copy()
    for j in range(na):
        if dep[j]:
            conv_masked[nd + j] = 0.0
    qdd = np.empty(n)
    _refined(L, J, w_meas, xa, conv_masked, alpha, refinements, qdd)     # eq. (12)
    _dependent_rates(Jfull, qdd, conv, nd, dep, n)
    res = math.sqrt(np.sum(phi_full * phi_full))
    v = Jfull @ qd
    vres = math.sqrt(np.sum(v * v))
    acc = Jfull @ qdd + conv
    ares = math.sqrt(np.sum(acc * acc))
    return q, qd, qdd, lam, Jfull, res, vres, ares, iterations, converged


@njit(cache=True)
def angle_values(q, dim, n_pts, angp, const, out):
    """Angles phi = atan2(S, C) from the points in q (NaN where a point is NaN)."""
    pa = np.empty(3)
    pb = np.empty(3)
    u = np.empty(3)
    r = np.empty(3)
    a = np.empty(3)
    rxu = np.empty(3)
    for j in range(angp.shape[0]):
        for vec, i0 in ((u, 0), (r, 2), (a, 4)):
            _pt(q, const, angp[j, i0 + 1], dim, n_pts, pb)
            _pt(q, const, angp[j, i0], dim, n_pts, pa)
            for c in range(3):
                vec[c] = pb[c] - pa[c]
        n2 = _dot3(a, a)
        _cross(r, u, rxu)
        S = _dot3(a, rxu) / math.sqrt(n2)
        C = _dot3(r, u) - _dot3(r, a) * _dot3(u, a) / n2
        out[j] = math.atan2(S, C)
