"""
A model's points and coordinates from raw markers, frame by frame.

`point_table` places the unmeasured points by their rules (`kc_ros.core.placement`),
`fill_from_shapes` by the calibrated body shapes, and `raw_coordinates` gives the
generalized coordinates the raw data say, before any smoothing or projection.
"""

import numpy as np

from kc_ros.core.placement import kabsch, place


def point_table(model, markers, extra=None):
    """
    Positions of markers, unmeasured points (by rule) and fixed points per frame.

    Parameters
    ----------
    model : Model
    markers : ndarray, shape (n_frames, n_markers, 3) or (n_frames, n_markers, dimension)
        Metres, NaN = missing, in model marker order.
    extra : dict, optional
        Calibration-only markers: name -> ndarray (n_frames, 3), usable in the rules.

    Returns
    -------
    ndarray, shape (n_frames, n_points + n_fixed, 3)
        Points in ``model.point_names + model.fixed_names`` order, NaN where unknown
        (an unmeasured point without a rule, or with a missing marker in its rule).

    """
    markers = np.asarray(markers, float)
    n_frames = markers.shape[0]
    dim = model.dimension
    n_all = model.n_points + len(model.fixed_names)
    P = np.full((n_frames, n_all + len(model.calibration_markers), 3), np.nan)
    P[:, :model.n_markers, :dim] = markers[:, :, :dim]
    if dim == 2:
        P[:, :model.n_markers, 2] = 0.0
    P[:, model.n_points:n_all] = model.fixed
    names = model.point_names + model.fixed_names + model.calibration_markers
    index = {n: i for i, n in enumerate(names)}
    for j, c in enumerate(model.calibration_markers):
        if extra is not None and c in extra:
            P[:, n_all + j, :dim] = np.asarray(extra[c], float)[:, :dim]
    measured = {b: [n for n in pts if n in model.marker_names]
                for b, pts in model.bodies.items()}
    for pname, rule in model.point_rules.items():
        P[:, index[pname]] = place(rule, P, index, measured, model.source)
    return P[:, :n_all]


def fill_from_shapes(model, P, average=False):
    """
    Place the unknown points of P by the calibrated body shapes, in place.

    Each body's shape is fitted (Kabsch) to its known points and gives the others; this is
    repeated so that a joint centre found from one body helps place the next.

    Parameters
    ----------
    model : Model
        Calibrated (``model.shapes``); without shapes nothing is placed.
    P : ndarray, shape (n_points, 3)
        Points in ``model.point_names`` order, NaN rows unknown; filled in place.
    average : bool
        A point of several bodies is the mean of what each body that sees three of its
        points predicts (the per-segment, "six degrees of freedom" estimate); else the
        first prediction is kept.

    Returns
    -------
    ndarray
        P itself.

    """
    known = np.isfinite(P).all(axis=1)
    bodies = _body_rows(model)
    for _ in range(max(1, len(model.shapes))):
        votes = {}
        for shape, rows in bodies:
            ok = known[rows]
            if ok.sum() >= 3 and not ok.all():
                mapped = _rigid_map(shape[ok], P[rows[ok]], shape[~ok])
                for r, x in zip(rows[~ok], mapped):
                    votes.setdefault(int(r), []).append(x)
        if not votes:
            break
        for r, xs in votes.items():
            P[r] = np.mean(xs, axis=0) if average else xs[0]
            known[r] = True
    return P


def assemble_unseen(model, P):
    """
    Place the unknown points of bodies that `fill_from_shapes` cannot fit, in place.

    A start for the projection where the markers do not determine a body: its shape is
    put where its known points are (two or more: the rigid motion that best fits them;
    one: translated onto it), body after body along the joints, and a body without any
    known point that touches no placed body gets its shape as calibrated, next to what
    is placed. For a tree of bodies joined at single points the result is an assembly
    (every body rigid, every joint closed), from which the projection converges; the
    points placed this way are not determined by the markers.

    Returns
    -------
    ndarray
        P itself.

    """
    known = np.isfinite(P).all(axis=1)
    todo = _body_rows(model)
    while todo:
        counts = [int(known[rows].sum()) for _, rows in todo]
        best = int(np.argmax(counts))
        shape, rows = todo.pop(best)
        ok = known[rows]
        if ok.all():
            continue
        if ok.sum() >= 2:
            mapped = _rigid_map(shape[ok], P[rows[ok]], shape[~ok])
        else:
            anchor = P[rows[ok]][0] - shape[ok][0] if ok.any() else \
                (P[known].mean(axis=0) if known.any() else np.zeros(3)) - shape.mean(axis=0)
            mapped = shape[~ok] + anchor
        P[rows[~ok]] = mapped
        known[rows] = True
    return P


def _body_rows(model):
    """Per calibrated body: its shape (rows of its points in the model) and those rows."""
    index = {n: i for i, n in enumerate(model.point_names)}
    out = []
    for bname, shape in model.shapes.items():
        members = model.bodies[bname]
        cols = [k for k, n in enumerate(members) if n in index]
        out.append((shape[cols], np.array([index[members[k]] for k in cols], int)))
    return out


def _rigid_map(ref, cur, points):
    """Map `points` (k, 3) by the rigid motion that best takes `ref` to `cur` (Kabsch)."""
    R, t = kabsch(ref, cur)
    return points @ R.T + t


def _unwrap(a):
    """np.unwrap along axis 0 over the finite samples of each column (NaN kept)."""
    out = np.array(a, dtype=float)
    for j in range(out.shape[1]):
        ok = np.isfinite(out[:, j])
        out[ok, j] = np.unwrap(out[ok, j])
    return out


def raw_coordinates(model, markers):
    """
    Generalized coordinates from raw markers: marker coordinates and unwrapped raw angles.

    Unmeasured points (joint centres) are placed per segment from the raw markers by the
    calibrated body shapes (each body fitted on its own, a point shared by two bodies
    averaged: the usual inconsistent "six degrees of freedom" estimate); what cannot be
    placed, and angles that need it, are NaN. This is what the raw data say, for the
    benchmark's raw derivatives and for plots.

    Parameters
    ----------
    model : Model
    markers : ndarray, shape (n_frames, n_markers, 3)

    Returns
    -------
    ndarray, shape (n_frames, n_coords)

    """
    dim, n = model.dimension, markers.shape[0]
    Q = np.full((n, model.n_coords), np.nan)
    Q[:, :model.n_markers * dim] = markers[:, :, :dim].reshape(n, -1)
    if model.unmeasured_names and model.shapes:
        P = np.full((model.n_points, 3), np.nan)
        for k in range(n):
            P[:] = np.nan
            P[:model.n_markers, :dim] = markers[k, :, :dim]
            fill_from_shapes(model, P, average=True)
            Q[k, :model.n_points * dim] = P[:, :dim].ravel()
    cons = model.constraints
    first = model.n_points * dim
    if model.n_angles:
        for k in range(n):
            Q[k, first:] = cons.angle_values(Q[k])
        Q[:, first:] = _unwrap(Q[:, first:])
    return Q
