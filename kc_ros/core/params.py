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
from kc_ros.core.projector import METHODS as PROJECTOR_METHODS
from kc_ros.core.smoother import check_newmark, newmark_from_cutoff
from kc_ros.core.yaml_files import load_yaml_file, load_yaml_text, MAX_DEPTH
from kc_ros.core.yaml_files import short_repr as _show


METHODS = PROJECTOR_METHODS + ('ekf',)
# The fewest frames 'auto' can tune on: the residual analysis needs 20 samples
# (kc_ros.core.tuning.MIN_SAMPLES) and the EKF likelihood as many after its 10-frame burn-in.
MIN_TUNING_FRAMES = 30
# The lowest non-zero cut-off: below it the pole pair at a mocap step size is 1 to the last
# bit (1 + a1 + a2 in smoother.newmark_from_cutoff rounds to 0).
MIN_CUTOFF_HZ = 0.01


@dataclass(frozen=True)
class Param:
    """
    One parameter of the node and the bag tool: a row of `TABLE`.

    Attributes
    ----------
    name : str
        Dotted name (``smoother.gamma``).
    type : type
        ``str``, ``int``, ``float`` or ``list`` (of strings): the ROS type of its value.
    default : object
        The default (``'auto'`` for a parameter whose default is chosen on the stream).
    text : str
        What it is and does, without its unit and range (`description` adds them).
    unit : str
        SI unit, ``'frames'``, or '' (dimensionless, or not a quantity).
    low, high : float or int or None
        The range; None: unbounded on that side.
    low_open, high_open : bool
        Whether that bound is excluded.
    auto : bool
        ``'auto'`` is allowed in place of a number (the ROS parameter is then dynamically
        typed).
    choices : tuple of str
        The allowed values of a string parameter; empty: any non-empty string.
    hint : str
        Said after the range in the error message (what a special value means).
    condition : str
        When the range applies: '' always (`validate` checks it); else the parameter is
        used only then, and its lower bound is part of a check of several parameters done
        by `validate` in that case (a necessary condition); its upper bound always holds.
    constraint : str
        A further condition involving other parameters, checked by `validate`.
    read_only : bool
        Fixed when the node starts.
    empty : bool
        '' is allowed.

    """

    name: str
    type: type
    default: object
    text: str
    unit: str = ''
    low: object = None
    high: object = None
    low_open: bool = False
    high_open: bool = False
    auto: bool = False
    choices: tuple = ()
    hint: str = ''
    condition: str = ''
    constraint: str = ''
    read_only: bool = False
    empty: bool = False

    def range_text(self):
        """The range as words: ``'> 0'``, ``'in (0, 1]'``, ``'an integer >= 1'``, ``''``."""
        if self.type is str:
            return f'one of {", ".join(self.choices)}' if self.choices else \
                'a string' if self.empty else 'a non-empty string'
        if self.type is list:
            return 'a list of distinct non-empty strings'
        low, high = _number(self.low), _number(self.high)
        if self.low is not None and self.high is not None:
            text = (f'in {"(" if self.low_open else "["}{low}, {high}'
                    f'{")" if self.high_open else "]"}')
        elif self.low is not None:
            text = f'{">" if self.low_open else ">="} {low}'
        elif self.high is not None:
            text = f'{"<" if self.high_open else "<="} {high}'
        else:
            text = ''
        return f'an integer {text}'.strip() if self.type is int else text

    def must_be(self):
        """What the error messages of `validate` say the value must be."""
        text = self.range_text() + (f' ({self.hint})' if self.hint else '')
        return text + " or 'auto'" if self.auto else text

    def contains(self, value, low=True):
        """Whether a number lies in the range (bounds as given, open or closed; `low`: both)."""
        if low and self.low is not None and (value < self.low
                                             or self.low_open and value == self.low):
            return False
        return self.high is None or not (value > self.high
                                         or self.high_open and value == self.high)

    @property
    def description(self):
        """``unit; text; range`` (the ROS descriptor's description, `SPEC`'s text)."""
        limits = self.range_text() if self.type is not str or self.choices else ''
        if self.auto:
            limits += " or 'auto'"
        if self.constraint:
            limits = f'{limits}, {self.constraint}' if limits else self.constraint
        if self.condition:
            limits += f' ({self.condition})'
        return '; '.join(part for part in (self.unit, self.text, limits) if part)


def _number(x):
    """A bound as written in the texts: 0, 1 and 3600, not 0.0, 1.0; 1e12 and 1e-6."""
    if x is None:
        return ''
    if float(x).is_integer() and (isinstance(x, int) or abs(x) < 1e5):
        return str(int(x))
    return f'{x:g}'.replace('e+', 'e').replace('e-0', 'e-').replace('e0', 'e')


