"""
The parameter table against what is made from it: `validate`, the node's descriptors,
`SPEC` and the documented parameters file ``config/kc_node.yaml``.
"""

import math
from pathlib import Path
import re

import numpy as np
import pytest
import yaml

from kc_ros.core import params
from kc_ros.core.errors import ParamError
from kc_ros.core.params import AUTO, MIN_TUNING_FRAMES, PARAMS, SPEC, TABLE, validate
from kc_ros.ros.conversions import descriptor_range_text, descriptors

PARAMS_FILE = Path(__file__).resolve().parents[2] / 'config' / 'kc_node.yaml'
NUMBERS = [p for p in TABLE if p.type is not str]
BOUNDED = [p for p in NUMBERS if p.low is not None or p.high is not None]
# Where gamma and beta are used (cutoff_hz 0): their ranges are the stability region's
# bounds, beta's at gamma = 1/2.
CONTEXT = {'smoother.beta': {'smoother.gamma': 0.5}}


def accepts(name, value):
    try:
        validate({**CONTEXT.get(name, {}), name: value})
    except ParamError:
        return False
    return True


def refusal(name, value):
    with pytest.raises(ParamError) as info:
        validate({**CONTEXT.get(name, {}), name: value})
    return str(info.value)


def outside(bound, direction):
    """A value just beyond a bound (beyond the round-off `check_newmark` allows)."""
    return bound + direction * 1e-6 * max(1.0, abs(bound)) if isinstance(bound, float) \
        else bound + direction


# -- the table -----------------------------------------------------------------------------
def test_rows_are_well_formed():
    assert len(PARAMS) == len(TABLE) and list(PARAMS) == [p.name for p in TABLE]
    for p in TABLE:
        assert p.type in (str, int, float), p.name
        assert isinstance(p.default, p.type) or (p.auto and p.default == 'auto'), p.name
        assert not (p.auto and p.type is not float), p.name
        assert not (p.choices and p.type is not str), p.name
        assert p.text and p.description.startswith(f'{p.unit}; ' if p.unit else p.text[:10])
        if p.low is not None and p.high is not None:
            assert p.low < p.high, p.name
        for bound in (p.low, p.high):
            assert bound is None or isinstance(bound, p.type), p.name


def test_the_names_made_from_the_table():
    assert SPEC == {p.name: (p.default, p.description) for p in TABLE}
    assert AUTO == ('smoother.cutoff_hz', 'kalman.measurement_noise', 'kalman.process_noise')
    assert PARAMS['method'].choices == params.METHODS
    assert PARAMS['tuning.frames'].low == MIN_TUNING_FRAMES
    assert [p.name for p in TABLE if p.read_only] == ['qos_depth']


def test_defaults_are_valid():
    assert validate({}) == {p.name: p.default for p in TABLE}
    assert all(p.contains(p.default) for p in NUMBERS if p.default != 'auto')


@pytest.mark.parametrize('p, text', [
    (PARAMS['smoother.damping'], 'in (0, 1]'), (PARAMS['projection.penalty'], '> 0'),
    (PARAMS['tuning.frames'], 'an integer >= 30'), (PARAMS['smoother.gamma'], '>= 0.5'),
    (PARAMS['method'], 'one of kcp, kc, raw, ekf'), (PARAMS['model'], 'a non-empty string')])
def test_range_texts(p, text):
    assert p.range_text() == text
    assert text in p.description or p.type is str


# -- validate checks the table's ranges ----------------------------------------------------
@pytest.mark.parametrize('p', BOUNDED, ids=lambda p: p.name)
def test_validate_checks_each_bound(p):
    for bound, is_open, direction in ((p.low, p.low_open, -1), (p.high, p.high_open, 1)):
        if bound is None:
            continue
        assert accepts(p.name, bound) != is_open, (p.name, bound)
        assert not accepts(p.name, outside(bound, direction)), (p.name, bound)
        assert accepts(p.name, outside(bound, -direction)), (p.name, bound)


@pytest.mark.parametrize('p', [p for p in BOUNDED if not p.condition], ids=lambda p: p.name)
def test_messages_say_the_tables_range(p):
    bound, direction = (p.low, -1) if p.low is not None else (p.high, 1)
    value = outside(bound, direction)
    shown = float(value) if p.type is float else value
    assert refusal(p.name, value) == f'<parameters>: {p.name}: must be {p.must_be()}, ' \
                                     f'got {shown!r}'


def test_conditional_ranges_apply_where_the_parameter_is_used():
    for p in TABLE:
        assert not p.condition or p.name in ('smoother.gamma', 'smoother.beta'), p.name
    validate({'smoother.cutoff_hz': 5.0, 'smoother.gamma': 0.1, 'smoother.beta': 0.0})
    assert 'stability region' in refusal('smoother.gamma', 0.4)


