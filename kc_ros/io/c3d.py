"""
Read the 3D marker points of C3D files with ``ezc3d``.

ezc3d (https://github.com/pyomeca/ezc3d) is the maintained reader; it already returns NaN
for samples whose residual word is negative ("invalid"), and this module masks
``residual < 0`` again so the rule does not depend on the reader's version. Positions are
converted to metres; axes are kept as in the file (clinical C3D files are usually Z-up,
see ``POINT:X_SCREEN`` / ``POINT:Y_SCREEN``).
"""

from pathlib import Path

import numpy as np

from kc_ros.core.errors import BagError
from kc_ros.io.mocap_trial import metres_per_unit, MocapTrial

# The 16-bit last-frame word of a C3D header saturates here for long trials.
_C3D_MAX_HEADER_FRAME = 65535


def _c3d_header_frame_count(path):
    """
    Return the frame count that the raw C3D header announces.

    ezc3d rewrites its header to the frames it could read, so a truncated
    file would load silently with fewer frames; the raw header words keep
    the count the writer meant.

    Parameters
    ----------
    path : Path
        C3D file that ezc3d has already opened.

    Returns
    -------
    int or None
        ``last - first + 1`` from header words 4 and 5, or None if the header
        cannot tell (saturated 16-bit word of a long trial, unknown processor).

    """
    with open(path, 'rb') as stream:
        head = stream.read(512)
        if len(head) < 10:
            return None
        stream.seek((head[0] - 1) * 512)
        parameter_head = stream.read(4)
    if len(parameter_head) < 4:
        return None
    # Parameter byte 4 is 83 + processor type: 1 Intel, 2 DEC (both little-endian
    # integers), 3 MIPS (big-endian).
    byteorder = {84: 'little', 85: 'little', 86: 'big'}.get(parameter_head[3])
    if byteorder is None:
        return None
    first = int.from_bytes(head[6:8], byteorder)
    last = int.from_bytes(head[8:10], byteorder)
    if last >= _C3D_MAX_HEADER_FRAME or last < first:
        return None
    return last - first + 1


def _c3d_labels(point_group, n_points, path):
    """
    Return the labels of the 3D points, joining LABELS, LABELS2, ... .

    Parameters
    ----------
    point_group : dict
        ezc3d's ``parameters['POINT']``.
    n_points : int
        Number of points in the data.
    path : Path
        File, for error messages.

    Returns
    -------
    tuple of str
        One label per point, whitespace stripped.

    Raises
    ------
    BagError
        If there are fewer labels than points.

    """
    labels = list(point_group['LABELS']['value']) if 'LABELS' in point_group else []
    i = 2
    while f'LABELS{i}' in point_group:
        labels.extend(point_group[f'LABELS{i}']['value'])
        i += 1
    if len(labels) < n_points:
        raise BagError(f'{path}: POINT:LABELS has {len(labels)} labels for {n_points} points')
    # Writers often reserve more labels than POINT:USED; only the first n_points are data.
    return tuple(str(label).strip() for label in labels[:n_points])


def read_c3d(path):
    """
    Read the 3D marker points of a C3D file with ezc3d.

    Analog channels, force plates and rotations are not read. Samples that
    ezc3d returns as NaN, or whose residual is negative (the C3D mark of an
    invalid sample), are NaN. Positions are converted from ``POINT:UNITS``
    (mm, cm or m) to metres; axes are kept as in the file (clinical C3D:
    Z up). Time is ``frame_index / POINT:RATE``, the first frame at 0.

    Parameters
    ----------
    path : str or Path
        C3D file.

    Returns
    -------
    MocapTrial
        The trial, ``first_frame`` being the header's first frame (1-based
        as in the file).

    Raises
    ------
    BagError
        If the file is missing, not a C3D file, corrupt or truncated, or
        lacks ``POINT:RATE``, ``POINT:UNITS`` or enough ``POINT:LABELS``.
        The message names the file.

    """
    # ezc3d is imported here so that the TRC path works without it.
    import ezc3d

    path = Path(path)
    if not path.is_file():
        raise BagError(f'{path}: no such file')
    try:
        c3d = ezc3d.c3d(str(path))
        points = np.asarray(c3d['data']['points'], dtype=np.float64)
        residuals = np.asarray(c3d['data']['meta_points'].get('residuals', np.empty(0)))
        point_group = c3d['parameters']['POINT']
        header_points = c3d['header']['points']
    except Exception as exc:  # ezc3d raises OSError or RuntimeError, as a rule
        raise BagError(f'{path}: not a readable C3D file ({exc})') from exc

    if points.ndim != 3 or points.shape[0] < 3:
        raise BagError(f'{path}: unexpected point array shape {points.shape}')
    n_points, n_frames = points.shape[1], points.shape[2]
    announced = _c3d_header_frame_count(path)
    if announced is not None and n_frames < announced:
        raise BagError(f'{path}: truncated, the header announces {announced} frames but '
                       f'only {n_frames} could be read')

    rate_values = point_group.get('RATE', {}).get('value', [])
    rate_hz = float(rate_values[0]) if len(rate_values) else float(header_points['frame_rate'])
    if not np.isfinite(rate_hz) or rate_hz <= 0.0:
        raise BagError(f'{path}: POINT:RATE {rate_hz} is not a positive rate')
    unit_values = point_group.get('UNITS', {}).get('value', [])
    if not len(unit_values) or not str(unit_values[0]).strip():
        raise BagError(f'{path}: POINT:UNITS is missing')
    units = str(unit_values[0]).strip()
    scale = metres_per_unit(units, f'{path}, POINT:UNITS')
    names = _c3d_labels(point_group, n_points, path)

    # ezc3d: (4, n_points, n_frames), homogeneous row 3 dropped.
    markers = np.transpose(points[:3], (2, 1, 0)) * scale
    invalid = np.isnan(markers).any(axis=2)
    if residuals.shape == (1, n_points, n_frames):
        invalid |= residuals[0].T < 0
    markers[invalid] = np.nan
    return MocapTrial(
        source=str(path),
        marker_names=names,
        rate_hz=rate_hz,
        t=np.arange(n_frames) / rate_hz,
        markers=markers,
        units=units,
        first_frame=int(header_points['first_frame']) + 1,  # ezc3d counts from 0
    )
