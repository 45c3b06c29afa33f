"""Tests of kc_ros.core.params: the ROS parameters file, overrides, validation, model paths."""

from pathlib import Path
import re

from hypothesis import given, settings, strategies as st
import pytest
import yaml

from kc_ros import config_path, load_params, ParamError
from kc_ros.core.params import _flatten, parse_override, SPEC, validate

CONFIG = Path(__file__).resolve().parents[2] / 'config'

NESTED = {'model': 'fourbar.yaml', 'method': 'kc',
          'smoother': {'gamma': 2.0, 'beta': 3.0, 'cutoff_hz': 0.0, 'damping': 0.5,
                       'max_gap': 0.3},
          'projection': {'penalty': 1.0e5, 'tolerance': 1.0e-9, 'max_iterations': 30},
          'outliers': {'threshold': 0.02, 'iterations': 2}, 'calibration': {'frames': 10},
          'qos_depth': 5, 'diagnostics_period': 2.0}
FLAT = {'model': 'fourbar.yaml', 'method': 'kc', 'smoother.gamma': 2.0, 'smoother.beta': 3.0,
        'smoother.cutoff_hz': 0.0, 'smoother.damping': 0.5, 'smoother.max_gap': 0.3,
        'projection.penalty': 1.0e5, 'projection.tolerance': 1.0e-9,
        'projection.max_iterations': 30, 'outliers.threshold': 0.02, 'outliers.iterations': 2,
        'calibration.frames': 10, 'qos_depth': 5, 'diagnostics_period': 2.0,
        'smoother.lag_frames': 0, 'kalman.measurement_noise': 'auto',
        'kalman.process_noise': 'auto', 'tuning.frames': 100,
        'input.max_distance': 0.0, 'input.max_stamp_jump': 1.0, 'input.stamp_jump_frames': 10,
        'diagnostics.min_converged': 0.95, 'diagnostics.max_dropped': 0.05,
        'input.type': 'pointcloud', 'input.marker_names': [], 'input.mapping_file': '',
        'input.labelling': 'off', 'labelling.gate': 5.0, 'labelling.min_spread': 0.005,
        'labelling.distance_tolerance': 0.015, 'labelling.repair_ratio': 0.5,
        'labelling.repair_margin': 0.01, 'labelling.reacquire_frames': 10}


class _Dumper(yaml.SafeDumper):
    """Writes a shared object out each time (the reader refuses anchors and aliases, as ROS)."""

    def ignore_aliases(self, data):
        return True


def write(tmp_path, data, name='kc_node.yaml'):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.dump(data, Dumper=_Dumper))
    return path


# -- defaults and files ------------------------------------------------------------------
def test_defaults():
    p = load_params()
    assert p.source == '<defaults>' and p.base_dir is None
    assert p.as_dict() == {name: default for name, (default, _) in SPEC.items()}
    assert p['model'] == 'fourbar.yaml'
    assert p['method'] == 'kcp'
    assert (p['smoother.gamma'], p['smoother.beta']) == (3.5, 40.0)
    assert p['smoother.cutoff_hz'] == 0.0 and p['smoother.damping'] == 0.707
    assert p['smoother.max_gap'] == 0.2
    assert p['projection.penalty'] == 1e6 and p['projection.tolerance'] == 1e-10
    assert isinstance(p['projection.max_iterations'], int)
    assert p['projection.max_iterations'] >= 1
    with pytest.raises(TypeError):
        p.values['method'] = 'kc'
    assert load_params(None, overrides={}).as_dict() == p.as_dict()


def test_shipped_parameters_file():
    path = CONFIG / 'kc_node.yaml'
    p = load_params(path)
    assert p.source == str(path)
    assert p.base_dir == CONFIG
    expected = _flatten(yaml.safe_load(path.read_text())['/**']['ros__parameters'], '')
    assert set(expected) <= set(SPEC)
    for name, value in expected.items():
        assert p[name] == value, name
    assert p.model_path() == CONFIG / 'fourbar.yaml'


@pytest.mark.parametrize('section', ['kc_node', '/kc_node', '/**'])
def test_ros_parameters_file(tmp_path, section):
    path = write(tmp_path, {section: {'ros__parameters': NESTED}})
    p = load_params(path)
    assert p.as_dict() == FLAT
    assert p.source == str(path) and p.base_dir == tmp_path.resolve()
    assert isinstance(p['projection.max_iterations'], int)


