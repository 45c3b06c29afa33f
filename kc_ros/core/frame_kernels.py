"""
The compiled ordinary frame of the Newmark path (numba): screen, raw coordinates, warm
start, Newmark step, KCP projection and the estimate's arrays in one call.

`run_frames` takes a run of frames and processes them one after the other as
`kc_ros.core.frames.FrameBuilder` (``screen``, ``prepare``), `Track.warm_start`,
`NewmarkPath.advance` and `build_estimate` would, on the same state arrays (updated in
place). It stops, before changing anything, at the first frame that is not ordinary
(see `NOT_ORDINARY`): that frame goes the Python way, on the same state. The Python code is
the reference; the tests compare the two frame by frame.

numba's cache of a kernel does not follow the kernels it calls in other modules: after
changing `kc_ros.core.kcp_solve` or `kc_ros.core.kcp_kernel`, touch this file so that
`run_frames` is compiled again.
"""

import math

import numpy as np
from numba import njit

from kc_ros.core.kc_kernels import kc_project
from kc_ros.core.kcp_kernel import angle_values
from kc_ros.core.kcp_solve import kcp_fast

# Why a frame is not ordinary (what `run_frames` returns; 0: the run ended).
NOT_ORDINARY = ('', 'time', 'screen', 'all_missing', 'restart', 'warm_start', 'smoother',
                'projection', 'not_converged', 'free_pattern', 'breakdown', 'unhealthy',
                'track_free', 'outliers', 'full_failed')
# Indices of the constant arrays (`pack` in kc_ros.core.frame_path).
F_MAX_DISTANCE, F_MAX_GAP, F_GAMMA, F_BETA, F_CUTOFF, F_DAMPING, F_LENGTH, F_ALPHA, \
    F_DQ_TOL, F_PHI_TOL, F_EPS, F_BOUND, F_OUTLIER, F_REGULAR = range(14)
I_DIM, I_N_PTS, I_N_MARKERS, I_MAX_IT, I_REFINE, I_OUT_IT, I_KC = range(7)
# Indices of the state's scalars: times (s) and flags.
T_LAST, T_TRACK, T_NEWEST = range(3)
G_DOUBTFUL, G_TRACK_FREE = range(2)


@njit(cache=True)
def _time_step(t, t_prev):
    """`kc_ros.core.frames.time_step`."""
    d = t - t_prev
    ns = round(d * 1e9)
    return ns / 1e9 if ns >= 1 else d


