"""
The table of the parameters of the node and the bag tool: one `Param` per row.

Everything made of the parameters comes from `TABLE`: validation
(`kc_ros.core.params.validate`), the node's descriptors, `SPEC` and the documented
parameters file. `kc_ros.core.params` re-exports every name defined here.
"""

from dataclasses import dataclass
from types import MappingProxyType

from kc_ros.core.projector import METHODS as PROJECTOR_METHODS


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
    Param('input.labelling', str, 'off', "off: frames come labelled, in model order | repair: "
          "labelled, and labels exchanged between markers are swapped back where the "
          "prediction and the model's distances say so by a clear margin | full: unlabelled "
          "clouds of any number of points in any order (ghosts, occluded markers), labelled on "
          "the prediction and the model's distances, from the distances alone at the start "
          "and after a long occlusion; 'off' must be quoted in YAML",
          choices=('off', 'repair', 'full')),
    Param('labelling.gate', _F, 5.0, "a point farther from a marker's prediction than this many "
          'spreads (per coordinate) is not that marker', low=1.0, high=1000.0),
    Param('labelling.min_spread', _F, 0.005, "least spread of a marker's prediction (its "
          'spread is the RMS of its recent prediction errors per coordinate)', unit='m',
          low=0.0, high=1.0e3, low_open=True),
    Param('labelling.distance_tolerance', _F, 0.015, 'a distance between two markers (or a '
          "marker and a fixed point) within this of the model's holds; a marker out of most "
          'of its distances loses its point', unit='m', low=0.0, high=1.0e3, low_open=True),
    Param('labelling.repair_ratio', _F, 0.5, 'repair: labels are exchanged only if that costs '
          'at most this share of the labels as given (cost: distance from the prediction '
          'plus distance errors, metres)', low=0.0, high=1.0, low_open=True, high_open=True),
    Param('labelling.repair_margin', _F, 0.01, 'repair: and only if it costs at least this '
          'much less', unit='m', low=0.0, high=1.0e3, low_open=True),
    Param('labelling.reacquire_frames', int, 10, 'full: a marker not seen for more frames than '
          'this (its body neither) has no usable prediction: it is found by the distances '
          'alone', unit='frames', low=1, high=100000),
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
