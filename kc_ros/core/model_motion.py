"""
Checks of a model's constraint Jacobian Phi_q: can it move, do the markers determine it.

`check_motion` refuses (`ModelError`, naming the points, angles or distances):

* a model that cannot move: Phi_q has rank n_coords at a generic configuration (every
  coordinate held by the fixed points);
* coordinates the markers do not determine: an unmeasured point or an angle that can
  move while every marker stays (the columns of Phi_q of the unmeasured points and the
  angles not of full rank), at a generic configuration or at the model's own;
* a singular model: Phi_q loses rank at the model's configuration compared with a
  generic one (a linkage locked in a dead point, lengths that force points onto a line),
  which leaves the projection without a unique answer.

The model's configuration is what a stream starts from without markers: the bodies
placed by their calibrated shapes and joined at their joint centres
(`kc_ros.core.raw_points.assemble_unseen`), the other points from seeded random starts,
made consistent by Gauss-Newton steps on the distance constraints (minimum-norm), the
angles computed from the points. Models with open lengths, or none found consistent,
are checked at the generic configuration only. Ranks count singular values above
`RANK_TOLERANCE` times the largest, of Phi_q with lengths scaled to the model's and rows
scaled to unit norm; at a configuration that satisfies the constraints to a residual r
(relative to L^2) the threshold is raised to 10 sqrt(r), the size of the singular values
a singular solution found to that residual keeps.

Models larger than `MAX_DENSE` coordinates or constraints are not checked here (a dense
SVD would take too long).
"""

import numpy as np

from kc_ros.core.errors import ModelError
from kc_ros.core.raw_points import assemble_unseen

RANK_TOLERANCE = 1e-9
MAX_DENSE = 1500
# A configuration is consistent when max |Phi_dist| <= this times L_max^2.
_CONSISTENT = 1e-12
_ITERATIONS = 80
_STARTS = 3


def _scaled(model, J):
    """Phi_q in length units of the model, each row of unit norm (zero rows kept)."""
    J = np.array(J, float)
    J[:, :model.n_points * model.dimension] *= model.length_scale
    norm = np.linalg.norm(J, axis=1, keepdims=True)
    # A row that rounding alone keeps from zero (an angle whose vector is its axis) is zero.
    big = norm > RANK_TOLERANCE * norm.max(initial=0.0)
    return np.divide(J, norm, out=np.zeros_like(J), where=big)


def _rank(J, tol):
    if not J.size:
        return 0, np.zeros(0), np.eye(J.shape[1]), np.eye(J.shape[0])
    U, s, Vt = np.linalg.svd(J)
    r = int(np.sum(s > tol * (s[0] if s.size and s[0] > 0 else 1.0)))
    return r, s, Vt, U


def _generic(model, rng):
    """A random configuration (points spread over the model's length scale)."""
    q = rng.standard_normal(model.n_coords)
    q[:model.n_points * model.dimension] *= model.length_scale
    return q


def _start(model, seed):
    """Points to start the search of a consistent configuration from."""
    rng = np.random.default_rng(seed)
    dim = model.dimension
    P = np.full((model.n_points, 3), np.nan)
    if seed == 0 and model.shapes:
        assemble_unseen(model, P)
    todo = ~np.isfinite(P).all(axis=1)
    centre = model.fixed.mean(axis=0) if len(model.fixed) else np.zeros(3)
    P[todo] = centre + model.length_scale * rng.standard_normal((int(todo.sum()), 3))
    return P[:, :dim].ravel()


def configuration(model):
    """
    A configuration satisfying the model's constraints, or None.

    Returns
    -------
    q : ndarray, shape (n_coords,) or None
    residual : float
        max |Phi_dist(q)| / L_max^2.

    """
    if model.needs_calibration:
        return None, np.inf
    cons = model.constraints
    n_pc, n_d = model.n_points * model.dimension, cons.n_dist
    scale = model.length_scale ** 2
    q = np.zeros(model.n_coords)
    for seed in range(_STARTS):
        q[:n_pc] = _start(model, seed)
        phi, J = cons.evaluate(q)
        size = np.abs(phi[:n_d]).max(initial=0.0) / scale
        for _ in range(_ITERATIONS):
            if size <= _CONSISTENT * 1e-3 or not np.isfinite(size):
                break
            step = np.linalg.lstsq(J[:n_d, :n_pc], phi[:n_d], rcond=None)[0]
            for _ in range(8):       # halve a step that does not reduce the residual
                trial = q.copy()
                trial[:n_pc] -= step
                phi_t, J_t = cons.evaluate(trial)
                new = np.abs(phi_t[:n_d]).max(initial=0.0) / scale
                if new < size:
                    break
                step = 0.5 * step
            if not new < size:
                break
            q, phi, J, size = trial, phi_t, J_t, new
        if size <= _CONSISTENT:
            if model.n_angles:
                q[n_pc:] = cons.angle_values(q)
            return q, size
    return None, np.inf


