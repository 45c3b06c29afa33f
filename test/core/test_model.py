"""Tests of kc_ros.core.model: loading, validation messages, calibration."""

import copy
import dataclasses
from pathlib import Path
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
import yaml

from kc_ros import calibrate, load_model, ModelError, Pipeline
from kc_ros.core.model import model_dict, model_from_dict, point_table, save_model

CONFIG = Path(__file__).resolve().parents[2] / 'config'
FOURBAR = CONFIG / 'fourbar.yaml'


@pytest.fixture
def fourbar_dict():
    return yaml.safe_load(FOURBAR.read_text())


def write(tmp_path, data, name='model.yaml'):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def cluster_dict():
    """A 3D rigid cluster of four markers with a joint centre between M1 and M3."""
    return {
        'name': 'cluster', 'dimension': 3, 'markers': ['M1', 'M2', 'M3', 'M4'],
        'fixed': {'O': [0.0, 0.0, 0.0]},
        'points': {'J': {'between': ['M1', 'M3'], 'at': 0.5}},
        'links': [['O', 'M1', None], ['M1', 'M2', 0.3]],
        'bodies': {'seg': ['M1', 'M2', 'M3', 'M4', 'J']},
        'angles': {}, 'drivers': [], 'weights': {},
    }


# -- the shipped four-bar --------------------------------------------------------------------
def test_fourbar_loads():
    model = load_model(FOURBAR)
    assert model.name == 'fourbar'
    assert model.dimension == 2
    assert model.coordinate_names == ('P1.x', 'P1.y', 'P2.x', 'P2.y', 'crank', 'rocker')
    assert model.marker_names == ('P1', 'P2')
    assert model.point_names == ('P1', 'P2')
    assert model.unmeasured_names == ()
    assert model.fixed_names == ('A', 'B')
    assert model.angle_names == ('crank', 'rocker')
    assert model.driver_names == ('crank',)
    assert (model.n_markers, model.n_points, model.n_angles, model.n_coords) == (2, 2, 2, 6)
    np.testing.assert_array_equal(model.fixed, [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    # points are numbered P1 = 0, P2 = 1, then the fixed A = 2, B = 3
    np.testing.assert_array_equal(model.pairs, [[2, 0], [0, 1], [3, 1]])
    np.testing.assert_array_equal(model.lengths, [2.0, 8.0, 5.0])
    assert model.pair_sources == ('link', 'link', 'link')
    np.testing.assert_array_equal(model.angle_index, [4, 5])
    np.testing.assert_array_equal(model.driver_index, [4])
    np.testing.assert_array_equal(model.weights, np.ones(6))
    assert not model.needs_calibration
    assert model.length_scale == 8.0
    assert model.source == str(FOURBAR)
    assert model.constraints.n_constraints == 5
    assert model.constraints.n_coords == 6


def test_model_is_immutable():
    model = load_model(FOURBAR)
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.dimension = 3
    for arr in (model.lengths, model.pairs, model.fixed, model.weights):
        with pytest.raises(ValueError, match='read-only'):
            arr[0] = 0


def test_dict_and_file_give_the_same_model(fourbar_dict):
    a = load_model(FOURBAR)
    b = load_model(fourbar_dict)
    assert b.source == '<dict>'
    assert load_model(fourbar_dict, source='mine').source == 'mine'
    for f in ('coordinate_names', 'driver_names', 'fixed_names'):
        assert getattr(a, f) == getattr(b, f)
    for f in ('pairs', 'lengths', 'fixed', 'weights'):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


def test_name_defaults_to_file_stem(tmp_path, fourbar_dict):
    del fourbar_dict['name']
    assert load_model(write(tmp_path, fourbar_dict, 'crank_rocker.yaml')).name == 'crank_rocker'


def test_empty_sections_may_be_null(tmp_path, fourbar_dict):
    for key in ('points', 'bodies', 'weights', 'drivers'):
        fourbar_dict[key] = None
    model = load_model(write(tmp_path, fourbar_dict))
    assert model.driver_names == ()
    assert model.coordinate_names[-2:] == ('crank', 'rocker')


def test_weights_per_point_and_angle(fourbar_dict):
    fourbar_dict['weights'] = {'P1': 0.5, 'rocker': 2.0, 'P2': 0}
    model = model_from_dict(fourbar_dict)
    np.testing.assert_array_equal(model.weights, [0.5, 0.5, 0.0, 0.0, 1.0, 2.0])


def test_3d_coordinates_and_unmeasured_points():
    model = model_from_dict(cluster_dict())
    assert model.coordinate_names == tuple(
        f'{p}.{c}' for p in ('M1', 'M2', 'M3', 'M4', 'J') for c in 'xyz')
    assert model.point_names == ('M1', 'M2', 'M3', 'M4', 'J')
    assert model.point_rules == {'J': ('between', 'M1', 'M3', 0.5)}
    assert model.bodies == {'seg': ('M1', 'M2', 'M3', 'M4', 'J')}
    # an unmeasured point is never measured: weight 0
    np.testing.assert_array_equal(model.weights, [1.0] * 12 + [0.0] * 3)
    # links, then the 10 pairs of the body; O is point 5
    assert len(model.pairs) == 2 + 10
    np.testing.assert_array_equal(model.pairs[:2], [[5, 0], [0, 1]])
    assert model.pair_sources == ('link', 'link') + ('seg',) * 10
    assert np.isnan(model.lengths[0]) and model.lengths[1] == 0.3
    assert np.isnan(model.lengths[2:]).all()
    assert model.needs_calibration
    # known lengths only, before calibration
    assert model.length_scale == 0.3


# -- refusals: every message names the file, the key and the problem --------------------------
def _set(path, value):
    def change(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return change


def _delete(key):
    def change(d):
        del d[key]
    return change


def _three_d(angle):
    def change(d):
        d.update(dimension=3, fixed={'A': [0.0, 0.0, 0.0], 'B': [10.0, 0.0, 0.0]})
        d['angles'] = {'crank': angle}
    return change


def _free_point(n_links):
    def change(d):
        d['points'] = {'J': {}}
        d['links'] += [['P1', 'J', 1.0], ['P2', 'J', 1.0]][:n_links]
    return change


BAD_MODELS = [
    # (id, change of the four-bar dictionary, key, problem)
    ('unknown top key', _set(['colour'], 'red'), 'colour', 'unknown key'),
    ('dimension 4', _set(['dimension'], 4), 'dimension', 'must be 2 or 3, got 4'),
    ('dimension 1', _set(['dimension'], 1), 'dimension', 'must be 2 or 3, got 1'),
    ('dimension missing', _delete('dimension'), 'dimension', 'must be 2 or 3, got None'),
    ('dimension bool', _set(['dimension'], True), 'dimension', 'must be 2 or 3, got True'),
    ('dimension text', _set(['dimension'], 'two'), 'dimension', "must be 2 or 3, got 'two'"),
    ('name not text', _set(['name'], 5), 'name', 'must be a non-empty string, got 5'),
    ('empty markers', _set(['markers'], []), 'markers', 'must not be empty'),
    ('no markers', _delete('markers'), 'markers', 'must be a list of names, got None'),
    ('markers not a list', _set(['markers'], 'P1'), 'markers', 'must be a list of names'),
    ('duplicate markers', _set(['markers'], ['P1', 'P2', 'P1']), 'markers',
     r"duplicate names \['P1'\]"),
    ('fixed not a mapping', _set(['fixed'], [[0, 0]]), 'fixed', 'must be a mapping, got list'),
    ('fixed with 3 coordinates in 2D', _set(['fixed', 'A'], [0.0, 0.0, 0.0]), 'fixed.A',
     r'must be a list of 2 coordinates \(dimension 2\)'),
    ('fixed with 1 coordinate', _set(['fixed', 'B'], [10.0]), 'fixed.B',
     'must be a list of 2 coordinates'),
    ('fixed not numeric', _set(['fixed', 'A'], ['x', 0.0]), 'fixed.A',
     "must be a finite number, got 'x'"),
    ('unknown point in link', _set(['links', 1], ['P1', 'Q', 8.0]), 'links[1]',
     "unknown point 'Q'"),
    ('unknown point in body', _set(['bodies'], {'arm': ['P1', 'Q']}), 'bodies.arm',
     "unknown point 'Q'"),
    ('unknown point in angle vector', _set(['angles', 'crank', 'vector'], ['A', 'Q']),
     'angles.crank.vector', "unknown point 'Q'"),
    ('unknown point in angle reference',
     _set(['angles', 'rocker'], {'vector': ['B', 'P2'], 'reference': ['Q', 'P1']}),
     'angles.rocker.reference', "unknown point 'Q'"),
    ('link to itself', _set(['links', 0], ['P1', 'P1', 2.0]), 'links[0]',
     "links 'P1' to itself"),
    ('negative length', _set(['links', 2], ['B', 'P2', -5.0]), 'links[2]',
     'length must be positive, got -5.0'),
    ('zero length', _set(['links', 2], ['B', 'P2', 0]), 'links[2]',
     'length must be positive, got 0.0'),
    ('non-numeric length', _set(['links', 1], ['P1', 'P2', 'long']), 'links[1]',
     "must be a finite number, got 'long'"),
    ('infinite length', _set(['links', 1], ['P1', 'P2', float('inf')]), 'links[1]',
     'must be a finite number, got inf'),
    ('link of four items', _set(['links', 1], ['P1', 'P2', 8.0, 1.0]), 'links[1]',
     r'must be \[a, b, length\]'),
    ('links not a list', _set(['links'], {'a': 1}), 'links', 'must be a list'),
    ('link between fixed points', _set(['links', 1], ['A', 'B', 10.0]), 'links[1]',
     'links two fixed points'),
    ('marker named like a fixed point', _set(['markers'], ['P1', 'A']),
     'markers/fixed/points/angles', r"names must be unique .*repeated: \['A'\]"),
    ('angle named like a marker', _set(['angles', 'P2'], {'vector': ['A', 'P1']}),
     'markers/fixed/points/angles', r"names must be unique .*repeated: \['P2'\]"),
    ('point named like a marker', _set(['points'], {'P1': {}}),
     'markers/fixed/points/angles', r"names must be unique .*repeated: \['P1'\]"),
    ('unmeasured point tied to one point', _free_point(1), 'points.J',
     r'is left free by the constraints: it is tied by distances to 1 point\(s\), '
     'a 2D point needs at least 2'),
    ('unmeasured point tied to nothing', _free_point(0), 'points.J',
     r'is left free by the constraints: it is tied by distances to 0 point\(s\)'),
    ('body of one point', _set(['bodies'], {'arm': ['P1']}), 'bodies.arm',
     'a body needs at least two points'),
    ('angle axis in 2D', _set(['angles', 'crank', 'axis'], ['A', 'B']), 'angles.crank.axis',
     r'is only for 3D models \(planar angles are about z\)'),
    ('angle without vector', _set(['angles', 'crank'], {'reference': ['A', 'B']}),
     'angles.crank.vector', r'is required: \[from, to\]'),
    ('angle vector of one point', _set(['angles', 'crank', 'vector'], ['P1', 'P1']),
     'angles.crank.vector', r"duplicate names \['P1'\]"),
    ('angle vector of three points', _set(['angles', 'crank', 'vector'], ['A', 'P1', 'P2']),
     'angles.crank.vector', 'must name two different points'),
    ('angle between fixed points', _set(['angles', 'crank', 'vector'], ['A', 'B']),
     'angles.crank.vector', 'joins two fixed points'),
    ('angle not a mapping', _set(['angles', 'crank'], ['A', 'P1']), 'angles.crank',
     'must be a mapping, got list'),
    ('unknown key in angle', _set(['angles', 'crank', 'colour'], 'red'),
     'angles.crank.colour', 'unknown key'),
    ('3D angle without axis', _three_d({'vector': ['A', 'P1'], 'reference': ['A', 'B']}),
     'angles.crank.axis', r'is required in 3D: \[from, to\]'),
    ('3D angle without reference', _three_d({'vector': ['A', 'P1'], 'axis': ['A', 'B']}),
     'angles.crank.reference', 'is required in 3D'),
    ('driver not an angle', _set(['drivers'], ['P1']), 'drivers', "'P1' is not an angle"),
    ('negative weight', _set(['weights'], {'P1': -1.0}), 'weights.P1',
     'must be >= 0, got -1.0'),
    ('non-numeric weight', _set(['weights'], {'P1': 'high'}), 'weights.P1',
     "must be a finite number, got 'high'"),
    ('weight of unknown name', _set(['weights'], {'Q': 1.0}), 'weights.Q',
     'not a marker, unmeasured point or angle of this model'),
    ('weight of a fixed point', _set(['weights'], {'A': 1.0}), 'weights.A',
     'not a marker, unmeasured point or angle'),
]


@pytest.mark.parametrize('change, key, problem', [c[1:] for c in BAD_MODELS],
                         ids=[c[0] for c in BAD_MODELS])
def test_bad_model_refused(tmp_path, fourbar_dict, change, key, problem):
    change(fourbar_dict)
    path = write(tmp_path, fourbar_dict)
    with pytest.raises(ModelError, match=re.escape(f'{path}: {key}: ') + problem):
        load_model(path)


POINT_RULES = [
    ({'between': ['P1', 'P2'], 'colour': 1}, 'points.J.colour', 'unknown key'),
    ({'at': 0.5}, 'points.J.at', 'needs `between`'),
    ({'between': ['P1', 'K']}, 'points.J.between',
     r"unknown point 'K' \(rules may name markers, fixed points"),
    ({'between': ['P1', 'P2', 'A']}, 'points.J.between', 'must name exactly two points'),
    ({'between': ['P1', 'P2'], 'at': 'half'}, 'points.J.at', "must be a number, got 'half'"),
    ({'mean': ['P1', 'K']}, 'points.J.mean', "unknown point 'K'"),
    ({'mean': []}, 'points.J.mean', r'must be a list of at least 1 point name\(s\), got \[\]'),
    ([1, 2], 'points.J', 'must be a mapping, got list'),
]


@pytest.mark.parametrize('rule, key, problem', POINT_RULES)
def test_bad_point_rule_refused(tmp_path, fourbar_dict, rule, key, problem):
    fourbar_dict['points'] = {'J': rule}
    fourbar_dict['links'] += [['P1', 'J', 1.0], ['P2', 'J', 1.0]]
    path = write(tmp_path, fourbar_dict)
    with pytest.raises(ModelError, match=re.escape(f'{path}: {key}: ') + problem):
        load_model(path)


def test_fixed_point_dimension_in_3d(tmp_path):
    data = cluster_dict()
    data['fixed'] = {'O': [0.0, 0.0]}
    path = write(tmp_path, data)
    with pytest.raises(ModelError, match=re.escape(f'{path}: fixed.O: ')
                       + r'must be a list of 3 coordinates \(dimension 3\)'):
        load_model(path)


def test_unmeasured_point_in_3d_needs_three_distances(tmp_path):
    data = cluster_dict()
    data['bodies'] = {}
    data['links'] += [['M1', 'J', 0.2], ['M2', 'J', 0.2]]
    path = write(tmp_path, data)
    with pytest.raises(ModelError, match=re.escape(f'{path}: points.J: ')
                       + r'is left free by the constraints: it is tied by distances to '
                       r'2 point\(s\), a 3D point needs at least 3'):
        load_model(path)
    data['links'].append(['M3', 'J', 0.2])
    assert load_model(write(tmp_path, data)).unmeasured_names == ('J',)


def test_not_a_mapping(tmp_path):
    path = write(tmp_path, '- P1\n- P2\n')
    with pytest.raises(ModelError,
                       match=re.escape(f'{path}: a model file must be a mapping at top level')):
        load_model(path)
    with pytest.raises(ModelError, match='^<dict>: a model file must be a mapping'):
        model_from_dict(['P1'])


def test_unreadable_file(tmp_path):
    missing = tmp_path / 'missing.yaml'
    with pytest.raises(ModelError, match=re.escape(f'{missing}: cannot read model file')):
        load_model(missing)
    with pytest.raises(ModelError, match=re.escape(f'{tmp_path}: cannot read model file')):
        load_model(tmp_path)


def test_invalid_yaml(tmp_path):
    path = write(tmp_path, 'name: x\nmarkers: [P1, P2\n')
    with pytest.raises(ModelError, match=re.escape(f'{path}: not valid YAML')):
        load_model(path)


def test_dict_errors_name_the_source(fourbar_dict):
    fourbar_dict['links'][0] = ['A', 'P1', -2.0]
    with pytest.raises(ModelError, match=re.escape('<dict>: links[0]: length must be positive')):
        model_from_dict(fourbar_dict)
    with pytest.raises(ModelError, match=re.escape('arm.yaml: links[0]: length must be')):
        load_model(fourbar_dict, source='arm.yaml')


def test_float_dimension_is_refused_or_accepted(fourbar_dict):
    fourbar_dict['dimension'] = 2.0
    try:
        model = model_from_dict(fourbar_dict)
    except ModelError as exc:
        assert 'dimension' in str(exc)
    else:
        assert model.coordinate_names[:2] == ('P1.x', 'P1.y')


# -- calibration ------------------------------------------------------------------------------
LOCAL = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.1, 0.25, 0.0], [0.05, 0.1, 0.2]])


