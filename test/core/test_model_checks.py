"""
Tests of the model checks at load (kc_ros.core.model_checks, kc_ros.core.model_motion).

Inconsistent, undetermined, singular and malformed models are refused with a ModelError
naming the key and the problem; every shipped and generated model still loads. Oracles:
models whose geometry decides the answer (a triangle that cannot close, a linkage locked
on a line), a pipeline run of a model with a point tied to the ground only, and random
model dictionaries (hypothesis): nothing but ModelError escapes.
"""

import copy
from pathlib import Path
import re

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
import yaml

from kc_ros import calibrate, load_model, ModelError, Pipeline
from kc_ros.core.model import model_from_dict
from kc_ros.core.model_checks import MAX_LINKS, MAX_NAMES
from kc_ros.core.multibody import Model
from kc_ros.studies.benchmark import make_fourbar_trial
from kc_ros.studies.family import family, fourbar_model_dict, random_fourbar
from kc_ros.studies.openchain_models import openchain_model

CONFIG = Path(__file__).resolve().parents[2] / 'config'
FOURBAR = CONFIG / 'fourbar.yaml'
# The model files of config/ (the others there are parameter files).
MODELS = sorted(p.name for p in CONFIG.glob('*.yaml')
                if 'dimension' in yaml.safe_load(p.read_text()))


@pytest.fixture
def fourbar():
    return yaml.safe_load(FOURBAR.read_text())


def refused(data, key, problem):
    """The ModelError of a model dictionary, checked to name `key` and `problem` (regexes)."""
    with pytest.raises(ModelError, match=f'^<dict>: {key}: {problem}'):
        model_from_dict(data)


def body_model(points, calibrated=None):
    """A 3D model of one body of marker points, its distances from the coordinates."""
    names = [f'M{i}' for i in range(len(points))]
    data = {'dimension': 3, 'markers': names, 'bodies': {'b': names}}
    distances = [[names[i], names[j], float(np.linalg.norm(np.subtract(points[i], points[j])))]
                 for i in range(len(names)) for j in range(i + 1, len(names))]
    for (i, j), L in (calibrated or {}).items():
        for d in distances:
            if {d[0], d[1]} == {names[i], names[j]}:
                d[2] = L
    data['calibration'] = {'distances': distances}
    return data


# -- every shipped and generated model loads --------------------------------------------
def test_the_shipped_models_are_found():
    assert {'fourbar.yaml', 'chain40.yaml', 'gait2392_lower_calibrated.yaml'} <= set(MODELS)
    assert 'kc_node.yaml' not in MODELS


@pytest.mark.parametrize('name', MODELS)
def test_shipped_models_load(name):
    model = load_model(CONFIG / name)
    assert model.n_coords > 0


def test_generated_models_load():
    assert openchain_model().n_angles == 3
    assert openchain_model(0.0).n_angles == 3
    rng = np.random.default_rng(4)
    for _ in range(40):
        model = model_from_dict(fourbar_model_dict(random_fourbar(rng)))
        assert model.n_coords == 6
    members = family(12)
    assert {m.kind for m in members} == {'fourbar', 'openchain'}
    for member in members:
        assert member.trial().model.n_coords > 0


# -- distances that no configuration has ------------------------------------------------
def test_triangle_in_a_body_that_cannot_close():
    points = [[0, 0, 0], [1, 0, 0], [0.2, 0.9, 0], [0.1, 0.2, 0.7]]
    assert isinstance(model_from_dict(body_model(points)), Model)
    # M0-M1 1, M1-M2 0.92, M0-M2 0.92: M0-M1 made 2 cannot be
    refused(body_model(points, {(0, 1): 2.0}), r'calibration\.distances\[0\]',
            'the distance M0-M1 of body b of length 2 is longer than the path M0-.*-M1 '
            r'of length 1\.8.*\(triangle inequality\)')


def test_exact_collinear_triangle_in_a_body_is_allowed():
    # M0, M1, M2 on a line (3 = 1 + 2 exactly); M3, M4 make the body span 3D
    points = [[0, 0, 0], [1, 0, 0], [3, 0, 0], [0, 1, 0], [0, 0, 1]]
    model = model_from_dict(body_model(points))
    assert model.lengths[1] == 3.0
    # within the relative tolerance (1e-9 of the longest distance) too
    assert model_from_dict(body_model(points, {(0, 2): 3.0 * (1 + 1e-12)}))
    refused(body_model(points, {(0, 2): 3.0 * (1 + 1e-6)}), r'calibration\.distances\[1\]',
            'the distance M0-M2 of body b .* is longer than the path M0-M1-M2 of length 3')


