"""
CDR of many per-frame messages at once, with numpy: input clouds decoded, outputs encoded.

The bag tool's per-message CDR (`kc_ros.io.cdr`) costs microseconds of Python per
message; here a block of messages of one layout is one array operation.

* `CloudSpec` and `decode_clouds`: PointCloud2 inputs that have the bytes of a reference
  message from its frame id's length to ``row_step`` (the layout part: height, width,
  fields, endianness, steps), the same total size and the same ``data`` size: their
  stamps, frame ids and points, read as (n, 3) float64 per message. Any other message
  (another layout, a frame id that is not UTF-8 or holds a NUL, a stamp that is not a
  capture time, other encapsulation) is left out for the per-message path.
* `BulkEncoder`: the five per-frame outputs of many estimates as Message records, the
  bytes of `kc_ros.io.cdr.FrameEncoder` (``test/io/test_bulk.py`` checks every topic).
"""

from typing import NamedTuple

import numpy as np

from kc_ros.io.cdr import cloud_from_cdr, FrameEncoder
from kc_ros.io.layout import FLOAT_TYPES, NS_PER_S, XYZ
from kc_ros.io.mcap_bulk import HEAD_BYTES, message_heads

_STAMP = np.dtype([('sec', '<i4'), ('nanosec', '<u4')])


class CloudSpec(NamedTuple):
    """The byte layout of the cloud messages `decode_clouds` reads like a reference one."""

    size: int          # bytes of the whole message
    fid_len: int       # CDR length of the frame id (with its NUL)
    layout_at: int     # offset of height .. row_step in the message
    layout: bytes      # those bytes
    compared: np.ndarray   # the offsets of those that are not padding
    data_at: int       # offset of the points' bytes
    data_size: int
    height: int
    width: int
    point_step: int
    row_step: int
    fields: tuple      # (offset, numpy dtype) of x, y, z


def cloud_spec(data):
    """
    The `CloudSpec` of a serialized PointCloud2, or None if its x, y, z cannot be read
    as one float each (the per-message path then decides what to do with such clouds).
    """
    cloud = cloud_from_cdr(data)
    if cloud is None or cloud.is_bigendian:
        return None
    raw = bytes(data)
    fid_len = int.from_bytes(raw[12:16], 'little')
    layout_at = 4 + 12 + fid_len
    layout_at += -(layout_at - 4) % 4
    data_size = len(cloud.data)
    data_at = len(raw) - 1 - data_size
    if data_at < layout_at or raw[data_at:data_at + data_size] != bytes(cloud.data):
        return None     # bytes after is_dense: leave such clouds to the per-message path
    found = {}
    for field in cloud.fields:
        if field.name in XYZ:
            if field.name in found or field.datatype not in FLOAT_TYPES or field.count > 1:
                return None
            found[field.name] = (field.offset, np.dtype(FLOAT_TYPES[field.datatype]))
    if len(found) != 3:
        return None
    step, row = int(cloud.point_step), int(cloud.row_step)
    h, w = int(cloud.height), int(cloud.width)
    for offset, dtype in found.values():
        if offset + dtype.itemsize > step:
            return None
    if h * w and (h - 1) * row + w * step > data_size or (h > 1 and row < w * step):
        return None
    layout = raw[layout_at:data_at - 4]
    return CloudSpec(len(raw), fid_len, layout_at, layout, layout_at + _meaningful(layout),
                     data_at, data_size, h, w, step, row, tuple(found[n] for n in XYZ))


def _meaningful(layout):
    """Offsets of the bytes of height .. row_step that are not alignment padding (rclpy
    leaves whatever was in memory there)."""
    keep = list(range(12))    # height, width, the number of fields
    (n_fields,) = np.frombuffer(layout, '<u4', 1, 8)
    at = 12
    for _ in range(int(n_fields)):
        (n,) = np.frombuffer(layout, '<u4', 1, at)
        keep += range(at, at + 4 + int(n))
        at += 4 + int(n)
        at += -at % 4
        keep += list(range(at, at + 5)) + list(range(at + 8, at + 12))  # offset, type, count
        at += 12
    keep += [at] + list(range(at + 4, at + 12))    # is_bigendian, point_step, row_step
    return np.array(keep, np.int64)