def rigid_frames(rng, n_frames, sigma=0.0):
    """Markers of a rigid cluster moving in space (the origin O at its own distance)."""
    rot = Rotation.random(n_frames, random_state=rng)
    shift = np.array([1.0, 0.5, 0.2]) + 0.01 * rng.standard_normal((n_frames, 3))
    markers = np.einsum('fij,mj->fmi', rot.as_matrix(), LOCAL) + shift[:, None, :]
    return markers + sigma * rng.standard_normal(markers.shape)


def expected_distances(model, markers):
    """Per-frame distances of every pair, computed independently of the model code."""
    names = ['M1', 'M2', 'M3', 'M4']
    pos = {n: markers[:, i] for i, n in enumerate(names)}
    pos['J'] = 0.5 * (pos['M1'] + pos['M3'])
    pos['O'] = np.zeros_like(pos['M1'])
    all_names = model.point_names + model.fixed_names
    return np.column_stack([np.linalg.norm(pos[all_names[a]] - pos[all_names[b]], axis=1)
                            for a, b in model.pairs])


def assert_shape_distances(calibrated, body):
    """
    A body's calibrated distances are those of its calibrated (rigid) shape.

    Except a pair that is also a link of known length: it keeps the link's length (one
    pair, one length; the model file would be refused otherwise).
    """
    names = calibrated.point_names + calibrated.fixed_names
    members = list(calibrated.bodies[body])
    shape = calibrated.shapes[body]
    linked = {frozenset(p): L for p, L, src in zip(calibrated.pairs.tolist(),
                                                   calibrated.lengths,
                                                   calibrated.pair_sources) if src == 'link'}
    checked = 0
    for k, (a, b) in enumerate(calibrated.pairs.tolist()):
        if calibrated.pair_sources[k] != body:
            continue
        if frozenset((a, b)) in linked:
            assert calibrated.lengths[k] == linked[frozenset((a, b))]
            continue
        i, j = members.index(names[a]), members.index(names[b])
        assert calibrated.lengths[k] == pytest.approx(np.linalg.norm(shape[i] - shape[j]),
                                                      rel=1e-12)
        checked += 1
    assert checked == len(members) * (len(members) - 1) // 2 - 1


