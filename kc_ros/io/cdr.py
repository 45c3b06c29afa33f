"""
CDR bytes of the per-frame messages of the bag tool, written and read without rclpy.

Used by the bag tool for speed; `test/bag/test_bag.py` checks every kind against
rclpy's serialization and the independent mcap_ros2 decoder.
"""

import struct
from typing import NamedTuple

import numpy as np

from kc_ros.io.layout import cloud_layout, Field, joint_state_selection, stamp_parts
from kc_ros.io.layout import trajectory_names


# -- CDR of the output messages --------------------------------------------------------
# The per-frame messages are written straight to CDR (little endian, plain CDR as
# rmw_fastrtps writes it; alignment counted from after the 4-byte encapsulation header;
# an empty sequence is not aligned) instead of building rclpy messages and calling
# serialize_message: 5-10 times faster per message. test_bag.py decodes every kind with
# rclpy and with mcap_ros2 against messages built by kc_ros.ros.conversions; what goes in
# them (fields, steps, status byte, coordinates) is kc_ros.io.layout's, shared with those.
_ENCAPSULATION = b'\x00\x01\x00\x00'


def _pad(offset, align):
    return b'\x00' * (-offset % align)


def _cdr_string(text, offset):
    """CDR of a string at body offset ``offset`` (4-aligned): length with NUL, bytes, NUL."""
    data = text.encode() + b'\x00'
    out = struct.pack('<I', len(data)) + data
    return out + _pad(offset + len(out), 4)


def _cloud_middle(layout, n_points):
    """CDR of a cloud's height .. row_step (all 4-aligned), from its `CloudLayout`."""
    fields = b''.join(_cdr_string(f.name, 0) + struct.pack('<IBxxxI', *f[1:])
                      for f in layout.fields)
    return (struct.pack('<III', 1, n_points, len(layout.fields)) + fields
            + struct.pack('<?xxxII', False, layout.point_step, layout.row_step(n_points)))


def _cdr_strings(names, offset):
    out = struct.pack('<I', len(names))
    for name in names:
        out += _cdr_string(name, offset + len(out))
    return out


class FrameEncoder:
    """
    Serialize the per-frame output messages of one model to CDR bytes.

    Parameters
    ----------
    model : Model
        Gives the point count (clouds), ``coordinate_names`` (JointTrajectory)
        and the angles (JointState).

    """

    def __init__(self, model):
        n_points = model.n_points
        self._coord_names = trajectory_names(model)
        self._angle_names, self._angle_index = joint_state_selection(model)
        self._xyz = cloud_layout()
        self._xyz_status = cloud_layout(status=True)
        self._cloud_middle = _cloud_middle(self._xyz, n_points)
        self._status_middle = _cloud_middle(self._xyz_status, n_points)
        self._n_points = n_points
        self._headers = {}  # frame_id -> (frame_id CDR, length)
        self._tails = {}    # (kind, body offset after the header) -> constant parts

    def header(self, stamp_ns, frame_id):
        """CDR of a ``std_msgs/Header`` (body offset 0), from integer ns and a frame id."""
        sec, nanosec = stamp_parts(stamp_ns)
        fid = self._headers.get(frame_id)
        if fid is None:
            data = frame_id.encode() + b'\x00'
            fid = self._headers[frame_id] = struct.pack('<I', len(data)) + data
        return struct.pack('<iI', sec, nanosec) + fid

    def cloud(self, head, points):
        """CDR of a PointCloud2 of float64 x, y, z from ``header()`` and (n_points, 3)."""
        return self._cloud(head, self._cloud_middle, *self._xyz.data(self._rows(points)))

    def status_cloud(self, head, points, status):
        """The cloud of ``cloud`` plus a UINT8 field ``status`` (point_step 32), as
        ``kc_ros.ros.conversions.cloud_from_points(..., status=...)`` builds it."""
        return self._cloud(head, self._status_middle,
                           *self._xyz_status.data(self._rows(points), status))

    def _rows(self, points):
        points = np.asarray(points)
        if points.shape != (self._n_points, 3):
            raise ValueError(f'points must have {self._n_points} rows')
        return points

    @staticmethod
    def _cloud(head, middle, data, dense):
        return b''.join((_ENCAPSULATION, head, _pad(len(head), 4), middle,
                         struct.pack('<I', len(data)), data, b'\x01' if dense else b'\x00'))

    def _f64_sequence(self, values, offset):
        """CDR of a float64 sequence at a 4-aligned offset: count, padding, values."""
        count = struct.pack('<I', len(values))
        if not len(values):
            return count
        return count + _pad(offset + 4, 8) + np.asarray(values, dtype='<f8').tobytes()

    def trajectory(self, head, q, qd, qdd):
        """CDR of the JointTrajectory of all coordinates (one point, time_from_start 0)."""
        offset = len(head)
        key = ('trajectory', offset)
        pre = self._tails.get(key)
        if pre is None:
            pre = _pad(offset, 4)
            pre += _cdr_strings(self._coord_names, offset + len(pre))
            pre = self._tails[key] = pre + struct.pack('<I', 1)
        parts = [_ENCAPSULATION, head, pre]
        offset += len(pre)
        for values in (q, qd, qdd):
            part = self._f64_sequence(values, offset)
            parts.append(part)
            offset += len(part)
        parts.append(struct.pack('<IiI', 0, 0, 0))   # effort [], time_from_start 0
        return b''.join(parts)

    def joint_state(self, head, q, qd):
        """CDR of the JointState of the angle coordinates (name, position, velocity)."""
        offset = len(head)
        key = ('joint_state', offset)
        pre = self._tails.get(key)
        if pre is None:
            pre = _pad(offset, 4)
            pre = self._tails[key] = pre + _cdr_strings(self._angle_names, offset + len(pre))
        parts = [_ENCAPSULATION, head, pre]
        offset += len(pre)
        for values in (q[self._angle_index], qd[self._angle_index]):
            part = self._f64_sequence(values, offset)
            parts.append(part)
            offset += len(part)
        parts.append(struct.pack('<I', 0))   # effort []
        return b''.join(parts)