class Clouds(NamedTuple):
    """What `decode_clouds` read: one row per message it took."""

    index: np.ndarray       # which of the messages given
    stamp_ns: np.ndarray    # int64
    frame_ids: list         # str
    points: np.ndarray      # (n, height * width, 3) float64, as sent (no missing rule)


def decode_clouds(buf, start, size, spec):
    """
    Decode the messages (``buf[start:start + size]``) that follow ``spec``.

    Returns
    -------
    Clouds
        ``index`` says which messages were read; the others are left to the caller.

    """
    candidates = np.flatnonzero(size == spec.size)
    rows = buf[(start[candidates, None] + np.arange(spec.size)).ravel()].reshape(
        len(candidates), spec.size)
    n = spec.fid_len
    good = (rows[:, 0] == 0) & (rows[:, 1] == 1)
    good &= rows[:, 12:16].copy().view('<u4').ravel() == n
    good &= rows[:, 15 + n] == 0
    reference = np.frombuffer(spec.layout, np.uint8)[spec.compared - spec.layout_at]
    good &= (rows[:, spec.compared] == reference).all(axis=1)
    good &= rows[:, spec.data_at - 4:spec.data_at].copy().view('<u4').ravel() == spec.data_size
    stamps = rows[:, 4:12].copy().view(_STAMP).ravel()
    good &= (stamps['sec'] >= 0) & (stamps['nanosec'] < NS_PER_S)   # else: bad_stamp
    fid = rows[:, 16:15 + n]
    names = np.empty(len(rows), object)
    if n > 1:
        kinds, inverse = np.unique(np.ascontiguousarray(fid).view(f'V{n - 1}').ravel(),
                                   return_inverse=True)
        texts = []
        for kind in kinds:
            raw = kind.tobytes()
            try:
                texts.append(None if b'\x00' in raw else raw.decode())
            except UnicodeDecodeError:
                texts.append(None)
        texts_arr = np.array(texts + [None], object)[:-1]
        names[:] = texts_arr[inverse.ravel()]
    else:
        names[:] = ''
    good &= names != None  # noqa: E711 (an object array compared element-wise)
    rows, stamps, names = rows[good], stamps[good], names[good]
    k = len(rows)
    points = np.empty((k, spec.height * spec.width, 3))
    if not k:    # (a strided view of no row is refused)
        return Clouds(candidates[good], np.zeros(0, np.int64), [], points)
    with np.errstate(invalid='ignore'):   # a signalling float32 NaN: a missing marker
        for i, (offset, dtype) in enumerate(spec.fields):
            view = np.ndarray((k, spec.height, spec.width), dtype, rows,
                              spec.data_at + offset, (spec.size, spec.row_step,
                                                      spec.point_step))
            points[:, :, i] = view.reshape(k, -1)
    ns = stamps['sec'].astype(np.int64) * NS_PER_S + stamps['nanosec'].astype(np.int64)
    return Clouds(candidates[good], ns, names.tolist(), points)


def markers_from_points(points, n_markers, order=None):
    """
    Model-ordered markers of decoded clouds, as `kc_ros.ros.inputs.MarkerInput.markers`.

    ``order``: per model marker its point (-1: none; `MarkerInput._order`), or None for
    the points in model order. A marker not finite, or at exactly (0, 0, 0), is NaN.
    """
    if order is None:
        out = points.copy()
    else:
        out = np.full((len(points), n_markers, 3), np.nan)
        listed = order >= 0
        out[:, listed] = points[:, order[listed]]
    missing = ~(np.isfinite(out).all(axis=2) & out.any(axis=2))
    out[missing] = np.nan
    return out


