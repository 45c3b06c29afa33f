"""
Conversions between ROS 2 messages and the numpy arrays of the kc_ros core.

The core works in seconds (float) and metres; messages carry
``builtin_interfaces/Time`` stamps and binary point clouds. This module is the
only place where the two meet: it imports message packages but never creates
an rclpy node, so it is usable (and tested) without ``rclpy.init``. What the output
messages hold (fields, steps, status byte, coordinates) is `kc_ros.io.layout`'s, which
the bag tool's CDR encoder follows too.
"""

from functools import lru_cache

from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from sensor_msgs.msg import JointState, PointCloud2, PointField
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from kc_ros.core.errors import FrameError
from kc_ros.core.params import TABLE
from kc_ros.io.layout import (cloud_layout, DATATYPE_NAMES, FLOAT_TYPES, joint_state_selection,
                              NS_PER_S, stamp_parts, trajectory_names, XYZ)

_INT32 = (-2**31, 2**31 - 1)
_INT64 = (-2**63, 2**63 - 1)
_MAX_STEP = 2**31 - 1    # numpy's largest item size

_LEVELS = {'OK': DiagnosticStatus.OK, 'WARN': DiagnosticStatus.WARN,
           'ERROR': DiagnosticStatus.ERROR, 'STALE': DiagnosticStatus.STALE}


class CloudFormatError(FrameError):
    """
    An input point cloud cannot be read; ``reason`` says why in one word.

    Reasons: ``'point_count'``, ``'fields'``, ``'datatype'``, ``'endianness'``,
    ``'layout'`` (point_step or row_step too small for the fields, or point_step beyond
    2^31 - 1 bytes), ``'truncated'``.

    """

    def __init__(self, reason, message):
        super().__init__(message, reason)


@lru_cache(maxsize=64)
def _cloud_dtype(fields, point_step):
    """Structured dtype of one point from ``((name, offset, datatype, count), ...)``."""
    found = {}
    for name, offset, datatype, count in fields:
        if name in XYZ:
            if name in found:
                raise CloudFormatError('fields', f'point cloud has field {name!r} twice')
            found[name] = (offset, datatype, count)
    missing = [n for n in XYZ if n not in found]
    if missing:
        have = [f[0] for f in fields]
        raise CloudFormatError(
            'fields', f'point cloud lacks field(s) {missing}; it has {have}')
    if point_step > _MAX_STEP:
        raise CloudFormatError('layout', f'point_step {point_step} is beyond {_MAX_STEP} bytes')
    formats, offsets = [], []
    for name in XYZ:
        offset, datatype, count = found[name]
        if datatype not in FLOAT_TYPES:
            kind = DATATYPE_NAMES.get(datatype, 'unknown')
            raise CloudFormatError(
                'datatype', f'field {name!r} has unsupported datatype {datatype} ({kind}); '
                'expected FLOAT32 (7) or FLOAT64 (8)')
        if count > 1:
            raise CloudFormatError('fields', f'field {name!r} has count {count}, expected 1')
        fmt = np.dtype(FLOAT_TYPES[datatype])
        if offset + fmt.itemsize > point_step:
            raise CloudFormatError(
                'layout', f'field {name!r} at offset {offset} does not fit in '
                f'point_step {point_step}')
        formats.append(fmt)
        offsets.append(offset)
    return np.dtype({'names': list(XYZ), 'formats': formats, 'offsets': offsets,
                     'itemsize': point_step})