def test_calibrate_rigid_cluster_with_noise():
    rng = np.random.default_rng(7)
    model = model_from_dict(cluster_dict())
    markers = rigid_frames(rng, 200, sigma=1e-3)
    calibrated, spread = calibrate(model, markers)
    d = expected_distances(model, markers)
    open_ = np.isnan(model.lengths)
    body = np.array([s == 'seg' for s in model.pair_sources])
    # the open link is the median of its distance; the body's distances are those of one
    # rigid shape (embeddable in 3D), close to the distance-by-distance medians
    assert calibrated.lengths[0] == pytest.approx(np.median(d[:, 0]), rel=1e-12)
    assert_shape_distances(calibrated, 'seg')
    np.testing.assert_allclose(calibrated.lengths[body], np.median(d, axis=0)[body], atol=3e-4)
    assert calibrated.lengths[1] == 0.3                  # a known length is kept
    np.testing.assert_allclose(spread[open_], np.std(d, axis=0)[open_], rtol=1e-10)
    # the medians are near the true rigid distances (noise 1 mm)
    true = expected_distances(model, rigid_frames(np.random.default_rng(7), 1))[0]
    body = np.array([s == 'seg' for s in model.pair_sources])
    np.testing.assert_allclose(calibrated.lengths[body], true[body], atol=1e-3)
    assert np.all((spread[body] > 2e-4) & (spread[body] < 3e-3))
    assert not calibrated.needs_calibration and model.needs_calibration
    assert calibrated.source == model.source
    assert calibrated.coordinate_names == model.coordinate_names


