"""
Tests of kc_ros.core.constraints and kc_ros.core._kernels: Phi, Phi_q and Phidot_q qdot.

Oracles: central finite differences of Phi (for Phi_q) and of Phi_q along a line
(for Phidot_q qdot), a five-point second derivative of Phi along q + s qdot, the
closed-form value of each constraint, and the NumPy reference for the numba kernels.
"""

import numpy as np
import pytest

from kc_ros.core import _kernels
from kc_ros.core.model import model_from_dict
from kc_ros.core.projector import Projector

# One model per constraint kind, each in the smallest form the loader accepts.
MODELS = {
    'distance marker-marker 2D': {
        'dimension': 2, 'markers': ['P', 'Q'], 'links': [['P', 'Q', 1.5]]},
    'distance marker-fixed 2D': {
        'dimension': 2, 'markers': ['P'], 'fixed': {'A': [0.3, -0.2]},
        'links': [['A', 'P', 1.0], ['P', 'A', 1.0]]},   # both orders; one length
    'planar absolute angle': {
        'dimension': 2, 'markers': ['P', 'Q'], 'angles': {'th': {'vector': ['P', 'Q']}}},
    'planar absolute angle from a fixed point': {
        'dimension': 2, 'markers': ['P'], 'fixed': {'A': [1.0, 2.0]},
        'angles': {'th': {'vector': ['A', 'P']}}},
    'planar relative angle': {
        'dimension': 2, 'markers': ['P', 'Q', 'R'],
        'angles': {'th': {'vector': ['Q', 'R'], 'reference': ['P', 'Q']}}},
    'planar relative angle to fixed reference': {
        'dimension': 2, 'markers': ['P', 'Q'], 'fixed': {'A': [0.0, 0.0], 'B': [0.5, 1.0]},
        'angles': {'th': {'vector': ['P', 'Q'], 'reference': ['B', 'A']}}},
    'planar angles sharing points': {
        'dimension': 2, 'markers': ['P', 'Q', 'R'], 'fixed': {'A': [0.0, 0.0]},
        'angles': {'a1': {'vector': ['A', 'P']},
                   'a2': {'vector': ['P', 'Q'], 'reference': ['A', 'P']},
                   'a3': {'vector': ['Q', 'R'], 'reference': ['Q', 'P']}}},
    'planar unmeasured point': {
        'dimension': 2, 'markers': ['P', 'Q'], 'points': {'J': {}},
        'links': [['P', 'J', 1.0], ['J', 'Q', 2.0]],
        'angles': {'th': {'vector': ['J', 'Q'], 'reference': ['P', 'J']}}},
    'distance marker-marker 3D': {
        'dimension': 3, 'markers': ['P', 'Q'], 'links': [['P', 'Q', 1.5]]},
    'distance marker-fixed 3D': {
        'dimension': 3, 'markers': ['P'], 'fixed': {'A': [0.3, -0.2, 0.7]},
        'links': [['P', 'A', 1.0]]},
    '3D angle about an axis': {
        'dimension': 3, 'markers': ['P', 'Q', 'R', 'S', 'T', 'U'],
        'angles': {'th': {'vector': ['P', 'Q'], 'reference': ['R', 'S'], 'axis': ['T', 'U']}}},
    '3D angle about a fixed axis': {
        'dimension': 3, 'markers': ['P', 'Q'],
        'fixed': {'O': [0.0, 0.0, 0.0], 'X': [1.0, 0.0, 0.0], 'Z': [0.2, 0.1, 1.0]},
        'angles': {'th': {'vector': ['P', 'Q'], 'reference': ['O', 'X'], 'axis': ['O', 'Z']}}},
    '3D angles sharing points': {
        'dimension': 3, 'markers': ['H', 'K', 'A', 'T'],
        'angles': {'knee': {'vector': ['K', 'A'], 'reference': ['H', 'K'], 'axis': ['K', 'T']},
                   'hip': {'vector': ['H', 'K'], 'reference': ['H', 'A'], 'axis': ['H', 'T']},
                   'same': {'vector': ['K', 'A'], 'reference': ['K', 'H'], 'axis': ['A', 'H']}}},
    '3D body with an unmeasured point': {
        'dimension': 3, 'markers': ['M1', 'M2', 'M3', 'M4'], 'fixed': {'O': [0.0, 0.0, 0.0]},
        'points': {'J': {}}, 'links': [['O', 'M1', 1.0]],
        'bodies': {'seg': ['M1', 'M2', 'M3', 'M4', 'J']},
        'angles': {'th': {'vector': ['M1', 'J'], 'reference': ['O', 'M2'],
                          'axis': ['M3', 'M4']}}},
}
IDS = list(MODELS)
ANGLE_IDS = [name for name in MODELS if MODELS[name].get('angles')]
SEEDS = range(4)


