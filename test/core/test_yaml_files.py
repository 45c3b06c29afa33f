"""Tests of kc_ros.core.yaml_files: the bounded YAML reader of parameters and model files."""

from pathlib import Path
import re
import time

from hypothesis import given, settings, strategies as st
import pytest

from kc_ros.core import yaml_files
from kc_ros.core.errors import KcError, ModelError, ParamError
from kc_ros.core.yaml_files import (load_yaml_file, load_yaml_text, MAX_BYTES, MAX_DEPTH,
                                    MAX_NODES)

CONFIG = Path(__file__).resolve().parents[2] / 'config'
# libyaml's parser when PyYAML has it (the default), and PyYAML's own: the same bounds.
LOADERS = pytest.mark.parametrize('loader', sorted({yaml_files._Loader, yaml_files._PyLoader},
                                                   key=lambda c: c.__name__),
                                  ids=lambda c: c.__name__)


def alias_bomb(levels=9):
    """'billion laughs': 9 levels of 9 aliases, 493 bytes that expand to 9**9 strings."""
    text = 'a: &a ["x","x","x","x","x","x","x","x","x"]\n'
    for i in range(1, levels):
        text += f'{chr(97 + i)}: &{chr(97 + i)} [' + ','.join([f'*{chr(96 + i)}'] * 9) + ']\n'
    return text


@LOADERS
@pytest.mark.parametrize('text, value', [
    ('a: 1.0e3', {'a': 1000.0}), ('a: 1e3', {'a': 1000.0}), ('a: 1E-3', {'a': 0.001}),
    ('a: .5', {'a': 0.5}), ('a: -.5', {'a': -0.5}), ('a: 1.5e+2', {'a': 150.0}),
    ('a: 40', {'a': 40}), ('a: 40.0', {'a': 40.0}), ('a: auto', {'a': 'auto'}),
    ('a: "1e3"', {'a': '1e3'}), ('a: true', {'a': True}), ('a: ~', {'a': None}),
    ('a: 2024-01-02', {'a': '2024-01-02'}), ('<<: {a: 1}\nb: 2', {'a': 1, 'b': 2}),
    ('\ufeffa: [x, y]', {'a': ['x', 'y']}), ('', None)])
def test_values(loader, text, value):
    got = load_yaml_text(text, 'f.yaml', loader_class=loader)
    assert got == value
    if isinstance(value, dict):
        assert [type(v) for v in got.values()] == [type(v) for v in value.values()]


@LOADERS
@pytest.mark.parametrize('text, message', [
    ('a: &x 1\nb: *x', r'^f\.yaml: line 1, column 4: anchors and aliases are not supported '
                       r'\(&x\)'),
    ('a: *x', r'^f\.yaml: line 1, column 4: anchors and aliases are not supported \(\*x\)'),
    ('a:\n  1: 2', r'^f\.yaml: line 2, column 3: mapping key 1 \(int\) is not a string'),
    ('yes: 1', r'^f\.yaml: line 1, column 1: mapping key True \(bool\) is not a string'),
    ('~: 1', r'mapping key None \(NoneType\) is not a string'),
    ('? [a]\n: 1', r'mapping key \[\] \(list\) is not a string'),
    ('a: 1\nb: 2\na: 3', r'^f\.yaml: line 3, column 1: duplicate key .a.'),
    ('[' * (MAX_DEPTH + 1) + ']' * (MAX_DEPTH + 1),
     rf'^f\.yaml: line 1, column {MAX_DEPTH + 1}: nested deeper than {MAX_DEPTH} levels'),
    ('a: ' + '9' * 5000, r'^f\.yaml: line 1, column 4: integer of 5000 characters'),
    ('a: !!set {x}', r'^f\.yaml: not valid YAML: line 1, column 4: .*tag:yaml.org,2002:set'),
    ('a: !!binary aGk=', r'not valid YAML: line 1, column 4: .*binary'),
    ('a: !!python/name:os.system x', r'not valid YAML: line 1, column 4'),
    ('a: !!bool maybe', r"^f\.yaml: line 1, column 4: cannot read 'maybe' as bool"),
    ('a: !!map x', r'^f\.yaml: not valid YAML: line 1, column 4: expected a mapping'),
    ('a: [1, 2', r'^f\.yaml: not valid YAML: line \d, column \d+: while parsing a flow'),
    ('a: 1\n---\nb: 2', r'^f\.yaml: not valid YAML: line 2, column 1: .*single document'),
    ('a: "\x00"', r'^f\.yaml: not valid YAML: line 1: unacceptable character #x0000'),
    ('b: 1\na: \x07', r'^f\.yaml: not valid YAML: line 2: unacceptable character #x0007'),
])
def test_refusals_name_the_text_and_the_line(loader, text, message):
    with pytest.raises(ParamError, match=message) as info:
        load_yaml_text(text, 'f.yaml', ParamError, loader_class=loader)
    assert '\n' not in str(info.value)


@LOADERS
def test_alias_bomb_refused_at_once(loader):
    text = alias_bomb()
    assert len(text) < 500
    start = time.perf_counter()
    with pytest.raises(ModelError, match=r'^bomb: line 1, column 4: anchors and aliases'):
        load_yaml_text(text, 'bomb', ModelError, loader_class=loader)
    assert time.perf_counter() - start < 0.5


@LOADERS
def test_value_count_is_bounded(loader, monkeypatch):
    monkeypatch.setattr(yaml_files, 'MAX_NODES', 1000)   # the bound read as the text is
    values = ['1'] * 1000
    with pytest.raises(ParamError, match=r'^f: line 1, column 2000: more than 1000 values'):
        load_yaml_text('[' + ','.join(values) + ']', 'f', ParamError, loader_class=loader)
    assert load_yaml_text('[' + ','.join(values[1:]) + ']', 'f', loader_class=loader) == \
        [1] * 999