def test_calibrate_exact_rigid_frames_give_zero_spread_and_zero_phi():
    rng = np.random.default_rng(3)
    model = model_from_dict(cluster_dict())
    markers = rigid_frames(rng, 20)
    # the origin link is not rigid here; calibrate a model without it
    data = cluster_dict()
    data['links'] = data['links'][1:]
    model = model_from_dict(data)
    calibrated, spread = calibrate(model, markers)
    body = np.array([s == 'seg' for s in model.pair_sources])
    np.testing.assert_allclose(spread[body], 0.0, atol=1e-14)
    P = point_table(calibrated, markers)
    for k in range(len(markers)):
        q = P[k, :calibrated.n_points].ravel()
        phi = calibrated.constraints.phi(q)
        np.testing.assert_allclose(phi[body], 0.0, atol=1e-14)


def test_calibrate_ignores_missing_samples():
    rng = np.random.default_rng(11)
    model = model_from_dict(cluster_dict())
    markers = rigid_frames(rng, 100, sigma=1e-3)
    for marker, frames in ((1, rng.choice(100, 30, replace=False)),
                           (3, rng.choice(100, 20, replace=False))):
        markers[frames, marker, rng.integers(0, 3)] = np.nan
    calibrated, spread = calibrate(model, markers)
    d = expected_distances(model, markers)
    assert np.isnan(d).any(axis=0)[2:].any()
    open_ = np.isnan(model.lengths)
    body = np.array([s == 'seg' for s in model.pair_sources])
    assert not np.isnan(calibrated.lengths).any()
    assert_shape_distances(calibrated, 'seg')
    np.testing.assert_allclose(calibrated.lengths[body], np.nanmedian(d, axis=0)[body],
                               atol=3e-4)
    np.testing.assert_allclose(spread[open_], np.nanstd(d, axis=0)[open_], rtol=1e-10)