_F = float
TABLE = (
    Param('model', str, 'fourbar.yaml', "model file; a relative path resolves against the "
          "parameters file's folder, then the package config folder"),
    Param('method', str, 'kcp', 'kcp (the paper: project all coordinates) | kc '
          '(Silva-Ambrosio: drivers held, Newton-Raphson for the rest) | ekf (extended Kalman '
          'filter on the independent coordinates, markers as measurements) | raw (no '
          'projection)', choices=METHODS),
    Param('smoother.gamma', _F, 3.5, 'Newmark gamma (eq. 6)', low=0.5, high=1.0e6,
          condition='used and checked when cutoff_hz is 0'),
    Param('smoother.beta', _F, 40.0, 'Newmark beta (eq. 5)', low=0.25, high=1.0e12,
          constraint='>= (1/2 + gamma)^2 / 4', condition='used and checked when cutoff_hz is 0'),
    Param('smoother.cutoff_hz', _F, 0.0, "> 0 derives gamma and beta from this cut-off and "
          "damping for each step size; 'auto' chooses it and the damping on the first "
          "tuning.frames frames (the pair whose consistent output best predicts the markers "
          "30 ms ahead)", unit='Hz', low=0.0, high=1.0e5, auto=True,
          hint=f'0 = use gamma and beta; else >= {MIN_CUTOFF_HZ:g}'),
    Param('smoother.damping', _F, 0.707, "damping ratio of the cut-off pole pair; chosen with "
          "the cut-off when cutoff_hz is 'auto'", low=0.0, high=1.0, low_open=True),
    Param('smoother.lag_frames', int, 0, 'N > 0 publishes frame n - N smoothed with the frames '
          'up to n (fixed-lag Rauch-Tung-Striebel smoother; for kcp, kc and raw it replaces '
          'Newmark by a constant-acceleration Kalman smoother per coordinate); 0 = causal',
          unit='frames', low=0, high=1000),
    Param('smoother.max_gap', _F, 0.2, 'a gap between frames longer than this restarts the '
          'smoother', unit='s', low=0.0, high=3600.0, low_open=True),
    Param('projection.penalty', _F, 1.0e6, 'penalty factor alpha of eqs. (10)-(12)', low=0.0,
          high=1.0e12, low_open=True),
    Param('projection.tolerance', _F, 1.0e-10, 'relative convergence tolerance (times the '
          'model length for |dq|, its square for |Phi|)', low=0.0, high=1.0, low_open=True),
    Param('projection.max_iterations', int, 50, 'position iterations per frame', low=1,
          high=1000),
    Param('kalman.measurement_noise', _F, 'auto', "standard deviation of a marker coordinate, "
          "for ekf and the lag smoother; 'auto': maximum likelihood of the innovations (ekf) "
          "or the residual analysis's noise level, on the first tuning.frames frames",
          unit='m', low=0.0, high=1.0e3, low_open=True, auto=True),
    Param('kalman.process_noise', _F, 'auto', "jerk noise density of the markers' motion (the "
          "square root of its spectral density q); the filter's cut-off is about "
          "(q / (r h))^(1/6) / (2 pi) Hz; 'auto' as kalman.measurement_noise",
          unit='m s^-2.5', low=0.0, high=1.0e9, low_open=True, auto=True),
    Param('tuning.frames', int, 100, "held at the start of a stream (and after a restart of "
          "the tuning) to choose the 'auto' values, then processed", unit='frames',
          low=MIN_TUNING_FRAMES, high=100000),
    Param('input.max_distance', _F, 0.0, 'a marker farther than this from its last estimate '
          'is treated as missing in that frame, and so always is one beyond 1e6 m or farther '
          'from most other markers than the model allows by 10 model lengths (its longest '
          'distance); 0 = 1e4 model lengths', unit='m', low=0.0, high=1.0e6,
          hint='0 = 1e4 model lengths'),
    Param('input.max_stamp_jump', _F, 1.0, 'a frame stamped more than this after the last '
          'accepted one is dropped (reason stamp_jump) without moving the clock', unit='s',
          low=1.0e-3, high=86400.0),
    Param('input.stamp_jump_frames', int, 10, 'this many stamp_jump frames in a row restart '
          'the stream at the new time (counted in resets)', unit='frames', low=1, high=100000),
    Param('outliers.threshold', _F, 0.0, '> 0: a marker farther than this from the consistent '
          'model is down-weighted (weight (threshold / distance)^2, 0 beyond 3 thresholds) and '
          'the frame projected again; 0 = off', unit='m', low=0.0, high=1.0e6, hint='0 = off'),
    Param('outliers.iterations', int, 3, 'reweighting passes per frame', low=1, high=20),
    Param('calibration.frames', int, 0, '> 0 calibrates a model with open lengths from the '
          'first frames of the stream (they are dropped, reason calibrating); 0 = such a model '
          'is refused', unit='frames', low=0, high=1000000),
    Param('input.type', str, 'pointcloud', 'pointcloud (sensor_msgs/PointCloud2) | '
          'mocap4r2_markers (mocap4r2_msgs/Markers)',
          choices=('pointcloud', 'mocap4r2_markers'), read_only=True),
    Param('input.marker_names', list, [], "pointcloud: the names of the cloud's points "
          "(others ignored); empty = model order"),
    Param('input.mapping_file', str, '', 'mocap4r2_markers: YAML index -> name, for '
          'markers without a name', empty=True, hint="'' = none"),
    Param('qos_depth', int, 100, 'queue depth of the subscription and the publishers; fixed '
          'when the node starts', unit='messages', low=1, high=10000, read_only=True),
    Param('diagnostics_period', _F, 1.0, 'time between /diagnostics messages; the node sends '
          'one at most every 1 ms, and below 0.1 s only after frames came in (a short period '
          'gives one after each frame)', unit='s', low=1.0e-6, high=3600.0),
    Param('diagnostics.min_converged', _F, 0.95, 'WARN below this converged share of the '
          "period's estimates", low=0.0, high=1.0),
    Param('diagnostics.max_dropped', _F, 0.05, "WARN above this dropped share of the period's "
          'frames', low=0.0, high=1.0),
)
PARAMS = MappingProxyType({p.name: p for p in TABLE})
# name: (default, description with unit and range)
SPEC = {p.name: (p.default, p.description) for p in TABLE}
AUTO = tuple(p.name for p in TABLE if p.auto)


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