def test_value_count_bounds_the_time():
    """A 1 MB flow list holds 500 000 values (30 s to read); reading stops after MAX_NODES."""
    text = '[' + ','.join(['1'] * (MAX_BYTES // 2 - 1)) + ']'
    start = time.perf_counter()
    with pytest.raises(ParamError, match=rf'more than {MAX_NODES} values'):
        load_yaml_text(text, 'f', ParamError)
    assert time.perf_counter() - start < 5.0   # 0.3 s with libyaml, 2 s without
    values = ['1'] * (MAX_NODES - 1)
    assert load_yaml_text('[' + ','.join(values) + ']', 'f') == [1] * (MAX_NODES - 1)


def test_size_limit(tmp_path):
    path = tmp_path / 'big.yaml'
    path.write_text('a: 1\n' + '#' * MAX_BYTES + '\n')
    with pytest.raises(ParamError, match=re.escape(
            f'{path}: parameters file is too large ({MAX_BYTES + 6} bytes; at most '
            f'{MAX_BYTES} bytes)')):
        load_yaml_file(path, ParamError, 'parameters file')
    path.write_text('a: 1\n' + '#' * (MAX_BYTES - 6) + '\n')
    assert load_yaml_file(path) == {'a': 1}


def test_a_device_without_end_is_read_bounded():
    with pytest.raises(ModelError, match=f'/dev/zero: model file is too large \\(more than '
                                         f'{MAX_BYTES} bytes'):
        load_yaml_file('/dev/zero', ModelError, 'model file')


def test_not_utf8(tmp_path):
    path = tmp_path / 'latin1.yaml'
    path.write_bytes('name: fourbar\nmarkers: [caf\xe9]\n'.encode('latin-1'))
    with pytest.raises(ModelError, match=re.escape(
            f'{path}: not UTF-8 text (line 2: byte 0xe9 at offset 27)')):
        load_yaml_file(path, ModelError, 'model file')


def test_unreadable_files(tmp_path):
    with pytest.raises(ParamError, match=re.escape(
            f'{tmp_path}: cannot read parameters file (is a directory)')):
        load_yaml_file(tmp_path, ParamError, 'parameters file')
    missing = tmp_path / 'missing.yaml'
    with pytest.raises(ModelError, match=re.escape(
            f'{missing}: cannot read model file (No such file or directory)')):
        load_yaml_file(missing, ModelError, 'model file')
    with pytest.raises(ModelError, match='cannot read model file'):
        load_yaml_file('x' * 5000, ModelError, 'model file')       # a name too long
    with pytest.raises(ModelError, match='cannot read model file'):
        load_yaml_file('a\0b.yaml', ModelError, 'model file')      # a NUL in the name


def test_every_shipped_config_file_reads():
    files = sorted(CONFIG.glob('*.yaml'))
    assert len(files) >= 10
    for path in files:
        assert isinstance(load_yaml_file(path, ModelError), dict), path


def test_the_error_class_is_the_callers():
    for error in (ModelError, ParamError):
        with pytest.raises(error):
            load_yaml_text('a: *x', 'f', error)
    with pytest.raises(KcError):
        load_yaml_text('a: *x', 'f')


YAML_PIECES = st.sampled_from(
    list('ab:-[]{}&*!,?|>\'"#% \n\t1e.0~<@`') + [
        '!!', '!!int ', '!!float ', '!!bool ', '!!str ', '!!map ', '!!seq ', '!!set ',
        '!!timestamp ', '!!binary ', '<<: ', '&a ', '*a', '- ', ': ', '\n  ', '---', '...',
        '%YAML 1.1\n', '%TAG ! tag:x,2000:\n', '\x85', '\ufeff', '\x00', '1e3', '.inf',
        '99999999999999999999', 'yes', 'null', 'ros__parameters', 'kc_node'])


@settings(max_examples=300, deadline=None)
@given(st.lists(YAML_PIECES, max_size=40).map(''.join))
def test_only_kc_errors_escape(text):
    for loader in {yaml_files._Loader, yaml_files._PyLoader}:
        try:
            load_yaml_text(text, 'f.yaml', ParamError, loader_class=loader)
        except ParamError as exc:
            assert str(exc).startswith('f.yaml: ') and '\n' not in str(exc)


def test_model_files_are_read_by_it(tmp_path):
    """load_model: the same bounds, as ModelError; YAML 1.2 floats are numbers (lengths)."""
    from kc_ros.core.model import load_model
    text = (CONFIG / 'fourbar.yaml').read_text()
    path = tmp_path / 'fourbar.yaml'
    path.write_text(text.replace('[P1, P2, 8.0]', '[P1, P2, 8e0]'))
    assert 8.0 in load_model(path).lengths
    for name, content, message in (
            ('bomb.yaml', alias_bomb(), 'line 1, column 4: anchors and aliases'),
            ('latin1.yaml', text.replace('fourbar', 'fourb\xe9r').encode('latin-1'),
             'not UTF-8 text (line '),
            ('deep.yaml', 'name: ' + '[' * 500 + ']' * 500, 'nested deeper than 32'),
            ('keys.yaml', text.replace('A: [0.0, 0.0]', '1: [0.0, 0.0]'),
             'mapping key 1 (int) is not a string')):
        path = tmp_path / name
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        start = time.perf_counter()
        with pytest.raises(ModelError, match='^' + re.escape(f'{path}: ') + '.*'
                           + re.escape(message)):
            load_model(path)
        assert time.perf_counter() - start < 1.0, name