def test_calibrate_refuses_too_few_samples():
    rng = np.random.default_rng(5)
    model = model_from_dict(cluster_dict())
    markers = rigid_frames(rng, 10)
    markers[:6, 3] = np.nan                       # M4 seen in 4 of 10 frames
    with pytest.raises(ModelError, match=re.escape(
            '<dict>: cannot calibrate the distance M1-M4: both points seen in 4 of 10 frames')):
        calibrate(model, markers)
    calibrated, _ = calibrate(model, markers, min_frames=4)
    assert not calibrated.needs_calibration


def test_calibrate_refuses_bad_shape():
    model = model_from_dict(cluster_dict())
    with pytest.raises(ModelError, match=re.escape(
            '<dict>: calibration data must have shape (n_frames, 4, 3), got (10, 3, 3)')):
        calibrate(model, np.zeros((10, 3, 3)))
    with pytest.raises(ModelError, match='calibration data must have shape'):
        calibrate(model, np.zeros((4, 3)))


def test_calibrate_planar_body_from_2d_arrays():
    data = {'dimension': 2, 'markers': ['P', 'Q', 'R'], 'bodies': {'tri': ['P', 'Q', 'R']}}
    model = model_from_dict(data)
    rng = np.random.default_rng(2)
    local = np.array([[0.0, 0.0], [1.0, 0.0], [0.2, 0.7]])
    angle = rng.uniform(-np.pi, np.pi, 30)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    markers = np.einsum('ijf,mj->fmi', rot, local) + rng.normal(0, 1, (30, 1, 2))
    calibrated, spread = calibrate(model, markers)
    np.testing.assert_allclose(calibrated.lengths,
                               [1.0, np.hypot(0.2, 0.7), np.hypot(0.8, 0.7)], rtol=1e-12)
    np.testing.assert_allclose(spread, 0.0, atol=1e-14)
    calibrated3, _ = calibrate(model, np.concatenate([markers, np.ones((30, 3, 1))], axis=2))
    np.testing.assert_array_equal(calibrated3.lengths, calibrated.lengths)