def build(name):
    model = model_from_dict(MODELS[name], name)
    if model.needs_calibration:
        rng = np.random.default_rng(99)
        model = model.with_lengths(rng.uniform(0.5, 2.0, len(model.lengths)))
    return model


def random_state(model, seed):
    """A random configuration (angles up to +/- 3 turns) and velocity."""
    rng = np.random.default_rng(seed)
    n_pc = model.n_points * model.dimension
    q = rng.normal(0.0, 1.0, model.n_coords)
    q[n_pc:] = rng.uniform(-6 * np.pi, 6 * np.pi, model.n_angles)
    qd = rng.normal(0.0, 1.0, model.n_coords)
    return q, qd


def fd_jacobian(cons, q, h=1e-6):
    cols = []
    for i in range(len(q)):
        e = np.zeros_like(q)
        e[i] = h
        cols.append((cons.phi(q + e) - cons.phi(q - e)) / (2.0 * h))
    return np.column_stack(cols)


def scale(x):
    return max(1.0, float(np.abs(x).max(initial=0.0)))


@pytest.fixture(params=IDS)
def model(request):
    return build(request.param)


@pytest.mark.parametrize('seed', SEEDS)
def test_jacobian_against_finite_differences(model, seed):
    q, _ = random_state(model, seed)
    cons = model.constraints
    phi, J = cons.evaluate(q)
    assert phi.shape == (cons.n_constraints,)
    assert J.shape == (cons.n_constraints, model.n_coords)
    np.testing.assert_array_equal(cons.phi(q), phi)
    np.testing.assert_array_equal(cons.jacobian(q), J)
    Jfd = fd_jacobian(cons, q)
    np.testing.assert_allclose(J, Jfd, rtol=1e-6, atol=1e-7 * scale(J))


@pytest.mark.parametrize('seed', SEEDS)
def test_convective_against_derivative_of_jacobian(model, seed):
    q, qd = random_state(model, seed)
    cons = model.constraints
    h = 1e-6
    fd = (cons.jacobian(q + h * qd) @ qd - cons.jacobian(q - h * qd) @ qd) / (2.0 * h)
    conv = cons.convective(q, qd)
    assert conv.shape == (cons.n_constraints,)
    np.testing.assert_allclose(conv, fd, rtol=1e-6, atol=1e-7 * scale(fd))


@pytest.mark.parametrize('seed', SEEDS)
def test_convective_against_second_derivative_of_phi(model, seed):
    q, qd = random_state(model, seed)
    cons = model.constraints
    s = 1e-3
    f = {k: cons.phi(q + k * s * qd) for k in (-2, -1, 0, 1, 2)}
    d2 = (-f[2] + 16.0 * f[1] - 30.0 * f[0] + 16.0 * f[-1] - f[-2]) / (12.0 * s * s)
    np.testing.assert_allclose(cons.convective(q, qd), d2, rtol=1e-6, atol=1e-7 * scale(d2))


