"""
Parameters shared by the node and the bag tool (the ROS parameters file).

The file is a ROS 2 parameters file (``kc_node: ros__parameters: ...``;
``/**`` is accepted too, and so is a bare mapping). Nested keys are
flattened to dotted names (``smoother.gamma``), the names used by
``load_params(None, overrides=...)``, by ``-p`` on the node's command line
and by ``set_parameters``.
"""

from dataclasses import dataclass, field
import math
import os
from pathlib import Path
import re
import sys
from types import MappingProxyType

import yaml

from kc_ros.core.errors import ParamError
from kc_ros.core.projector import METHODS as PROJECTOR_METHODS
from kc_ros.core.smoother import check_newmark, newmark_from_cutoff


class _Loader(yaml.SafeLoader):
    """YAML 1.1 loader that also reads exponents without a sign (1.0e6) as floats, as ROS does."""


_Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'''^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$''', re.X),
    list('-+0123456789.'))

# name: (default, description with units)
SPEC = {
    'model': ('fourbar.yaml', 'model file; a relative path resolves against the parameters '
                              "file's folder, then the package config folder"),
    'method': ('kcp', 'kcp (the paper: project all coordinates) | kc (Silva-Ambrosio: drivers '
                      'held, Newton-Raphson for the rest) | ekf (extended Kalman filter on '
                      'the independent coordinates, markers as measurements) | raw (no '
                      'projection)'),
    'smoother.gamma': (3.5, 'Newmark gamma (eq. 6), >= 1/2; used when cutoff_hz is 0'),
    'smoother.beta': (40.0, 'Newmark beta (eq. 5), >= (1/2 + gamma)^2 / 4; used when '
                            'cutoff_hz is 0'),
    'smoother.cutoff_hz': (0.0, "Hz; > 0 derives gamma and beta from this cut-off and damping "
                                "for each step size; 'auto' chooses it and the damping on the "
                                "first tuning.frames frames (the pair whose consistent output "
                                "best predicts the markers 30 ms ahead)"),
    'smoother.damping': (0.707, "damping ratio of the cut-off pole pair, in (0, 1]; chosen "
                                "with the cut-off when cutoff_hz is 'auto'"),
    'smoother.lag_frames': (0, 'frames: N > 0 publishes frame n - N smoothed with the frames up '
                               'to n (fixed-lag Rauch-Tung-Striebel smoother; for kcp, kc and '
                               'raw it replaces Newmark by a constant-acceleration Kalman '
                               'smoother per coordinate); 0 = causal'),
    'smoother.max_gap': (0.2, 's; a gap between frames longer than this restarts the smoother'),
    'projection.penalty': (1.0e6, 'penalty factor alpha of eqs. (10)-(12), > 0'),
    'projection.tolerance': (1.0e-10, 'relative convergence tolerance (times the model length '
                                      'for |dq|, its square for |Phi|), > 0'),
    'projection.max_iterations': (50, 'position iterations per frame, >= 1'),
    'kalman.measurement_noise': ('auto', "m; standard deviation of a marker coordinate, for ekf "
                                         "and the lag smoother; 'auto': maximum likelihood of "
                                         "the innovations (ekf) or the residual analysis's "
                                         "noise level, on the first tuning.frames frames"),
    'kalman.process_noise': ('auto', "m s^-2.5; jerk noise density of the markers' motion (the "
                                     "square root of its spectral density q); the filter's "
                                     "cut-off is about (q / (r h))^(1/6) / (2 pi) Hz; 'auto' as "
                                     "kalman.measurement_noise"),
    'tuning.frames': (100, "frames held at the start of a stream (and after a restart of the "
                           "tuning) to choose the 'auto' values, then processed; >= 30"),
    'outliers.threshold': (0.0, 'm; > 0: a marker farther than this from the consistent model '
                                'is down-weighted (weight (threshold / distance)^2, 0 beyond 3 '
                                'thresholds) and the '
                                'frame projected again; 0 = off'),
    'outliers.iterations': (3, 'reweighting passes per frame, >= 1'),
    'calibration.frames': (0, 'frames: > 0 calibrates a model with open lengths from the first '
                              'frames of the stream (they are dropped, reason calibrating); '
                              '0 = such a model is refused'),
    'qos_depth': (100, 'queue depth of the subscription and the publishers, >= 1'),
    'diagnostics_period': (1.0, 's between /diagnostics messages, > 0'),
}
# The fewest frames 'auto' can tune on: the residual analysis needs 20 samples
# (kc_ros.core.tuning.MIN_SAMPLES) and the EKF likelihood as many after its 10-frame burn-in.
MIN_TUNING_FRAMES = 30
_INT_MIN = {'tuning.frames': MIN_TUNING_FRAMES}
_INTS = ('projection.max_iterations', 'qos_depth', 'outliers.iterations', 'tuning.frames')
_NON_NEGATIVE_INTS = ('calibration.frames', 'smoother.lag_frames')
AUTO = ('smoother.cutoff_hz', 'kalman.measurement_noise', 'kalman.process_noise')
METHODS = PROJECTOR_METHODS + ('ekf',)


