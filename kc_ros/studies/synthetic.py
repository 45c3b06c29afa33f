"""
A synthetic 3D marker model with exact truth: a chain of rigid bodies with markers.

Used by the speed benchmarks and the tests of the 3D machinery. The default
is 8 bodies of 5 markers each (40 markers), a floating root, hinge joints
whose centres are unmeasured points shared by the two bodies of the joint, and
one 3D angle per joint (the child's long axis from the parent's, about the
hinge axis given by two markers of the parent).
"""

import numpy as np

from kc_ros.core.model import calibrate, model_from_dict
from kc_ros.core.projector import angle_function

SEGMENT_LENGTH = 0.4   # metres between consecutive joint centres


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1], R[..., 1, 2] = c, -s
    R[..., 2, 1], R[..., 2, 2] = s, c
    return R


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 2, 2] = 1.0
    R[..., 0, 0], R[..., 0, 1] = c, -s
    R[..., 1, 0], R[..., 1, 1] = s, c
    return R


def _local_markers(n_bodies, per_body, rng):
    """
    Marker offsets in each body frame.

    The first five surround the distal joint centre (0, 0, -L) without lying in one plane
    with it, and their mean is that centre (the placement rule of the joint centre; a
    `between` rule would put the centre on a line with two markers, where the three
    distance constraints are degenerate and the projection converges only slowly).
    The first two lie on the hinge axis (x).
    """
    if per_body < 5:
        raise ValueError('the chain needs at least 5 markers per body')
    L = SEGMENT_LENGTH
    out = np.empty((n_bodies, per_body, 3))
    ring = np.array([(-0.06, 0.0, 0.0), (0.06, 0.0, 0.0), (0.0, 0.07, 0.0),
                     (0.0, -0.035, 0.06), (0.0, -0.035, -0.06)])
    for k in range(n_bodies):
        out[k, :5] = ring + (0.0, 0.0, -L)
        for m in range(5, per_body):
            ang = rng.uniform(0, 2 * np.pi)
            out[k, m] = (0.07 * np.cos(ang), 0.07 * np.sin(ang), -rng.uniform(0.1, 0.3))
    return out


def chain_model_dict(n_bodies=8, per_body=5):
    """The model file dictionary of the chain (lengths open: calibrate it)."""
    markers, bodies, points, angles = [], {}, {}, {}
    for k in range(n_bodies):
        names = [f'B{k}M{m}' for m in range(per_body)]
        markers += names
        members = list(names)
        if k > 0:
            members.append(f'J{k}')
        if k < n_bodies - 1:
            members.append(f'J{k + 1}')
            points[f'J{k + 1}'] = {'mean': names[:5]}
        bodies[f'body{k}'] = members
    for k in range(1, n_bodies):
        child_end = f'J{k + 1}' if k < n_bodies - 1 else f'B{k}M2'
        parent_start = f'J{k - 1}' if k > 1 else 'B0M2'
        angles[f'joint{k}'] = {'vector': [f'J{k}', child_end],
                               'reference': [parent_start, f'J{k}'],
                               'axis': [f'B{k - 1}M0', f'B{k - 1}M1']}
    return {'name': f'chain{n_bodies * per_body}', 'dimension': 3, 'markers': markers,
            'points': points, 'bodies': bodies, 'angles': angles,
            'drivers': list(angles)}


def chain_motion(t, n_bodies=8, per_body=5, seed=0):
    """
    Exact marker trajectories of the chain.

    Returns
    -------
    markers : ndarray, shape (n_frames, n_bodies * per_body, 3), metres
    joints : ndarray, shape (n_frames, n_bodies - 1, 3), the joint centres

    """
    rng = np.random.default_rng(seed)
    local = _local_markers(n_bodies, per_body, rng)
    t = np.asarray(t, float)
    n = len(t)
    origin = np.stack([0.3 * np.sin(2 * np.pi * 0.5 * t), 0.8 * t,
                       1.0 + 0.02 * np.sin(2 * np.pi * 2 * t)], axis=1)
    R = _rot_z(0.3 * np.sin(2 * np.pi * 0.3 * t)) @ _rot_x(0.1 * np.sin(2 * np.pi * t))
    markers = np.empty((n, n_bodies, per_body, 3))
    joints = np.empty((n, max(n_bodies - 1, 0), 3))
    freqs = rng.uniform(0.5, 1.5, n_bodies)
    phases = rng.uniform(0, 2 * np.pi, n_bodies)
    for k in range(n_bodies):
        markers[:, k] = origin[:, None, :] + np.einsum('nij,mj->nmi', R, local[k])
        if k == n_bodies - 1:
            break
        origin = origin + R @ np.array([0.0, 0.0, -SEGMENT_LENGTH])
        joints[:, k] = origin
        theta = 0.4 + 0.5 * np.sin(2 * np.pi * freqs[k] * t + phases[k])
        R = R @ _rot_x(theta)
    return markers.reshape(n, n_bodies * per_body, 3), joints


def chain_coordinates(model, t, seed=0):
    """The chain's exact q(t) in the model's coordinate order (markers, joints, angles)."""
    markers, joints = chain_motion(t, seed=seed)
    n = len(t)
    q = np.zeros((n, model.n_coords))
    pc = model.n_points * 3
    q[:, :pc] = np.concatenate([markers, joints], axis=1).reshape(n, -1)
    angles = angle_function(model)
    q[:, pc:] = np.array([angles(qk) for qk in q])
    return q


def chain_states(model, t, seed=0):
    """
    Exact (q, qdot, qddot) of the chain at times t, the rates by central differences of
    the closed form (steps 1e-6 s and 1e-4 s: errors ~1e-9 and ~1e-7 relative).
    """
    t = np.asarray(t, float)
    q = chain_coordinates(model, t, seed)
    d1, d2 = 1e-6, 1e-4
    qd = (chain_coordinates(model, t + d1, seed) - chain_coordinates(model, t - d1, seed)) \
        / (2.0 * d1)
    qdd = (chain_coordinates(model, t + d2, seed) - 2.0 * q
           + chain_coordinates(model, t - d2, seed)) / (d2 * d2)
    return q, qd, qdd


def chain_model(n_bodies=8, per_body=5, seed=0):
    """The chain model, calibrated on its exact motion."""
    model = model_from_dict(chain_model_dict(n_bodies, per_body), f'<chain{n_bodies}x{per_body}>')
    t = np.arange(0.0, 1.0, 0.01)
    markers, _ = chain_motion(t, n_bodies, per_body, seed)
    return calibrate(model, markers)[0]


def chain_trial(duration=2.0, rate=100.0, noise=0.002, n_bodies=8, per_body=5, seed=0,
                noise_seed=None):
    """
    Times and noisy markers (i.i.d. gaussian, `noise` metres) of the chain.

    ``seed`` sets the chain (marker layout, joint motion: `chain_model` with the same seed
    fits it), ``noise_seed`` the noise (default seed + 1).
    """
    t = np.arange(int(round(duration * rate))) / rate
    markers, _ = chain_motion(t, n_bodies, per_body, seed)
    rng = np.random.default_rng(seed + 1 if noise_seed is None else noise_seed)
    return t, markers + noise * rng.standard_normal(markers.shape)
