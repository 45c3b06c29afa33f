"""
CDR bytes of the view messages (`kc_ros.ros.views`), for the live node's publishers.

rclpy publishers take serialized messages (``publish(bytes)``): the node writes its
per-frame messages straight to CDR (little endian, as rmw_fastrtps writes them; alignment
counted from after the 4-byte encapsulation header; the elements of an empty sequence not
aligned) instead of building Python messages that rclpy converts field by field. The
content is `ViewBuilder`'s, message for message; test/ros/test_node_output.py checks the
bytes against rclpy's serialization of `ViewBuilder.messages`.
"""

import struct

import numpy as np
from visualization_msgs.msg import Marker

from kc_ros.ros.views import body_poses, JOINT_ACCELERATIONS, JOINT_STATES, POSES, SKELETON
from kc_ros.ros.views import ViewBuilder

ENCAPSULATION = b'\x00\x01\x00\x00'
_I32, _U32, _F32X4 = struct.Struct('<i'), struct.Struct('<I'), struct.Struct('<4f')
_STAMP = struct.Struct('<iI')


class Writer:
    """CDR of one message, field by field; `offset` counts from after the encapsulation."""

    def __init__(self):
        self.parts, self.offset = [ENCAPSULATION], 0

    def raw(self, data):
        self.parts.append(data)
        self.offset += len(data)

    def align(self, size):
        pad = -self.offset % size
        if pad:
            self.raw(b'\x00' * pad)

    def u32(self, value):
        self.align(4)
        self.raw(_U32.pack(value))

    def i32(self, value):
        self.align(4)
        self.raw(_I32.pack(value))

    def string(self, data):
        """A string given as bytes with its NUL (``text.encode() + b'\\x00'``)."""
        self.u32(len(data))
        self.raw(data)

    def f64(self, values):
        """Float64 values in a row (a fixed array or struct members), no count."""
        self.align(8)
        self.raw(np.ascontiguousarray(values, dtype='<f8').tobytes())

    def f64_sequence(self, values):
        self.u32(len(values))
        if len(values):
            self.f64(values)

    def header(self, sec, nanosec, frame_id):
        self.i32(sec)
        self.u32(nanosec)
        self.string(frame_id)

    def bytes(self):
        return b''.join(self.parts)


