"""
The offline side of the bag tool: process, fourbar, score, info, import and plot.

Works on ROS 2 MCAP bags through `kc_ros.bagio` and on messages through
`kc_ros.conversions`, and never creates an rclpy node (`kc_ros.live` does
the live graph). `process` runs the node's per-frame path, frame by frame:
``t = header.stamp`` in seconds, ``markers_from_cloud``, ``Pipeline.step``,
the node's output topics, so live and offline results for the same input
are identical. Bags are streamed, never loaded whole.
"""

from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import struct
import sys
import time
from types import SimpleNamespace

import numpy as np
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from kc_ros.bagio import BagReader, BagWriter
from kc_ros.benchmark import central_differences, make_fourbar_trial, PATTERNS
from kc_ros.conversions import (
    CloudFormatError, diagnostics_from_stats, estimate_arrays_from_trajectory,
    markers_from_cloud, NS_PER_S, stamp_from_ns, stamp_to_ns, stamp_to_sec)
from kc_ros.errors import BagError, FrameError, KcError, ParamError
from kc_ros.metrics import eta, format_eta_table
from kc_ros.model import load_model, Model
from kc_ros.mocap_files import read_mocap
from kc_ros.params import config_path, load_params, Params
from kc_ros.pipeline import Pipeline
from kc_ros.smoother import WARMUP

CLOUD = 'sensor_msgs/msg/PointCloud2'
TRAJECTORY = 'trajectory_msgs/msg/JointTrajectory'
JOINT_STATE = 'sensor_msgs/msg/JointState'
DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
INPUT_TOPIC = '/markers'
# The node's outputs (DESIGN.md, Topics), in the root namespace.
OUTPUT_TOPICS = {'/consistent/markers': CLOUD, '/consistent/velocities': CLOUD,
                 '/consistent/accelerations': CLOUD, '/consistent/coordinates': TRAJECTORY,
                 '/joint_states': JOINT_STATE, '/diagnostics': DIAGNOSTICS}
TRUTH_TOPICS = {'/truth/markers': CLOUD, '/truth/velocities': CLOUD,
                '/truth/accelerations': CLOUD, '/truth/coordinates': TRAJECTORY}
NODE_NAME = 'kc_node'


# -- CDR of the output messages --------------------------------------------------------
# The per-frame messages are written straight to CDR (little endian, plain CDR as
# rmw_fastrtps writes it; alignment counted from after the 4-byte encapsulation header;
# an empty sequence is not aligned) instead of building rclpy messages and calling
# serialize_message: 5-10 times faster per message. test_bag.py decodes every kind with
# rclpy and with mcap_ros2 against messages built by kc_ros.conversions.
_ENCAPSULATION = b'\x00\x01\x00\x00'
_FLOAT64 = 8   # PointField.FLOAT64


def _pad(offset, align):
    return b'\x00' * (-offset % align)


def _cdr_string(text, offset):
    """CDR of a string at body offset ``offset`` (4-aligned): length with NUL, bytes, NUL."""
    data = text.encode() + b'\x00'
    out = struct.pack('<I', len(data)) + data
    return out + _pad(offset + len(out), 4)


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
        self._coord_names = tuple(model.coordinate_names)
        self._angle_names = tuple(model.angle_names)
        self._angle_index = np.asarray(model.angle_index, dtype=int)
        fields = b''
        for i, name in enumerate('xyz'):
            fields += _cdr_string(name, 0) + struct.pack('<IBxxxI', 8 * i, _FLOAT64, 1)
        # height, width, fields, is_bigendian, point_step, row_step: all 4-aligned
        self._cloud_middle = (struct.pack('<III', 1, n_points, 3) + fields
                              + struct.pack('<?xxxIII', False, 24, 24 * n_points,
                                            24 * n_points))
        self._cloud_bytes = 24 * n_points
        self._headers = {}  # frame_id -> (frame_id CDR, length)
        self._tails = {}    # (kind, body offset after the header) -> constant parts

    def header(self, stamp_ns, frame_id):
        """CDR of a ``std_msgs/Header`` (body offset 0), from integer ns and a frame id."""
        sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
        fid = self._headers.get(frame_id)
        if fid is None:
            data = frame_id.encode() + b'\x00'
            fid = self._headers[frame_id] = struct.pack('<I', len(data)) + data
        return struct.pack('<iI', sec, nanosec) + fid

    def cloud(self, head, points):
        """CDR of a PointCloud2 of float64 x, y, z from ``header()`` and (n_points, 3)."""
        data = np.ascontiguousarray(points, dtype='<f8').tobytes()
        if len(data) != self._cloud_bytes:
            raise ValueError(f'points must have {self._cloud_bytes // 24} rows')
        dense = b'\x01' if np.isfinite(points).all() else b'\x00'
        return b''.join((_ENCAPSULATION, head, _pad(len(head), 4), self._cloud_middle,
                         struct.pack('<I', len(data)), data, dense))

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


