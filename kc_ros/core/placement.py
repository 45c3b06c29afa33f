"""
Placement rules of unmeasured points (joint centres) for calibration.

An unmeasured point is solved from the constraints at run time; to calibrate
its distances to the other points of its bodies it must be placed in the
calibration frames first. Rules (the value of ``points.NAME`` in a model file):

* ``{between: [a, b], at: 0.5}``: on the line a-b (e.g. the knee centre between
  the epicondyle markers of a static trial);
* ``{mean: [a, b, ...]}``: the centroid of points;
* ``{origin: [..], x: [..], y: [..], offset: [dx, dy, dz], scale: [p, q]}``: a
  fixed offset in a frame built from points (each entry a list, averaged):
  e1 from origin towards x, e2 towards y made orthogonal to e1, e3 = e1 x e2;
  the offset is multiplied by the distance p-q when `scale` is given (regression
  joint centres, e.g. the hip from the pelvis width);
* ``{joint: [bodyA, bodyB]}``: the functional centre of rotation of two bodies
  (SCoRE, Ehrig et al. 2006): the point fixed in both body frames, by least
  squares over the calibration frames (which must contain motion at that joint).

Rules may name markers, fixed points, the model's ``calibration_markers``
(seen in the static trial only) and unmeasured points defined before.
"""

import numpy as np

from kc_ros.core.errors import ModelError

RULE_KEYS = ('between', 'at', 'mean', 'origin', 'x', 'y', 'offset', 'scale', 'joint')
# The keys of each kind of rule (the first one names the kind).
KINDS = (('between', 'at'), ('mean',), ('origin', 'x', 'y', 'offset', 'scale'), ('joint',))


def _names(source, key, value, known, at_least=1):
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)) or len(value) < at_least \
            or not all(isinstance(v, str) for v in value):
        raise ModelError(f'{source}: {key}: must be a list of at least {at_least} point '
                         f'name(s), got {value!r}')
    for v in value:
        if v not in known:
            raise ModelError(f'{source}: {key}: unknown point {v!r} (rules may name markers, '
                             f'fixed points, calibration_markers and earlier points)')
    return tuple(value)


def _floats(source, key, value, n):
    ok = isinstance(value, (list, tuple)) and len(value) == n and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
        for v in value)
    if not ok:
        raise ModelError(f'{source}: {key}: must be a list of {n} numbers, got {value!r}')
    return tuple(float(v) for v in value)


def parse_rule(source, key, rule, known, bodies):
    """Validate one rule; return its tuple form, or None when the point has no rule."""
    if not rule:
        return None
    bad = sorted(set(rule) - set(RULE_KEYS))
    if bad:
        raise ModelError(f'{source}: {key}.{bad[0]}: unknown key (valid: {", ".join(RULE_KEYS)})')
    kinds = [k for k in KINDS if k[0] in rule]
    if len(kinds) > 1:
        raise ModelError(f'{source}: {key}.{kinds[1][0]}: one rule per point, and '
                         f'`{kinds[0][0]}` is given too')
    if kinds:
        stray = sorted(set(rule) - set(kinds[0]))
        if stray:
            raise ModelError(f'{source}: {key}.{stray[0]}: not a key of a `{kinds[0][0]}` rule '
                             f'(its keys: {", ".join(kinds[0])})')
    if 'between' in rule:
        ab = _names(source, f'{key}.between', rule['between'], known, 2)
        if len(ab) != 2:
            raise ModelError(f'{source}: {key}.between: must name exactly two points')
        at = rule.get('at', 0.5)
        if isinstance(at, bool) or not isinstance(at, (int, float)) or not np.isfinite(at):
            raise ModelError(f'{source}: {key}.at: must be a number, got {at!r}')
        return ('between', ab[0], ab[1], float(at))
    if 'at' in rule:
        raise ModelError(f'{source}: {key}.at: needs `between`')
    if 'mean' in rule:
        return ('mean', _names(source, f'{key}.mean', rule['mean'], known))
    if 'origin' in rule:
        for part in ('x', 'y', 'offset'):
            if part not in rule:
                raise ModelError(f'{source}: {key}.{part}: is required with `origin`')
        scale = None
        if 'scale' in rule:
            scale = _names(source, f'{key}.scale', rule['scale'], known, 2)
            if len(scale) != 2:
                raise ModelError(f'{source}: {key}.scale: must name exactly two points (their '
                                 f'distance scales the offset), got {list(scale)}')
        return ('frame', _names(source, f'{key}.origin', rule['origin'], known),
                _names(source, f'{key}.x', rule['x'], known),
                _names(source, f'{key}.y', rule['y'], known),
                _floats(source, f'{key}.offset', rule['offset'], 3), scale)
    if 'joint' in rule:
        pair = rule['joint']
        if not isinstance(pair, (list, tuple)) or len(pair) != 2 \
                or not all(isinstance(b, str) for b in pair) or pair[0] == pair[1]:
            raise ModelError(f'{source}: {key}.joint: must name two different bodies, '
                             f'got {pair!r}')
        for b in pair:
            if b not in bodies:
                raise ModelError(f'{source}: {key}.joint: {b!r} is not a body '
                                 f'(bodies: {", ".join(bodies) or "none"})')
        return ('joint', str(pair[0]), str(pair[1]))
    raise ModelError(f'{source}: {key}: a rule needs one of between, mean, origin, joint')