class BulkEncoder:
    """
    The five per-frame outputs of many estimates as Message records (a head's room each).

    The topics and their order are `kc_ros.bag.process`'s: the status cloud of the
    points, the clouds of their velocities and accelerations, the JointTrajectory and the
    JointState. Bytes as `FrameEncoder`'s.
    """

    def __init__(self, model):
        self.model = model
        self.encoder = FrameEncoder(model)
        self._angles = np.asarray(model.angle_index, dtype=int)
        self._layouts = {}   # frame id -> (template row, record sizes, places)

    def _layout(self, frame_id):
        """Template row of a frame id: the five records, and where their values go."""
        got = self._layouts.get(frame_id)
        if got is not None:
            return got
        enc, model = self.encoder, self.model
        nc, npt, na = len(model.coordinate_names), model.n_points, len(self._angles)
        head = enc.header(0, frame_id)
        zeros, q = np.zeros((npt, 3)), np.zeros(nc)
        msgs = [enc.status_cloud(head, zeros, np.zeros(npt, np.uint8)),
                enc.cloud(head, zeros), enc.cloud(head, zeros), enc.trajectory(head, q, q, q),
                enc.joint_state(head, q, q)]
        places, at, row = [], 0, []
        h = len(head)
        cloud_data = 4 + h + (-h % 4) + len(enc._status_middle) + 4
        plain_data = 4 + h + (-h % 4) + len(enc._cloud_middle) + 4
        for k, msg in enumerate(msgs):
            base = at + HEAD_BYTES
            if k < 3:
                data = cloud_data if k == 0 else plain_data
                places.append((base, base + data, base + len(msg) - 1))
            else:
                pre = enc._tails[('trajectory' if k == 3 else 'joint_state', h)]
                offset, seqs = h + len(pre), []
                for _ in range(3 if k == 3 else 2):
                    count = nc if k == 3 else na
                    if count:
                        pad = -(offset + 4) % 8
                        seqs.append(base + 4 + offset + 4 + pad)
                        offset += 4 + pad + 8 * count
                    else:
                        seqs.append(None)
                        offset += 4
                places.append((base, seqs))
            row.append(message_heads([len(msg)], 0, 0, 0).tobytes() + msg)
            at += HEAD_BYTES + len(msg)
        got = (np.frombuffer(b''.join(row), np.uint8),
               np.array([len(m) for m in msgs], np.int64), places)
        self._layouts[frame_id] = got
        return got

    def encode(self, stamp_ns, frame_id, traj, rows, log_ns=None):
        """
        The records of the rows ``rows`` of a `Trajectory` (one frame id); with ``log_ns``
        (one per row) their heads too (`MessageBlock.heads`: log and publish time that).

        Returns
        -------
        buf : ndarray of uint8
            ``len(rows)`` rows of five records, row after row.
        start, size : ndarray of int64, shape (len(rows), 5)
            Where each message's bytes are in ``buf``.

        """
        template, sizes, places = self._layout(frame_id)
        n, width = len(rows), len(template)
        out = np.empty((n, width), np.uint8)
        out[:] = template
        stamps = np.empty(n, _STAMP)
        sec, nanosec = np.divmod(np.asarray(stamp_ns, np.int64), NS_PER_S)
        stamps['sec'], stamps['nanosec'] = sec, nanosec
        stamp_bytes = stamps.view(np.uint8).reshape(n, 8)
        if log_ns is not None:
            times = np.ascontiguousarray(log_ns, '<u8').view(np.uint8).reshape(n, 8)
            for where in places:
                out[:, where[0] - 16:where[0] - 8] = times   # log time, then publish time
                out[:, where[0] - 8:where[0]] = times
        clouds = (traj.points[rows], traj.point_velocities[rows],
                  traj.point_accelerations[rows])
        for k, where in enumerate(places):
            base = where[0]
            out[:, base + 4:base + 12] = stamp_bytes
            if k < 3:
                values = np.ascontiguousarray(clouds[k], dtype='<f8')
                dense = np.isfinite(values).all(axis=(1, 2))
                if k == 0:
                    padded = np.zeros(values.shape[:2] + (4,), '<f8')
                    padded[:, :, :3] = values
                    raw = padded.view(np.uint8).reshape(n, values.shape[1], 32)
                    raw[:, :, 24] = traj.point_status[rows].astype(np.uint8)
                    raw = raw.reshape(n, -1)
                else:
                    raw = values.view(np.uint8).reshape(n, -1)
                out[:, where[1]:where[1] + raw.shape[1]] = raw
                out[:, where[2]] = dense
                continue
            arrays = ((traj.q, traj.qd, traj.qdd) if k == 3 else
                      (traj.q[:, self._angles], traj.qd[:, self._angles]))
            for at, values in zip(where[1], arrays):
                if at is not None:
                    raw = np.ascontiguousarray(values[rows], '<f8').view(np.uint8)
                    out[:, at:at + raw.shape[1]] = raw.reshape(n, -1)
        firsts = np.cumsum(sizes + HEAD_BYTES) - sizes
        start = np.arange(n)[:, None] * width + firsts
        return out.ravel(), start, np.broadcast_to(sizes, (n, 5)).copy()