# -- process ------------------------------------------------------------------------------
class Progress:
    """
    A one-line progress bar on a stream, drawn only when that stream is a terminal.

    Parameters
    ----------
    total : int
        Expected count (0 if unknown).
    stream : file, optional
        ``sys.stderr`` by default.
    enabled : bool, optional
        Force it on or off; by default on when ``stream.isatty()``.

    """

    def __init__(self, total, stream=None, enabled=None, label='frames'):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, 'isatty', None)
            enabled = bool(isatty and isatty())
        self.enabled, self.total, self.label = enabled, total, label
        self._start = time.perf_counter()
        self._next = 0.0

    def update(self, done):
        """Redraw, at most 5 times a second."""
        if not self.enabled:
            return
        now = time.perf_counter() - self._start
        if now < self._next:
            return
        self._next = now + 0.2
        rate = done / now if now > 0 else 0.0
        if self.total:
            frac = min(done / self.total, 1.0)
            bar = '#' * int(30 * frac)
            text = f'[{bar:<30}] {100 * frac:5.1f}% {done}/{self.total} {self.label}'
        else:
            text = f'{done} {self.label}'
        self.stream.write(f'\r{text}, {rate:,.0f}/s ')
        self.stream.flush()

    def close(self):
        """Clear the line."""
        if self.enabled:
            self.stream.write('\r' + ' ' * 79 + '\r')
            self.stream.flush()


def drop_reason(exc):
    """One-word reason of a dropped frame (`FrameError`), for the counts."""
    if isinstance(exc, CloudFormatError):
        return exc.reason
    text = str(exc)
    for key, reason in (('not after the previous', 'stamp_order'),
                        ('all markers missing', 'all_missing'),
                        ('markers must have shape', 'point_count'), ('time ', 'stamp')):
        if key in text:
            return reason
    return 'other'


@dataclass
class ProcessSummary:
    """
    What `process` did.

    Attributes
    ----------
    frames_in, frames_out : int
        Messages of the input topic, and frames that gave outputs.
    dropped : dict
        Reason -> count of dropped frames; ``first_drops`` reason -> the first
        message and its stamp.
    wall_s : float
        Wall time of the frame loop, seconds.
    worst_residual : float
        Largest position-constraint residual ||Phi(q)|| of any frame.
    worst_residual_stamp_ns : int or None
    messages_copied : int
        Input messages copied to the output (all topics).
    replaced : int
        Input messages on output topic names, not copied (re-processing).
    not_converged : int
        Frames whose projection did not converge.

    """

    input: str
    output: str
    input_topic: str
    frames_in: int = 0
    frames_out: int = 0
    dropped: dict = field(default_factory=dict)
    first_drops: dict = field(default_factory=dict)
    wall_s: float = 0.0
    worst_residual: float = 0.0
    worst_residual_stamp_ns: int = None
    messages_copied: int = 0
    replaced: int = 0
    not_converged: int = 0
    diagnostics: int = 0

    @property
    def frames_per_second(self):
        """Input frames per second of wall time."""
        return self.frames_in / self.wall_s if self.wall_s > 0 else float('nan')

    def format(self):
        """Closing summary, several lines."""
        n_drop = sum(self.dropped.values())
        lines = [f'{self.output}: {self.frames_in} frames in ({self.input_topic}), '
                 f'{self.frames_out} out, {n_drop} dropped',
                 f'  wall time {self.wall_s:.3f} s, {self.frames_per_second:,.0f} frames/s']
        for reason, count in sorted(self.dropped.items()):
            stamp, message = self.first_drops[reason]
            lines.append(f'  dropped {count} x {reason} (first at stamp {stamp / 1e9:.9f} s: '
                         f'{message})')
        where = ('' if self.worst_residual_stamp_ns is None
                 else f' (stamp {self.worst_residual_stamp_ns / 1e9:.9f} s)')
        lines.append(f'  worst constraint residual ||Phi(q)|| {self.worst_residual:.3e}{where}'
                     f'; {self.not_converged} frames not converged')
        extra = f', {self.replaced} old output messages replaced' if self.replaced else ''
        lines.append(f'  {self.messages_copied} input messages copied, '
                     f'{self.diagnostics} /diagnostics written{extra}')
        return '\n'.join(lines)