def test_node_section_is_preferred_to_others(tmp_path):
    other = dict(NESTED, method='raw')
    path = write(tmp_path, {'other_node': {'ros__parameters': other},
                            'kc_node': {'ros__parameters': NESTED}})
    assert load_params(path)['method'] == 'kc'


def test_bare_mapping_and_empty_files(tmp_path):
    assert load_params(write(tmp_path, NESTED)).as_dict() == FLAT
    defaults = load_params().as_dict()
    assert load_params(write(tmp_path, '')).as_dict() == defaults
    assert load_params(write(tmp_path, 'kc_node:\n  ros__parameters:\n')).as_dict() == defaults
    partial = load_params(write(tmp_path, {'kc_node': {'ros__parameters': {
        'smoother': {'gamma': 2.0}}}}))
    assert partial['smoother.gamma'] == 2.0
    assert partial['smoother.beta'] == defaults['smoother.beta']


def test_file_errors(tmp_path):
    path = write(tmp_path, {'kc_node': {'method': 'kc'}})
    with pytest.raises(ParamError, match=re.escape(f'{path}: kc_node: missing ros__parameters')):
        load_params(path)
    path = write(tmp_path, {'other_node': {'ros__parameters': {'method': 'kc'}}})
    with pytest.raises(ParamError, match=re.escape(
            f"{path}: no section for node 'kc_node' or /** (found other_node)")):
        load_params(path)
    path = write(tmp_path, '- method\n- kc\n')
    with pytest.raises(ParamError,
                       match=re.escape(f'{path}: a parameters file must be a mapping')):
        load_params(path)
    path = write(tmp_path, 'kc_node: [ros__parameters\n')
    with pytest.raises(ParamError, match=re.escape(f'{path}: not valid YAML')):
        load_params(path)
    missing = tmp_path / 'missing.yaml'
    with pytest.raises(ParamError, match=re.escape(f'{missing}: cannot read parameters file')):
        load_params(missing)


def test_exponent_without_sign_is_a_number(tmp_path):
    path = write(tmp_path, 'kc_node:\n  ros__parameters:\n    projection:\n'
                           '      penalty: 1.0e6\n      tolerance: 1.0e-10\n')
    p = load_params(path)
    assert p['projection.penalty'] == 1e6


# -- overrides --------------------------------------------------------------------------------
def test_overrides_with_dotted_names():
    p = load_params(None, overrides={'method': 'kc', 'smoother.gamma': 2.0})
    assert p['method'] == 'kc' and p['smoother.gamma'] == 2.0
    assert p.source == '<defaults>'
    nested = load_params(None, overrides={'smoother': {'gamma': 2.0}, 'method': 'kc'})
    assert nested.as_dict() == p.as_dict()


def test_overrides_beat_the_file(tmp_path):
    path = write(tmp_path, {'kc_node': {'ros__parameters': NESTED}})
    p = load_params(path, overrides={'projection.penalty': 1e7, 'method': 'raw'})
    assert p['projection.penalty'] == 1e7 and p['method'] == 'raw'
    assert p['smoother.gamma'] == 2.0
    assert p.base_dir == tmp_path.resolve()


def test_replace_validates_and_keeps_the_source(tmp_path):
    path = write(tmp_path, {'kc_node': {'ros__parameters': NESTED}})
    p = load_params(path)
    q = p.replace({'smoother.damping': 0.9})
    assert q['smoother.damping'] == 0.9 and p['smoother.damping'] == 0.5
    assert q.source == p.source and q.base_dir == p.base_dir
    with pytest.raises(ParamError,
                       match=re.escape(f'{path}: projection.penalty: must be in (0, 1e12]')):
        p.replace({'projection.penalty': -1.0})


def test_types_are_normalised():
    p = load_params(None, overrides={'smoother.beta': 40, 'projection.max_iterations': 30.0,
                                     'qos_depth': 3.0})
    assert isinstance(p['smoother.beta'], float) and p['smoother.beta'] == 40.0
    assert isinstance(p['projection.max_iterations'], int)
    assert p['projection.max_iterations'] == 30
    assert isinstance(p['qos_depth'], int)


def test_gamma_beta_not_checked_with_a_cutoff():
    p = load_params(None, overrides={'smoother.cutoff_hz': 5.0, 'smoother.gamma': 0.1,
                                     'smoother.beta': 0.0})
    assert p['smoother.cutoff_hz'] == 5.0


