"""
Checks of a model file beyond the type of each field (`kc_ros.core.model_file`).

Each raises `ModelError` with the file, the key and the problem:

* `check_plain`: the dictionary is plain data of bounded size (mappings with string
  keys, lists, strings, numbers, booleans, null; at most `MAX_DEPTH` levels of nesting
  and `MAX_ITEMS` values), so that no later check meets a type it does not expect;
* `check_distances`: the known lengths can be realised: a pair given two different
  lengths, or a distance longer than a path of other known distances between its ends
  (the triangle inequality, within a body or around a loop of links and ground), is
  refused, to a relative `TRIANGLE_TOLERANCE` of the longest distance so that an exact
  degenerate (collinear) triangle passes;
* `check_reachable`: every unmeasured point is tied, through links and bodies, to a
  marker or a fixed point; `check_partners`: to at least ``dimension`` points.

The field validators the model file reader shares (`name_list`, `number`, `mapping`)
and the reading of its ``calibration`` section (`apply_calibration`) are here too. The
rank of the constraint Jacobian (singular models, coordinates the markers do not
determine) is checked by `kc_ros.core.model_motion`.
"""

from collections import Counter
import itertools
import math
import numbers
import reprlib

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from kc_ros.core.errors import ModelError

# Bounds of a model file: far above any body model, low enough to keep loading fast.
MAX_NAMES = 10_000          # markers, fixed, unmeasured points, angles, calibration markers
MAX_FIXED = 1_000
MAX_LINKS = 10_000
MAX_DISTANCES = 100_000     # links and body pairs
MAX_DEPTH = 8               # nesting of mappings and lists (the schema needs 6)
MAX_ITEMS = 1_000_000       # values in the whole file
MAX_TEXT = 1_000            # characters of one name
TRIANGLE_TOLERANCE = 1e-9   # relative to the longest known distance
_LARGEST = 1e300            # beyond this a number is no length, weight or coordinate

_short = reprlib.Repr()
_short.maxstring = 60
_short.maxother = 60
_short.maxlist = _short.maxtuple = _short.maxdict = 8
_short.maxlevel = 3


def short(value):
    """A bounded repr of a value for messages (long lists and deep nesting cut short)."""
    return _short.repr(value)


def _err(source, key, problem):
    return ModelError(f'{source}: {key}: {problem}')


def is_number(value):
    """True for a real number that is not a boolean (Python or numpy)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def name_list(source, key, value, allow_empty=True):
    """A list of distinct names (None: empty, when allowed)."""
    if value is None and allow_empty:
        return []
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise _err(source, key, f'must be a list of names, got {short(value)}')
    if not value and not allow_empty:
        raise _err(source, key, 'must not be empty')
    if len(value) > MAX_NAMES:
        raise _err(source, key, f'{len(value)} names (at most {MAX_NAMES})')
    unique_names(source, key, value)
    return list(value)


def number(source, key, value):
    """A finite number as float."""
    # Booleans are not numbers here; neither is text such as '1.0e3' (YAML 1.1 reads it
    # as a string).
    try:
        ok = is_number(value) and math.isfinite(value)
    except (OverflowError, TypeError, ValueError):
        ok = False
    if not ok:
        raise _err(source, key, f'must be a finite number, got {short(value)}')
    return float(value)


def mapping(source, key, value):
    """A mapping (None: empty)."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _err(source, key, f'must be a mapping, got {type(value).__name__}')
    return value


def check_plain(source, data):
    """
    Refuse a model dictionary that is not plain, bounded data.

    Mappings must have string keys; values are mappings, lists (or tuples), strings,
    numbers, booleans or None; nesting is at most `MAX_DEPTH` deep, the whole holds at
    most `MAX_ITEMS` values, a string at most `MAX_TEXT` characters, a number at most
    1e300 in size. The walk is iterative (no recursion, whatever the depth).
    """
    stack = [('', data, 0)]
    count = 0
    while stack:
        path, value, depth = stack.pop()
        where = path or 'top level'
        if isinstance(value, (dict, list, tuple)):
            if depth >= MAX_DEPTH:
                raise _err(source, where, f'nested deeper than {MAX_DEPTH} levels')
            count += len(value)
            if count > MAX_ITEMS:
                raise ModelError(f'{source}: the model holds more than {MAX_ITEMS} values')
            if isinstance(value, dict):
                for k in value:
                    if not isinstance(k, str):
                        raise _err(source, where, f'keys must be names (strings), got '
                                                  f'{short(k)} ({type(k).__name__})')
                children = [(f'{path}.{k}' if path else k, v) for k, v in value.items()]
            else:
                children = [(f'{path}[{i}]', v) for i, v in enumerate(value)]
            stack.extend((p, v, depth + 1) for p, v in reversed(children))
        elif isinstance(value, str):
            if len(value) > MAX_TEXT:
                raise _err(source, where, f'a text of {len(value)} characters (at most '
                                          f'{MAX_TEXT})')
        elif is_number(value):
            try:      # inf and nan pass: the field's own check names them
                big = math.isfinite(float(value)) and abs(float(value)) > _LARGEST
            except (OverflowError, ValueError, TypeError):
                big = True
            if big:
                raise _err(source, where, f'number too large: {short(value)}')
        elif value is not None and not isinstance(value, (bool, np.bool_)):
            raise _err(source, where, f'must be a name, number, list or mapping, got '
                                      f'{type(value).__name__}')


