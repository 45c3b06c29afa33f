"""
Parameters shared by the node and the bag tool (the ROS parameters file).

The file is a ROS 2 parameters file (``kc_node: ros__parameters: ...``;
``/**`` is accepted too, and so is a bare mapping). Nested keys are
flattened to dotted names (``smoother.gamma``), the names used by
``load_params(None, overrides=...)``, by ``-p`` on the node's command line
and by ``set_parameters``.
"""

from collections.abc import Mapping
from dataclasses import dataclass, field
import math
from pathlib import Path
from types import MappingProxyType

from kc_ros.core.config_files import config_dirs, config_path, resolve_config_path  # noqa: F401
from kc_ros.core.errors import ParamError
from kc_ros.core.param_table import (  # noqa: F401
    AUTO, METHODS, MIN_CUTOFF_HZ, MIN_TUNING_FRAMES, Param, PARAMS, SPEC, TABLE)
from kc_ros.core.smoother import check_newmark, newmark_from_cutoff
from kc_ros.core.yaml_files import load_yaml_file, load_yaml_text, MAX_DEPTH
from kc_ros.core.yaml_files import short_repr as _show


@dataclass(frozen=True)
class Params:
    """
    Validated parameters (immutable); read them as ``params['smoother.gamma']``.

    Attributes
    ----------
    values : mapping
        Dotted name -> value, every name of `TABLE`.
    source : str
        The parameters file, or '<defaults>'.
    base_dir : Path or None
        Folder of the parameters file (for relative model paths).

    """

    values: MappingProxyType
    source: str = '<defaults>'
    base_dir: Path = field(default=None)

    def __getitem__(self, name):
        return self.values[name]

    def as_dict(self):
        """Plain dictionary of dotted name -> value."""
        return dict(self.values)

    def replace(self, overrides):
        """Return new validated parameters with `overrides` (dotted names) applied."""
        merged = dict(self.values)
        merged.update(_flatten(overrides, self.source))
        return Params(MappingProxyType(validate(merged, self.source)), self.source,
                      self.base_dir)

    def model_path(self):
        """Resolve the `model` parameter to an existing file."""
        return resolve_config_path(self['model'], self.base_dir, 'model')


def _flatten(mapping, source, prefix=''):
    """Nested mappings -> dotted names (a ROS file's nesting, or overrides given in code)."""
    if mapping is None:
        return {}
    if not isinstance(mapping, Mapping):
        where = f'{prefix[:-1]}: ' if prefix else ''
        raise ParamError(f'{source}: {where}parameters must be a mapping of names to values, '
                         f'got {_show(mapping)}')
    if prefix.count('.') >= MAX_DEPTH:   # no parameter is that deep (a cycle in code is)
        raise ParamError(f'{source}: unknown parameter {_show(prefix[:-1])} (nested deeper '
                         f'than {MAX_DEPTH} levels)')
    out = {}
    for key, value in mapping.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            out.update(_flatten(value, source, name + '.'))
        else:
            out[name] = value
    return out


def validate(values, source='<parameters>'):
    """
    Check every value of a flat parameter dictionary against `TABLE`.

    Parameters
    ----------
    values : dict
        Dotted name -> value; a missing name takes its default.
    source : str, optional
        Where the values come from, the start of every message.

    Returns
    -------
    dict
        Every name of `TABLE`, ints as int and numbers as float.

    Raises
    ------
    ParamError
        ``'{source}: {name}: must be ..., got {value!r}'`` (a long value cut short).

    """
    unknown = sorted((name for name in values if name not in PARAMS), key=repr)
    if unknown:
        raise ParamError(f'{source}: unknown parameter {_show(unknown[0])} '
                         f'(known: {", ".join(PARAMS)})')
    out = {p.name: values.get(p.name, p.default) for p in TABLE}
    for p in TABLE:
        out[p.name] = _typed(p, out[p.name], source)
    for p in TABLE:
        if p.choices and out[p.name] not in p.choices:
            raise ParamError(f'{source}: {p.name}: must be {p.must_be()}, '
                             f'got {_show(out[p.name])}')
    cutoff = out['smoother.cutoff_hz']
    p = PARAMS['smoother.cutoff_hz']
    if cutoff != 'auto' and (not p.contains(cutoff) or 0 < cutoff < MIN_CUTOFF_HZ):
        raise ParamError(f'{source}: {p.name}: must be {p.must_be()}, got {cutoff!r}')
    try:
        if cutoff != 'auto' and cutoff > 0:
            # The step size is only known from the stream (a cut-off above its Nyquist
            # frequency drops frames with that reason); check the map well below Nyquist.
            # This checks the damping too, saying why it must be in (0, 1].
            newmark_from_cutoff(cutoff, out['smoother.damping'], 0.1 / cutoff)
    except ParamError as exc:
        raise ParamError(f'{source}: {exc}') from None
    for p in TABLE:
        value = out[p.name]
        # gamma and beta: their upper bounds here, used or not; where used (cutoff_hz 0),
        # the stability region below stands for their lower bounds, its message says why
        if p.type is float and value != 'auto' and not p.contains(value, low=not p.condition):
            raise ParamError(f'{source}: {p.name}: must be {p.must_be()}, got {value!r}')
    if cutoff == 0:
        try:
            check_newmark(out['smoother.gamma'], out['smoother.beta'])
        except ParamError as exc:
            raise ParamError(f'{source}: {exc}') from None
    return out