# -- refusals: every message names the parameter -------------------------------------------
BAD = [
    ({'smoother.gama': 3.5}, r"unknown parameter 'smoother\.gama' \(known: model, method"),
    ({'colour': 'red'}, r"unknown parameter 'colour'"),
    ({'method': 'fast'}, r"method: must be one of kcp, kc, raw, ekf, got 'fast'"),
    ({'method': 5}, r'method: must be one of kcp, kc, raw, ekf, got 5'),
    ({'model': ''}, r"model: must be a non-empty string, got ''"),
    ({'model': None}, r'model: must be a non-empty string, got None'),
    ({'smoother.gamma': 0.4}, r'smoother\.gamma: 0\.4 is outside the stability region'),
    ({'smoother.beta': 3.9}, r'smoother\.beta: 3\.9 is outside the stability region'),
    ({'smoother.gamma': 20.0}, r'smoother\.beta: 40\.0 is outside the stability region'),
    ({'smoother.gamma': float('nan')}, r'smoother\.gamma: must be a finite number, got nan'),
    ({'smoother.beta': float('inf')}, r'smoother\.beta: must be a finite number, got inf'),
    ({'smoother.gamma': '3.5'}, r"smoother\.gamma: must be a finite number, got '3\.5'"),
    ({'smoother.cutoff_hz': -1.0}, r'smoother\.cutoff_hz: must be in \[0, 100000\] \(0 = use '
                                   r"gamma and beta; else >= 0\.01\) or 'auto', got -1\.0"),
    ({'smoother.damping': 1.5}, r'smoother\.damping: must be in \(0, 1\], got 1\.5'),
    ({'smoother.damping': 0.0}, r'smoother\.damping: must be in \(0, 1\], got 0\.0'),
    ({'smoother.damping': 1.5, 'smoother.cutoff_hz': 5.0},
     r'smoother\.damping: must be in \(0, 1\] \(above 1'),
    ({'smoother.max_gap': 0.0}, r'smoother\.max_gap: must be in \(0, 3600\], got 0\.0'),
    ({'projection.penalty': -1.0}, r'projection\.penalty: must be in \(0, 1e12\], got -1\.0'),
    ({'projection.penalty': 0}, r'projection\.penalty: must be in \(0, 1e12\], got 0\.0'),
    ({'projection.penalty': True}, r'projection\.penalty: must be a finite number, got True'),
    ({'projection.penalty': '1e6'}, r"projection\.penalty: must be a finite number, got '1e6'"),
    ({'projection.tolerance': -1e-10}, r'projection\.tolerance: must be in \(0, 1\], got -1e-10'),
    ({'projection.tolerance': 0.0}, r'projection\.tolerance: must be in \(0, 1\], got 0\.0'),
    ({'projection.max_iterations': 0}, r'projection\.max_iterations: must be an integer in '
                                       r'\[1, 1000\], got 0'),
    ({'projection.max_iterations': 2.5}, r'projection\.max_iterations: must be an integer in '
                                         r'\[1, 1000\], got 2\.5'),
    ({'projection.max_iterations': -3}, r'projection\.max_iterations: must be an integer'),
    ({'projection.max_iterations': True}, r'projection\.max_iterations: must be a finite '
                                          r'number, got True'),
    ({'projection.max_iterations': 'ten'}, r'projection\.max_iterations: must be a finite '
                                           r"number, got 'ten'"),
    ({'qos_depth': 0}, r'qos_depth: must be an integer in \[1, 10000\], got 0'),
    ({'tuning.frames': 20}, r'tuning\.frames: must be an integer in \[30, 100000\], got 20'),
    ({'kalman.process_noise': 0.0}, r"kalman\.process_noise: must be in \(0, 1e9\] or 'auto', "
                                    r"got 0\.0"),
    ({'outliers.threshold': -0.1}, r'outliers\.threshold: must be in \[0, 1e6\] \(0 = off\), '
                                   r'got -0\.1'),
    ({'diagnostics_period': -1.0}, r'diagnostics_period: must be in \[1e-6, 3600\], got -1\.0'),
    ({'smoother.damping': False}, r'smoother\.damping: must be a finite number, got False'),
]


@pytest.mark.parametrize('override, message', BAD)
def test_invalid_override_refused(override, message):
    with pytest.raises(ParamError, match='^' + re.escape('<defaults>: ') + message):
        load_params(None, overrides=override)