def test_loop_of_links_that_cannot_close(fourbar):
    fourbar['links'] = [['A', 'P1', 2.0], ['P1', 'P2', 3.0], ['B', 'P2', 4.0]]
    refused(fourbar, 'links', 'the fixed points A and B are 10 apart, farther than the '
                              r'path A-P1-P2-B of length 9: the links cannot reach')
    fourbar['links'][1] = ['P1', 'P2', 20.0]
    refused(fourbar, r'links\[1\]', 'P1-P2 of length 20 is longer than the path '
                                    r'P1-A-B-P2 of length 16 .*\(triangle inequality\)')


def test_link_listed_twice(fourbar):
    fourbar['links'].append(['P2', 'P1', 8.5])
    refused(fourbar, r'links\[3\]', r'P2-P1 is given the length 8\.5 here and 8 at links\[1\]')
    fourbar['links'][3] = ['P2', 'P1', 8.0]       # the same length twice is only redundant
    assert model_from_dict(fourbar).lengths[3] == 8.0


def test_calibrated_body_pair_against_a_link():
    data = body_model([[0, 0, 0], [1, 0, 0], [0.2, 0.9, 0], [0.1, 0.2, 0.7]])
    data['links'] = [['M0', 'M1', 1.5]]
    refused(data, r'calibration\.distances\[0\]',
            r'the distance M0-M1 of body b is given the length 1 here and 1\.5 at links\[0\]')


# -- names in links that are not points --------------------------------------------------
@pytest.mark.parametrize('name, problem', [
    ('crank', "'crank' is an angle, not a point"),
    ('K1', "'K1' is a calibration marker .*not a point of the model"),
    ('Q', "unknown point 'Q'"),
    (['P1'], r"must name points, got \['P1'\]"),
    (3, 'must name points, got 3'),
    (None, 'must name points, got None'),
    (True, 'must name points, got True'),
])
def test_link_names_that_are_not_points(fourbar, name, problem):
    fourbar['calibration_markers'] = ['K1']
    fourbar['links'][1] = ['P1', name, 8.0]
    refused(fourbar, r'links\[1\]', problem)


# -- unmeasured points: reachable and determined -----------------------------------------
def test_unmeasured_points_tied_only_to_each_other(fourbar):
    fourbar['points'] = {'J1': {}, 'J2': {}, 'J3': {}}
    fourbar['links'] += [['J1', 'J2', 1.0], ['J2', 'J3', 1.0], ['J3', 'J1', 1.0]]
    refused(fourbar, 'points.J1', r"is not tied to any marker or fixed point \(its links and "
                                  r"bodies join only \['J1', 'J2', 'J3'\]\): nothing "
                                  'determines its position')


def test_unmeasured_points_that_swing_about_one_marker(fourbar):
    # J1, J2 each tied to the other and to P1 only: the pair turns about P1 freely
    fourbar['points'] = {'J1': {}, 'J2': {}}
    fourbar['links'] += [['J1', 'J2', 1.0], ['P1', 'J1', 1.0], ['P1', 'J2', 1.0]]
    refused(fourbar, r'points\.J[12]', 'is not determined by the markers: it can move while '
                                       'every marker and fixed point stays')


def test_angle_along_its_axis_is_refused():
    data = body_model([[0, 0, 0], [1, 0, 0], [0.2, 0.9, 0], [0.1, 0.2, 0.7]])
    data['angles'] = {'spin': {'vector': ['M0', 'M1'], 'reference': ['M0', 'M2'],
                               'axis': ['M0', 'M1']}}
    refused(data, 'angles.spin', 'is not determined: its vector is along its axis')
    data['angles']['spin']['axis'] = ['M0', 'M3']
    assert model_from_dict(data).n_angles == 1


# -- singular models and models that cannot move -----------------------------------------
def test_linkage_locked_on_a_line_is_singular(fourbar):
    # 2 + 3 + 5 = 10: the only configuration puts every point on the line A-B
    fourbar['links'] = [['A', 'P1', 2.0], ['P1', 'P2', 3.0], ['B', 'P2', 5.0]]
    refused(fourbar, 'links/bodies', r'the model is singular: .*link A-P1.* make Phi_q lose '
                                     r'rank at the model\'s configuration \(rank 4 where a '
                                     r'generic one has 5\)')


