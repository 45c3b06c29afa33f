"""
The layout of kc_ros's output messages, shared by the CDR encoder and the rclpy builders.

`kc_ros.io.cdr.FrameEncoder` (the bag tool, bytes written by hand) and the builders of
`kc_ros.ros.conversions` (the node, rclpy messages) both take from here what they put in
a message: the fields, offsets, datatypes and steps of the point clouds, the bytes of
their points and ``is_dense``, the status codes of ``consistent/markers``, which
coordinates go in ``consistent/coordinates`` and ``joint_states``, and how a stamp splits
into seconds and nanoseconds. No message package is imported here: the datatype codes are
those of ``sensor_msgs/msg/PointField`` (``test/io/test_layout.py`` checks them).
"""

from types import MappingProxyType
from typing import NamedTuple

import numpy as np

from kc_ros.core.estimates import (DOWNWEIGHTED, MEASURED, RECONSTRUCTED, SOLVED, STATUS_NAMES,
                                   UNRECOVERABLE)

NS_PER_S = 1_000_000_000   # nanoseconds per second: stamps are int ns at the bag boundary

# -- point clouds ----------------------------------------------------------------------
# sensor_msgs/msg/PointField datatype codes
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPE_NAMES = MappingProxyType({INT8: 'INT8', UINT8: 'UINT8', INT16: 'INT16',
                                   UINT16: 'UINT16', INT32: 'INT32', UINT32: 'UINT32',
                                   FLOAT32: 'FLOAT32', FLOAT64: 'FLOAT64'})
# the datatypes of x, y, z: written (FLOAT64 by default) and read -> little-endian numpy type
FLOAT_TYPES = MappingProxyType({FLOAT32: '<f4', FLOAT64: '<f8'})
XYZ = ('x', 'y', 'z')
STATUS_FIELD = 'status'   # UINT8 after z, on consistent/markers
# Per-point status codes of the ``status`` field (defined by the core: `Estimate.point_status`)
STATUS_CODES = MappingProxyType(dict(zip(
    STATUS_NAMES, (MEASURED, RECONSTRUCTED, SOLVED, UNRECOVERABLE, DOWNWEIGHTED))))


class Field(NamedTuple):
    """One ``sensor_msgs/PointField``: name, byte offset in a point, datatype code, count."""

    name: str
    offset: int
    datatype: int
    count: int


class CloudLayout(NamedTuple):
    """
    The layout of an output ``sensor_msgs/PointCloud2``: height 1, width n, little endian.

    Attributes
    ----------
    fields : tuple of Field
        ``x``, ``y``, ``z`` packed from offset 0, then ``status`` (UINT8) if `status`.
    point_step : int
        Bytes per point: 3 values, or 4 with the status byte and its zero padding
        (24 or 32 for float64, 12 or 16 for float32).
    dtype : numpy.dtype
        Little-endian type of x, y, z.
    status : bool
        Whether the ``status`` field is present.

    """

    fields: tuple
    point_step: int
    dtype: np.dtype
    status: bool

    def row_step(self, n_points):
        """Bytes of a row of ``n_points`` points (the whole cloud: height is 1)."""
        return self.point_step * n_points

    def data(self, points, status=None):
        """
        The ``data`` bytes and ``is_dense`` of a cloud.

        Parameters
        ----------
        points : array_like, shape (n, 3)
            Positions (or velocities, accelerations); NaN rows are kept.
        status : array_like of int, shape (n,), optional
            Per-point codes (`STATUS_CODES`); required if and only if the layout has
            the ``status`` field.

        Returns
        -------
        data : bytes
            ``n * point_step`` bytes.
        is_dense : bool
            False if any coordinate is not finite.

        """
        values = np.ascontiguousarray(points, dtype=self.dtype)
        dense = bool(np.isfinite(values).all())
        if not self.status:
            return values.tobytes(), dense
        n = values.shape[0]
        padded = np.zeros((n, 4), self.dtype)
        padded[:, :3] = values
        raw = padded.view(np.uint8).reshape(n, self.point_step)
        raw[:, self.fields[3].offset] = np.asarray(status).reshape(n).astype(np.uint8)
        return raw.tobytes(), dense


_CLOUD_LAYOUTS = {}


def cloud_layout(dtype=np.float64, status=False):
    """
    The `CloudLayout` of an output cloud of float32 or float64 values.

    Parameters
    ----------
    dtype : numpy dtype, optional
        ``np.float64`` (default; what kc_ros publishes) or ``np.float32``.
    status : bool, optional
        Add the UINT8 field ``status`` after z (``consistent/markers``).

    Raises
    ------
    ValueError
        Another dtype.

    """
    dtype = np.dtype(dtype)
    key = (dtype, bool(status))
    layout = _CLOUD_LAYOUTS.get(key)
    if layout is not None:
        return layout
    if dtype == np.float64:
        datatype = FLOAT64
    elif dtype == np.float32:
        datatype = FLOAT32
    else:
        raise ValueError(f'dtype must be float32 or float64, got {dtype}')
    size = dtype.itemsize
    fields = tuple(Field(name, i * size, datatype, 1) for i, name in enumerate(XYZ))
    if status:
        fields += (Field(STATUS_FIELD, 3 * size, UINT8, 1),)
    layout = CloudLayout(fields, len(fields) * size, np.dtype(FLOAT_TYPES[datatype]),
                         bool(status))
    _CLOUD_LAYOUTS[key] = layout
    return layout


# -- coordinates -------------------------------------------------------------------------
def trajectory_names(model):
    """
    ``joint_names`` of ``consistent/coordinates`` (a ``trajectory_msgs/JointTrajectory``).

    All the generalized coordinates, in the model's order (``P1.x``, ..., the angles); the
    message has one point with their positions, velocities and accelerations, no effort,
    and ``time_from_start`` 0.
    """
    return tuple(model.coordinate_names)


def joint_state_selection(model):
    """
    The coordinates of ``joint_states`` (a ``sensor_msgs/JointState``): the angles.

    Returns
    -------
    names : tuple of str
        ``model.angle_names``.
    index : ndarray of int
        Their indices into q (``model.angle_index``); position and velocity are
        ``q[index]`` and ``qd[index]`` (rad, rad/s), effort is empty.

    """
    return tuple(model.angle_names), np.asarray(model.angle_index, dtype=int)


# -- stamps and topics -------------------------------------------------------------------
def stamp_parts(ns):
    """``(sec, nanosec)`` of integer nanoseconds, ``0 <= nanosec < 1e9`` (the ROS rule)."""
    return divmod(int(ns), NS_PER_S)


def absolute_topic(topic):
    """Topic names in a bag are absolute; a relative one is taken in the root namespace."""
    return topic if topic.startswith('/') else '/' + topic