@pytest.mark.parametrize('override, message', BAD[:12:3])
def test_invalid_file_value_refused(tmp_path, override, message):
    name, value = next(iter(override.items()))
    nested = {}
    target = nested
    *parents, leaf = name.split('.')
    for key in parents:
        target = target.setdefault(key, {})
    target[leaf] = value
    path = write(tmp_path, {'kc_node': {'ros__parameters': nested}})
    with pytest.raises(ParamError, match='^' + re.escape(f'{path}: ') + message):
        load_params(path)


def test_validate_names_its_source():
    with pytest.raises(ParamError, match=r'^here: method: must be one of kcp, kc, raw'):
        validate({'method': 'x'}, 'here')
    assert validate({})['method'] == 'kcp'


# -- model path resolution ------------------------------------------------------------------
def test_model_relative_to_the_parameters_file(tmp_path):
    (tmp_path / 'models').mkdir()
    (tmp_path / 'mine.yaml').write_text('x: 1\n')
    (tmp_path / 'models' / 'arm.yaml').write_text('x: 1\n')
    p = load_params(write(tmp_path, {'kc_node': {'ros__parameters': {'model': 'mine.yaml'}}}))
    assert p.model_path() == tmp_path.resolve() / 'mine.yaml'
    p = p.replace({'model': 'models/arm.yaml'})
    assert p.model_path() == tmp_path.resolve() / 'models' / 'arm.yaml'


def test_model_falls_back_to_the_package_config(tmp_path):
    p = load_params(write(tmp_path, {'kc_node': {'ros__parameters': {'model': 'fourbar.yaml'}}}))
    assert p.model_path() == CONFIG / 'fourbar.yaml'
    assert load_params().model_path() == CONFIG / 'fourbar.yaml'
    # a file beside the parameters file comes first
    (tmp_path / 'fourbar.yaml').write_text('x: 1\n')
    assert p.model_path() == tmp_path.resolve() / 'fourbar.yaml'


def test_model_in_the_working_folder(tmp_path, monkeypatch):
    (tmp_path / 'here.yaml').write_text('x: 1\n')
    monkeypatch.chdir(tmp_path)
    p = load_params(None, overrides={'model': 'here.yaml'})
    assert p.model_path().resolve() == (tmp_path / 'here.yaml').resolve()


def test_model_absolute_path(tmp_path):
    target = tmp_path / 'abs.yaml'
    target.write_text('x: 1\n')
    assert load_params(None, overrides={'model': str(target)}).model_path() == target
    missing = tmp_path / 'gone.yaml'
    with pytest.raises(ParamError, match=re.escape(f'model: {missing} does not exist')):
        load_params(None, overrides={'model': str(missing)}).model_path()


def test_model_not_found_message(tmp_path):
    path = write(tmp_path, {'kc_node': {'ros__parameters': {'model': 'nope.yaml'}}})
    p = load_params(path)
    with pytest.raises(ParamError, match=re.escape("model: 'nope.yaml' not found (looked in ")
                       + '.*' + re.escape(str(tmp_path.resolve())) + '.*'
                       + re.escape(str(CONFIG))):
        p.model_path()


def test_config_path():
    assert config_path('fourbar.yaml') == CONFIG / 'fourbar.yaml'
    assert config_path('kc_node.yaml') == CONFIG / 'kc_node.yaml'
    with pytest.raises(ParamError, match=re.escape("config file: 'absent.yaml' not found")):
        config_path('absent.yaml')


# -- hostile files and values: only ParamError escapes --------------------------------------
def _deep(levels):
    return 'kc_node:\n  ros__parameters:\n    smoother: ' + '{a: ' * levels + '1' + '}' * levels


HOSTILE_FILES = {   # name: (file content, message after the path)
    'ros__parameters_a_list': ('kc_node:\n  ros__parameters:\n    - model\n',
                               "kc_node: ros__parameters must be a mapping of names to values, "
                               "got ['model']"),
    'mixed_key_types': ('kc_node:\n  ros__parameters:\n    1: 2\n    model: fourbar.yaml\n',
                        'line 3, column 5: mapping key 1 (int) is not a string'),
    'deep': (_deep(2000), 'line 3, column '),
    'alias': ('kc_node:\n  ros__parameters: &p {method: kc}\nother: *p\n',
              'line 2, column 20: anchors and aliases are not supported (&p)'),
    'not_utf8': (b'kc_node:\n  ros__parameters:\n    model: caf\xe9.yaml\n',
                 'not UTF-8 text (line 3: byte 0xe9'),
    'duplicate': ('kc_node:\n  ros__parameters:\n    method: kc\n    method: raw\n',
                  "line 4, column 5: duplicate key 'method'"),
    'a_number': ('3.5\n', 'a parameters file must be a mapping, got a float'),
}