def _typed(p, value, source):
    """The value of parameter `p` as its type, its type and integer range checked."""
    if p.type is str:
        if value is False and 'off' in p.choices:
            return 'off'     # YAML 1.1 reads an unquoted off as false
        if not isinstance(value, str) or not (value or p.empty):
            raise ParamError(f'{source}: {p.name}: must be {p.range_text()}, '
                             f'got {_show(value)}')
        return value
    if p.type is list:
        if not isinstance(value, (list, tuple)) or len(set(map(str, value))) < len(value) \
                or not all(isinstance(v, str) and v for v in value):
            raise ParamError(f'{source}: {p.name}: must be {p.range_text()}, '
                             f'got {_show(value)}')
        return list(value)
    if p.auto and isinstance(value, str):
        if value != 'auto':
            raise ParamError(f"{source}: {p.name}: must be a number or 'auto', "
                             f"got {_show(value)}")
        return value
    # True is an int in Python, not a number here; an int beyond a float's range is no
    # finite number either (math.isfinite would raise OverflowError on it).
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            abs(value) < 1e300 if isinstance(value, int) else math.isfinite(value)):
        raise ParamError(f'{source}: {p.name}: must be a finite number, got {_show(value)}')
    if p.type is float:
        return float(value)
    if int(value) != value or not p.contains(value):
        raise ParamError(f'{source}: {p.name}: must be {p.must_be()}, got {_show(value)}')
    return int(value)


def load_params(path=None, overrides=None):
    """
    Load a ROS parameters file, apply overrides and validate.

    Parameters
    ----------
    path : str or Path, optional
        The parameters file (``config/kc_node.yaml``); defaults if None.
    overrides : dict, optional
        Dotted names (or nested dictionaries) that replace file values.

    Returns
    -------
    Params

    Raises
    ------
    ParamError
        Naming the file and the parameter.

    """
    values, source, base = {}, '<defaults>', None
    if path is not None:
        path = Path(path)
        source = str(path)
        data = load_yaml_file(path, ParamError, 'parameters file')
        base = path.resolve().parent
        values = _flatten(_node_section(data, source), source)
    if overrides:
        values.update(_flatten(overrides, source))
    return Params(MappingProxyType(validate(values, source)), source, base)


def parse_override(text):
    """``'name:=value'`` -> (name, value), the value read as YAML (as ``ros2 run -p``)."""
    name, sep, value = str(text).partition(':=')
    if not sep or not name:
        raise ParamError(f'parameter override {_show(text)}: expected NAME:=VALUE')
    return name.strip(), load_yaml_text(value, f'parameter override {_show(text)}', ParamError)


def _node_section(data, source, node_name='kc_node'):
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ParamError(f'{source}: a parameters file must be a mapping, got a '
                         f'{type(data).__name__}')
    for key in (node_name, '/' + node_name, '/**'):
        section = data.get(key)
        if isinstance(section, dict):
            if 'ros__parameters' not in section:
                raise ParamError(f'{source}: {key}: missing ros__parameters')
            params = section['ros__parameters']
            if params is not None and not isinstance(params, dict):
                raise ParamError(f'{source}: {key}: ros__parameters must be a mapping of '
                                 f'names to values, got {_show(params)}')
            return params or {}
    if any(isinstance(v, dict) and 'ros__parameters' in v for v in data.values()):
        raise ParamError(f'{source}: no section for node {node_name!r} or /** '
                         f'(found {_show(", ".join(data))[1:-1]})')
    return data
