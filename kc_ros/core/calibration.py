"""
Calibration: the open lengths and the rigid body shapes of a model, from marker frames.
"""

from dataclasses import replace
import math

import numpy as np

from kc_ros.core.errors import ModelError
from kc_ros.core.placement import kabsch
from kc_ros.core.raw_points import point_table


def calibrate(model, markers, extra=None, min_fraction=0.5):
    """
    Fill the open lengths of a model, and find its body shapes, from frames of marker data.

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
        With the open lengths filled and ``shapes`` set (bodies seen in enough frames).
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