def test_model_that_cannot_move(fourbar):
    # A brace P2-A closes the four-bar into a rigid truss (consistent lengths).
    p1 = np.array([2.0 * np.cos(1.0), 2.0 * np.sin(1.0)])
    c = np.linalg.norm(p1 - [10.0, 0.0])
    x = (c ** 2 + 64.0 - 25.0) / (2 * c)                   # P2 from P1 along P1-B
    u = (np.array([10.0, 0.0]) - p1) / c
    p2 = p1 + x * u + np.sqrt(64.0 - x ** 2) * np.array([-u[1], u[0]])
    fourbar['links'].append(['P2', 'A', float(np.linalg.norm(p2))])
    refused(fourbar, 'links/bodies', r'leave no motion: .*\(rank of Phi_q 6 = 6 '
                                     r'coordinates\), so no marker can move')


def test_generic_models_are_not_singular(fourbar):
    # a four-bar near (not at) its locked lengths still loads
    fourbar['links'] = [['A', 'P1', 2.0], ['P1', 'P2', 3.0], ['B', 'P2', 5.1]]
    assert model_from_dict(fourbar).n_coords == 6


# -- an unmeasured point tied to fixed points only ----------------------------------------
@pytest.fixture(scope='module')
def fourbar_trial():
    truth, markers = make_fourbar_trial('none')
    n = 120
    return truth.t[:n], np.concatenate([markers[:n], np.zeros((n, 2, 1))], axis=2)


def test_point_tied_to_fixed_points_only_is_a_constant(fourbar, fourbar_trial):
    fourbar['points'] = {'J': {}}
    fourbar['links'] += [['A', 'J', 6.0], ['B', 'J', 8.0]]
    model = model_from_dict(fourbar)
    traj = Pipeline(model).run(*fourbar_trial)      # no IndexError: every frame comes out
    assert len(traj.t) == len(fourbar_trial[0]) and not traj.dropped
    assert traj.converged.all()
    J = traj.points[:, 2]
    # one of the two points 6 from A and 8 from B (A-B is 10: a right angle at J)
    np.testing.assert_allclose(np.abs(J), np.tile([3.6, 4.8, 0.0], (len(J), 1)), atol=1e-9)
    assert np.ptp(J, axis=0).max() < 1e-9


def test_point_tied_to_a_fixed_point_and_a_marker(fourbar, fourbar_trial):
    fourbar['points'] = {'J': {}}
    fourbar['links'] += [['A', 'J', 3.0], ['P1', 'J', 2.5]]
    traj = Pipeline(model_from_dict(fourbar)).run(*fourbar_trial)
    assert len(traj.t) == len(fourbar_trial[0]) and traj.converged.all()
    J, P1 = traj.points[:, 2], traj.points[:, 0]
    np.testing.assert_allclose(np.linalg.norm(J, axis=1), 3.0, rtol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(J - P1, axis=1), 2.5, rtol=1e-8)


# -- numbers, types and structure -------------------------------------------------------
@pytest.mark.parametrize('value, shown', [
    ('1.0e3', "'1.0e3'"), ('8', "'8'"), (True, 'True'), (False, 'False'), ([8.0], r'\[8\.0\]'),
    ({'m': 8.0}, r"\{'m': 8\.0\}"), (float('nan'), 'nan'), (float('-inf'), '-inf')])
def test_length_that_is_not_a_number(fourbar, value, shown):
    fourbar['links'][1] = ['P1', 'P2', value]
    refused(fourbar, r'links\[1\]', f'must be a finite number, got {shown}')


def test_numpy_numbers_are_numbers(fourbar):
    fourbar['links'][1] = ['P1', 'P2', np.float32(8.0)]
    fourbar['fixed']['B'] = [np.int64(10), np.float64(0.0)]
    fourbar['dimension'] = np.int64(2)
    model = model_from_dict(fourbar)
    assert model.lengths[1] == 8.0 and model.fixed[1, 0] == 10.0


def test_bools_are_not_numbers(fourbar):
    refused(dict(fourbar, weights={'P1': True}), 'weights.P1', 'must be a finite number')
    fourbar['fixed']['A'] = [False, 0.0]
    refused(fourbar, 'fixed.A', 'must be a finite number, got False')


def _deep(depth):
    value = 1.0
    for _ in range(depth):
        value = [value]
    return value