def test_convective_is_quadratic_in_velocity(model):
    q, qd = random_state(model, 0)
    cons = model.constraints
    np.testing.assert_allclose(cons.convective(q, 3.0 * qd), 9.0 * cons.convective(q, qd),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(cons.convective(q, np.zeros_like(qd)), 0.0)


# -- closed-form values -------------------------------------------------------------------
def positions(model, q):
    """Name -> 3D position, read from q by coordinate name (fixed points from the model)."""
    names = model.coordinate_names
    pos = {}
    for p in model.point_names:
        pos[p] = np.array([q[names.index(f'{p}.{c}')] if f'{p}.{c}' in names else 0.0
                           for c in 'xyz'])
    for p, xyz in zip(model.fixed_names, model.fixed):
        pos[p] = np.array(xyz)
    return pos


def analytic_angles(model, q):
    """
    Angle of each angle coordinate from its points, with its magnitude |r_perp||u_perp|.

    2D: atan2 of (r x u).z and r.u (r = e_x without reference); 3D: the signed angle from
    r to u about the axis, after projecting both onto the plane normal to the axis.
    """
    pos = positions(model, q)
    spec = MODELS[model.source].get('angles', {})
    values, sizes = [], []
    for name in model.angle_names:
        rule = spec[name]
        u = pos[rule['vector'][1]] - pos[rule['vector'][0]]
        if 'reference' in rule:
            r = pos[rule['reference'][1]] - pos[rule['reference'][0]]
        else:
            r = np.array([1.0, 0.0, 0.0])
        if model.dimension == 2:
            values.append(np.arctan2(r[0] * u[1] - r[1] * u[0], r[0] * u[0] + r[1] * u[1]))
            sizes.append(np.hypot(*r[:2]) * np.hypot(*u[:2]))
        else:
            axis = pos[rule['axis'][1]] - pos[rule['axis'][0]]
            n = axis / np.linalg.norm(axis)
            rp, up = r - (r @ n) * n, u - (u @ n) * n
            values.append(np.arctan2(n @ np.cross(rp, up), rp @ up))
            sizes.append(np.linalg.norm(rp) * np.linalg.norm(up))
    return np.array(values), np.array(sizes)


@pytest.mark.parametrize('seed', SEEDS)
def test_phi_values_closed_form(model, seed):
    q, _ = random_state(model, seed)
    pos = positions(model, q)
    names = model.point_names + model.fixed_names
    dist = [np.sum((pos[names[a]] - pos[names[b]]) ** 2) - L ** 2
            for (a, b), L in zip(model.pairs, model.lengths)]
    phi_angle, size = analytic_angles(model, q)
    theta = q[model.angle_index]
    expected = np.concatenate([dist, size * np.sin(phi_angle - theta)])
    np.testing.assert_allclose(model.constraints.phi(q), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('seed', SEEDS)
@pytest.mark.parametrize('name', ANGLE_IDS)
def test_angle_values_and_the_angle_equation(name, seed):
    model = build(name)
    q, _ = random_state(model, seed)
    cons = model.constraints
    expected, size = analytic_angles(model, q)
    np.testing.assert_allclose(cons.angle_values(q), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cons.angle_values(cons.extended(q)), expected, atol=1e-12)
    assert np.all(np.abs(expected) <= np.pi)
    rows = slice(cons.n_dist, None)
    for turns in (-2, 0, 1):
        q_at = q.copy()
        q_at[model.angle_index] = expected + 2.0 * np.pi * turns
        np.testing.assert_allclose(cons.phi(q_at)[rows], 0.0, atol=1e-12 * scale(size))
        for delta in (1e-3, -1e-2, 0.3):
            q_off = q_at.copy()
            q_off[model.angle_index] += delta
            off = cons.phi(q_off)[rows]
            np.testing.assert_allclose(off, -size * np.sin(delta), rtol=1e-9)
            assert np.all(np.abs(off) > 0.5 * abs(delta) * size)


def test_angle_values_nan_where_a_point_is_missing():
    model = build('3D angles sharing points')
    q, _ = random_state(model, 0)
    q[model.coordinate_names.index('T.y')] = np.nan     # T is the axis of knee and hip only
    values = model.constraints.angle_values(q)
    assert np.isnan(values[:2]).all() and np.isfinite(values[2])
    out = np.empty(model.n_angles)
    _kernels.angle_values(q, *angle_args(model), out)
    np.testing.assert_array_equal(np.isnan(out), np.isnan(values))
    np.testing.assert_allclose(out[2], values[2], atol=1e-13)


# -- numba kernels against the NumPy reference --------------------------------------------
def kernel_args(model):
    """(dim, n_points, pairs, L^2, angle points, constants) built from the model alone."""
    cons = model.constraints
    pseudo = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])   # origin, e_x, e_z
    const = np.concatenate([np.array(model.fixed).reshape(-1, 3), pseudo])
    return (model.dimension, model.n_points, np.array(model.pairs),
            np.array(model.lengths) ** 2, np.array(cons.angle_points), const)