def unique_names(source, key, names):
    """Refuse repeated names (counted in one pass: lists can be long)."""
    dup = sorted(n for n, c in Counter(names).items() if c > 1)
    if dup:
        raise _err(source, key, f'duplicate names {short(dup)}')


def check_distances(source, names, n_points, pairs, lengths, keys, sources, fixed):
    """
    Refuse known lengths that no configuration can have.

    Parameters
    ----------
    names : sequence of str
        Point names by index (coordinate points, then fixed points).
    n_points : int
        Number of coordinate points (indices past it are fixed points).
    pairs, lengths : sequences
        The distance constraints and their lengths (NaN = to be calibrated).
    keys : sequence of str
        Where each length comes from in the model file (``links[2]``, ...).
    sources : sequence of str
        'link' or the body of each distance.
    fixed : ndarray, shape (n_fixed, 3)

    """
    lengths = np.asarray(lengths, float)
    known = np.flatnonzero(np.isfinite(lengths))
    if not known.size:
        return
    longest = float(lengths[known].max())
    edges = {}
    for k in known:
        a, b = sorted((int(pairs[k][0]), int(pairs[k][1])))
        other = edges.get((a, b))
        if other is None:
            edges[(a, b)] = k
        elif abs(lengths[other] - lengths[k]) > TRIANGLE_TOLERANCE * longest:
            raise _err(source, keys[k], f'{_what(names, pairs[k], sources[k])} is given the '
                       f'length {lengths[k]:.9g} here and {lengths[other]:.9g} at '
                       f'{keys[other]}')
    grounded = sorted({i for e in edges for i in e if i >= n_points})
    ground = {}
    for i, j in itertools.combinations(grounded, 2):
        d = float(np.linalg.norm(fixed[i - n_points] - fixed[j - n_points]))
        if d > 0.0:
            ground[(i, j)] = d
    longest = max([longest] + list(ground.values()))
    tol = TRIANGLE_TOLERANCE * longest
    rows = [e[0] for e in edges] + [e[0] for e in ground]
    cols = [e[1] for e in edges] + [e[1] for e in ground]
    weights = [lengths[k] for k in edges.values()] + list(ground.values())
    graph = coo_matrix((weights, (rows, cols)), shape=(len(names),) * 2).tocsr()
    # Every known distance, links and body pairs (tag k) and the ground (tag None), must
    # be at most the shortest path of the others between its ends.
    by_source = {}
    for (a, b), k in edges.items():
        by_source.setdefault(a, []).append((b, lengths[k], k))
    for (a, b), d in ground.items():
        by_source.setdefault(a, []).append((b, d, None))
    starts = sorted(by_source)
    bad = []
    for c in range(0, len(starts), 64):
        chunk = starts[c:c + 64]
        limit = max(L for a in chunk for _, L, _ in by_source[a]) * (1.0 + 1e-6)
        dist, pred = dijkstra(graph, directed=False, indices=chunk, limit=limit,
                              return_predecessors=True)
        for r, a in enumerate(chunk):
            for b, L, k in by_source[a]:
                if dist[r, b] < L - tol:
                    order = len(lengths) + a if k is None else k
                    bad.append((order, a, b, L, k, dist[r, b], pred[r]))
    if bad:
        _, a, b, L, k, d, pred = min(bad, key=lambda x: x[0])
        path = [b]
        while path[-1] != a and len(path) <= len(names):
            path.append(int(pred[path[-1]]))
        route = '-'.join(names[i] for i in reversed(path))
        if k is None:
            raise _err(source, 'links', f'the fixed points {names[a]} and {names[b]} are '
                       f'{L:.9g} apart, farther than the path {route} of length {d:.9g}: '
                       f'the links cannot reach from one to the other (triangle inequality)')
        raise _err(source, keys[k], f'{_what(names, pairs[k], sources[k])} of length '
                   f'{L:.9g} is longer than the path {route} of length {d:.9g} through the '
                   f'other distances: no configuration has them (triangle inequality)')


