"""Which points of a frame the seen markers hold body by body (rigid bodies of a model)."""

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