def test_calibrate_spread_is_measured_for_known_lengths_too():
    # the spread says how rigid the trial was, for every distance (documented)
    rng = np.random.default_rng(7)
    model = model_from_dict(cluster_dict())
    frames = rigid_frames(rng, 50, sigma=1e-3)
    calibrated, spread = calibrate(model, frames)
    a, b = model.pairs[1]
    d = np.linalg.norm(frames[:, a] - frames[:, b], axis=1)
    assert calibrated.lengths[1] == model.lengths[1] == 0.3
    assert spread[1] == pytest.approx(np.std(d), rel=1e-12)


def test_with_lengths_refuses_non_positive():
    model = model_from_dict(cluster_dict())
    lengths = np.ones(len(model.lengths))
    lengths[4] = -0.1
    with pytest.raises(ModelError, match=re.escape('<dict>: calibrated lengths must be positive')):
        model.with_lengths(lengths)
    lengths[4] = 0.0
    with pytest.raises(ModelError, match='calibrated lengths must be positive'):
        model.with_lengths(lengths)


def test_with_lengths_updates_constraints():
    model = model_from_dict(cluster_dict())
    rng = np.random.default_rng(0)
    # The distances of random points: lengths a model file may give (one per pair).
    points = np.vstack([rng.uniform(-1.0, 1.0, (model.n_points, 3)), model.fixed])
    lengths = np.linalg.norm(points[model.pairs[:, 0]] - points[model.pairs[:, 1]], axis=1)
    new = model.with_lengths(lengths)
    np.testing.assert_array_equal(new.lengths, lengths)
    np.testing.assert_array_equal(new.constraints.lengths, lengths)
    assert not new.lengths.flags.writeable
    data = copy.deepcopy(cluster_dict())
    data['bodies'] = {}
    data['links'] = [[model.point_names[a] if a < 5 else 'O',
                      model.point_names[b] if b < 5 else 'O', float(L)]
                     for (a, b), L in zip(model.pairs, lengths)]
    direct = model_from_dict(data)
    q = rng.normal(size=model.n_coords)
    np.testing.assert_allclose(new.constraints.phi(q), direct.constraints.phi(q), rtol=1e-14)