@njit(cache=True)
def _wrap(x):
    return (x + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _newmark_gb(cutoff, damping, h, gb):
    """`kc_ros.core.smoother.newmark_from_cutoff` into gb; False where it would raise."""
    if not h > 0 or cutoff * h >= 0.5:
        return False
    w = 2.0 * math.pi * cutoff
    r = math.exp(-damping * w * h)
    wd = w * math.sqrt(max(0.0, 1.0 - damping * damping))
    a1 = -2.0 * r * math.cos(wd * h)
    a2 = r * r
    den = 1.0 + a1 + a2
    if den == 0.0:
        return False
    beta = 1.0 / den
    gamma = beta * (a1 + 2.0) - 0.5
    if gamma < 0.5:
        return False
    gb[0] = gamma
    gb[1] = beta
    return True


@njit(cache=True)
def _screen(X, dim, nm, ref, fixed, reach, max_distance, bound, seen):
    """`FrameBuilder.screen` without its changes: True if every marker is plausible."""
    nf = fixed.shape[0]
    n_ok = 0
    for i in range(nm):
        s = True
        for c in range(dim):
            if not math.isfinite(X[i, c]):
                s = False
        seen[i] = s
        if not s:
            continue
        for c in range(dim):
            if not abs(X[i, c]) <= bound:
                return False
        d2 = 0.0
        for c in range(dim):
            d2 += (X[i, c] - ref[i * dim + c]) ** 2
        if math.sqrt(d2) > max_distance:
            return False
        n_ok += 1
    if n_ok + nf < 2:
        return True
    na = nm + nf
    pts = np.empty((na, dim))
    for i in range(na):
        for c in range(dim):
            pts[i, c] = (X[i, c] if seen[i] else np.nan) if i < nm else fixed[i - nm, c]
    for i in range(nm):
        if not seen[i]:
            continue
        votes = 0
        valid = 0
        for j in range(na):
            d2 = 0.0
            for c in range(dim):
                d2 += (pts[i, c] - pts[j, c]) ** 2
            d = math.sqrt(d2)
            if math.isfinite(d) and math.isfinite(reach[i, j]):
                valid += 1
                if d > reach[i, j]:
                    votes += 1
        if 2 * votes > valid:
            return False
    return True


@njit(cache=True)
def _kc(q_in, v, a, q_start, fc, ic, pairs, L2, angp, const, kcd, kcu, q, qd, qdd):
    """`KcProjector._kc` into q, qd, qdd: (ok, residuals, iterations, converged)."""
    kq, kqd, kqdd, phi, J, c, it, conv = kc_project(
        q_in, v, a, q_start, kcd, kcu, fc[F_DQ_TOL], fc[F_PHI_TOL], ic[I_MAX_IT],
        fc[F_REGULAR], ic[I_DIM], ic[I_N_PTS], pairs, L2, angp, const)
    q[:] = kq
    qd[:] = kqd
    qdd[:] = kqdd
    vel = J @ kqd
    acc = J @ kqdd + c
    return True, np.sqrt(np.sum(phi * phi)), np.sqrt(np.sum(vel * vel)), \
        np.sqrt(np.sum(acc * acc)), it, conv


@njit(cache=True)
def _project(q_in, v, a, w, q_start, fc, ic, pairs, L2, angp, const, rowptr, cols, ws,
             kcd, kcu, q, qd, qdd, res):
    """
    `Projector.project` (kcp, or kc where ``ic[I_KC]``) into q, qd, qdd and res
    (residuals, iterations); 0 when it converged to finite values, else why not (an index
    of `NOT_ORDINARY`).
    """
    try:
        if ic[I_KC]:
            ok, r, vr, ar, it, conv = _kc(q_in, v, a, q_start, fc, ic, pairs, L2, angp,
                                          const, kcd, kcu, q, qd, qdd)
        else:
            ok, r, vr, ar, it, conv = kcp_fast(
                q_in, v, a, w, q_start, fc[F_ALPHA], fc[F_DQ_TOL], fc[F_PHI_TOL],
                ic[I_MAX_IT], ic[I_REFINE], fc[F_EPS], ic[I_DIM], ic[I_N_PTS], pairs, L2,
                angp, const, rowptr, cols, ws, q, qd, qdd, np.zeros(rowptr.size - 1))
    except Exception:
        return 7
    if not ok:
        return 7
    for i in range(q.size):
        if not math.isfinite(q[i]):
            return 10
    if not conv:
        return 8
    res[0] = r
    res[1] = vr
    res[2] = ar
    res[3] = it
    return 0


@njit(cache=True)
def _outlier_factors(q, X, seen, c, dim, out):
    """
    `kc_ros.core.estimators.projection.outlier_factors` of the markers' distances from
    the consistent points, into out; False where a distance is within 1e-9 (relative) of
    c or 3 c, where rounding could decide the weight (the frame then goes the Python way).
    """
    for p in range(out.size):
        if not seen[p]:
            out[p] = 1.0
            continue
        d2 = 0.0
        for k in range(dim):
            d2 += (q[p * dim + k] - X[p, k]) ** 2
        r = math.sqrt(d2)
        if abs(r - c) <= 1e-9 * c or abs(r - 3.0 * c) <= 3e-9 * c:
            return False
        if r > 3.0 * c:
            out[p] = 0.0
        elif r > c:
            out[p] = (c / r) ** 2
        else:
            out[p] = 1.0
    return True


@njit(cache=True)
def _lookup(zero, patterns, frees, n_cached, free):
    """
    The row of `frees` whose pattern (a row of `patterns`) is ``zero``, into free; False
    where none is (the free coordinates of a weight-0 pattern, `Projector._free`, or the
    coordinates a seen pattern places, `Track.placed`).
    """
    for k in range(n_cached):
        if _member(zero, patterns[k:k + 1], 1):
            free[:] = frees[k]
            return True
    return False


@njit(cache=True)
def _member(zero, patterns, n_patterns):
    """Whether ``zero`` is one of the first n_patterns rows of `patterns`."""
    for k in range(n_patterns):
        same = True
        for i in range(zero.size):
            if patterns[k, i] != zero[i]:
                same = False
                break
        if same:
            return True
    return False


@njit(cache=True)
def _frame(t, m, sq, sv, sa, count, tq, tqd, tqdd, ang_ref, doubtful, times, flags,
           fc, ic, weights, reach, fixed, pairs, L2, angp, const, rowptr, cols, ws, kcd, kcu,
           kc_free, patterns, frees, n_cached, seens, places, n_seens, unconverged,
           n_unconverged, free_out, zero_out, out_q, out_qd, out_qdd, out_p, out_pv, out_pa,
           out_res, out_status):
    """One ordinary frame; 0 when done (state updated, outputs written), else why not."""
    dim, n_pts, nm = ic[I_DIM], ic[I_N_PTS], ic[I_N_MARKERS]
    bound = fc[F_BOUND]
    n = sq.size
    na = angp.shape[0]
    n_pc = n_pts * dim
    if not math.isfinite(t) or not t > times[T_NEWEST]:
        return 1
    # Track.reference: no reference for a marker the last frame left undetermined
    held = np.zeros(nm, np.bool_)
    ref = tq
    if flags[G_TRACK_FREE]:
        ref = tq.copy()
        for k in range(nm):
            for c in range(dim):
                held[k] |= free_out[k * dim + c]
            if held[k]:
                for c in range(dim):
                    ref[k * dim + c] = np.nan
    X = m[:, :dim]
    seen = np.empty(nm, np.bool_)
    if not _screen(X, dim, nm, ref, fixed, reach, fc[F_MAX_DISTANCE], bound, seen):
        return 2
    if not seen.any():
        return 3
    if flags[G_TRACK_FREE]:
        # Track._reseat: only where this frame's markers place none of the points
        # undetermined in the last frame (the pattern's placed coordinates met before)
        placed = np.zeros(n, np.bool_)
        if not _lookup(seen, seens, places, n_seens, placed):
            return 12
        for i in range(n_pc):
            if placed[i] and free_out[i]:
                return 12
    # FrameBuilder.prepare
    h = _time_step(t, times[T_LAST])
    if h > fc[F_MAX_GAP]:
        return 4
    q_star = np.full(n, np.nan)
    measured = np.zeros(n, np.bool_)
    for i in range(nm):
        if seen[i]:
            for c in range(dim):
                q_star[i * dim + c] = X[i, c]
                measured[i * dim + c] = True
    new_ref = ang_ref.copy()
    if na:
        phi = np.empty(na)
        angle_values(q_star, dim, n_pts, angp, const, phi)
        for j in range(na):
            ref = ang_ref[j]
            raw = ref + _wrap(phi[j] - ref) if math.isfinite(ref) else phi[j]
            if math.isfinite(phi[j]):
                q_star[n_pc + j] = raw
                measured[n_pc + j] = True
                new_ref[j] = raw
    w = np.empty(n)
    for i in range(n):
        w[i] = weights[i] if measured[i] else 0.0
    # Track.warm_start
    h2 = _time_step(t, times[T_TRACK])
    q_in = np.empty(n)
    for i in range(n):
        if not (math.isfinite(tq[i]) and math.isfinite(tqd[i]) and math.isfinite(tqdd[i])):
            return 5
        qa = tq[i] + h2 * tqd[i] + (0.5 * h2 * h2) * tqdd[i]
        if not math.isfinite(qa):
            return 5
        q_in[i] = q_star[i] if measured[i] else qa
        if i < nm * dim and (i % dim) == dim - 1 and seen[i // dim] and not held[i // dim]:
            k = i // dim
            d2 = 0.0
            for c in range(dim):
                qc = tq[k * dim + c] + h2 * tqd[k * dim + c] + (0.5 * h2 * h2) * tqdd[k * dim + c]
                d2 += (qc - X[k, c]) ** 2
            if not math.sqrt(d2) <= fc[F_LENGTH]:
                return 5
    # NewmarkSmoother.step, with the restarts of NewmarkPath
    cnt = count.copy()
    if flags[G_DOUBTFUL]:
        for i in range(n):
            if measured[i] and doubtful[i]:
                cnt[i] = 0
    lowest, highest = 2, 0
    for i in range(n):
        lowest = min(lowest, cnt[i])
        highest = max(highest, cnt[i])
    gamma, beta = fc[F_GAMMA], fc[F_BETA]
    if (lowest >= 2 or highest >= 2) and fc[F_CUTOFF] > 0:
        gb = np.empty(2)
        if not _newmark_gb(fc[F_CUTOFF], fc[F_DAMPING], h, gb):
            return 6
        gamma, beta = gb[0], gb[1]
    v = np.empty(n)
    a = np.empty(n)
    for i in range(n):
        if cnt[i] >= 2:
            a_new = ((q_in[i] - sq[i]) / (beta * h * h) - sv[i] / (beta * h)
                     - (0.5 / beta - 1.0) * sa[i])
            v[i] = sv[i] + h * ((1.0 - gamma) * sa[i] + gamma * a_new)
            a[i] = a_new
        elif cnt[i] == 1:
            v[i] = (q_in[i] - sq[i]) / h
            a[i] = 0.0
        else:
            v[i] = 0.0
            a[i] = 0.0
    # FrameProjection.project (no outliers), Projector.project (kcp, converged); a
    # pattern whose last full projection failed (its determined part converging) goes the
    # Python way at once
    zero = w <= 0.0
    if zero.any() and _member(zero, unconverged, n_unconverged):
        return 8
    q, qd, qdd = np.empty(n), np.empty(n), np.empty(n)
    why = _project(q_in, v, a, w, q_in, fc, ic, pairs, L2, angp, const, rowptr, cols, ws,
                   kcd, kcu, q, qd, qdd, out_res)
    if why == 8 and zero.any() and not ic[I_KC]:
        # the full projection failed: the Python way projects the determined part first
        # (`Projector.full_failed`), not the same full projection again
        zero_out[:] = zero
        return 14
    if why:
        return why
    # FrameProjection.reweight (outliers.threshold c > 0)
    c_out = fc[F_OUTLIER]
    down = np.ones(nm)
    if c_out > 0:
        w_out = w.copy()
        for _ in range(ic[I_OUT_IT]):
            new = np.empty(nm)
            if not _outlier_factors(q, X, seen, c_out, dim, new):
                return 13          # a distance at a decision of the weights: Python's way
            same = True
            for p in range(nm):
                if not abs(new[p] - down[p]) <= 1e-6 + 1e-3 * abs(down[p]):
                    same = False
            if same:
                break
            down[:] = new
            for p in range(nm):
                for c in range(dim):
                    w_out[p * dim + c] = w[p * dim + c] * down[p]
            why = _project(q_in, v, a, w_out, q.copy(), fc, ic, pairs, L2, angp, const,
                           rowptr, cols, ws, kcd, kcu, q, qd, qdd, out_res)
            if why:
                return why
        w = w_out
        for p in range(nm):    # a marker down-weighted is not measured for the smoother
            if down[p] < 1.0:
                for c in range(dim):
                    measured[p * dim + c] = False
    zero = w <= 0.0
    free = np.zeros(n, np.bool_)
    if ic[I_KC]:
        free[:] = kc_free        # `KcProjector._kc`: the same for every frame
    elif zero.any() and not _lookup(zero, patterns, frees, n_cached, free):
        return 9
    for i in range(n):
        if not (math.isfinite(qd[i]) and math.isfinite(qdd[i]) and abs(q[i]) <= bound):
            return 10
    # NewmarkPath: the smoother's state, its health
    nq = q_in.copy()
    for i in range(n):
        if not measured[i]:
            nq[i] = q[i]
            v[i] = qd[i]
            a[i] = qdd[i]
    for i in range(n):
        if not (math.isfinite(nq[i]) and math.isfinite(v[i]) and math.isfinite(a[i])
                and abs(nq[i]) <= bound):
            return 11
    # Commit: the state of the smoother, the track, the builder and the path.
    any_free = False
    any_doubt = False
    for i in range(n):
        sq[i] = nq[i]
        sv[i] = v[i]
        sa[i] = a[i]
        count[i] = min(cnt[i] + 1, 2)
        tq[i] = q[i]
        tqd[i] = qd[i]
        tqdd[i] = qdd[i]
        free_out[i] = free[i]
        doubtful[i] = free[i] and not measured[i]
        any_free |= free[i]
        any_doubt |= doubtful[i]
    for j in range(na):
        ang_ref[j] = new_ref[j]
    flags[G_TRACK_FREE] = any_free
    flags[G_DOUBTFUL] = any_doubt
    times[T_LAST] = t
    times[T_TRACK] = t
    times[T_NEWEST] = t
    # build_estimate
    for i in range(n):
        f = free[i]
        out_q[i] = np.nan if f else q[i]
        out_qd[i] = np.nan if f else qd[i]
        out_qdd[i] = np.nan if f else qdd[i]
    for p in range(n_pts):
        fp = False
        for c in range(dim):
            fp |= free[p * dim + c]
        out_status[p] = 3 if fp else (((4 if seen[p] and down[p] < 1.0 else 0) if seen[p]
                                       else 1) if p < nm else 2)
        for c in range(3):
            if fp:
                out_p[p, c] = out_pv[p, c] = out_pa[p, c] = np.nan
            elif c < dim:
                out_p[p, c] = q[p * dim + c]
                out_pv[p, c] = qd[p * dim + c]
                out_pa[p, c] = qdd[p * dim + c]
            else:
                out_p[p, c] = out_pv[p, c] = out_pa[p, c] = 0.0
    return 0


@njit(cache=True)
def run_frames(T, M, k0, r0, sq, sv, sa, count, tq, tqd, tqdd, ang_ref, doubtful, times,
               flags, fc, ic, weights, reach, fixed, pairs, L2, angp, const, rowptr, cols, ws,
               kcd, kcu, kc_free, patterns, frees, n_cached, seens, places, n_seens,
               unconverged, n_unconverged, free_out, zero_out, OT, OQ, OQD, OQDD, OP, OPV, OPA,
               ORES, OST):
    """
    Frames k0, k0 + 1, ... of (T, M) into output rows r0, r0 + 1, ... while ordinary.

    Returns (frames done, why the next is not ordinary: an index of `NOT_ORDINARY`, 0 at
    the end of T).
    """
    k = k0
    r = r0
    while k < T.size:
        why = _frame(T[k], M[k], sq, sv, sa, count, tq, tqd, tqdd, ang_ref, doubtful, times,
                     flags, fc, ic, weights, reach, fixed, pairs, L2, angp, const, rowptr,
                     cols, ws, kcd, kcu, kc_free, patterns, frees, n_cached, seens, places,
                     n_seens, unconverged, n_unconverged, free_out, zero_out, OQ[r], OQD[r],
                     OQDD[r], OP[r], OPV[r], OPA[r], ORES[r], OST[r])
        if why:
            return k - k0, why
        OT[r] = T[k]
        k += 1
        r += 1
    return k - k0, 0