def _what(names, pair, src):
    a, b = names[int(pair[0])], names[int(pair[1])]
    return f'{a}-{b}' if src == 'link' else f'the distance {a}-{b} of body {src}'


def check_reachable(source, names, n_markers, n_points, pairs):
    """
    Refuse unmeasured points tied to no marker and no fixed point.

    Points are connected by their links and body pairs; a group of unmeasured points
    that no distance ties to a marker or a fixed point floats: nothing places it.
    """
    if n_points == n_markers:
        return
    inner = [(a, b) for a, b in pairs if a < n_points and b < n_points]
    rows = [a for a, _ in inner]
    cols = [b for _, b in inner]
    graph = coo_matrix((np.ones(len(inner)), (rows, cols)), shape=(n_points, n_points))
    _, label = connected_components(graph, directed=False)
    anchored = set(label[:n_markers].tolist())
    for a, b in pairs:
        for p, q in ((a, b), (b, a)):
            if p < n_points <= q:
                anchored.add(int(label[p]))
    for i in range(n_markers, n_points):
        if label[i] not in anchored:
            group = [names[j] for j in np.flatnonzero(label == label[i])]
            raise _err(source, f'points.{names[i]}', f'is not tied to any marker or fixed '
                       f'point (its links and bodies join only {short(group)}): nothing '
                       f'determines its position')


def apply_calibration(source, calib, index, pairs, lengths, bodies, keys):
    """
    Fill open distances from the ``calibration`` section; return its body shapes.

    ``calibration: {distances: [[a, b, L], ...], shapes: {BODY: [[x, y, z], ...]},
    spread: [...]}`` (a shape lists its body's points in the order of ``bodies``).
    ``keys[k]`` becomes the entry that gave distance k its length.
    """
    calib = mapping(source, 'calibration', calib)
    bad = sorted(set(calib) - {'distances', 'spread', 'shapes'})
    if bad:
        raise _err(source, f'calibration.{bad[0]}',
                   'unknown key (valid: distances, spread, shapes)')
    shapes = {}
    for bname, shape in mapping(source, 'calibration.shapes', calib.get('shapes')).items():
        key = f'calibration.shapes.{bname}'
        if bname not in bodies:
            raise _err(source, key, 'is not a body of this model')
        n = len(bodies[bname])
        if not isinstance(shape, (list, tuple)) or len(shape) != n or not all(
                isinstance(x, (list, tuple)) and len(x) == 3 for x in shape):
            raise _err(source, key, f'must be one [x, y, z] per point of the body ({n})')
        shapes[bname] = np.array([[number(source, key, v) for v in x] for x in shape])
    where = {}
    for k, (ia, ib) in enumerate(pairs):
        where.setdefault(frozenset((ia, ib)), []).append(k)
    spread = calib.get('spread')
    if spread is not None and (not isinstance(spread, (list, tuple)) or not all(
            is_number(x) for x in spread)):
        raise _err(source, 'calibration.spread', f'must be a list of numbers (metres, '
                                                 f'NaN where unknown), got {short(spread)}')
    entries = calib.get('distances') or []
    if not isinstance(entries, (list, tuple)) or len(entries) > MAX_DISTANCES:
        raise _err(source, 'calibration.distances',
                   f'must be a list of at most {MAX_DISTANCES} [a, b, length]')
    for n, entry in enumerate(entries):
        key = f'calibration.distances[{n}]'
        if not isinstance(entry, (list, tuple)) or len(entry) != 3:
            raise _err(source, key, f'must be [a, b, length], got {short(entry)}')
        for p in entry[:2]:
            if not isinstance(p, str) or p not in index:
                raise _err(source, key, f'unknown point {short(p)}')
        length = number(source, key, entry[2])
        if length <= 0:
            raise _err(source, key, f'length must be positive, got {length}')
        ks = where.get(frozenset((index[entry[0]], index[entry[1]])))
        if not ks:
            raise _err(source, key, f'{entry[0]}-{entry[1]} is not a link or body pair')
        for k in ks:
            if math.isnan(lengths[k]):
                lengths[k] = length
                keys[k] = key
    return shapes


def check_partners(source, dim, coord_points, markers, pairs, angle_rows):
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
