"""
Calibration: the open lengths and the rigid body shapes of a model, from marker frames.

Each part of the model is calibrated from the frames that see it: a body's shape from
the frames that see the whole body, an open link from the frames that see both its ends.
A part is refused only when fewer than a minimum number of frames see it, so a trial in
which the subject is in view for a fraction of the time (most overground walks) still
calibrates the model.
"""

from dataclasses import dataclass, replace
import math
import numbers
import warnings

import numpy as np

from kc_ros.core.errors import ModelError
from kc_ros.core.placement import kabsch
from kc_ros.core.raw_points import point_table

DEFAULT_MIN_FRAMES = 20


@dataclass(frozen=True)
class CalibrationUsage:
    """
    How many frames calibrated each part of a model.

    Attributes
    ----------
    n_frames : int
        Frames given.
    min_frames : int
        The minimum a body shape or a distance needed.
    bodies : dict
        Body -> frames that see the whole body (its markers and its placed points).
    shapes : tuple of str
        The bodies whose shape was found (seen whole in at least `min_frames` frames);
        the distances of the others come one by one from the frames that see both ends.
    distances : dict
        ``(a, b)`` point names -> ``(source, frames)`` for each open distance calibrated
        on its own: the open links, and the distances of a body without shape (source is
        ``'link'`` or the body).
    points : dict
        Point name (markers, placed points) -> frames that see it.
    in_view : tuple
        ``(count, first, last)``: the frames that see at least one marker, and the
        indices of the first and last of them (``(0, None, None)`` if none does).

    """

    n_frames: int
    min_frames: int
    bodies: dict
    shapes: tuple
    distances: dict
    points: dict
    in_view: tuple = (0, None, None)


def required_frames(n_frames, min_frames=None, min_fraction=None):
    """
    The number of frames a body shape or a distance needs, from the calibrate options.

    Parameters
    ----------
    n_frames : int
        Frames given.
    min_frames : int, optional
        The number itself (>= 1). By default `DEFAULT_MIN_FRAMES`, or half the frames
        (rounded up) when fewer than twice that many are given: a short calibration
        (``calibration.frames`` of a stream, a static trial of a few frames) then needs
        what it always did.
    min_fraction : float, optional
        Deprecated: a fraction of `n_frames` (in (0, 1]); use `min_frames`.

    Returns
    -------
    int

    Raises
    ------
    ModelError
        Both options given, or a value out of range.

    """
    if min_fraction is not None:
        if min_frames is not None:
            raise ModelError(f'calibrate: give min_frames ({min_frames}) or the deprecated '
                             f'min_fraction ({min_fraction}), not both')
        warnings.warn('calibrate(min_fraction=...) is deprecated; use min_frames, a number '
                      'of frames', DeprecationWarning, stacklevel=3)
        if not isinstance(min_fraction, numbers.Real) or not 0.0 < float(min_fraction) <= 1.0:
            raise ModelError(f'calibrate: min_fraction must be in (0, 1], got {min_fraction}')
        return max(1, math.ceil(float(min_fraction) * n_frames - 1e-9))
    if min_frames is None:
        return max(1, min(DEFAULT_MIN_FRAMES, math.ceil(n_frames / 2)))
    whole = isinstance(min_frames, numbers.Integral) or (
        isinstance(min_frames, numbers.Real) and math.isfinite(min_frames)
        and min_frames == int(min_frames))
    if isinstance(min_frames, (bool, np.bool_)) or not whole or min_frames < 1:
        raise ModelError(f'calibrate: min_frames must be a whole number >= 1, got '
                         f'{min_frames!r}')
    return int(min_frames)


