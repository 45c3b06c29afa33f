"""
Tests of kc_ros.core.placement: the rules that place joint centres for calibration.

Oracles: Bell's hip centre computed by hand in a pelvis frame of round numbers,
the rigid motion of the markers (every rule must move with them), uniform
scaling (a `scale` offset grows with the markers, a fixed one does not), and
synthetic two-body motion about a known common point for the functional
(SCoRE) centre; every validation message with ``pytest.raises(match=...)``.
"""

from pathlib import Path
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
import yaml

from kc_ros import calibrate, load_model, ModelError
from kc_ros.core.model import model_from_dict, point_table
from kc_ros.core.placement import parse_rule, place, RULE_KEYS

CONFIG = Path(__file__).resolve().parents[2] / 'config'
SRC = 'm.yaml'
BELL = {'origin': ['R.ASIS', 'L.ASIS'], 'x': ['R.ASIS'], 'y': ['V.Sacral'],
        'offset': [0.36, 0.19, 0.30], 'scale': ['R.ASIS', 'L.ASIS']}
PELVIS_NAMES = ('R.ASIS', 'L.ASIS', 'V.Sacral')
# A pelvis of round numbers: inter-ASIS distance PW = 0.26, origin at mid-ASIS,
# e1 = x, e2 = (0, 12, 5) / 13 (V.Sacral made orthogonal to e1), e3 = e1 x e2 = (0, -5, 12) / 13.
PELVIS = np.array([[0.13, 0.0, 0.0], [-0.13, 0.0, 0.0], [0.01, 0.12, 0.05]])
# 0.26 * (0.36 e1 + 0.19 e2 + 0.30 e3), by hand: 0.26 / 13 = 0.02.
RHJC = np.array([0.0936, 0.02 * (0.19 * 12 - 0.30 * 5), 0.02 * (0.19 * 5 + 0.30 * 12)])