def check_motion(model):
    """Refuse a model that cannot move, is not determined by its markers, or is singular."""
    if max(model.n_coords, model.constraints.n_constraints) > MAX_DENSE:
        return
    cons = model.constraints
    q_g = _generic(model, np.random.default_rng(12345))
    J_g = _scaled(model, cons.jacobian(q_g))
    r_g, _, _, _ = _rank(J_g, RANK_TOLERANCE)
    if r_g >= model.n_coords:
        raise ModelError(f'{model.source}: links/bodies: leave no motion: every coordinate '
                         f'is held by the distances to the fixed points (rank of Phi_q '
                         f'{r_g} = {model.n_coords} coordinates), so no marker can move')
    _check_determined(model, J_g, RANK_TOLERANCE, '')
    q, residual = configuration(model)
    if q is None:
        return
    tol = max(RANK_TOLERANCE, 10.0 * np.sqrt(max(residual, np.finfo(float).eps)))
    J = _scaled(model, cons.jacobian(q))
    _check_determined(model, J, tol, ' at the model\'s configuration')
    r, _, _, U = _rank(J, tol)
    if r < r_g:
        raise ModelError(f'{model.source}: links/bodies: the model is singular: '
                         f'{_rows(model, J_g, r, r_g, U)} make Phi_q lose rank at the '
                         f'model\'s configuration (rank {r} where a generic one has {r_g}): '
                         f'the lengths lock it in a dead point or force points onto a line, '
                         f'where its motion is not determined')


def _check_determined(model, J, tol, where):
    """Refuse unmeasured points and angles that can move while every marker stays."""
    dim = model.dimension
    first = model.n_markers * dim
    cols = np.arange(first, model.n_coords)
    if not cols.size:
        return
    sub = J[:, cols]
    r, _, Vt, _ = _rank(sub, tol)
    if r >= cols.size:
        return
    null = Vt[r:].T                           # motions of the free columns
    weight = np.sqrt((null ** 2).sum(axis=1))
    n_u = len(model.unmeasured_names) * dim
    for j in np.argsort(-weight, kind='stable'):
        if weight[j] <= 1e-6:
            break
        if j < n_u:
            name = model.unmeasured_names[j // dim]
            raise ModelError(f'{model.source}: points.{name}: is not determined by the '
                             f'markers{where}: it can move while every marker and fixed '
                             f'point stays (tied by too few distances to points whose '
                             f'positions are known)')
        name = model.angle_names[j - n_u]
        raise ModelError(f'{model.source}: angles.{name}: is not determined{where}: its '
                         f'vector is along its axis or has no direction across it (the '
                         f'angle equation holds for every angle)')


def _rows(model, J_g, r, r_g, U):
    """The constraints that lose rank (most involved first), named as in the model file."""
    def involvement(M, rank):
        if rank >= M.shape[0]:
            return np.zeros(M.shape[0])
        _, _, _, V = _rank(M, 0.0)
        return (V[:, rank:] ** 2).sum(axis=1)
    extra = (U[:, r:] ** 2).sum(axis=1) - involvement(J_g, r_g)
    names = model.point_names + model.fixed_names
    labels = [f'link {names[a]}-{names[b]}' if src == 'link' else
              f'{names[a]}-{names[b]} of body {src}'
              for (a, b), src in zip(model.pairs, model.pair_sources)] + \
        [f'angle {a}' for a in model.angle_names]
    order = [k for k in np.argsort(-extra, kind='stable') if extra[k] > 0.05][:6]
    if not order:
        order = list(np.argsort(-extra, kind='stable')[:3])
    return ', '.join(labels[k] for k in order)