@dataclass(frozen=True)
class Params:
    """
    Validated parameters (immutable); read them as ``params['smoother.gamma']``.

    Attributes
    ----------
    values : mapping
        Dotted name -> value, every name of `SPEC`.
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
    out = {}
    for key, value in (mapping or {}).items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(_flatten(value, source, name + '.'))
        else:
            out[name] = value
    return out


def validate(values, source='<parameters>'):
    """Check every value of a flat parameter dictionary; return it with types normalised."""
    unknown = sorted(set(values) - set(SPEC))
    if unknown:
        raise ParamError(f'{source}: unknown parameter {unknown[0]!r} '
                         f'(known: {", ".join(SPEC)})')
    out = {name: values.get(name, default) for name, (default, _) in SPEC.items()}
    for name, value in out.items():
        if name in ('model', 'method'):
            if not isinstance(value, str) or not value:
                raise ParamError(f'{source}: {name}: must be a non-empty string, got {value!r}')
            continue
        if name in AUTO and isinstance(value, str):
            if value != 'auto':
                raise ParamError(f"{source}: {name}: must be a number or 'auto', got {value!r}")
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            raise ParamError(f'{source}: {name}: must be a finite number, got {value!r}')
        if name in _INTS or name in _NON_NEGATIVE_INTS:
            low = _INT_MIN.get(name, 1 if name in _INTS else 0)
            if int(value) != value or value < low:
                raise ParamError(f'{source}: {name}: must be an integer >= {low}, '
                                 f'got {value!r}')
            out[name] = int(value)
        else:
            out[name] = float(value)
    if out['method'] not in METHODS:
        raise ParamError(f'{source}: method: must be one of {", ".join(METHODS)}, '
                         f'got {out["method"]!r}')
    for name in ('projection.penalty', 'projection.tolerance', 'smoother.max_gap',
                 'diagnostics_period'):
        if out[name] <= 0:
            raise ParamError(f'{source}: {name}: must be > 0, got {out[name]!r}')
    if out['outliers.threshold'] < 0:
        raise ParamError(f'{source}: outliers.threshold: must be >= 0 (0 = off), '
                         f'got {out["outliers.threshold"]!r}')
    for name in ('kalman.measurement_noise', 'kalman.process_noise'):
        if out[name] != 'auto' and out[name] <= 0:
            raise ParamError(f"{source}: {name}: must be > 0 or 'auto', got {out[name]!r}")
    cutoff = out['smoother.cutoff_hz']
    if cutoff != 'auto' and cutoff < 0:
        raise ParamError(f"{source}: smoother.cutoff_hz: must be >= 0 (0 = use gamma and beta) "
                         f"or 'auto', got {cutoff!r}")
    try:
        if cutoff == 'auto':
            if not 0 < out['smoother.damping'] <= 1:
                raise ParamError(f'smoother.damping: must be in (0, 1], '
                                 f'got {out["smoother.damping"]!r}')
        elif out['smoother.cutoff_hz'] > 0:
            # The step size is only known from the stream (a cut-off above its Nyquist
            # frequency drops frames with that reason); check the map well below Nyquist.
            newmark_from_cutoff(out['smoother.cutoff_hz'], out['smoother.damping'],
                                0.1 / out['smoother.cutoff_hz'])
        else:
            if not 0 < out['smoother.damping'] <= 1:
                raise ParamError(f'smoother.damping: must be in (0, 1], '
                                 f'got {out["smoother.damping"]!r}')
            check_newmark(out['smoother.gamma'], out['smoother.beta'])
    except ParamError as exc:
        raise ParamError(f'{source}: {exc}') from None
    return out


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
        base = path.resolve().parent
        try:
            data = yaml.load(path.read_text(), Loader=_Loader)
        except OSError as exc:
            raise ParamError(f'{path}: cannot read parameters file ({exc.strerror or exc})') \
                from None
        except yaml.YAMLError as exc:
            raise ParamError(f'{path}: not valid YAML ({exc})') from None
        values = _flatten(_node_section(data, source), source)
    if overrides:
        values.update(_flatten(overrides, source))
    return Params(MappingProxyType(validate(values, source)), source, base)


def parse_override(text):
    """``'name:=value'`` -> (name, value), the value read as YAML (as ``ros2 run -p``)."""
    name, sep, value = str(text).partition(':=')
    if not sep or not name:
        raise ParamError(f'parameter override {text!r}: expected NAME:=VALUE')
    try:
        return name.strip(), yaml.load(value, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise ParamError(f'parameter override {text!r}: not a YAML value ({exc})') from None


def _node_section(data, source, node_name='kc_node'):
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ParamError(f'{source}: a parameters file must be a mapping')
    for key in (node_name, '/' + node_name, '/**'):
        section = data.get(key)
        if isinstance(section, dict):
            if 'ros__parameters' not in section:
                raise ParamError(f'{source}: {key}: missing ros__parameters')
            return section['ros__parameters'] or {}
    if any(isinstance(v, dict) and 'ros__parameters' in v for v in data.values()):
        raise ParamError(f'{source}: no section for node {node_name!r} or /** '
                         f'(found {", ".join(map(str, data))})')
    return data


def config_dirs():
    """Folders searched for shipped config files: the source tree, then the installed share."""
    dirs = [Path(__file__).resolve().parents[2] / 'config']
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) + [sys.prefix]:
        if prefix:
            dirs.append(Path(prefix) / 'share' / 'kc_ros' / 'config')
    return [d for d in dirs if d.is_dir()]


def config_path(name):
    """Path of a shipped config file (e.g. 'fourbar.yaml')."""
    return resolve_config_path(name, None, 'config file')


def resolve_config_path(name, base_dir, what):
    """Resolve `name` against base_dir, the package config folders and the working folder."""
    p = Path(name).expanduser()
    if p.is_absolute():
        if p.is_file():
            return p
        raise ParamError(f'{what}: {p} does not exist')
    tried = ([base_dir] if base_dir else []) + config_dirs() + [Path.cwd()]
    for d in tried:
        if (d / p).is_file():
            return d / p
    raise ParamError(f'{what}: {name!r} not found (looked in {", ".join(map(str, tried))})')