STRUCTURE = [
    # (id, change of the four-bar dictionary, key, problem)
    ('links a mapping', lambda d: d.update(links={'a': ['A', 'P1', 2.0]}), 'links',
     'must be a list'),
    ('markers a mapping', lambda d: d.update(markers={'P1': 1}), 'markers',
     'must be a list of names'),
    ('bodies a list', lambda d: d.update(bodies=[['P1', 'P2']]), 'bodies',
     'must be a mapping, got list'),
    ('points a list', lambda d: d.update(points=['J']), 'points', 'must be a mapping, got list'),
    ('angles a list', lambda d: d.update(angles=['crank']), 'angles', 'must be a mapping'),
    ('weights a list', lambda d: d.update(weights=[1.0]), 'weights', 'must be a mapping'),
    ('calibration a list', lambda d: d.update(calibration=[1]), 'calibration',
     'must be a mapping'),
    ('mixed key types', lambda d: d['fixed'].update({1: [0.0, 1.0]}), 'fixed',
     r'keys must be names \(strings\), got 1 \(int\)'),
    ('a None key', lambda d: d['weights'].update({None: 1.0}), 'weights', 'keys must be names'),
    ('top-level int key', lambda d: d.update({2: 'x'}), 'top level', 'keys must be names'),
    ('fixed point None', lambda d: d['fixed'].update(A=None), 'fixed.A',
     'must be a list of 2 coordinates'),
    ('markers None', lambda d: d.update(markers=None), 'markers', 'must be a list of names'),
    ('nested link', lambda d: d['links'].append([['A', 'P1'], 2.0]), r'links\[3\]',
     'must name points'),
    ('link of one item', lambda d: d['links'].append(['A']), r'links\[3\]',
     r'must be \[a, b, length\]'),
    ('link None', lambda d: d['links'].append(None), r'links\[3\]', r'must be \[a, b, length\]'),
    ('deep nesting', lambda d: d['links'].append(_deep(10_000)), r'links\[3\](\[0\])+',
     'nested deeper than 8 levels'),
    ('a set', lambda d: d.update(drivers={'crank'}), 'drivers',
     'must be a name, number, list or mapping, got set'),
    ('bytes', lambda d: d.update(name=b'fourbar'), 'name',
     'must be a name, number, list or mapping, got bytes'),
    ('huge integer', lambda d: d['fixed'].update(B=[10 ** 400, 0]), r'fixed\.B\[0\]',
     'number too large'),
    ('negative length', lambda d: d['links'].__setitem__(0, ['A', 'P1', -2.0]), r'links\[0\]',
     'length must be positive'),
    ('zero length', lambda d: d['links'].__setitem__(0, ['A', 'P1', 0]), r'links\[0\]',
     'length must be positive'),
    ('shape of None', lambda d: d.update(bodies={'c': ['P1', 'P2']},
                                         calibration={'shapes': {'c': [None, None]}}),
     r'calibration\.shapes\.c', r'must be one \[x, y, z\] per point'),
    ('shape with NaN', lambda d: d.update(bodies={'c': ['P1', 'P2']}, calibration={
        'shapes': {'c': [[0, 0, 0], [float('nan'), 0, 0]]}}), r'calibration\.shapes\.c',
     'must be a finite number, got nan'),
    ('spread a text', lambda d: d.update(calibration={'spread': 'small'}),
     r'calibration\.spread', "must be a list of numbers .*got 'small'"),
    ('distances a mapping', lambda d: d.update(calibration={'distances': {'a': 1}}),
     r'calibration\.distances', 'must be a list'),
    ('distance of a list name', lambda d: d.update(calibration={'distances': [[['P1'], 'P2',
                                                                              8.0]]}),
     r'calibration\.distances\[0\]', "unknown point \\['P1'\\]"),
    ('rule key not a name', lambda d: d.update(points={'J': {1: 'x'}}), 'points.J',
     'keys must be names'),
    ('huge rule offset', lambda d: d.update(points={'J': {'origin': ['P1'], 'x': ['P2'],
                                                          'y': ['A'], 'offset': [1e308 * 10,
                                                                                 0, 0]}}),
     r'points\.J\.offset', 'must be a list of 3 numbers'),
]


@pytest.mark.parametrize('change, key, problem', [c[1:] for c in STRUCTURE],
                         ids=[c[0] for c in STRUCTURE])
def test_structure_refused(fourbar, change, key, problem):
    change(fourbar)
    with pytest.raises(ModelError, match=re.escape('<dict>: ') + key + ': ' + problem):
        model_from_dict(fourbar)