def markers_from_cloud(msg, n_markers):
    """
    Read marker positions from a ``sensor_msgs/PointCloud2``.

    Parameters
    ----------
    msg : sensor_msgs.msg.PointCloud2
        One point per model marker, in model order (``width * height`` points,
        rows ``row_step`` bytes apart). Fields ``x``, ``y``, ``z`` as FLOAT32 or
        FLOAT64 at any offsets; other fields and padding are ignored.
    n_markers : int
        Number of markers the model expects.

    Returns
    -------
    markers : ndarray, shape (n_markers, 3), float64
        Positions in metres. A marker with NaN or infinite coordinates, or with
        all three exactly 0.0 (the usual occlusion code of mocap systems), is a
        row of NaN (missing).

    Raises
    ------
    CloudFormatError
        A ``FrameError`` whose ``reason`` is one of ``'point_count'``,
        ``'fields'``, ``'datatype'``, ``'endianness'``, ``'layout'``,
        ``'truncated'``.

    """
    width, height = int(msg.width), int(msg.height)
    if width * height != n_markers:
        raise CloudFormatError(
            'point_count', f'point cloud has {width * height} points ({width} x {height}), '
            f'the model has {n_markers} markers')
    if msg.is_bigendian:
        raise CloudFormatError('endianness', 'big-endian point clouds are not supported')
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    fields = tuple((f.name, int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields)
    dtype = _cloud_dtype(fields, point_step)
    if height > 1 and row_step < width * point_step:
        raise CloudFormatError(
            'layout', f'row_step {row_step} is less than width * point_step '
            f'({width} * {point_step})')
    data = msg.data
    if isinstance(data, list):
        data = np.asarray(data, dtype=np.uint8)
    buf = memoryview(data).cast('B')
    needed = (height - 1) * row_step + width * point_step if n_markers else 0
    if buf.nbytes < needed:
        raise CloudFormatError(
            'truncated', f'point cloud data has {buf.nbytes} bytes, its layout needs {needed}')
    points = np.ndarray((height, width), dtype=dtype, buffer=buf, strides=(row_step, point_step))
    markers = np.empty((n_markers, 3))
    with np.errstate(invalid='ignore'):   # a signalling float32 NaN: a missing marker
        for i, name in enumerate(XYZ):
            markers[:, i] = points[name].ravel()
    # missing: any coordinate NaN or inf, or all three exactly 0 (NaN counts as non-zero)
    missing = ~(np.isfinite(markers).all(axis=1) & markers.any(axis=1))
    if missing.any():
        markers[missing] = np.nan
    return markers


def cloud_from_points(points, header, dtype=np.float64, status=None):
    """
    Build a ``sensor_msgs/PointCloud2`` with fields x, y, z from an array.

    Parameters
    ----------
    points : array_like, shape (n, 3)
        Positions (or velocities, accelerations); NaN rows are kept as NaN.
    header : std_msgs.msg.Header
        Stamp and frame of the cloud.
    dtype : numpy dtype, optional
        ``np.float64`` (default, point_step 24) or ``np.float32`` (point_step 12).
    status : array_like of int, shape (n,), optional
        Per-point status (`kc_ros.io.layout.STATUS_CODES`: 0 measured, 1 reconstructed,
        2 solved, 3 unrecoverable, 4 down-weighted), added as a UINT8 field ``status``
        after z; the point is then padded to 4 values (point_step 32 for float64).

    Returns
    -------
    sensor_msgs.msg.PointCloud2
        Height 1, width n, little-endian, ``is_dense`` False if any value is
        not finite.

    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f'points must have shape (n, 3), got {points.shape}')
    layout = cloud_layout(dtype, status is not None)
    msg = PointCloud2()
    msg.header = header
    msg.height = 1
    msg.width = points.shape[0]
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                  for f in layout.fields]
    msg.is_bigendian = False
    msg.point_step = layout.point_step
    msg.row_step = layout.row_step(points.shape[0])
    msg.data, msg.is_dense = layout.data(points, status)
    return msg


def trajectory_from_estimate(est, model, header):
    """
    Build a ``trajectory_msgs/JointTrajectory`` holding all generalized coordinates.

    Parameters
    ----------
    est : Estimate
        Per-frame result with ``q``, ``qd``, ``qdd``, shape (n_coords,).
    model : Model
        Provides ``coordinate_names`` (``P1.x``, ..., angle names).
    header : std_msgs.msg.Header
        Stamp and frame of the input frame.

    Returns
    -------
    trajectory_msgs.msg.JointTrajectory
        ``joint_names`` = ``model.coordinate_names``; one point with positions,
        velocities, accelerations and ``time_from_start`` 0.

    """
    names = list(trajectory_names(model))
    arrays = [np.asarray(a, dtype=float).ravel() for a in (est.q, est.qd, est.qdd)]
    for label, a in zip(('q', 'qd', 'qdd'), arrays):
        if a.size != len(names):
            raise ValueError(f'estimate {label} has {a.size} values, the model has '
                             f'{len(names)} coordinates')
    point = JointTrajectoryPoint(positions=arrays[0].tolist(), velocities=arrays[1].tolist(),
                                 accelerations=arrays[2].tolist(), time_from_start=Duration())
    return JointTrajectory(header=header, joint_names=names, points=[point])


def estimate_arrays_from_trajectory(msg):
    """
    Read the coordinates back from a ``JointTrajectory`` (inverse of ``trajectory_from_estimate``).

    Parameters
    ----------
    msg : trajectory_msgs.msg.JointTrajectory
        Its first point is read.

    Returns
    -------
    names : tuple of str
        The joint (coordinate) names.
    q, qd, qdd : ndarray, shape (n_coords,)
        Positions, velocities, accelerations; an empty list in the message
        (not given) reads as all NaN.

    Raises
    ------
    FrameError
        The message has no point, or a list of the wrong length.

    """
    names = tuple(msg.joint_names)
    if len(msg.points) == 0:
        raise FrameError('joint trajectory has no point')
    point = msg.points[0]
    out = []
    for label in ('positions', 'velocities', 'accelerations'):
        values = np.asarray(getattr(point, label), dtype=float)
        if values.size == 0:
            values = np.full(len(names), np.nan)
        elif values.size != len(names):
            raise FrameError(f'joint trajectory has {len(names)} joint names but '
                             f'{values.size} {label}')
        out.append(values)
    return (names, *out)


def joint_state_from_estimate(est, model, header):
    """
    Build a ``sensor_msgs/JointState`` with the angle coordinates.

    Parameters
    ----------
    est : Estimate
        Per-frame result (``q``, ``qd``).
    model : Model
        Provides ``angle_names`` and ``angle_index`` (their indices into q).
    header : std_msgs.msg.Header
        Stamp and frame of the input frame.

    Returns
    -------
    sensor_msgs.msg.JointState
        ``name``, ``position`` (rad), ``velocity`` (rad/s); ``effort`` empty.

    """
    names, index = joint_state_selection(model)
    return JointState(header=header, name=list(names),
                      position=np.asarray(est.q, dtype=float)[index].tolist(),
                      velocity=np.asarray(est.qd, dtype=float)[index].tolist(), effort=[])


def _level(value):
    """Diagnostic level byte from 'OK'/'WARN'/'ERROR'/'STALE', 0-3 or a byte."""
    if isinstance(value, bytes) and len(value) == 1:
        return value
    if isinstance(value, str) and value.upper() in _LEVELS:
        return _LEVELS[value.upper()]
    if isinstance(value, (int, np.integer)) and 0 <= value <= 3:
        return bytes([int(value)])
    raise ValueError(f"diagnostic level must be 'OK', 'WARN', 'ERROR', 'STALE' or 0-3, "
                     f'got {value!r}')


def diagnostics_from_stats(stats, header_stamp, node_name, hardware_id):
    """
    Build a ``diagnostic_msgs/DiagnosticArray`` with one status from a statistics dict.

    Parameters
    ----------
    stats : dict
        ``level`` ('OK', 'WARN', 'ERROR', 'STALE' or 0-3; default 'OK'),
        ``message`` (str, default ''), and any other keys, each published as a
        ``KeyValue`` with ``str(value)``, in the dict's order.
    header_stamp : builtin_interfaces.msg.Time
        Stamp of the array.
    node_name : str
        The status is named ``f'{node_name}: kinematic consistency'``.
    hardware_id : str
        Hardware id of the status (e.g. the subject or mocap system).

    Returns
    -------
    diagnostic_msgs.msg.DiagnosticArray

    """
    status = DiagnosticStatus(
        level=_level(stats.get('level', 'OK')), name=f'{node_name}: kinematic consistency',
        message=str(stats.get('message', '')), hardware_id=str(hardware_id),
        values=[KeyValue(key=str(k), value=str(v)) for k, v in stats.items()
                if k not in ('level', 'message')])
    array = DiagnosticArray(status=[status])
    array.header.stamp = header_stamp
    return array


def stamp_to_ns(stamp):
    """Integer nanoseconds of a ``builtin_interfaces/Time`` (exact)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def stamp_to_sec(stamp):
    """
    Seconds (float) of a capture stamp, a ``builtin_interfaces/Time``: the float nearest it.

    The one conversion of the node and the bag tool (`sec_from_ns` of its nanoseconds).
    ``sec + nanosec / 1e9`` and ``ns * 1e-9`` round twice and may be an ulp off it; the
    pipeline rounds its steps to the nanosecond (`kc_ros.core.frames.time_step`), so that
    such a difference changes no result.

    Raises
    ------
    FrameError
        Reason ``'bad_stamp'``: ``nanosec`` outside [0, 1e9) (the ROS rule; 4e9 would read
        as 4 s later) or a negative ``sec`` (no capture time is before 1970).

    """
    sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    if not 0 <= nanosec < NS_PER_S or sec < 0:
        raise FrameError(f'stamp sec {sec}, nanosec {nanosec} is not a capture time '
                         f'(needs sec >= 0 and 0 <= nanosec < 1e9)', 'bad_stamp')
    return sec_from_ns(sec * NS_PER_S + nanosec)


def sec_from_ns(ns):
    """Seconds (float) of integer nanoseconds, correctly rounded (exact integer division)."""
    return int(ns) / NS_PER_S


def stamp_from_ns(ns):
    """
    Build a ``builtin_interfaces/Time`` from integer nanoseconds (exact).

    Negative times give a negative ``sec`` and ``0 <= nanosec < 1e9``, the ROS
    convention; times outside the int32 range of ``sec`` raise ``ValueError``.

    """
    sec, nanosec = stamp_parts(ns)
    if not _INT32[0] <= sec <= _INT32[1]:
        raise ValueError(f'time {ns} ns is outside the range of builtin_interfaces/Time')
    return Time(sec=sec, nanosec=nanosec)


def stamp_from_sec(t):
    """Build a ``builtin_interfaces/Time`` from seconds, rounded to the nearest nanosecond."""
    return stamp_from_ns(round(float(t) * NS_PER_S))


def descriptors():
    """
    The ``rcl_interfaces/ParameterDescriptor`` of every parameter, from `params.TABLE`.

    The range of a number is the table's, closed (ROS ranges cannot exclude a bound, so a
    descriptor range is never stricter than `validate`, which excludes it); the rest of
    what `validate` checks is said in ``additional_constraints``. A parameter that may be
    'auto' is dynamically typed (its range then applies to the values that are numbers).

    Returns
    -------
    dict
        Dotted name -> ParameterDescriptor, in the table's order.

    """
    out = {}
    for p in TABLE:
        desc = ParameterDescriptor(name=p.name, description=p.description,
                                   read_only=p.read_only, dynamic_typing=p.auto,
                                   additional_constraints=_additional_constraints(p))
        if p.type is float and (p.low is not None or p.high is not None):
            lo = -float('inf') if p.low is None else float(p.low)
            hi = float('inf') if p.high is None else float(p.high)
            desc.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi)]
        elif p.type is int and (p.low is not None or p.high is not None):
            lo = _INT64[0] if p.low is None else int(p.low) + p.low_open
            hi = _INT64[1] if p.high is None else int(p.high) - p.high_open
            desc.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=1)]
        out[p.name] = desc
    return out


def _additional_constraints(p):
    parts = []
    if p.choices or (p.type is float and (p.low_open or p.high_open)):
        parts.append(p.range_text())
    if p.hint:   # what a special value means; a cut-off's gap above 0 (0 or >= 0.01)
        parts.append(f'({p.hint})')
    text = ', '.join(parts + [text for text in (p.constraint, p.condition) if text])
    return f"{text} or 'auto'".strip() if p.auto else text


def descriptor_range_text(desc):
    """The range of a descriptor as words (``'>= 0.0'``, ``'in [0.0, 1.0]'``), or ''."""
    ranges = desc.floating_point_range or desc.integer_range
    if not ranges:
        return ''
    lo, hi = ranges[0].from_value, ranges[0].to_value
    if hi in (float('inf'), _INT64[1]):
        return f'>= {lo}'
    return f'in [{lo}, {hi}]'