def test_pipeline_refuses_uncalibrated_model():
    model = model_from_dict(cluster_dict())
    with pytest.raises(ModelError, match=re.escape('<dict>: the model has open lengths')
                       + '.*calibrate it first'):
        Pipeline(model)


# -- the calibration section and save_model --------------------------------------------------
def assert_same_model(a, b):
    for f in ('name', 'dimension', 'coordinate_names', 'point_names', 'fixed_names',
              'angle_names', 'driver_names', 'pair_sources', 'angle_points', 'point_rules',
              'bodies'):
        assert getattr(a, f) == getattr(b, f), f
    for f in ('pairs', 'lengths', 'fixed', 'weights'):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_save_model_round_trip(tmp_path):
    rng = np.random.default_rng(8)
    data = cluster_dict()
    data['angles'] = {'tilt': {'vector': ['M1', 'M2'], 'reference': ['O', 'M3'],
                               'axis': ['M1', 'M4']}}
    data['drivers'] = ['tilt']
    data['weights'] = {'M2': 0.5, 'tilt': 2.0}
    model = model_from_dict(data)
    calibrated, spread = calibrate(model, rigid_frames(rng, 40, sigma=1e-3))
    path = tmp_path / 'saved.yaml'
    save_model(calibrated, path, spread)
    loaded = load_model(path)
    assert not loaded.needs_calibration
    assert_same_model(loaded, calibrated)
    saved = yaml.safe_load(path.read_text())
    assert len(saved['calibration']['distances']) == 10      # the body pairs
    np.testing.assert_array_equal(saved['calibration']['spread'], spread)
    # the shipped four-bar survives the trip too, without a spread
    fourbar = load_model(FOURBAR)
    save_model(fourbar, path)
    assert_same_model(load_model(path), fourbar)
    assert_same_model(model_from_dict(model_dict(fourbar)), fourbar)