def test_huge_lists_are_bounded(fourbar):
    names = [f'M{i}' for i in range(MAX_NAMES + 1)]
    refused(dict(fourbar, markers=names), 'markers', f'{MAX_NAMES + 1} names '
                                                     f'\\(at most {MAX_NAMES}\\)')
    refused(dict(fourbar, links=[['A', 'P1', 2.0]] * (MAX_LINKS + 1)), 'links',
            f'{MAX_LINKS + 1} links')
    refused(dict(fourbar, bodies={'all': ['P1', 'P2'] + names[:600]}, markers=['P1', 'P2']
                 + names[:600]), 'bodies.all', 'links and bodies give more than 100000')
    # at the bound, a large model still loads (and quickly: no quadratic step)
    big = dict(fourbar, markers=['P1', 'P2'] + names[:MAX_NAMES - 10])
    assert model_from_dict(big).n_markers == MAX_NAMES - 8


def test_long_messages_are_cut_short(fourbar):
    fourbar['markers'] = ['P1', 'P2', ['x'] * 100_000]
    with pytest.raises(ModelError) as info:
        model_from_dict(fourbar)
    assert len(str(info.value)) < 300 and 'markers' in str(info.value)


def test_calibrate_refuses_bad_data():
    data = body_model([[0, 0, 0], [1, 0, 0], [0.2, 0.9, 0], [0.1, 0.2, 0.7]])
    del data['calibration']
    model = model_from_dict(data)
    frames = np.tile(np.array([[0, 0, 0], [1, 0, 0], [0.2, 0.9, 0], [0.1, 0.2, 0.7]]),
                     (5, 1, 1))
    assert not calibrate(model, frames)[0].needs_calibration
    for bad, problem in ((frames.astype(str).tolist() + [['x']], 'must be an array of numbers'),
                         (frames[:, :, :1], r'must have shape \(n_frames, 4, 3\)'),
                         (np.where(frames == 1, np.inf, frames), 'infinite values')):
        with pytest.raises(ModelError, match=problem):
            calibrate(model, bad)
    for extra in ({'K': np.zeros((4, 3))}, {'K': 'abc'}, [np.zeros((5, 3))]):
        with pytest.raises(ModelError, match='calibration marker'):
            calibrate(model, frames, extra)
    for option in ('3', float('nan'), 2.5, True, 0):
        with pytest.raises(ModelError, match='min_frames must be a whole number'):
            calibrate(model, frames, min_frames=option)


# -- random model dictionaries: only ModelError --------------------------------------------
NAMES = st.sampled_from(['P1', 'P2', 'A', 'B', 'J', 'crank', 'rocker', 'M', ''])
LEAVES = (st.none() | st.booleans() | st.integers(-3, 12) | NAMES
          | st.floats(allow_nan=True, allow_infinity=True) | st.integers())
VALUES = st.recursive(LEAVES, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(NAMES | st.integers(0, 2), inner, max_size=4),
                      max_leaves=12)
KEYS = st.sampled_from(['name', 'dimension', 'markers', 'fixed', 'points', 'links', 'bodies',
                        'angles', 'drivers', 'weights', 'calibration', 'calibration_markers'])


def _paths(value, prefix=()):
    """Every path to a value inside nested dicts and lists."""
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, prefix + (i,))


# Derandomized: the same examples every run (a failure reproduces as it is).
FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])


def _only_model_error(data):
    try:
        model = model_from_dict(data)
    except ModelError as exc:
        assert str(exc).startswith('<dict>: ')
    else:
        assert isinstance(model, Model)


@FUZZ
@given(st.dictionaries(KEYS, VALUES, max_size=8))
def test_random_model_dictionaries_give_only_model_errors(data):
    _only_model_error(data)


BASE = yaml.safe_load(FOURBAR.read_text())
BASE['points'] = {'J': {'between': ['P1', 'P2'], 'at': 0.5}}
BASE['links'] = BASE['links'] + [['J', 'P1', 5.0], ['J', 'P2', 5.0]]
BASE_PATHS = [p for p in _paths(BASE) if p]


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(BASE_PATHS), VALUES), min_size=1, max_size=3))
def test_mutated_model_dictionaries_give_only_model_errors(changes):
    data = copy.deepcopy(BASE)
    for path, value in changes:
        target = data
        try:
            for key in path[:-1]:
                target = target[key]
            target[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue                    # an earlier change removed this path
    _only_model_error(data)
