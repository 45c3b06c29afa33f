"""
Model files: load, validate and describe a multibody model.

A model (DESIGN.md, Model file) lists measured markers, fixed ground points,
unmeasured points (joint centres), links of constant length, rigid bodies
(clusters whose pairwise distances are constant), angle coordinates and the
drivers of the KC baseline. The loaded `Model` is immutable; a stream's
state lives in a `Pipeline`.
"""

from dataclasses import dataclass, field, replace
from pathlib import Path
import itertools
import math

import numpy as np
import yaml

from kc_ros.core.constraints import Constraints
from kc_ros.core.errors import ModelError
from kc_ros.core.placement import kabsch, parse_rule, place

_TOP_KEYS = ('name', 'dimension', 'markers', 'fixed', 'points', 'links', 'bodies', 'angles',
             'drivers', 'weights', 'calibration', 'calibration_markers')
_ANGLE_KEYS = ('vector', 'reference', 'axis')


@dataclass(frozen=True)
class Model:
    """
    A validated multibody model (immutable).

    Attributes
    ----------
    name : str
    dimension : int
        2 (planar, x-y) or 3.
    marker_names, unmeasured_names, angle_names : tuple of str
    point_names : tuple of str
        Markers, then unmeasured points: the rows of every point output.
    fixed_names : tuple of str
    fixed : ndarray, shape (n_fixed, 3)
        Ground points, metres (z = 0 in 2D).
    coordinate_names : tuple of str
        ``P.x, P.y[, P.z]`` for each point, then the angles.
    pairs : ndarray of int, shape (n_dist, 2)
        Distance constraints (links, then body pairs); indices past n_points
        are fixed points.
    lengths : ndarray, shape (n_dist,)
        Their lengths, metres; NaN where still to be calibrated.
    pair_sources : tuple of str
        For each distance, the link or body it comes from ('link' or the body name).
    driver_names : tuple of str
    weights : ndarray, shape (n_coords,)
        Diagonal of W for the measured coordinates (default 1.0).
    point_rules : dict
        Placement rules of unmeasured points for calibration (`kc_ros.core.placement`).
    bodies : dict
        Body name -> its point names.
    calibration_markers : tuple of str
        Markers seen only in calibration trials (e.g. epicondyles), usable in rules.
    shapes : dict
        After calibration: body -> its rigid shape (n_points_of_body, 3), in the order of
        ``bodies[name]``: places missing markers and joint centres at a stream's start.
    constraints : Constraints
    source : str
        The file the model came from ('<dict>' otherwise).

    """

    name: str
    dimension: int
    marker_names: tuple
    unmeasured_names: tuple
    fixed_names: tuple
    fixed: np.ndarray
    angle_names: tuple
    pairs: np.ndarray
    lengths: np.ndarray
    pair_sources: tuple
    angle_points: tuple
    driver_names: tuple
    weights: np.ndarray
    point_rules: dict
    bodies: dict
    calibration_markers: tuple
    point_specs: dict
    source: str
    constraints: Constraints = field(repr=False, compare=False)
    shapes: dict = field(default_factory=dict, compare=False)

    @property
    def point_names(self):
        return self.marker_names + self.unmeasured_names

    @property
    def n_markers(self):
        return len(self.marker_names)

    @property
    def n_points(self):
        return len(self.point_names)

    @property
    def n_angles(self):
        return len(self.angle_names)

    @property
    def n_coords(self):
        return self.n_points * self.dimension + self.n_angles

    @property
    def coordinate_names(self):
        axes = 'xyz'[:self.dimension]
        return tuple(f'{p}.{c}' for p in self.point_names for c in axes) + self.angle_names

    @property
    def angle_index(self):
        """Indices of the angle coordinates in q."""
        return np.arange(self.n_points * self.dimension, self.n_coords)

    @property
    def driver_index(self):
        """Indices of the driver angles in q."""
        base = self.n_points * self.dimension
        return np.array([base + self.angle_names.index(d) for d in self.driver_names], int)

    @property
    def needs_calibration(self):
        """True while some distance is still open (NaN)."""
        return bool(np.isnan(self.lengths).any())

    @property
    def length_scale(self):
        """A characteristic length of the model, metres (for relative tolerances)."""
        known = self.lengths[np.isfinite(self.lengths)]
        return float(known.max()) if known.size else 1.0

    def with_lengths(self, lengths):
        """Return the model with the distance lengths replaced (e.g. after calibration)."""
        lengths = np.array(lengths, float).reshape(self.lengths.shape)
        if np.any(lengths[np.isfinite(lengths)] <= 0):
            raise ModelError(f'{self.source}: calibrated lengths must be positive')
        lengths.flags.writeable = False
        return replace(self, lengths=lengths, constraints=self.constraints.with_lengths(lengths))


