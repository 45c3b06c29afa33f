"""
Which points of a frame the seen markers hold body by body (rigid bodies of a model), and
the projection of a frame's determined part alone.
"""

import copy
from dataclasses import replace

import numpy as np


def body_point_rows(model):
    """Per body of the model: the rows of its points in ``model.point_names``."""
    index = {name: i for i, name in enumerate(model.point_names)}
    return [np.array([index[p] for p in pts if p in index], int)
            for pts in getattr(model, 'bodies', {}).values()]


def weakly_held(body_rows, unmeasured, dimension):
    """
    Points of bodies that the frame's markers do not hold by themselves.

    A body holds its points when it has ``dimension`` known points (3 in 3D), a known
    point being a measured one or one of a body that holds its points (a joint centre of
    a held neighbour). Bodies without that may still be determined together (two
    two-marker bodies sharing a joint centre: the circles of the centre cross), but only
    barely, which is where a projection fails to converge.

    Parameters
    ----------
    body_rows : list of ndarray of int
        `body_point_rows` of the model.
    unmeasured : ndarray of bool, shape (n_points,)
        Points without a measurement in the frame.
    dimension : int

    Returns
    -------
    ndarray of bool, shape (n_points,)
        Points of some body, not held.

    """
    known = ~np.asarray(unmeasured, bool)
    held = np.zeros_like(known)
    changed = True
    while changed:
        changed = False
        for rows in body_rows:
            if not held[rows].all() and known[rows].sum() >= dimension:
                known[rows] = held[rows] = True
                changed = True
    in_body = np.zeros_like(known)
    for rows in body_rows:
        in_body[rows] = True
    return in_body & ~known


def project_determined(projector, q_star, qd_star, qdd_star, weights, q_start):
    """
    A frame projected without its undetermined points (where the full projection fails).

    ``projector``: the frame's `kc_ros.core.projector.Projector`.

    Where bodies are seen by too few markers (a subject entering the volume), the
    points the markers leave undetermined (free at the start, as `_free` finds them:
    their outputs are NaN anyway) still carry their distance constraints, and the
    projection, dragging their garbage start along directions of tiny damping, can
    wander or break down. Here the distances that touch such a point are left out:
    the determined part is projected alone (the undetermined points stay put, free)
    and converges as a frame that sees only it would. The projection where it converges,
    else None.
    """
    w = np.asarray(weights, float)
    q0 = np.asarray(q_star if q_start is None else q_start, float)
    zero = w <= 0.0
    if not zero.any() or not np.isfinite(q0).all():
        return None
    free = projector._free_at(q0, zero)
    dim, n_pts = projector.cons.dimension, projector.cons.n_points
    free_pts = free[:n_pts * dim].reshape(n_pts, dim).any(axis=1)
    free_pts |= weakly_held(projector._body_point_rows,
                            zero[:n_pts * dim].reshape(n_pts, dim).any(axis=1), dim)
    touches = np.zeros(projector.cons.n_dist, bool)
    for c in (0, 1):
        idx = projector.cons.pairs[:, c]
        inner = idx < n_pts
        touches[inner] |= free_pts[idx[inner]]
    if not touches.any():
        return None
    sub = sub_projector(projector, ~touches)
    again = sub._kcp(q_star, qd_star, qdd_star, w, q0, None)
    if not again.converged:
        return None
    lam = np.zeros(projector.cons.n_constraints)
    keep = np.concatenate((~touches, np.ones(projector.cons.n_angles, bool)))
    lam[keep] = again.multipliers
    return replace(again, multipliers=lam, free=again.free | free)


def sub_projector(projector, keep):
    """``projector`` on the distance constraints ``keep`` only (cached)."""
    key = keep.tobytes()
    sub = projector._sub_cache.get(key)
    if sub is None:
        cons = projector.cons
        sub = copy.copy(projector)
        sub.cons = cons.subset(keep)
        sub._free_cache, sub._sub_cache, sub.unconverged = {}, {}, {}
        sub._kargs = (cons.dimension, cons.n_points, np.array(sub.cons.pairs),
                      np.array(sub.cons.squared_lengths), np.array(cons.angle_points),
                      np.array(cons.constant_points))
        if len(projector._sub_cache) < 64:
            projector._sub_cache[key] = sub
    return sub
