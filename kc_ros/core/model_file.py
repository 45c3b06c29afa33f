"""
Model files: read and validate a model file into a `Model`, and write one back.

The schema is that of DESIGN.md, Model file. Every problem is a `ModelError` whose
message names the file, the key and the problem: types and structure, bounded sizes and
the consistency of the lengths (`kc_ros.core.model_checks`), a model that cannot move,
is singular or leaves points and angles undetermined (`kc_ros.core.model_motion`). The
``calibration`` section holds the distances and body shapes found by
`kc_ros.core.calibration.calibrate`; `save_model` writes them.
"""

from collections import Counter
from pathlib import Path
import itertools
import math

import numpy as np
import yaml

from kc_ros.core.constraints import Constraints
from kc_ros.core.errors import ModelError
from kc_ros.core.model_checks import (
    apply_calibration as _apply_calibration, check_distances, check_partners as
    _check_determined, check_plain, check_reachable, is_number, mapping as _mapping,
    MAX_DISTANCES, MAX_FIXED, MAX_LINKS, MAX_NAMES, name_list as _name_list,
    number as _number, short)
from kc_ros.core.model_motion import check_motion
from kc_ros.core.multibody import Model
from kc_ros.core.placement import parse_rule

_TOP_KEYS = ('name', 'dimension', 'markers', 'fixed', 'points', 'links', 'bodies', 'angles',
             'drivers', 'weights', 'calibration', 'calibration_markers')
_ANGLE_KEYS = ('vector', 'reference', 'axis')


def _err(source, key, problem):
    return ModelError(f'{source}: {key}: {problem}')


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
    from kc_ros.core.yaml_files import load_yaml_file   # bounded: size, depth, no aliases
    data = load_yaml_file(path, ModelError, 'model file')
    return model_from_dict(data, str(path))