def _params(params):
    return params if isinstance(params, Params) else load_params(params)


def _model(model, params=None):
    """A `Model` from a Model, a path, or the ``model`` parameter."""
    if isinstance(model, Model):
        return model
    if model is None:
        return load_model(_params(params).model_path())
    return load_model(model)


class _Diagnostics:
    """The /diagnostics statistics of one window of frames (node's layout)."""

    def __init__(self, period_s):
        self.period_ns = int(round(period_s * NS_PER_S))
        self.frames_in = self.frames_out = self.rejected = 0
        self.last_ns = None
        self._reset()

    def _reset(self):
        self.window = 0
        self.res = [0.0, 0.0, 0.0]
        self.iterations = []
        self.compute = []
        self.not_converged = 0

    def add(self, est, compute_s):
        self.window += 1
        self.res = [max(self.res[0], est.residual), max(self.res[1], est.velocity_residual),
                    max(self.res[2], est.acceleration_residual)]
        self.iterations.append(est.iterations)
        self.compute.append(compute_s)
        self.not_converged += not est.converged

    def due(self, stamp_ns):
        if self.last_ns is None:
            self.last_ns = stamp_ns
        return stamp_ns - self.last_ns >= self.period_ns

    def stats(self, stamp_ns):
        self.last_ns = stamp_ns
        level = 'WARN' if self.not_converged else 'OK'
        message = (f'{self.not_converged} frames not converged' if self.not_converged
                   else 'consistent')
        it = self.iterations or [0]
        ms = [1e3 * c for c in self.compute] or [0.0]
        stats = {'level': level, 'message': message, 'frames_in': self.frames_in,
                 'frames_out': self.frames_out, 'frames_rejected': self.rejected,
                 'window_frames': self.window,
                 'position_residual_max': f'{self.res[0]:.3e}',
                 'velocity_residual_max': f'{self.res[1]:.3e}',
                 'acceleration_residual_max': f'{self.res[2]:.3e}',
                 'iterations_mean': f'{np.mean(it):.2f}', 'iterations_max': max(it),
                 'compute_ms_mean': f'{np.mean(ms):.4f}', 'compute_ms_max': f'{max(ms):.4f}'}
        self._reset()
        return stats