def calibrate(model, markers, extra=None, min_frames=None, min_fraction=None,
              return_usage=False):
    """
    Fill the open lengths of a model, and find its body shapes, from frames of marker data.

    Unmeasured points are placed by their rules (`kc_ros.core.placement`) in each
    frame first. The distances of a body come from one rigid shape, the
    coordinate-wise median of its frames aligned on each other (Kabsch) over the
    frames where all its points are seen: medians of the distances one by one
    are not, in general, the distances of any rigid shape once a body has more
    than four points, and the projection could then never satisfy them. A link
    of open length, or a body seen whole in too few frames, takes the median of
    its distance over the frames where both ends are seen. A body pair that is also a
    link of known length keeps the link's length.

    Parameters
    ----------
    model : Model
    markers : ndarray, shape (n_frames, n_markers, 3) or (n_frames, n_markers, dimension)
        Metres, NaN = missing, in model marker order.
    extra : dict, optional
        Calibration-only markers: name -> ndarray (n_frames, 3).
    min_frames : int, optional
        Frames that must see a whole body for its shape, and both ends of a distance
        calibrated on its own (`required_frames`: default 20, or half the frames of a
        calibration of fewer than 40).
    min_fraction : float, optional
        Deprecated (a fraction of all frames, which refuses a trial where the subject
        is in view part of the time); use `min_frames`.
    return_usage : bool
        Also return the `CalibrationUsage` (frames per body and distance).

    Returns
    -------
    calibrated : Model
        With the open lengths filled and ``shapes`` set (bodies seen in enough frames).
    spread : ndarray, shape (n_dist,)
        Standard deviation over frames of each distance (metres): how rigid the body
        was in the calibration trial.
    usage : CalibrationUsage
        Only with ``return_usage``.

    Raises
    ------
    ModelError
        Bad data (not numbers, wrong shape, infinite values; also of `extra`), bad
        options, or an open distance seen in fewer than the minimum of frames (the
        message names the distance, its body, the count and the option).

    """
    markers = _frames_array(model, markers)
    extra = _extra_markers(model, extra, len(markers))
    need = required_frames(len(markers), min_frames, min_fraction)
    P = point_table(model, markers, extra)
    lengths = model.lengths.copy()
    spread = np.zeros_like(lengths)
    names = model.point_names + model.fixed_names
    index = {n: i for i, n in enumerate(names)}
    whole, shapes = {}, {}
    for b, pts in model.bodies.items():
        X = P[:, [index[n] for n in pts]]
        full = np.isfinite(X).all(axis=(1, 2))
        whole[b] = int(full.sum())
        if whole[b] >= need:
            shapes[b] = _body_shape(X[full])
    distances = {}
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
            distances[(names[ia], names[ib])] = (src, int(ok.sum()))
            if ok.sum() < need:
                raise ModelError(_refusal(model, names[ia], names[ib], src, ok, whole, need))
            lengths[k] = float(np.median(d[ok]))
        spread[k] = float(np.std(d[ok])) if ok.any() else math.nan
    # A body pair that is also a link of known length takes that length: one pair, one
    # length (a model file giving it two is refused when loaded).
    given = {frozenset(map(int, p)): L for p, L in zip(model.pairs, model.lengths)
             if np.isfinite(L)}
    for k, p in enumerate(model.pairs):
        if np.isnan(model.lengths[k]) and frozenset(map(int, p)) in given:
            lengths[k] = given[frozenset(map(int, p))]
    calibrated = replace(model.with_lengths(lengths), shapes=shapes)
    if not return_usage:
        return calibrated, spread
    seen = np.isfinite(P).all(axis=2).sum(axis=0)
    view = np.flatnonzero(np.isfinite(markers).all(axis=2).any(axis=1))
    usage = CalibrationUsage(len(markers), need, whole, tuple(shapes), distances,
                             {n: int(seen[i]) for i, n in enumerate(model.point_names)},
                             (len(view), int(view[0]), int(view[-1])) if len(view) else
                             (0, None, None))
    return calibrated, spread, usage


def _frames_array(model, markers):
    """The calibration frames as float (n_frames, n_markers, 3 or dimension), or refuse."""
    try:
        markers = np.asarray(markers, float)
    except (TypeError, ValueError):
        raise ModelError(f'{model.source}: calibration data must be an array of numbers '
                         f'(n_frames, {model.n_markers}, 3)') from None
    if markers.ndim != 3 or markers.shape[1] != model.n_markers \
            or markers.shape[2] not in (model.dimension, 3):
        raise ModelError(f'{model.source}: calibration data must have shape '
                         f'(n_frames, {model.n_markers}, 3), got {markers.shape}')
    if np.isinf(markers).any():
        raise ModelError(f'{model.source}: calibration data hold infinite values')
    return markers


def _extra_markers(model, extra, n_frames):
    """The calibration markers as {name: (n_frames, 3 or dimension) float}, or refuse."""
    if extra is None:
        return None
    if not isinstance(extra, dict):
        raise ModelError(f'{model.source}: calibration markers must be a mapping name -> '
                         f'(n_frames, 3) array, got {type(extra).__name__}')
    out = {}
    for name, values in extra.items():
        try:
            values = np.asarray(values, float)
        except (TypeError, ValueError):
            values = None
        if values is None or values.shape not in ((n_frames, 3), (n_frames, model.dimension)) \
                or np.isinf(values).any():
            shape = None if values is None else values.shape
            raise ModelError(f'{model.source}: calibration marker {name!r} must be finite '
                             f'numbers of shape ({n_frames}, 3), got {shape}')
        out[name] = values
    return out


def _refusal(model, a, b, source, ok, whole, need):
    """The message refusing a distance seen in too few frames."""
    part = ('a link' if source == 'link' else
            f'of body {source}, seen whole in {whole[source]} frames')
    return (f'{model.source}: cannot calibrate the distance {a}-{b}: both points seen in '
            f'{ok.sum()} of {len(ok)} frames ({part}), fewer than the minimum of {need} '
            f'(min_frames; kc_bag calibrate --min-frames N)')


def _body_shape(F):
    """Median rigid shape (n, 3) of a cluster seen whole in frames F (n_frames, n, 3)."""
    ref = F[0] - F[0].mean(axis=0)
    aligned = np.empty_like(F)
    for _ in range(2):                 # align on the first frame, then on the median shape
        for k in range(len(F)):
            R, t = kabsch(F[k], ref)
            aligned[k] = F[k] @ R.T + t
        ref = np.median(aligned, axis=0)
    return ref