def rigid_poses(n, seed):
    """n random proper rotations (n, 3, 3) and translations (n, 3), seeded."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=rng.integers(2 ** 31)).as_matrix()
    return R, rng.uniform(-2.0, 2.0, (n, 3))


def move(points, R, t):
    """points (k, 3) in each pose: (n, k, 3)."""
    return np.einsum('nij,kj->nki', R, points) + t[:, None, :]


def table(names, points):
    """A point table (1, k, 3) or (n, k, 3) and its index, as `place` takes them."""
    P = np.asarray(points, float)
    return (P[None] if P.ndim == 2 else P), {n: i for i, n in enumerate(names)}


def rule_of(spec, names=PELVIS_NAMES, bodies=None):
    return parse_rule(SRC, 'points.J', spec, set(names), bodies or {})


# -- frame {origin, x, y, offset, scale} ----------------------------------------------------
def test_bell_hip_by_hand():
    P, index = table(PELVIS_NAMES, PELVIS)
    out = place(rule_of(BELL), P, index, {}, SRC)
    np.testing.assert_allclose(out[0], RHJC, rtol=0, atol=1e-15)
    left = dict(BELL, offset=[-0.36, 0.19, 0.30])
    mirrored = RHJC * (-1.0, 1.0, 1.0)
    np.testing.assert_allclose(place(rule_of(left), P, index, {}, SRC)[0], mirrored,
                               rtol=0, atol=1e-15)


def test_bell_hip_moves_rigidly_with_the_pelvis():
    R, t = rigid_poses(50, seed=1)
    P, index = table(PELVIS_NAMES, move(PELVIS, R, t))
    out = place(rule_of(BELL), P, index, {}, SRC)
    np.testing.assert_allclose(out, R @ RHJC + t, rtol=0, atol=1e-12)


def test_shipped_gait_model_places_bell_hips():
    """The hips of gait2392_lower.yaml, through point_table, in random poses of the pelvis."""
    model = load_model(CONFIG / 'gait2392_lower.yaml')
    R, t = rigid_poses(20, seed=2)
    markers = np.full((20, model.n_markers, 3), np.nan)
    for name, xyz in zip(PELVIS_NAMES, PELVIS):
        markers[:, model.marker_names.index(name)] = R @ xyz + t
    P = point_table(model, markers)
    right = P[:, model.point_names.index('RHJC')]
    left = P[:, model.point_names.index('LHJC')]
    np.testing.assert_allclose(right, R @ RHJC + t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(left, R @ (RHJC * (-1.0, 1.0, 1.0)) + t, rtol=0, atol=1e-12)
    # knees and ankles need the static trial's calibration markers: unknown here
    assert np.isnan(P[:, model.point_names.index('RKJC')]).all()


def test_frame_axes_follow_the_definition():
    """Unit offsets along each axis give e1, e2, e3 of a random pose."""
    R, t = rigid_poses(10, seed=3)
    P, index = table(PELVIS_NAMES, move(PELVIS, R, t))
    E = np.eye(3)
    expected = [E[0], np.array([0.0, 12.0, 5.0]) / 13.0, np.array([0.0, -5.0, 12.0]) / 13.0]
    for axis, e in zip(E, expected):
        spec = dict(BELL, offset=axis.tolist())
        del spec['scale']
        out = place(rule_of(spec), P, index, {}, SRC)
        o = 0.5 * (P[:, 0] + P[:, 1])
        np.testing.assert_allclose(out - o, R @ e, rtol=0, atol=1e-14)


def test_scale_multiplies_the_offset_by_the_distance():
    R, t = rigid_poses(10, seed=4)
    P, index = table(PELVIS_NAMES, move(PELVIS, R, t))
    fixed = dict(BELL)
    del fixed['scale']
    o = 0.5 * (P[:, 0] + P[:, 1])
    metres = place(rule_of(fixed), P, index, {}, SRC) - o
    np.testing.assert_allclose(np.linalg.norm(metres, axis=1), np.linalg.norm(BELL['offset']),
                               rtol=1e-14)
    for pair in (['R.ASIS', 'L.ASIS'], ['L.ASIS', 'V.Sacral']):
        s = np.linalg.norm(P[:, index[pair[0]]] - P[:, index[pair[1]]], axis=1)[:, None]
        scaled = place(rule_of(dict(BELL, scale=pair)), P, index, {}, SRC) - o
        np.testing.assert_allclose(scaled, s * metres, rtol=0, atol=1e-14)
    # markers scaled by k about the origin: a scaled offset scales with them, a fixed one does not
    k = 1.7
    Pk = o[:, None] + k * (P - o[:, None])
    ok = place(rule_of(BELL), Pk, index, {}, SRC)
    np.testing.assert_allclose(ok - o, k * (place(rule_of(BELL), P, index, {}, SRC) - o),
                               rtol=0, atol=1e-14)
    np.testing.assert_allclose(place(rule_of(fixed), Pk, index, {}, SRC) - o, metres,
                               rtol=0, atol=1e-14)


def test_frame_entries_are_averaged():
    """Lists in origin and x act as their centroids: the same as naming the midpoints."""
    names = ('a', 'b', 'c', 'd', 'ab', 'bc')
    local = np.array([[0.1, 0.0, 0.0], [0.3, 0.02, 0.0], [-0.2, 0.1, 0.3], [0.0, 0.25, -0.1]])
    local = np.concatenate([local, [0.5 * (local[0] + local[1]), 0.5 * (local[1] + local[2])]])
    R, t = rigid_poses(10, seed=5)
    P, index = table(names, move(local, R, t))
    lists = {'origin': ['a', 'b'], 'x': ['b', 'c'], 'y': ['d'], 'offset': [0.05, -0.02, 0.1]}
    mids = dict(lists, origin=['ab'], x=['bc'])
    np.testing.assert_allclose(place(rule_of(lists, names), P, index, {}, SRC),
                               place(rule_of(mids, names), P, index, {}, SRC),
                               rtol=0, atol=1e-15)


# -- mean and between -----------------------------------------------------------------------
def test_mean_and_between_move_rigidly():
    names = ('a', 'b', 'c')
    local = np.array([[0.1, 0.2, 0.0], [-0.3, 0.05, 0.1], [0.0, -0.1, 0.4]])
    R, t = rigid_poses(30, seed=6)
    P, index = table(names, move(local, R, t))
    out = place(rule_of({'mean': ['a', 'b', 'c']}, names), P, index, {}, SRC)
    np.testing.assert_allclose(out, R @ local.mean(axis=0) + t, rtol=0, atol=1e-14)
    one = place(rule_of({'mean': 'c'}, names), P, index, {}, SRC)
    np.testing.assert_array_equal(one, P[:, 2])
    for at in (0.0, 0.25, 0.5, 1.0, 1.5):
        spec = {'between': ['a', 'b'], 'at': at}
        out = place(rule_of(spec, names), P, index, {}, SRC)
        np.testing.assert_allclose(out, R @ (local[0] + at * (local[1] - local[0])) + t,
                                   rtol=0, atol=1e-14)
    assert rule_of({'between': ['a', 'b']}, names) == ('between', 'a', 'b', 0.5)


def test_missing_marker_leaves_the_point_unknown():
    P, index = table(PELVIS_NAMES, np.stack([PELVIS, PELVIS]))
    P[1, 2] = np.nan
    for spec in (BELL, {'mean': list(PELVIS_NAMES)}, {'between': ['L.ASIS', 'V.Sacral']}):
        out = place(rule_of(spec), P, index, {}, SRC)
        assert np.isfinite(out[0]).all() and np.isnan(out[1]).all()


# -- joint {SCoRE} --------------------------------------------------------------------------
TETRA = 0.06 / np.sqrt(3.0) * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
JOINT_NAMES = ('A0', 'A1', 'A2', 'A3', 'B0', 'B1', 'B2', 'B3')
JOINT_BODIES = {'thigh': list(JOINT_NAMES[:4]), 'shank': list(JOINT_NAMES[4:])}


def two_body_motion(n=100, seed=0, relative=0.5, noise=0.0):
    """
    Two 4-marker clusters turning about a common point in random 3D rotations.

    Returns the markers (n, 8, 3), the centre (n, 3), the rotations of A (n, 3, 3) and the
    local marker offsets of A and B from the centre.
    """
    rng = np.random.default_rng(seed)
    turn = Rotation.random(random_state=rng.integers(2 ** 31)).as_matrix()
    la = TETRA @ turn.T + (0.02, 0.03, 0.2)          # the clusters 0.2 m from the joint
    lb = TETRA + (-0.03, 0.01, -0.2)
    RA = Rotation.from_rotvec(rng.normal(0.0, 0.4, (n, 3)))
    RB = RA * Rotation.from_rotvec(rng.normal(0.0, relative, (n, 3)))
    centre = rng.uniform(-1.0, 1.0, (n, 3))
    X = np.concatenate([move(la, RA.as_matrix(), centre), move(lb, RB.as_matrix(), centre)],
                       axis=1)
    return X + noise * rng.standard_normal(X.shape), centre, RA.as_matrix(), la, lb


def joint_centre(X):
    P, index = table(JOINT_NAMES, X)
    rule = rule_of({'joint': ['thigh', 'shank']}, JOINT_NAMES, JOINT_BODIES)
    assert rule == ('joint', 'thigh', 'shank')
    return place(rule, P, index, JOINT_BODIES, SRC)


def test_functional_centre_is_exact_without_noise():
    X, centre, _, _, _ = two_body_motion(seed=10)
    np.testing.assert_allclose(joint_centre(X), centre, rtol=0, atol=1e-9)


@pytest.mark.parametrize('seed', [11, 12, 13])
def test_functional_centre_with_half_a_millimetre_of_noise(seed):
    X, centre, RA, _, _ = two_body_motion(seed=seed, noise=0.0005)
    out = joint_centre(X)
    err = np.linalg.norm(out - centre, axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.002
    # the centre found in the thigh's frame (the per-frame scatter is the clusters' pose noise)
    local = np.einsum('nji,nj->ni', RA, out - centre).mean(axis=0)
    assert np.linalg.norm(local) < 0.001


def test_functional_centre_uses_one_body_when_the_other_is_hidden():
    X, centre, _, _, _ = two_body_motion(seed=14)
    X[20:25, 5:7] = np.nan                       # two of the shank's markers: 2 left
    X[30:33, 0:2] = np.nan                       # two of the thigh's
    X[40, :] = np.nan                            # nothing
    out = joint_centre(X)
    ok = np.ones(len(X), bool)
    ok[40] = False
    np.testing.assert_allclose(out[ok], centre[ok], rtol=0, atol=1e-9)
    assert np.isnan(out[40]).all()


def test_pure_translation_does_not_move_the_joint_enough():
    X, _, _, la, lb = two_body_motion(seed=15)
    shift = np.random.default_rng(15).uniform(-1.0, 1.0, (100, 1, 3))
    still = np.concatenate([la, lb])[None] + shift
    with pytest.raises(ModelError, match=re.escape(
            f'{SRC}: joint centre thigh-shank: the calibration frames do not move that joint '
            f'enough to locate its centre')):
        joint_centre(still)


def test_a_hinge_does_not_locate_a_centre_either():
    """Rotation about one fixed axis leaves the centre free along that axis."""
    rng = np.random.default_rng(16)
    X, centre, RA, la, lb = two_body_motion(seed=16)
    RB = RA @ Rotation.from_rotvec(np.outer(rng.uniform(-1.0, 1.0, 100), [1, 0, 0])).as_matrix()
    X[:, 4:] = np.einsum('nij,kj->nki', RB, lb) + centre[:, None]
    with pytest.raises(ModelError, match='do not move that joint enough'):
        joint_centre(X)


def test_functional_centre_needs_seen_bodies_and_enough_frames():
    X, _, _, _, _ = two_body_motion(n=30, seed=17)
    hidden = X.copy()
    hidden[np.arange(30), 4 + np.arange(30) % 4] = np.nan     # the shank never fully seen
    with pytest.raises(ModelError, match=re.escape(
            f'{SRC}: joint centre thigh-shank: a body is never fully seen in the '
            f'calibration frames')):
        joint_centre(hidden)
    few = X.copy()
    few[9:, 0:2] = np.nan
    with pytest.raises(ModelError, match=re.escape(
            f'{SRC}: joint centre thigh-shank: needs >= 10 frames with both bodies seen, got 9')):
        joint_centre(few)


def test_calibrating_a_functional_centre_gives_the_true_distances():
    data = {'name': 'knee', 'dimension': 3, 'markers': list(JOINT_NAMES),
            'points': {'J': {'joint': ['thigh', 'shank']}},
            'bodies': {'thigh': list(JOINT_NAMES[:4]) + ['J'],
                       'shank': list(JOINT_NAMES[4:]) + ['J']}}
    model = model_from_dict(data, '<knee>')
    X, centre, _, la, lb = two_body_motion(seed=18)
    calibrated, spread = calibrate(model, X)
    names = model.point_names
    local = dict(zip(names, np.concatenate([la, lb, np.zeros((1, 3))])))
    checked = 0
    for (a, b), length, body in zip(model.pairs, calibrated.lengths, model.pair_sources):
        if 'J' in (names[a], names[b]):
            assert np.isclose(length, np.linalg.norm(local[names[a]] - local[names[b]]),
                              rtol=0, atol=1e-9)
            checked += 1
    assert checked == 8
    assert spread.max() < 1e-9


# -- parse_rule: every validation message -----------------------------------------------------
KNOWN = ('a', 'b', 'c')
BODIES = {'thigh': ['a', 'b'], 'shank': ['b', 'c']}
FRAME = {'origin': ['a'], 'x': ['b'], 'y': ['c'], 'offset': [0.1, 0.2, 0.3]}
BAD_RULES = [
    (dict(FRAME, colour=1), 'points.J.colour',
     re.escape(f'unknown key (valid: {", ".join(RULE_KEYS)})')),
    ({'between': ['a', 'b'], 'Mean': ['a']}, 'points.J.Mean', 'unknown key'),
    ({'between': ['a', 'k']}, 'points.J.between',
     re.escape("unknown point 'k' (rules may name markers, fixed points, calibration_markers "
               'and earlier points)')),
    ({'between': ['a']}, 'points.J.between',
     re.escape("must be a list of at least 2 point name(s), got ['a']")),
    ({'between': ['a', 'b', 'c']}, 'points.J.between', 'must name exactly two points'),
    ({'between': ['a', 3]}, 'points.J.between',
     re.escape("must be a list of at least 2 point name(s), got ['a', 3]")),
    ({'between': ['a', 'b'], 'at': 'half'}, 'points.J.at', "must be a number, got 'half'"),
    ({'between': ['a', 'b'], 'at': True}, 'points.J.at', 'must be a number, got True'),
    ({'between': ['a', 'b'], 'at': float('nan')}, 'points.J.at', 'must be a number, got nan'),
    ({'at': 0.5}, 'points.J.at', 'needs `between`'),
    ({'mean': ['a', 'k']}, 'points.J.mean', "unknown point 'k'"),
    ({'mean': []}, 'points.J.mean', re.escape('must be a list of at least 1 point name(s)')),
    ({'mean': {'a': 1}}, 'points.J.mean', '.*' + re.escape("got {'a': 1}")),
    ({k: v for k, v in FRAME.items() if k != 'x'}, 'points.J.x', 'is required with `origin`'),
    ({k: v for k, v in FRAME.items() if k != 'y'}, 'points.J.y', 'is required with `origin`'),
    ({k: v for k, v in FRAME.items() if k != 'offset'}, 'points.J.offset',
     'is required with `origin`'),
    (dict(FRAME, origin=['k']), 'points.J.origin', "unknown point 'k'"),
    (dict(FRAME, x=['a', 'k']), 'points.J.x', "unknown point 'k'"),
    (dict(FRAME, y='k'), 'points.J.y', "unknown point 'k'"),
    (dict(FRAME, y=[]), 'points.J.y', re.escape('must be a list of at least 1 point name(s)')),
    (dict(FRAME, offset=[0.1, 0.2]), 'points.J.offset',
     re.escape('must be a list of 3 numbers, got [0.1, 0.2]')),
    (dict(FRAME, offset=[0.1, 0.2, 0.3, 0.4]), 'points.J.offset',
     'must be a list of 3 numbers'),
    (dict(FRAME, offset=[0.1, 'up', 0.3]), 'points.J.offset',
     re.escape("must be a list of 3 numbers, got [0.1, 'up', 0.3]")),
    (dict(FRAME, offset=[0.1, True, 0.3]), 'points.J.offset', 'must be a list of 3 numbers'),
    (dict(FRAME, offset=[0.1, float('inf'), 0.3]), 'points.J.offset',
     'must be a list of 3 numbers'),
    (dict(FRAME, offset=0.3), 'points.J.offset', 'must be a list of 3 numbers, got 0.3'),
    (dict(FRAME, scale=['a']), 'points.J.scale',
     re.escape("must be a list of at least 2 point name(s), got ['a']")),
    (dict(FRAME, scale=['a', 'k']), 'points.J.scale', "unknown point 'k'"),
    ({'joint': ['thigh', 'hip']}, 'points.J.joint',
     re.escape("'hip' is not a body (bodies: thigh, shank)")),
    ({'joint': ['thigh', 'thigh']}, 'points.J.joint',
     re.escape("must name two different bodies, got ['thigh', 'thigh']")),
    ({'joint': ['thigh']}, 'points.J.joint', 'must name two different bodies'),
    ({'joint': ['thigh', 'shank', 'foot']}, 'points.J.joint', 'must name two different bodies'),
    ({'joint': 'thigh'}, 'points.J.joint', "must name two different bodies, got 'thigh'"),
    ({'x': ['a']}, 'points.J', 'a rule needs one of between, mean, origin, joint'),
    ({'offset': [0.0, 0.0, 0.0], 'scale': ['a', 'b']}, 'points.J', 'a rule needs one of'),
]


@pytest.mark.parametrize('spec, key, problem', BAD_RULES,
                         ids=[f'{n}-{key}' for n, (_, key, _) in enumerate(BAD_RULES)])
def test_bad_rule_refused(spec, key, problem):
    with pytest.raises(ModelError, match=re.escape(f'{SRC}: {key}: ') + problem):
        parse_rule(SRC, 'points.J', spec, set(KNOWN), BODIES)


def test_joint_in_a_model_without_bodies():
    with pytest.raises(ModelError, match=re.escape(
            f"{SRC}: points.J.joint: 'thigh' is not a body (bodies: none)")):
        parse_rule(SRC, 'points.J', {'joint': ['thigh', 'shank']}, set(KNOWN), {})


def test_empty_rule_is_no_rule():
    assert parse_rule(SRC, 'points.J', {}, set(KNOWN), BODIES) is None


def test_a_rule_may_name_earlier_points_only(tmp_path):
    data = {'name': 'pair', 'dimension': 3, 'markers': ['a', 'b', 'c', 'd'],
            'points': {'J1': {'mean': ['a', 'b']}, 'J2': {'between': ['J1', 'c']}},
            'bodies': {'seg': ['a', 'b', 'c', 'd', 'J1', 'J2']}}
    model = model_from_dict(data, '<pair>')
    assert model.point_rules['J2'] == ('between', 'J1', 'c', 0.5)
    data['points'] = {'J1': {'between': ['J2', 'c']}, 'J2': {'mean': ['a', 'b']}}
    path = tmp_path / 'pair.yaml'
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ModelError, match=re.escape(
            f"{path}: points.J1.between: unknown point 'J2' (rules may name markers")):
        load_model(path)


def test_joint_rule_names_bodies_of_the_model_file(tmp_path):
    data = yaml.safe_load((CONFIG / 'c3d_sample01_clusters.yaml').read_text())
    data['points']['RKJC'] = {'joint': ['r_thigh', 'r_shin']}
    path = tmp_path / 'clusters.yaml'
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ModelError, match=re.escape(
            f"{path}: points.RKJC.joint: 'r_shin' is not a body (bodies: pelvis, r_thigh, ")):
        load_model(path)


# -- validation gaps found while writing these tests ----------------------------------------
def test_joint_names_must_be_strings():
    with pytest.raises(ModelError, match=re.escape(f'{SRC}: points.J.joint: ')):
        parse_rule(SRC, 'points.J', {'joint': [['thigh'], 'shank']}, set(KNOWN), BODIES)


@pytest.mark.parametrize('spec, stray', [
    ({'mean': ['a', 'b'], 'offset': [0.0, 0.0, 0.1]}, 'offset'),
    ({'between': ['a', 'b'], 'joint': ['thigh', 'shank']}, 'joint'),
    ({'mean': ['a'], 'scale': ['a', 'b']}, 'scale'),
], ids=['offset with mean', 'joint with between', 'scale with mean'])
def test_keys_of_another_rule_refused(spec, stray):
    with pytest.raises(ModelError, match=re.escape(f'{SRC}: points.J.{stray}: ')):
        parse_rule(SRC, 'points.J', spec, set(KNOWN), BODIES)


def test_scale_names_exactly_two_points():
    with pytest.raises(ModelError, match=re.escape(f'{SRC}: points.J.scale: ')):
        parse_rule(SRC, 'points.J', dict(FRAME, scale=['a', 'b', 'c']), set(KNOWN), BODIES)
