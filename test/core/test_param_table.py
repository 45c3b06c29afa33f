"""
The parameter table against what is made from it: `validate`, the node's descriptors,
`SPEC` and the documented parameters file ``config/kc_node.yaml``.
"""

import math
from pathlib import Path
import re

import numpy as np
import pytest

from kc_ros.core import params
from kc_ros.core.errors import ParamError
from kc_ros.core.params import (AUTO, MIN_CUTOFF_HZ, MIN_TUNING_FRAMES, PARAMS, SPEC, TABLE,
                                validate)
from kc_ros.core.yaml_files import load_yaml_file
from kc_ros.ros.conversions import descriptor_range_text, descriptors

PARAMS_FILE = Path(__file__).resolve().parents[2] / 'config' / 'kc_node.yaml'
NUMBERS = [p for p in TABLE if p.type in (int, float)]
BOUNDED = [p for p in NUMBERS if p.low is not None or p.high is not None]
# Where gamma and beta are used (cutoff_hz 0): their lower bounds are the stability region's,
# beta's at gamma = 1/2; gamma's upper bound is stable with beta at its upper bound.
CONTEXT = {'smoother.beta': {'smoother.gamma': 0.5}, 'smoother.gamma': {'smoother.beta': 1e12}}
# The first value above a lower bound that validate accepts, where it is not the bound's
# neighbour: a cut-off is 0 (gamma and beta) or at least MIN_CUTOFF_HZ.
FIRST_ABOVE = {'smoother.cutoff_hz': MIN_CUTOFF_HZ}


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
        assert p.type in (str, int, float, list), p.name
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
    assert [p.name for p in TABLE if p.read_only] == ['input.type', 'qos_depth']


def test_defaults_are_valid():
    assert validate({}) == {p.name: p.default for p in TABLE}
    assert all(p.contains(p.default) for p in NUMBERS if p.default != 'auto')


@pytest.mark.parametrize('p, text', [
    (PARAMS['smoother.damping'], 'in (0, 1]'), (PARAMS['projection.penalty'], 'in (0, 1e12]'),
    (PARAMS['tuning.frames'], 'an integer in [30, 100000]'),
    (PARAMS['smoother.gamma'], 'in [0.5, 1e6]'), (PARAMS['diagnostics_period'], 'in [1e-6, 3600]'),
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
        inside = FIRST_ABOVE.get(p.name) if direction < 0 else None
        assert accepts(p.name, inside or outside(bound, -direction)), (p.name, bound)


def test_every_number_is_bounded_on_both_sides():
    """No integer, time or other number is unbounded: 2**62 iterations would hang a frame."""
    for p in NUMBERS:
        assert p.low is not None and p.high is not None, p.name
        assert p.high <= (1e12 if p.type is float else 10**6), p.name


def test_a_cutoff_is_zero_or_at_least_the_minimum():
    for value in (0.0, MIN_CUTOFF_HZ, 5.0):
        assert accepts('smoother.cutoff_hz', value)
    for value in (1e-300, 5e-324, MIN_CUTOFF_HZ / 2):
        assert f'else >= {MIN_CUTOFF_HZ:g}' in refusal('smoother.cutoff_hz', value)


def test_unused_gamma_and_beta_are_held_to_their_upper_bounds():
    """With a cut-off, gamma and beta are unused: their stability is not checked, their size is."""
    with_cutoff = {'smoother.cutoff_hz': 5.0}
    validate({**with_cutoff, 'smoother.gamma': 0.1, 'smoother.beta': 0.0})
    for name, value in (('smoother.gamma', 1.0e200), ('smoother.beta', 1.0e300)):
        with pytest.raises(ParamError, match=re.escape(f'{name}: must be in [')):
            validate({**with_cutoff, name: value})
        with pytest.raises(ParamError, match=re.escape(f'{name}: ')):
            validate({name: value})   # used: no OverflowError from (1/2 + gamma)^2


HOSTILE = [1e308, -1e308, math.inf, -math.inf, math.nan, 2**62, -2**62, 10**400, True, False,
           '1e3', 'x' * 100000, None, [1.0], {'a': 1.0}, b'1', 1j]


@pytest.mark.parametrize('p', NUMBERS, ids=lambda p: p.name)
def test_hostile_values_are_refused_with_the_name(p):
    for value in HOSTILE:
        try:
            out = validate({**CONTEXT.get(p.name, {}), p.name: value})
        except ParamError as exc:
            message = str(exc)
            assert message.startswith(f'<parameters>: {p.name}: ') or (
                p.name in ('smoother.gamma', 'smoother.beta') and 'stability' in message), \
                (p.name, value, message)
            assert len(message) < 400, (p.name, message[:80])   # a huge value is cut short
        else:
            raise AssertionError(f'{p.name} accepted {value!r:.40}: {out[p.name]!r:.40}')


@pytest.mark.parametrize('name', [p.name for p in TABLE if p.type is str])
def test_hostile_strings_are_refused_with_the_name(name):
    for value in ('' if not PARAMS[name].empty else [''], None, 5, True, ['kcp'],
                  'x' * 100000):
        message = refusal(name, value) if name not in ('model', 'input.mapping_file') \
            or value != 'x' * 100000 else None
        if message is not None:
            assert message.startswith(f'<parameters>: {name}: ') and len(message) < 400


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
    assert descriptor_range_text(descs['projection.penalty']) == 'in [0.0, 1000000000000.0]'
    assert descriptor_range_text(descs['smoother.damping']) == 'in [0.0, 1.0]'
    assert descriptor_range_text(descs['tuning.frames']) == f'in [{MIN_TUNING_FRAMES}, 100000]'
    assert descriptor_range_text(descs['model']) == ''


# -- the documented parameters file ---------------------------------------------------------
def test_parameters_file_holds_the_table_at_its_defaults():
    data = load_yaml_file(PARAMS_FILE, ParamError)
    flat = params._flatten(data['/**']['ros__parameters'], str(PARAMS_FILE))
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