def process(in_path, out_path, params=None, model=None, input_topic=INPUT_TOPIC, force=False,
            progress=None):
    """
    Run the node's pipeline over every frame of a bag and write the outputs beside the input.

    Parameters
    ----------
    in_path, out_path : str or Path
        Input bag; output bag (written to a temporary file, renamed when complete).
    params : Params, str or Path, optional
        The parameters (file); defaults if None.
    model : Model, str or Path, optional
        Overrides the ``model`` parameter.
    input_topic : str
        The PointCloud2 marker topic.
    force : bool
        Overwrite an existing ``out_path``.
    progress : bool, optional
        Progress bar on stderr; by default when stderr is a terminal.

    Returns
    -------
    ProcessSummary

    Raises
    ------
    KcError
        Bad parameters or model, missing topic, existing output, or an input
        that breaks off or is corrupt (the message names the file and where);
        no output is left behind then.

    """
    params = _params(params)
    model = _model(model, params)
    in_path, out_path = Path(in_path), Path(out_path)
    if in_path.resolve() == out_path.resolve():
        raise BagError(f'{out_path}: the output must not be the input bag')
    if input_topic in OUTPUT_TOPICS:
        raise BagError(f'{in_path}: the input topic {input_topic} is an output topic')
    reader = BagReader(in_path)
    topics = reader.topics()
    if input_topic not in topics:
        raise BagError(f'{in_path}: no topic {input_topic}; it has {sorted(topics)}')
    if topics[input_topic].msg_type != CLOUD:
        raise BagError(f'{in_path}: topic {input_topic} has type '
                       f'{topics[input_topic].msg_type}, not {CLOUD}')
    if reader.error:
        raise BagError(f'{reader.error}; {out_path} not written')
    pipe = Pipeline(model, params)
    encoder = FrameEncoder(model)
    diag = _Diagnostics(params['diagnostics_period'])
    summary = ProcessSummary(str(in_path), str(out_path), input_topic)
    bar = Progress(topics[input_topic].message_count,
                   enabled=progress if progress is not None else None)
    n_markers, depth = model.n_markers, params['qos_depth']
    start = time.perf_counter()
    last_out = None
    writer = BagWriter(out_path, force=force)
    try:
        for topic in topics:
            if topic not in OUTPUT_TOPICS:
                writer.add_channel(topic, reader.channel_info(topic))
        for topic, msg_type in OUTPUT_TOPICS.items():
            writer.add_topic(topic, msg_type, depth=depth)
        write = writer.write_serialized
        for topic, data, log_ns, publish_ns in reader.messages(decode=False):
            if topic in OUTPUT_TOPICS:
                summary.replaced += 1
                continue
            write(topic, data, log_ns, publish_ns)
            summary.messages_copied += 1
            if topic != input_topic:
                continue
            summary.frames_in += 1
            diag.frames_in += 1
            stamp_ns = None
            try:
                try:
                    msg = deserialize_message(data, PointCloud2)
                except Exception as exc:  # rclpy raises assorted types on bad CDR
                    raise FrameError(f'cannot deserialize: {exc}') from exc
                stamp_ns = stamp_to_ns(msg.header.stamp)
                markers = markers_from_cloud(msg, n_markers)
                t0 = time.perf_counter()
                est = pipe.step(stamp_to_sec(msg.header.stamp), markers)
                compute_s = time.perf_counter() - t0
            except FrameError as exc:
                reason = 'undecodable' if stamp_ns is None else drop_reason(exc)
                summary.dropped[reason] = summary.dropped.get(reason, 0) + 1
                summary.first_drops.setdefault(
                    reason, (log_ns if stamp_ns is None else stamp_ns, str(exc)))
                diag.rejected += 1
                bar.update(summary.frames_in)
                continue
            head = encoder.header(stamp_ns, msg.header.frame_id)
            write('/consistent/markers', encoder.cloud(head, est.points), log_ns, log_ns)
            write('/consistent/velocities', encoder.cloud(head, est.point_velocities),
                  log_ns, log_ns)
            write('/consistent/accelerations', encoder.cloud(head, est.point_accelerations),
                  log_ns, log_ns)
            write('/consistent/coordinates', encoder.trajectory(head, est.q, est.qd, est.qdd),
                  log_ns, log_ns)
            write('/joint_states', encoder.joint_state(head, est.q, est.qd), log_ns, log_ns)
            summary.frames_out += 1
            last_out = (stamp_ns, log_ns)
            diag.frames_out += 1
            diag.add(est, compute_s)
            summary.not_converged += not est.converged
            if est.residual > summary.worst_residual or summary.worst_residual_stamp_ns is None:
                summary.worst_residual = float(est.residual)
                summary.worst_residual_stamp_ns = stamp_ns
            if diag.due(stamp_ns):
                _write_diagnostics(writer, diag, stamp_ns, log_ns)
                summary.diagnostics += 1
            bar.update(summary.frames_in)
        if diag.window:  # the frames since the last /diagnostics
            _write_diagnostics(writer, diag, *last_out)
            summary.diagnostics += 1
        summary.wall_s = time.perf_counter() - start
        writer.close()
    except BaseException as exc:
        writer.abort()
        bar.close()
        if isinstance(exc, BagError) and str(exc).startswith(str(in_path)):
            raise BagError(f'{exc}; {out_path} not written') from exc
        raise
    bar.close()
    return summary


def _write_diagnostics(writer, diag, stamp_ns, log_ns):
    msg = diagnostics_from_stats(diag.stats(stamp_ns), stamp_from_ns(stamp_ns), NODE_NAME,
                                 'kc_bag')
    writer.write('/diagnostics', msg, log_ns, log_ns)