@pytest.mark.parametrize('case', list(HOSTILE_FILES))
def test_hostile_parameters_files_refused(tmp_path, case):
    content, message = HOSTILE_FILES[case]
    path = tmp_path / 'kc_node.yaml'
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(ParamError, match='^' + re.escape(f'{path}: ') + '.*'
                       + re.escape(message)):
        load_params(path)


def test_a_folder_or_a_huge_file_is_refused(tmp_path):
    with pytest.raises(ParamError, match=re.escape(
            f'{tmp_path}: cannot read parameters file (is a directory)')):
        load_params(tmp_path)
    path = write(tmp_path, 'kc_node:\n  ros__parameters: {}\n' + '#' * (2 << 20) + '\n')
    with pytest.raises(ParamError, match=re.escape(f'{path}: parameters file is too large')):
        load_params(path)


def test_hostile_overrides_in_code():
    cyclic = {}
    cyclic['smoother'] = cyclic
    for overrides, message in (({1: 2, 'method': 'kc'}, "unknown parameter '1'"),
                               ({'smoother': ['gamma']}, "unknown parameter 'smoother'"),
                               ({'smoother': {1.5: 2.0}}, "unknown parameter 'smoother.1.5'"),
                               (cyclic, 'nested deeper than 32 levels'),
                               (['method', 'kc'], 'parameters must be a mapping')):
        with pytest.raises(ParamError, match=re.escape(message)):
            load_params(None, overrides=overrides)


def test_hostile_override_texts():
    assert parse_override('smoother.gamma:=1e3') == ('smoother.gamma', 1000.0)
    for text, message in (('a:=&x [*x]', 'anchors and aliases are not supported'),
                          ('a:=[1, 2', 'not valid YAML'), ('a:=' + '[' * 100, 'nested deeper'),
                          ('a', 'expected NAME:=VALUE')):
        with pytest.raises(ParamError, match=re.escape(message)):
            parse_override(text)


@pytest.mark.parametrize('name', ['x' * 100000, 'a\0b.yaml', '~no_such_user_kc/x.yaml'])
def test_unusable_model_paths_refused(name):
    with pytest.raises(ParamError, match='^model: ') as info:
        load_params(None, overrides={'model': name}).model_path()
    assert len(str(info.value)) < 1000


_NAMES = st.sampled_from(sorted(SPEC)) | st.text(max_size=8)
_PLAIN = st.one_of(   # what a YAML file can hold
    st.none(), st.booleans(), st.integers(), st.integers(min_value=-2**70, max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
    st.sampled_from(['auto', 'kcp', 'ekf', 'fourbar.yaml', '1e3', '']),
    st.lists(st.floats(), max_size=3))
_VALUES = _PLAIN | st.binary(max_size=4) | st.complex_numbers(max_magnitude=2)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(_NAMES, _VALUES, max_size=6))
def test_only_param_errors_escape_validate(values):
    try:
        out = validate(values)
    except ParamError as exc:
        assert str(exc).startswith('<parameters>: ') and len(str(exc)) < 2000
    else:
        assert set(out) == set(SPEC)


@pytest.fixture(scope='module')
def fuzz_file(tmp_path_factory):
    return tmp_path_factory.mktemp('fuzz') / 'kc_node.yaml'


@settings(max_examples=200, deadline=None)
@given(section=st.dictionaries(_NAMES, st.recursive(
           _PLAIN, lambda inner: st.lists(inner, max_size=3)
           | st.dictionaries(_NAMES, inner, max_size=3), max_leaves=8), max_size=5),
       node=st.sampled_from(['kc_node', '/**', 'other', None]))
def test_only_param_errors_escape_load_params(fuzz_file, section, node):
    data = section if node is None else {node: {'ros__parameters': section}}
    fuzz_file.write_text(yaml.dump(data, Dumper=_Dumper, allow_unicode=True))
    try:
        load_params(fuzz_file)
    except ParamError as exc:
        assert str(exc).startswith(f'{fuzz_file}: ') and '\n' not in str(exc)