def _err(source, key, problem):
    return ModelError(f'{source}: {key}: {problem}')


def _name_list(source, key, value, allow_empty=True):
    if value is None and allow_empty:
        return []
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise _err(source, key, f'must be a list of names, got {value!r}')
    if not value and not allow_empty:
        raise _err(source, key, 'must not be empty')
    dup = sorted({v for v in value if value.count(v) > 1})
    if dup:
        raise _err(source, key, f'duplicate names {dup}')
    return list(value)


def _number(source, key, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _err(source, key, f'must be a finite number, got {value!r}')
    return float(value)


def _mapping(source, key, value):
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _err(source, key, f'must be a mapping, got {type(value).__name__}')
    return value


def load_model(path_or_dict, source=None):
    """
    Load and validate a model file.

    Parameters
    ----------
    path_or_dict : str, Path or dict
        A YAML model file (DESIGN.md schema) or the equivalent dictionary.
    source : str, optional
        Name used in error messages when a dictionary is given.

    Returns
    -------
    Model

    Raises
    ------
    ModelError
        With a message that names the file, the key and the problem.

    """
    if isinstance(path_or_dict, dict):
        return model_from_dict(path_or_dict, source or '<dict>')
    path = Path(path_or_dict)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ModelError(f'{path}: cannot read model file ({exc.strerror or exc})') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ModelError(f'{path}: not valid YAML ({exc})') from None
    return model_from_dict(data, str(path))


def model_from_dict(data, source='<dict>'):
    """Build a `Model` from the dictionary of a model file; see `load_model`."""
    if not isinstance(data, dict):
        raise ModelError(f'{source}: a model file must be a mapping at top level')
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise _err(source, unknown[0], f'unknown key (valid keys: {", ".join(_TOP_KEYS)})')
    name = data.get('name', Path(source).stem)
    if not isinstance(name, str) or not name:
        raise _err(source, 'name', f'must be a non-empty string, got {name!r}')
    dim = data.get('dimension')
    if isinstance(dim, bool) or not isinstance(dim, (int, float)) or dim not in (2, 3):
        raise _err(source, 'dimension', f'must be 2 or 3, got {dim!r}')
    dim = int(dim)

    markers = _name_list(source, 'markers', data.get('markers'), allow_empty=False)
    fixed_map = _mapping(source, 'fixed', data.get('fixed'))
    fixed_names, fixed = [], []
    for fname, pos in fixed_map.items():
        key = f'fixed.{fname}'
        if not isinstance(pos, (list, tuple)) or len(pos) != dim:
            raise _err(source, key, f'must be a list of {dim} coordinates (dimension {dim}), '
                                    f'got {pos!r}')
        xyz = [_number(source, key, v) for v in pos] + [0.0] * (3 - dim)
        fixed_names.append(str(fname))
        fixed.append(xyz)
    points_map = _mapping(source, 'points', data.get('points'))
    unmeasured = [str(p) for p in points_map]
    angles_map = _mapping(source, 'angles', data.get('angles'))
    angle_names = [str(a) for a in angles_map]

    everything = markers + fixed_names + unmeasured + angle_names
    dup = sorted({v for v in everything if everything.count(v) > 1})
    if dup:
        raise _err(source, 'markers/fixed/points/angles',
                   f'names must be unique across points and angles; repeated: {dup}')
    coord_points = markers + unmeasured
    index = {p: i for i, p in enumerate(coord_points)}
    index.update({f: len(coord_points) + i for i, f in enumerate(fixed_names)})

    def point(key, p):
        if p not in index:
            raise _err(source, key, f'unknown point {p!r} (known: {", ".join(index)})')
        return index[p]

    pairs, lengths, sources = [], [], []
    links = data.get('links') or []
    if not isinstance(links, list):
        raise _err(source, 'links', 'must be a list of [a, b, length]')
    for k, link in enumerate(links):
        key = f'links[{k}]'
        if not isinstance(link, (list, tuple)) or len(link) not in (2, 3):
            raise _err(source, key, f'must be [a, b, length] (length may be null), got {link!r}')
        a, b = link[0], link[1]
        ia, ib = point(key, a), point(key, b)
        if ia == ib:
            raise _err(source, key, f'links {a!r} to itself')
        if ia >= len(coord_points) and ib >= len(coord_points):
            raise _err(source, key, 'links two fixed points (a constant, not a constraint)')
        length = link[2] if len(link) == 3 else None
        if length is None:
            length = math.nan
        else:
            length = _number(source, key, length)
            if length <= 0:
                raise _err(source, key, f'length must be positive, got {length}')
        pairs.append((ia, ib))
        lengths.append(length)
        sources.append('link')
    bodies = {}
    for bname, members in _mapping(source, 'bodies', data.get('bodies')).items():
        key = f'bodies.{bname}'
        members = _name_list(source, key, members)
        if len(members) < 2:
            raise _err(source, key, 'a body needs at least two points')
        idx = [point(key, p) for p in members]
        bodies[str(bname)] = tuple(members)
        for ia, ib in itertools.combinations(idx, 2):
            if ia >= len(coord_points) and ib >= len(coord_points):
                continue
            pairs.append((ia, ib))
            lengths.append(math.nan)
            sources.append(str(bname))

    calib_markers = _name_list(source, 'calibration_markers', data.get('calibration_markers'))
    for c in calib_markers:
        if c in index or c in angle_names:
            raise _err(source, 'calibration_markers', f'{c!r} is already a model point or angle')
    known = set(markers) | set(fixed_names) | set(calib_markers)
    rules = {}
    for pname, rule in points_map.items():
        key = f'points.{pname}'
        r = parse_rule(source, key, _mapping(source, key, rule), known, bodies)
        if r is not None:
            rules[pname] = r
        known.add(pname)

    angle_rows = []
    n_cp = len(coord_points)
    for aname, spec in angles_map.items():
        key = f'angles.{aname}'
        spec = _mapping(source, key, spec)
        bad = sorted(set(spec) - set(_ANGLE_KEYS))
        if bad:
            raise _err(source, f'{key}.{bad[0]}', f'unknown key (valid: {", ".join(_ANGLE_KEYS)})')
        row = []
        for part in _ANGLE_KEYS:
            sub = f'{key}.{part}'
            value = spec.get(part)
            if value is None:
                if part == 'vector':
                    raise _err(source, sub, 'is required: [from, to]')
                if dim == 3:
                    raise _err(source, sub, 'is required in 3D: [from, to]')
                row += [-1, -2] if part == 'reference' else [-1, -3]
                continue
            if part == 'axis' and dim == 2:
                raise _err(source, sub, 'is only for 3D models (planar angles are about z)')
            ends = _name_list(source, sub, value)
            if len(ends) != 2 or ends[0] == ends[1]:
                raise _err(source, sub, f'must name two different points, got {value!r}')
            i0, i1 = point(sub, ends[0]), point(sub, ends[1])
            if part == 'vector' and i0 >= n_cp and i1 >= n_cp:
                raise _err(source, sub, 'joins two fixed points: the angle would be constant')
            row += [i0, i1]
        angle_rows.append(row)

    drivers = _name_list(source, 'drivers', data.get('drivers'))
    for d in drivers:
        if d not in angle_names:
            raise _err(source, 'drivers', f'{d!r} is not an angle (angles: {angle_names})')

    weights_map = _mapping(source, 'weights', data.get('weights'))
    axes = dim
    weights = np.ones(n_cp * dim + len(angle_names))
    for wname, w in weights_map.items():
        key = f'weights.{wname}'
        w = _number(source, key, w)
        if w < 0:
            raise _err(source, key, f'must be >= 0, got {w}')
        if wname in index and index[wname] < n_cp:
            i = index[wname]
            weights[i * axes:(i + 1) * axes] = w
        elif wname in angle_names:
            weights[n_cp * dim + angle_names.index(wname)] = w
        else:
            raise _err(source, key, 'not a marker, unmeasured point or angle of this model')
    for pname in unmeasured:
        i = index[pname]
        weights[i * dim:(i + 1) * dim] = 0.0   # never measured: solved from the constraints

    _check_determined(source, dim, coord_points, markers, pairs, angle_rows)

    shapes = _apply_calibration(source, data.get('calibration'), index, pairs, lengths,
                                bodies)
    pairs_arr = np.array(pairs, int).reshape(-1, 2)
    lengths_arr = np.array(lengths, float)
    fixed_arr = np.array(fixed, float).reshape(-1, 3)
    constraints = Constraints(dim, n_cp, fixed_arr, pairs_arr, lengths_arr,
                              np.array(angle_rows, int).reshape(-1, 6))
    for arr in (pairs_arr, lengths_arr, fixed_arr, weights):
        arr.flags.writeable = False
    return Model(name=name, dimension=dim, marker_names=tuple(markers),
                 unmeasured_names=tuple(unmeasured), fixed_names=tuple(fixed_names),
                 fixed=fixed_arr, angle_names=tuple(angle_names), pairs=pairs_arr,
                 lengths=lengths_arr, pair_sources=tuple(sources),
                 angle_points=tuple(tuple(r) for r in angle_rows),
                 driver_names=tuple(drivers), weights=weights, point_rules=rules,
                 bodies=bodies, calibration_markers=tuple(calib_markers),
                 point_specs={p: points_map[p] for p in unmeasured}, source=source,
                 constraints=constraints, shapes=shapes)


def _apply_calibration(source, calib, index, pairs, lengths, bodies):
    """
    Fill open distances from the ``calibration`` section; return its body shapes.

    ``calibration: {distances: [[a, b, L], ...], shapes: {BODY: [[x, y, z], ...]},
    spread: [...]}`` (a shape lists its body's points in the order of ``bodies``).
    """
    calib = _mapping(source, 'calibration', calib)
    bad = sorted(set(calib) - {'distances', 'spread', 'shapes'})
    if bad:
        raise _err(source, f'calibration.{bad[0]}',
                   'unknown key (valid: distances, spread, shapes)')
    shapes = {}
    for bname, shape in _mapping(source, 'calibration.shapes', calib.get('shapes')).items():
        key = f'calibration.shapes.{bname}'
        if bname not in bodies:
            raise _err(source, key, 'is not a body of this model')
        try:
            shapes[bname] = np.array(shape, float).reshape(len(bodies[bname]), 3)
        except (TypeError, ValueError):
            raise _err(source, key, f'must be one [x, y, z] per point of the body '
                                    f'({len(bodies[bname])})') from None
    where = {}
    for k, (ia, ib) in enumerate(pairs):
        where.setdefault(frozenset((ia, ib)), []).append(k)
    for n, entry in enumerate(calib.get('distances') or []):
        key = f'calibration.distances[{n}]'
        if not isinstance(entry, (list, tuple)) or len(entry) != 3:
            raise _err(source, key, f'must be [a, b, length], got {entry!r}')
        for p in entry[:2]:
            if p not in index:
                raise _err(source, key, f'unknown point {p!r}')
        length = _number(source, key, entry[2])
        if length <= 0:
            raise _err(source, key, f'length must be positive, got {length}')
        ks = where.get(frozenset((index[entry[0]], index[entry[1]])))
        if not ks:
            raise _err(source, key, f'{entry[0]}-{entry[1]} is not a link or body pair')
        for k in ks:
            if math.isnan(lengths[k]):
                lengths[k] = length
    return shapes


def save_model(model, path, spread=None, comment=None):
    """
    Write a model file, with its calibrated distances in a ``calibration`` section.

    Links are written with their (possibly calibrated) lengths, body distances in the
    section, with `spread` (the SD of each distance over the calibration trial) if given.
    """
    data = dict(model_dict(model))
    names = model.point_names + model.fixed_names
    dist = [[names[a], names[b], float(L)] for (a, b), L, src
            in zip(model.pairs, model.lengths, model.pair_sources)
            if src != 'link' and np.isfinite(L)]
    data['calibration'] = {'distances': dist}
    if model.shapes:
        data['calibration']['shapes'] = {b: s.tolist() for b, s in model.shapes.items()}
    if spread is not None:
        data['calibration']['spread'] = [float(x) for x in spread]
    head = ''.join(f'# {line}\n' for line in (comment or '').splitlines())
    Path(path).write_text(head + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def model_dict(model):
    """The dictionary of a model file describing `model` (without calibration)."""
    dim = model.dimension
    names = model.point_names + model.fixed_names
    angles = {}
    for aname, row in zip(model.angle_names, model.angle_points):
        spec = {'vector': [names[row[0]], names[row[1]]]}
        if row[2] >= 0:
            spec['reference'] = [names[row[2]], names[row[3]]]
        if row[4] >= 0:
            spec['axis'] = [names[row[4]], names[row[5]]]
        angles[aname] = spec
    links = [[names[a], names[b], None if not np.isfinite(L) else float(L)]
             for (a, b), L, src in zip(model.pairs, model.lengths, model.pair_sources)
             if src == 'link']
    points = {p: model.point_specs.get(p) for p in model.unmeasured_names}
    weights = {}
    for i, p in enumerate(model.marker_names):
        if model.weights[i * dim] != 1.0:
            weights[p] = float(model.weights[i * dim])
    base = model.n_points * dim
    for j, a in enumerate(model.angle_names):
        if model.weights[base + j] != 1.0:
            weights[a] = float(model.weights[base + j])
    return {'name': model.name, 'dimension': dim, 'markers': list(model.marker_names),
            'fixed': {f: [float(x) for x in model.fixed[i, :dim]]
                      for i, f in enumerate(model.fixed_names)},
            'points': points, 'links': links,
            'bodies': {b: list(m) for b, m in model.bodies.items()},
            'angles': angles, 'drivers': list(model.driver_names), 'weights': weights,
            **({'calibration_markers': list(model.calibration_markers)}
               if model.calibration_markers else {})}


def _check_determined(source, dim, coord_points, markers, pairs, angle_rows):
    """Refuse unmeasured points that the distance constraints cannot pin down."""
    n_cp = len(coord_points)
    partners = {i: set() for i in range(len(markers), n_cp)}
    for ia, ib in pairs:
        if ia in partners:
            partners[ia].add(ib)
        if ib in partners:
            partners[ib].add(ia)
    for i, others in partners.items():
        if len(others) < dim:
            raise _err(source, f'points.{coord_points[i]}',
                       f'is left free by the constraints: it is tied by distances to '
                       f'{len(others)} point(s), a {dim}D point needs at least {dim} '
                       f'(put it in bodies or links)')


def calibrate(model, markers, extra=None, min_fraction=0.5):
    """
    Fill the open lengths of a model from frames of marker data.

    Unmeasured points are placed by their rules (`kc_ros.core.placement`) in each
    frame first. The distances of a body come from one rigid shape, the
    coordinate-wise median of its frames aligned on each other (Kabsch) over the
    frames where all its points are seen: medians of the distances one by one
    are not, in general, the distances of any rigid shape once a body has more
    than four points, and the projection could then never satisfy them. A link
    of open length, or a body never fully seen, takes the median of its
    distance over the frames where both ends are seen.

    Parameters
    ----------
    model : Model
    markers : ndarray, shape (n_frames, n_markers, 3) or (n_frames, n_markers, dimension)
        Metres, NaN = missing, in model marker order.
    extra : dict, optional
        Calibration-only markers: name -> ndarray (n_frames, 3).
    min_fraction : float
        Minimum fraction of frames in which both ends of a distance must be seen.

    Returns
    -------
    calibrated : Model
    spread : ndarray, shape (n_dist,)
        Standard deviation over frames of each distance (metres): how rigid the body
        was in the calibration trial.

    """
    markers = np.asarray(markers, float)
    if markers.ndim != 3 or markers.shape[1] != model.n_markers:
        raise ModelError(f'{model.source}: calibration data must have shape '
                         f'(n_frames, {model.n_markers}, 3), got {markers.shape}')
    P = point_table(model, markers, extra)
    lengths = model.lengths.copy()
    spread = np.zeros_like(lengths)
    names = model.point_names + model.fixed_names
    index = {n: i for i, n in enumerate(names)}
    shapes = {b: _body_shape(P[:, [index[n] for n in pts]], min_fraction)
              for b, pts in model.bodies.items()}
    shapes = {b: s for b, s in shapes.items() if s is not None}
    for k, (ia, ib) in enumerate(model.pairs):
        d = np.linalg.norm(P[:, ia] - P[:, ib], axis=1)
        ok = np.isfinite(d)
        src = model.pair_sources[k]
        shape = shapes.get(src) if src != 'link' else None
        if np.isnan(model.lengths[k]) and shape is not None:
            members = model.bodies[src]
            a, b = members.index(names[ia]), members.index(names[ib])
            lengths[k] = float(np.linalg.norm(shape[a] - shape[b]))
        elif np.isnan(model.lengths[k]):
            if ok.mean() < min_fraction:
                raise ModelError(
                    f'{model.source}: cannot calibrate the distance {names[ia]}-{names[ib]}: '
                    f'both points seen in {ok.sum()} of {len(d)} frames')
            lengths[k] = float(np.median(d[ok]))
        spread[k] = float(np.std(d[ok])) if ok.any() else math.nan
    calibrated = model.with_lengths(lengths)
    return replace(calibrated, shapes=shapes), spread


def _body_shape(X, min_fraction):
    """
    Median rigid shape (n, 3) of a cluster seen in frames X (n_frames, n, 3).

    None when fewer than `min_fraction` of the frames see the whole cluster.
    """
    full = np.isfinite(X).all(axis=(1, 2))
    if not full.any() or full.mean() < min_fraction:
        return None
    F = X[full]
    ref = F[0] - F[0].mean(axis=0)
    aligned = np.empty_like(F)
    for _ in range(2):                 # align on the first frame, then on the median shape
        for k in range(len(F)):
            R, t = kabsch(F[k], ref)
            aligned[k] = F[k] @ R.T + t
        ref = np.median(aligned, axis=0)
    return ref


def fill_from_shapes(model, P, average=False):
    """
    Place unknown points of P (n_points, 3) by the calibrated body shapes, in place.

    Each body's shape is fitted (Kabsch) to its known points and gives the others; this is
    repeated so that a joint centre found from one body helps place the next. With
    `average`, a point of several bodies is the mean of what each body that sees three of
    its points predicts (the per-segment, "six degrees of freedom" estimate), else the
    first prediction is kept. Returns P.
    """
    index = {n: i for i, n in enumerate(model.point_names)}
    known = np.isfinite(P).all(axis=1)
    for _ in range(max(1, len(model.shapes))):
        votes = {}
        for bname, shape in model.shapes.items():
            members = model.bodies[bname]
            cols = [k for k, n in enumerate(members) if n in index]
            rows = np.array([index[members[k]] for k in cols], int)
            ok = known[rows]
            if ok.sum() >= 3 and not ok.all():
                mapped = _rigid_map(shape[cols][ok], P[rows[ok]], shape[cols][~ok])
                for r, x in zip(rows[~ok], mapped):
                    votes.setdefault(int(r), []).append(x)
        if not votes:
            break
        for r, xs in votes.items():
            P[r] = np.mean(xs, axis=0) if average else xs[0]
            known[r] = True
    return P


def _rigid_map(ref, cur, points):
    """Map `points` (k, 3) by the rigid motion that best takes `ref` to `cur` (Kabsch)."""
    R, t = kabsch(ref, cur)
    return points @ R.T + t


def _unwrap(a):
    """np.unwrap along axis 0 over the finite samples of each column (NaN kept)."""
    out = np.array(a, dtype=float)
    for j in range(out.shape[1]):
        ok = np.isfinite(out[:, j])
        out[ok, j] = np.unwrap(out[ok, j])
    return out


def raw_coordinates(model, markers):
    """
    Generalized coordinates from raw markers: marker coordinates and unwrapped raw angles.

    Unmeasured points (joint centres) are placed per segment from the raw markers by the
    calibrated body shapes (each body fitted on its own, a point shared by two bodies
    averaged: the usual inconsistent "six degrees of freedom" estimate); what cannot be
    placed, and angles that need it, are NaN. This is what the raw data say, for the
    benchmark's raw derivatives and for plots.

    Parameters
    ----------
    model : Model
    markers : ndarray, shape (n_frames, n_markers, 3)

    Returns
    -------
    ndarray, shape (n_frames, n_coords)

    """
    dim, n = model.dimension, markers.shape[0]
    Q = np.full((n, model.n_coords), np.nan)
    Q[:, :model.n_markers * dim] = markers[:, :, :dim].reshape(n, -1)
    if model.unmeasured_names and model.shapes:
        P = np.full((model.n_points, 3), np.nan)
        for k in range(n):
            P[:] = np.nan
            P[:model.n_markers, :dim] = markers[k, :, :dim]
            fill_from_shapes(model, P, average=True)
            Q[k, :model.n_points * dim] = P[:, :dim].ravel()
    cons = model.constraints
    first = model.n_points * dim
    if model.n_angles:
        for k in range(n):
            Q[k, first:] = cons.angle_values(Q[k])
        Q[:, first:] = _unwrap(Q[:, first:])
    return Q


def point_table(model, markers, extra=None):
    """
    Positions of markers, unmeasured points (by rule) and fixed points per frame.

    Returns an array of shape (n_frames, n_points + n_fixed, 3), NaN where unknown
    (an unmeasured point without a rule, or with a missing marker in its rule).
    """
    markers = np.asarray(markers, float)
    n_frames = markers.shape[0]
    dim = model.dimension
    n_all = model.n_points + len(model.fixed_names)
    P = np.full((n_frames, n_all + len(model.calibration_markers), 3), np.nan)
    P[:, :model.n_markers, :dim] = markers[:, :, :dim]
    if dim == 2:
        P[:, :model.n_markers, 2] = 0.0
    P[:, model.n_points:n_all] = model.fixed
    names = model.point_names + model.fixed_names + model.calibration_markers
    index = {n: i for i, n in enumerate(names)}
    for j, c in enumerate(model.calibration_markers):
        if extra is not None and c in extra:
            P[:, n_all + j, :dim] = np.asarray(extra[c], float)[:, :dim]
    measured = {b: [n for n in pts if n in model.marker_names]
                for b, pts in model.bodies.items()}
    for pname, rule in model.point_rules.items():
        P[:, index[pname]] = place(rule, P, index, measured, model.source)
    return P[:, :n_all]