def model_from_dict(data, source='<dict>'):
    """Build a `Model` from the dictionary of a model file; see `load_model`."""
    if not isinstance(data, dict):
        raise ModelError(f'{source}: a model file must be a mapping at top level')
    check_plain(source, data)
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise _err(source, unknown[0], f'unknown key (valid keys: {", ".join(_TOP_KEYS)})')
    name = data.get('name', Path(source).stem)
    if not isinstance(name, str) or not name:
        raise _err(source, 'name', f'must be a non-empty string, got {short(name)}')
    dim = data.get('dimension')
    if not is_number(dim) or dim not in (2, 3):
        raise _err(source, 'dimension', f'must be 2 or 3, got {short(dim)}')
    dim = int(dim)

    markers = _name_list(source, 'markers', data.get('markers'), allow_empty=False)
    fixed_map = _mapping(source, 'fixed', data.get('fixed'))
    if len(fixed_map) > MAX_FIXED:
        raise _err(source, 'fixed', f'{len(fixed_map)} fixed points (at most {MAX_FIXED})')
    fixed_names, fixed = [], []
    for fname, pos in fixed_map.items():
        key = f'fixed.{fname}'
        if not isinstance(pos, (list, tuple)) or len(pos) != dim:
            raise _err(source, key, f'must be a list of {dim} coordinates (dimension {dim}), '
                                    f'got {short(pos)}')
        xyz = [_number(source, key, v) for v in pos] + [0.0] * (3 - dim)
        fixed_names.append(str(fname))
        fixed.append(xyz)
    points_map = _mapping(source, 'points', data.get('points'))
    unmeasured = [str(p) for p in points_map]
    angles_map = _mapping(source, 'angles', data.get('angles'))
    angle_names = [str(a) for a in angles_map]

    everything = markers + fixed_names + unmeasured + angle_names
    if len(everything) > MAX_NAMES:
        raise _err(source, 'markers/fixed/points/angles',
                   f'{len(everything)} names (at most {MAX_NAMES})')
    dup = sorted(n for n, c in Counter(everything).items() if c > 1)
    if dup:
        raise _err(source, 'markers/fixed/points/angles',
                   f'names must be unique across points and angles; repeated: {short(dup)}')
    coord_points = markers + unmeasured
    index = {p: i for i, p in enumerate(coord_points)}
    index.update({f: len(coord_points) + i for i, f in enumerate(fixed_names)})

    raw_calib = data.get('calibration_markers')
    calib_names = set(raw_calib) if isinstance(raw_calib, list) else set()

    def point(key, p):
        if not isinstance(p, str):
            raise _err(source, key, f'must name points, got {short(p)}')
        if p not in index:
            if p in angle_names:
                raise _err(source, key, f'{p!r} is an angle, not a point')
            if p in calib_names:
                raise _err(source, key, f'{p!r} is a calibration marker (of calibration '
                                        f'trials only), not a point of the model')
            known = ', '.join(itertools.islice(index, 20)) + (', ...' if len(index) > 20 else '')
            raise _err(source, key, f'unknown point {p!r} (known: {known})')
        return index[p]

    pairs, lengths, sources = [], [], []
    links = data.get('links') or []
    if not isinstance(links, (list, tuple)):
        raise _err(source, 'links', 'must be a list of [a, b, length]')
    if len(links) > MAX_LINKS:
        raise _err(source, 'links', f'{len(links)} links (at most {MAX_LINKS})')
    for k, link in enumerate(links):
        key = f'links[{k}]'
        if not isinstance(link, (list, tuple)) or len(link) not in (2, 3):
            raise _err(source, key, f'must be [a, b, length] (length may be null), '
                                    f'got {short(link)}')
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
        if len(pairs) + len(idx) * (len(idx) - 1) // 2 > MAX_DISTANCES:
            raise _err(source, key, f'links and bodies give more than {MAX_DISTANCES} '
                                    f'distances')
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
                raise _err(source, sub, f'must name two different points, got {short(value)}')
            i0, i1 = point(sub, ends[0]), point(sub, ends[1])
            if part == 'vector' and i0 >= n_cp and i1 >= n_cp:
                raise _err(source, sub, 'joins two fixed points: the angle would be constant')
            row += [i0, i1]
        angle_rows.append(row)

    drivers = _name_list(source, 'drivers', data.get('drivers'))
    for d in drivers:
        if d not in angle_names:
            raise _err(source, 'drivers', f'{d!r} is not an angle (angles: {short(angle_names)})')

    weights_map = _mapping(source, 'weights', data.get('weights'))
    axes = dim
    weights = np.ones(n_cp * dim + len(angle_names))
    angle_index = {a: j for j, a in enumerate(angle_names)}
    for wname, w in weights_map.items():
        key = f'weights.{wname}'
        w = _number(source, key, w)
        if w < 0:
            raise _err(source, key, f'must be >= 0, got {w}')
        if wname in index and index[wname] < n_cp:
            i = index[wname]
            weights[i * axes:(i + 1) * axes] = w
        elif wname in angle_index:
            weights[n_cp * dim + angle_index[wname]] = w
        else:
            raise _err(source, key, 'not a marker, unmeasured point or angle of this model')
    for pname in unmeasured:
        i = index[pname]
        weights[i * dim:(i + 1) * dim] = 0.0   # never measured: solved from the constraints

    _check_determined(source, dim, coord_points, markers, pairs, angle_rows)

    keys = [f'links[{k}]' if s == 'link' else f'bodies.{s}' for k, s in enumerate(sources)]
    shapes = _apply_calibration(source, data.get('calibration'), index, pairs, lengths,
                                bodies, keys)
    check_distances(source, coord_points + fixed_names, n_cp, pairs, lengths, keys, sources,
                    np.array(fixed, float).reshape(-1, 3))
    check_reachable(source, coord_points, len(markers), n_cp, pairs)
    pairs_arr = np.array(pairs, int).reshape(-1, 2)
    lengths_arr = np.array(lengths, float)
    fixed_arr = np.array(fixed, float).reshape(-1, 3)
    constraints = Constraints(dim, n_cp, fixed_arr, pairs_arr, lengths_arr,
                              np.array(angle_rows, int).reshape(-1, 6))
    for arr in (pairs_arr, lengths_arr, fixed_arr, weights):
        arr.flags.writeable = False
    model = Model(name=name, dimension=dim, marker_names=tuple(markers),
                  unmeasured_names=tuple(unmeasured), fixed_names=tuple(fixed_names),
                  fixed=fixed_arr, angle_names=tuple(angle_names), pairs=pairs_arr,
                  lengths=lengths_arr, pair_sources=tuple(sources),
                  angle_points=tuple(tuple(r) for r in angle_rows),
                  driver_names=tuple(drivers), weights=weights, point_rules=rules,
                  bodies=bodies, calibration_markers=tuple(calib_markers),
                  point_specs={p: points_map[p] for p in unmeasured}, source=source,
                  constraints=constraints, shapes=shapes)
    check_motion(model)
    return model


def save_model(model, path, spread=None, comment=None):
    """
    Write a model file, with its calibrated distances in a ``calibration`` section.

    Links are written with their (possibly calibrated) lengths, body distances and the
    body shapes in the section.

    Parameters
    ----------
    model : Model
    path : str or Path
        The YAML file written (replaced if it exists), atomically
        (`kc_ros.core.atomic.write_text`): if writing fails (a full disk: a
        ``ModelError`` naming the file) an existing file is left as it was.
    spread : sequence of float, optional
        The SD of each distance over the calibration trial (the ``spread`` of
        `kc_ros.core.calibration.calibrate`), written as ``calibration.spread``.
    comment : str, optional
        Written first, each line as a ``#`` comment.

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
    from kc_ros.core.atomic import write_text
    head = ''.join(f'# {line}\n' for line in (comment or '').splitlines())

    class NoAliasDumper(yaml.SafeDumper):   # a repeated object written out: no aliases,
        def ignore_aliases(self, data):     # which the reader refuses
            return True
    text = head + yaml.dump(data, Dumper=NoAliasDumper, sort_keys=False,
                            default_flow_style=None)
    try:
        write_text(path, text)
    except OSError as exc:
        raise ModelError(f'{path}: cannot write: {exc.strerror or exc}') from exc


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