def _mean(P, index, names):
    return np.mean([P[:, index[n]] for n in names], axis=0)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def place(rule, P, index, bodies, source):
    """Positions (n_frames, 3) of a point by its rule, from the table P of known points."""
    kind = rule[0]
    if kind == 'between':
        a, b = P[:, index[rule[1]]], P[:, index[rule[2]]]
        return a + rule[3] * (b - a)
    if kind == 'mean':
        return _mean(P, index, rule[1])
    if kind == 'frame':
        o = _mean(P, index, rule[1])
        e1 = _unit(_mean(P, index, rule[2]) - o)
        y = _mean(P, index, rule[3]) - o
        e2 = _unit(y - np.sum(y * e1, axis=1, keepdims=True) * e1)
        e3 = np.cross(e1, e2)
        d = np.asarray(rule[4])
        s = 1.0
        if rule[5] is not None:
            s = np.linalg.norm(P[:, index[rule[5][0]]] - P[:, index[rule[5][1]]], axis=1)[:, None]
        return o + s * (d[0] * e1 + d[1] * e2 + d[2] * e3)
    return functional_centre(P, [index[n] for n in bodies[rule[1]] if n in index],
                             [index[n] for n in bodies[rule[2]] if n in index], source, rule)


def kabsch(a, b):
    """
    The rigid motion that best takes points a to points b (least squares, no reflection).

    Parameters
    ----------
    a, b : ndarray, shape (k, 3), k >= 3

    Returns
    -------
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
        With b ~ a @ R.T + t.

    """
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    R = u @ np.diag([1.0, 1.0, d]) @ vt
    return R, cb - R @ ca


def _body_frames(X):
    """
    Rigid motion of a marker cluster from its first complete frame (Kabsch).

    X : (n_frames, n, 3) with NaN. Returns R (n_frames, 3, 3), t (n_frames, 3) with
    x_k = R_k x_ref + t_k, and a mask of frames with >= 3 markers seen.
    """
    n_frames = X.shape[0]
    seen = np.isfinite(X).all(axis=2)
    full = np.flatnonzero(seen.all(axis=1))
    if not full.size:
        return None
    ref = X[full[0]]
    R = np.full((n_frames, 3, 3), np.nan)
    t = np.full((n_frames, 3), np.nan)
    ok = seen.sum(axis=1) >= 3
    for k in np.flatnonzero(ok):
        s = seen[k]
        R[k], t[k] = kabsch(ref[s], X[k, s])
    return R, t, ok


def functional_centre(P, idx_a, idx_b, source, rule):
    """SCoRE: the point c with R_A c_A + t_A = R_B c_B + t_B in every frame (least squares)."""
    fa, fb = _body_frames(P[:, idx_a]), _body_frames(P[:, idx_b])
    if fa is None or fb is None:
        raise ModelError(f'{source}: joint centre {rule[1]}-{rule[2]}: a body is never fully '
                         f'seen in the calibration frames')
    (Ra, ta, oka), (Rb, tb, okb) = fa, fb
    use = np.flatnonzero(oka & okb)
    if len(use) < 10:
        raise ModelError(f'{source}: joint centre {rule[1]}-{rule[2]}: needs >= 10 frames '
                         f'with both bodies seen, got {len(use)}')
    A = np.concatenate([np.hstack((Ra[k], -Rb[k])) for k in use])
    rhs = np.concatenate([tb[k] - ta[k] for k in use])
    sol, _, rank, sv = np.linalg.lstsq(A, rhs, rcond=None)
    if rank < 6 or sv[-1] < 1e-3 * sv[0]:
        raise ModelError(f'{source}: joint centre {rule[1]}-{rule[2]}: the calibration frames '
                         f'do not move that joint enough to locate its centre')
    ca, cb = sol[:3], sol[3:]
    out = np.full((P.shape[0], 3), np.nan)
    both = oka & okb
    out[both] = 0.5 * (np.einsum('kij,j->ki', Ra[both], ca) + ta[both]
                       + np.einsum('kij,j->ki', Rb[both], cb) + tb[both])
    only_a = oka & ~okb
    out[only_a] = np.einsum('kij,j->ki', Ra[only_a], ca) + ta[only_a]
    only_b = okb & ~oka
    out[only_b] = np.einsum('kij,j->ki', Rb[only_b], cb) + tb[only_b]
    return out