def test_calibration_section_fills_open_lengths_only():
    data = cluster_dict()
    data['calibration'] = {'distances': [['M1', 'M2', 0.3], ['M3', 'M4', 0.25],
                                         ['J', 'M2', 0.125]]}
    model = model_from_dict(data)
    names = model.point_names + model.fixed_names
    pairs = [frozenset((names[a], names[b])) for a, b in model.pairs]
    lengths = dict(zip(pairs, model.lengths))
    assert lengths[frozenset(('M3', 'M4'))] == 0.25
    assert lengths[frozenset(('M2', 'J'))] == 0.125
    assert model.lengths[1] == 0.3                    # the link's own length is kept
    assert model.needs_calibration                    # other pairs are still open


CALIBRATION_ERRORS = [
    ({'colour': 1}, 'calibration.colour', r'unknown key \(valid: distances, spread, shapes\)'),
    ([1], 'calibration', 'must be a mapping, got list'),
    ({'distances': [['M1', 'M2']]}, 'calibration.distances[0]', r'must be \[a, b, length\]'),
    ({'distances': [['M1', 'M3', 0.1], ['M1', 'Q', 0.1]]}, 'calibration.distances[1]',
     "unknown point 'Q'"),
    ({'distances': [['M1', 'M3', -1.0]]}, 'calibration.distances[0]',
     'length must be positive, got -1.0'),
    ({'distances': [['M1', 'M3', 'far']]}, 'calibration.distances[0]',
     "must be a finite number, got 'far'"),
    ({'distances': [['M2', 'O', 0.2]]}, 'calibration.distances[0]',
     'M2-O is not a link or body pair'),
]


@pytest.mark.parametrize('section, key, problem', CALIBRATION_ERRORS)
def test_bad_calibration_section_refused(tmp_path, section, key, problem):
    data = cluster_dict()
    data['calibration'] = section
    path = write(tmp_path, data)
    with pytest.raises(ModelError, match=re.escape(f'{path}: {key}: ') + problem):
        load_model(path)