def angle_args(model):
    dim, n_pts, _, _, angp, const = kernel_args(model)
    return dim, n_pts, angp, const


def test_projector_kernel_arguments(model):
    ours = kernel_args(model)
    theirs = Projector(model)._kargs
    assert ours[:2] == theirs[:2]
    for a, b in zip(ours[2:], theirs[2:]):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize('seed', SEEDS)
def test_kernels_equal_numpy_reference(model, seed):
    q, qd = random_state(model, seed)
    cons = model.constraints
    dim, n_pts, pairs, L2, angp, const = kernel_args(model)
    m, n = cons.n_constraints, model.n_coords
    phi_ref, J_ref = cons.evaluate(q)
    phi = np.full(m, np.nan)
    J = np.full((m, n), np.nan)
    _kernels.evaluate(q, dim, n_pts, pairs, L2, angp, const, phi, J, True)
    np.testing.assert_allclose(phi, phi_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(J, J_ref, rtol=1e-12, atol=1e-12)
    phi_only = np.full(m, np.nan)
    _kernels.evaluate(q, dim, n_pts, pairs, L2, angp, const, phi_only, J, False)
    np.testing.assert_array_equal(phi_only, phi)
    conv = np.full(m, np.nan)
    _kernels.convective(q, qd, dim, n_pts, pairs, angp, const, conv)
    np.testing.assert_allclose(conv, cons.convective(q, qd), rtol=1e-12, atol=1e-12)
    if model.n_angles:
        out = np.full(model.n_angles, np.nan)
        _kernels.angle_values(q, dim, n_pts, angp, const, out)
        np.testing.assert_allclose(out, cons.angle_values(q), rtol=0, atol=1e-12)


def test_kernel_overwrites_a_dirty_jacobian():
    model = build('3D angle about an axis')
    q, _ = random_state(model, 1)
    m, n = model.constraints.n_constraints, model.n_coords
    J = np.full((m, n), 7.0)
    _kernels.evaluate(q, *kernel_args(model)[:6], np.empty(m), J, True)
    np.testing.assert_allclose(J, model.constraints.jacobian(q), rtol=1e-12, atol=1e-12)


def test_with_lengths_keeps_the_angle_pseudo_points():
    model = build('3D angle about a fixed axis')
    cons = model.constraints
    q, qd = random_state(model, 2)
    again = cons.with_lengths(cons.lengths)
    np.testing.assert_array_equal(again.angle_points, cons.angle_points)
    for a, b in zip(again.evaluate(q), cons.evaluate(q)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(again.convective(q, qd), cons.convective(q, qd))
    planar = build('planar relative angle').constraints
    q, _ = random_state(build('planar relative angle'), 2)
    np.testing.assert_array_equal(planar.with_lengths(planar.lengths).phi(q), planar.phi(q))


def test_planar_jacobian_has_no_z_columns():
    model = build('planar angles sharing points')
    assert model.n_coords == 3 * 2 + 3
    q, _ = random_state(model, 3)
    assert model.constraints.jacobian(q).shape == (3, 9)