class ViewEncoder(ViewBuilder):
    """
    `ViewBuilder` whose views come as CDR bytes (`serialized`), in `TOPICS` order.

    Parameters
    ----------
    model : Model

    """

    def __init__(self, model):
        super().__init__(model)
        self._name_bytes = [n.encode() + b'\x00' for n in self._names]
        self._label = (','.join(self._names)).encode() + b'\x00'
        self._cdr_groups = [(ns.encode() + b'\x00', idx, pairs,
                             _F32X4.pack(c.r, c.g, c.b, c.a))
                            for ns, idx, pairs, c in self._groups]
        self._marker_parts = {}   # (spec, frame id, offset % 8) -> (head, tail) bytes
        self._names_cdr = {}      # frame id -> the JointState's names after its header
        self._templates = {}      # frame id -> the all-finite MarkerArray's template
        self._placed = model.dimension == 3 and any(b in model.shapes for b in model.bodies)

    def serialized(self, est, sec, nanosec, frame_id, wanted=None):
        """
        The (topic, bytes) of the views of `est`, as `messages` gives them.

        Parameters
        ----------
        est : Estimate
        sec, nanosec : int
            The stamp of the views' headers.
        frame_id : bytes
            The frame id with its NUL.
        wanted : set of str, optional
            Only these topics (a view nobody subscribes to is not encoded).

        """
        views = ((SKELETON, lambda: self.skeleton_cdr(est.points, sec, nanosec, frame_id)),
                 (POSES, lambda: self.poses_cdr(est.points, sec, nanosec, frame_id)),
                 (JOINT_STATES, lambda: self.joint_state_cdr(est, sec, nanosec, frame_id)),
                 (JOINT_ACCELERATIONS, lambda: self.accelerations_cdr(est)))
        return [(topic, encode()) for topic, encode in views
                if wanted is None or topic in wanted]

    def skeleton_cdr(self, points, sec, nanosec, frame_id):
        """The MarkerArray of `ViewBuilder.skeleton`, in CDR."""
        rows = np.vstack([np.asarray(points, float).reshape(-1, 3), self.model.fixed])
        ok = np.isfinite(rows).all(axis=1)
        if not self._first and ok.all():   # every point: the bytes of a template
            return self._skeleton_template(rows, sec, nanosec, frame_id)
        return self._skeleton_writer(rows, ok.tolist(), sec, nanosec, frame_id)

    def _skeleton_template(self, rows, sec, nanosec, frame_id):
        """
        The MarkerArray with every point finite: its layout is the same each frame, so the
        bytes are a copy of the first one's with the stamps and the coordinates written in.
        """
        made = self._templates.get(frame_id)
        if made is None:
            w = Writer()
            w.marks = []
            self._skeleton_writer(rows, [True] * len(rows), 0, 0, frame_id, w)
            stamps = [at for kind, at, _ in w.marks if kind == 'stamp']
            values = [(at, idx) for kind, at, idx in w.marks if kind == 'points']
            at = np.concatenate([a + np.arange(24 * len(i)) for a, i in values])
            made = self._templates[frame_id] = (
                np.frombuffer(w.bytes(), np.uint8).copy(),
                (np.array(stamps)[:, None] + np.arange(8)).ravel(), at,
                np.concatenate([i for _, i in values]))
        template, stamp_at, values_at, gather = made
        out = template.copy()
        out[stamp_at] = np.tile(np.frombuffer(_STAMP.pack(sec, nanosec), np.uint8),
                                len(stamp_at) // 8)
        out[values_at] = np.ascontiguousarray(rows[gather], '<f8').view(np.uint8).ravel()
        return out.tobytes()

    def _skeleton_writer(self, rows, finite, sec, nanosec, frame_id, w=None):
        """The MarkerArray field by field (marks: where the stamps and values go)."""
        w = Writer() if w is None else w
        first, self._first = self._first, False
        w.u32(2 * len(self._cdr_groups) + first)
        stamp = struct.pack('<iI', sec, nanosec)
        if first:
            self._marker(w, stamp, frame_id, (b'\x00', 0, 0, Marker.DELETEALL, False, 0.0,
                                              b'\x00' * 16), ())
        for ns, idx, pairs, colour in self._cdr_groups:
            sphere = [i for i in idx if finite[i]]
            line = [i for a, b in pairs if finite[a] and finite[b] for i in (a, b)]
            self._marker(w, stamp, frame_id, (ns, 0, Marker.SPHERE_LIST, Marker.ADD, True,
                                              self._sphere, colour), rows[sphere],
                         np.array(sphere, int))
            self._marker(w, stamp, frame_id, (ns, 1, Marker.LINE_LIST, Marker.ADD, True,
                                              self._line, colour), rows[line],
                         np.array(line, int))
        return w.bytes()

    def _marker(self, w, stamp, frame_id, spec, points, indices=None):
        """One Marker: its constant parts made once per spec, frame id and alignment."""
        w.align(4)
        key = (spec, frame_id, w.offset % 8)
        parts = self._marker_parts.get(key)
        if parts is None:
            head = Writer()
            head.parts, head.offset = [], w.offset % 8
            _marker_head(head, frame_id, *spec)
            tail = Writer()
            tail.parts = []
            _marker_tail(tail)
            parts = self._marker_parts[key] = (head.bytes()[8:], tail.bytes())
        marks = getattr(w, 'marks', None)
        if marks is not None:
            marks.append(('stamp', len(ENCAPSULATION) + w.offset, None))
        w.raw(stamp)
        w.raw(parts[0])
        w.raw(_U32.pack(len(points)))
        if len(points):
            w.align(8)
            if marks is not None:
                marks.append(('points', len(ENCAPSULATION) + w.offset, indices))
            w.f64(points)
        w.raw(parts[1])

    def poses_cdr(self, points, sec, nanosec, frame_id):
        """The PoseArray of `ViewBuilder.poses`, in CDR."""
        if self._placed:
            _, poses, _ = body_poses(self.model, np.asarray(points, float).reshape(-1, 3))
        else:   # no body with a shape (2D, or none calibrated): an empty array
            poses = ()
        w = Writer()
        w.header(sec, nanosec, frame_id)
        w.u32(len(poses))
        if len(poses):
            w.f64(poses)
        return w.bytes()

    def joint_state_cdr(self, est, sec, nanosec, frame_id):
        """The JointState of `ViewBuilder.joint_state` (all coordinates), in CDR."""
        w = Writer()
        names = self._names_cdr.get(frame_id)
        if names is None:   # the names after a header of this frame id: made once
            head = Writer()
            head.header(0, 0, frame_id)
            start = len(head.parts)
            head.u32(len(self._name_bytes))
            for name in self._name_bytes:
                head.string(name)
            names = self._names_cdr[frame_id] = b''.join(head.parts[start:])
        w.header(sec, nanosec, frame_id)
        w.raw(names)
        w.f64_sequence(est.q)
        w.f64_sequence(est.qd)
        w.u32(0)   # effort []
        return w.bytes()

    def accelerations_cdr(self, est):
        """The Float64MultiArray of `ViewBuilder.accelerations`, in CDR."""
        w = Writer()
        n = len(self._names)
        w.u32(1)
        w.string(self._label)
        w.u32(n)
        w.u32(n)
        w.u32(0)   # data_offset
        w.f64_sequence(est.qdd)
        return w.bytes()


def _marker_head(w, frame_id, ns, ident, kind, action, locked, size, colour):
    """A visualization_msgs/Marker up to its points' count (the fields `views._marker` sets,
    the others their defaults), stamped 0."""
    w.header(0, 0, frame_id)
    w.string(ns)
    w.i32(ident)
    w.i32(kind)
    w.i32(action)
    if action == Marker.DELETEALL:   # a default pose and scale
        w.f64((0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    else:
        w.f64((0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, size, size, size))
    w.align(4)
    w.raw(colour)
    w.raw(b'\x00' * 8)               # lifetime 0 (4-aligned after the colour)
    w.raw(b'\x01' if locked else b'\x00')
    w.align(4)                        # then the points: count, values


def _marker_tail(w):
    """A Marker after its points (4-aligned): every field empty."""
    w.u32(0)                          # colors []
    w.string(b'\x00')                 # texture_resource ''
    w.header(0, 0, b'\x00')           # texture: header, format '', data []
    w.string(b'\x00')
    w.u32(0)
    w.u32(0)                          # uv_coordinates []
    w.string(b'\x00')                 # text ''
    w.string(b'\x00')                 # mesh_resource ''
    w.string(b'\x00')                 # mesh_file: filename '', data []
    w.u32(0)
    w.raw(b'\x00')                    # mesh_use_embedded_materials false