class CdrCloud(NamedTuple):
    """The PointCloud2 fields `markers_from_cloud` reads, plus the header."""

    sec: int
    nanosec: int
    frame_id: str
    height: int
    width: int
    fields: tuple
    is_bigendian: bool
    point_step: int
    row_step: int
    data: memoryview


_LAYOUTS = {}   # CDR bytes of height .. row_step -> (height, width, fields, big, steps)


def cloud_from_cdr(data):
    """
    Read a serialized ``sensor_msgs/PointCloud2`` (little-endian CDR) without rclpy.

    A fast path for `process`: about 3x faster than ``deserialize_message`` for
    small clouds, as the layout part (fields, steps) repeats from frame to
    frame and is parsed once. Returns None for anything it does not read
    (another encapsulation, a string that is not UTF-8 or holds a NUL, bytes
    that run short), so the caller falls back to ``deserialize_message``.

    Returns
    -------
    CdrCloud or None
        With the attributes of a PointCloud2 that `markers_from_cloud` uses;
        ``data`` is a memoryview into ``data``.

    """
    try:
        body = memoryview(data)[4:]
        if bytes(data[:2]) != b'\x00\x01':
            return None
        sec, nanosec, n = struct.unpack_from('<iII', body, 0)
        if n < 1 or body[11 + n] != 0:
            return None
        frame_id = _text(bytes(body[12:11 + n]))
        at = 12 + n
        at += -at % 4
        # height .. row_step: the fields' names make its length vary; find its end
        end = at + 12
        (n_fields,) = struct.unpack_from('<I', body, at + 8)
        for _ in range(n_fields):
            (n,) = struct.unpack_from('<I', body, end)
            end += 4 + n
            end += -end % 4
            end += 12          # offset, datatype (+3 padding), count
        end += 12              # is_bigendian (+3 padding), point_step, row_step
        key = bytes(body[at:end])
        layout = _LAYOUTS.get(key)
        if layout is None:
            layout = _parse_layout(key)
            if len(_LAYOUTS) < 64:
                _LAYOUTS[key] = layout
        (size,) = struct.unpack_from('<I', body, end)
        if end + 4 + size + 1 > len(body):
            return None
        return CdrCloud(sec, nanosec, frame_id, *layout, body[end + 4:end + 4 + size])
    except (struct.error, IndexError, UnicodeDecodeError, ValueError):
        return None


def _text(raw):
    """A CDR string's bytes as text; one with a NUL inside is left to rclpy (it cuts there)."""
    if b'\x00' in raw:
        raise ValueError('NUL inside a string')
    return raw.decode()


def _parse_layout(raw):
    height, width, n_fields = struct.unpack_from('<III', raw, 0)
    at, fields = 12, []
    for _ in range(n_fields):
        (n,) = struct.unpack_from('<I', raw, at)
        if n < 1 or raw[at + 3 + n] != 0:
            raise ValueError('bad field name')
        name = _text(raw[at + 4:at + 3 + n])
        at += 4 + n
        at += -at % 4
        offset, datatype, count = struct.unpack_from('<IBxxxI', raw, at)
        fields.append(Field(name, offset, datatype, count))
        at += 12
    big, point_step, row_step = struct.unpack_from('<?xxxII', raw, at)
    return height, width, tuple(fields), big, point_step, row_step