@pytest.mark.parametrize('p', NUMBERS, ids=lambda p: p.name)
def test_auto_only_where_the_table_allows_it(p):
    if p.auto:
        assert validate({p.name: 'auto'})[p.name] == 'auto'
        assert "or 'auto'" in refusal(p.name, 'automatic')
    else:
        assert 'must be a finite number' in refusal(p.name, 'auto')
    assert 'must be a finite number' in refusal(p.name, math.nan)


def test_types_follow_the_table():
    out = validate({p.name: int(p.default) for p in NUMBERS
                    if p.default != 'auto' and float(p.default).is_integer()})
    for p in NUMBERS:
        if p.default != 'auto':
            assert type(out[p.name]) is p.type, p.name
    assert 'must be an integer' in refusal('qos_depth', 2.5)


# -- the node's descriptors -----------------------------------------------------------------
def descriptor_bounds(desc):
    ranges = desc.floating_point_range or desc.integer_range
    return (ranges[0].from_value, ranges[0].to_value) if ranges else None


def test_a_descriptor_for_every_row():
    descs = descriptors()
    assert list(descs) == [p.name for p in TABLE]
    for p in TABLE:
        d = descs[p.name]
        assert d.name == p.name and d.description == SPEC[p.name][1]
        assert d.read_only == p.read_only and d.dynamic_typing == p.auto
        assert not (d.floating_point_range and d.integer_range)
        if p.type is not float:
            assert not d.floating_point_range, p.name
        if p.type is not int:
            assert not d.integer_range, p.name
        if p.choices:
            assert p.range_text() in d.additional_constraints


@pytest.mark.parametrize('p', NUMBERS, ids=lambda p: p.name)
def test_descriptor_ranges_equal_the_tables_closed(p):
    """ROS ranges are closed: an open bound is the same number, said in the constraints."""
    bounds = descriptor_bounds(descriptors()[p.name])
    if p not in BOUNDED:
        assert bounds is None
        return
    inf = math.inf if p.type is float else 2**63
    low = -inf if p.low is None else p.low
    high = inf - (p.type is int) if p.high is None else p.high
    if p.type is int:
        low, high = low + p.low_open, high - p.high_open
    assert bounds == (low, high)
    if p.type is float and (p.low_open or p.high_open):
        assert p.range_text() in descriptors()[p.name].additional_constraints


@pytest.mark.parametrize('p', BOUNDED, ids=lambda p: p.name)
def test_descriptor_ranges_never_stricter_than_validate(p):
    """Every value validate accepts (at the bounds and between) is inside the ROS range."""
    lo, hi = descriptor_bounds(descriptors()[p.name])
    rng = np.random.default_rng(1)
    span_lo = p.low if p.low is not None else -1e6
    span_hi = p.high if p.high is not None else span_lo + 1e3
    values = [p.low, p.high] + list(rng.uniform(span_lo, span_hi, 50))
    if p.type is int:
        values = [None if v is None else int(round(v)) for v in values]
    for value in values:
        if value is not None and accepts(p.name, value):
            assert lo <= value <= hi, (p.name, value)
    for value in (outside(lo, -1), outside(hi, 1)):
        if abs(value) < 1e300 and abs(value) < 2**62:
            assert not accepts(p.name, value), (p.name, value)


def test_start_up_refusals_say_the_descriptor_range():
    descs = descriptors()
    assert descriptor_range_text(descs['projection.penalty']) == '>= 0.0'
    assert descriptor_range_text(descs['smoother.damping']) == 'in [0.0, 1.0]'
    assert descriptor_range_text(descs['tuning.frames']) == f'>= {MIN_TUNING_FRAMES}'
    assert descriptor_range_text(descs['model']) == ''


# -- the documented parameters file ---------------------------------------------------------
def test_parameters_file_holds_the_table_at_its_defaults():
    data = yaml.load(PARAMS_FILE.read_text(), Loader=params._Loader)
    flat = params._flatten(data['kc_node']['ros__parameters'], str(PARAMS_FILE))
    assert list(sorted(flat)) == sorted(PARAMS)
    for p in TABLE:
        assert flat[p.name] == p.default and type(flat[p.name]) is type(p.default), p.name


def test_parameters_file_comments_give_each_unit():
    lines = PARAMS_FILE.read_text().splitlines()
    for p in TABLE:
        leaf = p.name.rsplit('.', 1)[-1]
        row = next(i for i, ln in enumerate(lines)
                   if re.match(rf'\s*{re.escape(leaf)}:', ln)
                   and (p.name.count('.') == 0) == (not ln.startswith(' ' * 6)))
        comment = ' '.join(ln.split('#', 1)[-1] for ln in lines[row - 2:row + 3] if '#' in ln)
        for unit in p.unit.split() if p.unit not in ('', 'frames', 'messages') else ():
            assert unit in comment, (p.name, unit)
