"""
The offline side of the bag tool: process, fourbar, score, info and import.

Works on ROS 2 MCAP bags through `kc_ros.bagio` and on messages through
`kc_ros.conversions`, and never creates an rclpy node (`kc_ros.live` does
the live graph; `kc_ros.plotting` draws, `kc_ros.cdr` encodes). `process`
runs the node's per-frame path, frame by frame: ``t = header.stamp`` in
seconds, ``markers_from_cloud``, ``Pipeline.step``,
the node's output topics, so live and offline results for the same input
are identical. Bags are streamed, never loaded whole.
"""

from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import sys
import time
from types import SimpleNamespace

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2

from kc_ros.bagio import BagReader, BagWriter
from kc_ros.cdr import _Cloud, cloud_from_cdr, FrameEncoder
from kc_ros.benchmark import make_fourbar_trial, PATTERNS
from kc_ros.conversions import (
    diagnostics_from_stats, estimate_arrays_from_trajectory,
    markers_from_cloud, NS_PER_S, stamp_from_ns, stamp_to_ns, stamp_to_sec)
from kc_ros.errors import BagError, FrameError, ParamError
from kc_ros.metrics import eta, format_eta_table
from kc_ros.mocap_files import read_mocap
from kc_ros.model import load_model, Model
from kc_ros.stats import frame_reason, FrameStats, tuning_report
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
    tuned : dict
        The 'auto' values chosen and what was measured to choose them.
    lag : str
        'causal', 'lag N frames' or 'zero lag'.
    filter_events : dict
        ``method: ekf``: partition changes, projected updates and restarts of the filter.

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
    tuned: dict = field(default_factory=dict)
    lag: str = 'causal'
    filter_events: dict = field(default_factory=dict)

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
            lines.append(f'  dropped {count} x {reason} (first at {stamp / 1e9:.9f} s: '
                         f'{message})')
        where = ('' if self.worst_residual_stamp_ns is None
                 else f' (stamp {self.worst_residual_stamp_ns / 1e9:.9f} s)')
        lines.append(f'  worst constraint residual ||Phi(q)|| {self.worst_residual:.3e}{where}'
                     f'; {self.not_converged} frames not converged')
        lines.append(f'  outputs {self.lag}')
        if self.tuned:
            lines.append('  auto values: ' + ', '.join(
                f'{k} {v:.4g}' if isinstance(v, float) else f'{k} {v}'
                for k, v in self.tuned.items()))
        if self.filter_events:
            lines.append('  ekf: ' + ', '.join(f'{v} {k}' for k, v in self.filter_events.items()))
        extra = f', {self.replaced} old output messages replaced' if self.replaced else ''
        lines.append(f'  {self.messages_copied} input messages copied, '
                     f'{self.diagnostics} /diagnostics written{extra}')
        return '\n'.join(lines)


def _absolute(topic):
    """Topic names in a bag are absolute; a relative one is taken in the root namespace."""
    return topic if topic.startswith('/') else '/' + topic


def _params(params):
    return params if isinstance(params, Params) else load_params(params)


def _model(model, params=None):
    """A `Model` from a Model, a path, or the ``model`` parameter."""
    if isinstance(model, Model):
        return model
    if model is None:
        return load_model(_params(params).model_path())
    return load_model(model)


def process(in_path, out_path, params=None, model=None, input_topic=INPUT_TOPIC, force=False,
            progress=None, zero_lag=False):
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
    zero_lag : bool
        Smooth the whole trial both ways (RTS smoother for ekf, a constant-acceleration
        RTS smoother per coordinate otherwise) before the projection; every output is
        written after the last input frame is read.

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
    input_topic = _absolute(input_topic)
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
    run = _Run(model, params, input_topic, zero_lag=zero_lag)
    summary = run.summary
    lag = params['smoother.lag_frames']
    summary.lag = 'zero-lag (whole trial smoothed)' if zero_lag else (
        f'{lag} frames behind (fixed-lag smoother)' if lag else 'causal')
    summary.input, summary.output = str(in_path), str(out_path)
    bar = Progress(topics[input_topic].message_count, enabled=progress)
    start = time.perf_counter()
    writer = BagWriter(out_path, force=force)
    try:
        for topic in topics:
            if topic not in OUTPUT_TOPICS:
                writer.add_channel(topic, reader.channel_info(topic))
        for topic, msg_type in OUTPUT_TOPICS.items():
            writer.add_topic(topic, msg_type, depth=params['qos_depth'])
        write = writer.write_serialized
        log_ns = 0
        for topic, data, log_ns, publish_ns in reader.messages(decode=False):
            if topic in OUTPUT_TOPICS:
                summary.replaced += 1
                continue
            write(topic, data, log_ns, publish_ns)
            summary.messages_copied += 1
            if topic == input_topic:
                for out_topic, out_data in run.frame(data, log_ns):
                    write(out_topic, out_data, log_ns, log_ns)
                bar.update(summary.frames_in)
        for out_topic, out_data, log_ns in run.finish(log_ns):
            write(out_topic, out_data, log_ns, log_ns)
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


class _Run:
    """
    The node's per-frame path over serialized input clouds (one stream).

    ``frame(data, log_ns)`` returns the (topic, CDR bytes) to write for one
    input message; /diagnostics come about once per ``diagnostics_period`` of
    bag time, with the node's statistics (`kc_ros.node.FrameStats`).

    """

    def __init__(self, model, params, input_topic, zero_lag=False):
        self.model, self.params = model, params
        self.pipe = Pipeline(model, params, zero_lag=zero_lag)
        self.encoder = FrameEncoder(model)
        self.stats = FrameStats()
        self.period_ns = int(round(params['diagnostics_period'] * NS_PER_S))
        self.summary = ProcessSummary('', '', input_topic)
        self.input_topic = input_topic
        self._diag_ns = None    # stamp of the last /diagnostics (or of the first frame)
        self._last = None       # (stamp ns, log ns) of the last frame with outputs
        self._since = 0         # frames with outputs since the last /diagnostics

    def _drop(self, reason, exc, stamp_ns):
        summary = self.summary
        summary.dropped[reason] = summary.dropped.get(reason, 0) + 1
        summary.first_drops.setdefault(reason, (stamp_ns, str(exc)))
        self.stats.dropped[reason] = self.stats.dropped.get(reason, 0) + 1
        return []

    def frame(self, data, log_ns):
        summary, stats = self.summary, self.stats
        summary.frames_in += 1
        stats.received += 1
        msg = cloud_from_cdr(data)
        if msg is None:
            try:
                full = deserialize_message(data, PointCloud2)
            except Exception as exc:  # rclpy raises assorted types on bad CDR
                return self._drop('undecodable', f'cannot deserialize: {exc}', log_ns)
            stamp = full.header.stamp
            msg = _Cloud(stamp.sec, stamp.nanosec, full.header.frame_id, full.height,
                         full.width, tuple(full.fields), full.is_bigendian, full.point_step,
                         full.row_step, full.data)
        stamp_ns = stamp_to_ns(msg)   # a _Cloud has the stamp's sec and nanosec
        try:
            start = time.perf_counter()
            markers = markers_from_cloud(msg, self.model.n_markers)
            ests = self.pipe.push(stamp_to_sec(msg), markers, tag=(stamp_ns, msg.frame_id))
            ms = 1e3 * (time.perf_counter() - start)
        except FrameError as exc:   # CloudFormatError included
            return self._drop(frame_reason(exc), exc, stamp_ns)
        except Exception as exc:    # as the node: a bug must not stop the stream
            return self._drop('internal_error', repr(exc), stamp_ns)
        self._late_drops()
        out = []
        for est in ests:
            out += self._outputs(est, ms / len(ests), log_ns)
        return out

    def _late_drops(self):
        """Count the held frames that failed when the pipeline processed them."""
        for (stamp_ns, _), exc in self.pipe.take_late_drops():
            self._drop(frame_reason(exc), exc, stamp_ns)

    def _outputs(self, est, ms, log_ns):
        """The output messages of one estimate (its stamp and frame id from its tag)."""
        summary, stats, enc = self.summary, self.stats, self.encoder
        stamp_ns, frame_id = est.tag
        head = enc.header(stamp_ns, frame_id)
        out = [('/consistent/markers', enc.status_cloud(head, est.points, est.point_status)),
               ('/consistent/velocities', enc.cloud(head, est.point_velocities)),
               ('/consistent/accelerations', enc.cloud(head, est.point_accelerations)),
               ('/consistent/coordinates', enc.trajectory(head, est.q, est.qd, est.qdd)),
               ('/joint_states', enc.joint_state(head, est.q, est.qd))]
        summary.frames_out += 1
        stats.published += 1
        stats.frame(est, ms)
        summary.not_converged += not est.converged
        res, worst = float(est.residual), summary.worst_residual
        # NaN (a failed projection) is the worst there is
        if summary.worst_residual_stamp_ns is None or res > worst or (
                math.isnan(res) and not math.isnan(worst)):
            summary.worst_residual, summary.worst_residual_stamp_ns = res, stamp_ns
        self._last = (stamp_ns, log_ns)
        self._since += 1
        if self._diag_ns is None:
            self._diag_ns = stamp_ns
        elif stamp_ns - self._diag_ns >= self.period_ns:
            out.append(('/diagnostics', self._diagnostics(stamp_ns)))
        return out

    def _diagnostics(self, stamp_ns):
        self._diag_ns, self._since = stamp_ns, 0
        self.summary.diagnostics += 1
        stats = self.stats.report(self.params['diagnostics_period'])
        stats.update(model=self.model.name, method=self.params['method'])
        stats.update(tuning_report(self.pipe))
        msg = diagnostics_from_stats(stats, stamp_from_ns(stamp_ns), '/' + NODE_NAME,
                                     self.input_topic)
        return serialize_message(msg)

    def finish(self, log_ns=None):
        """
        The frames still held (lag, zero-lag, tuning), then the closing /diagnostics.

        Returns (topic, bytes, log ns); the held frames are logged at ``log_ns`` (the last
        input message's).
        """
        out = []
        try:
            ests = self.pipe.flush()
        except Exception as exc:    # as the node: a bug must not lose the bag
            ests = []
            self._drop('internal_error', repr(exc), self._last[0] if self._last else 0)
        self._late_drops()
        for est in ests:
            out += [(t, d, log_ns) for t, d in self._outputs(est, 0.0, log_ns)]
        self.summary.tuned = dict(self.pipe.tuned)
        if self.pipe.ekf is not None:
            self.summary.filter_events = {
                'repartitions': self.pipe.ekf.repartitions,
                'projected updates': self.pipe.ekf.nearest_frames,
                'restarts': self.pipe.ekf_restarts}
            if self.pipe.lag != 0:
                self.summary.filter_events['smoothed frames that kept their filtered '
                                           'estimate'] = self.pipe.smoothing_fallbacks
        if not self._since:
            return out
        stamp_ns, last_log = self._last
        return out + [('/diagnostics', self._diagnostics(stamp_ns), max(last_log, log_ns or 0))]


# -- fourbar ------------------------------------------------------------------------------
def fourbar(out_path, noise, seed=0, duration=2.0, force=False, frame_id='world'):
    """
    Write the four-bar benchmark (METHOD.md section 6) as a bag.

    ``/markers``: the corrupted markers P1, P2 (PointCloud2, float64, z = 0);
    ``/truth/markers``, ``/truth/velocities``, ``/truth/accelerations`` (PointCloud2
    in the layout of the consistent outputs) and ``/truth/coordinates``
    (JointTrajectory of all coordinates). Frame k is stamped (and logged) at
    ``round(t_k * 1e9)`` ns, ``t_k = 0.01 k`` s.

    Parameters
    ----------
    out_path : str or Path
    noise : str
        One of ``kc_ros.benchmark.PATTERNS``.
    seed : int
        Seed of the corruption (the core study's ``seed``).
    duration : float
        Seconds; 2 s (201 frames) is the paper's trial.
    force : bool
        Overwrite an existing ``out_path``.

    Returns
    -------
    int
        Number of frames written.

    """
    if noise not in PATTERNS:
        raise ParamError(f'noise: must be one of {", ".join(PATTERNS)}, got {noise!r}')
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ParamError(f'duration: must be a positive number of seconds, got {duration!r}')
    writer = BagWriter(out_path, force=force)   # refuse an existing file before the work
    with writer:
        truth, markers = make_fourbar_trial(noise, seed=seed, duration=duration)
        model = load_model(config_path('fourbar.yaml'))
        encoder = FrameEncoder(model)
        writer.add_topic(INPUT_TOPIC, CLOUD)
        for topic, msg_type in TRUTH_TOPICS.items():
            writer.add_topic(topic, msg_type)
        n = truth.n_frames

        def planar(a):   # (n, 2, 2) -> (n, 2, 3), z = 0
            return np.concatenate([a, np.zeros(a.shape[:2] + (1,))], axis=2)

        clouds = {INPUT_TOPIC: planar(markers), '/truth/markers': planar(truth.markers),
                  '/truth/velocities': planar(truth.marker_velocities),
                  '/truth/accelerations': planar(truth.marker_accelerations)}
        for k in range(n):
            ns = round(float(truth.t[k]) * NS_PER_S)
            head = encoder.header(ns, frame_id)
            for topic, values in clouds.items():
                writer.write_serialized(topic, encoder.cloud(head, values[k]), ns, ns)
            writer.write_serialized('/truth/coordinates', encoder.trajectory(
                head, truth.q[k], truth.qd[k], truth.qdd[k]), ns, ns)
    return n


# -- score --------------------------------------------------------------------------------
@dataclass
class ScoreResult:
    """
    eta (%) of the consistent coordinates against the truth.

    Attributes
    ----------
    names : tuple of str
        Coordinate names.
    eta : ndarray, shape (3, n_coords)
        Rows q, qdot, qddot; NaN where the true signal is identically zero.
    frames_scored : int
        Frames matched by stamp, from index ``warmup`` of the estimates on.
    warmup : int
        Leading estimates not scored (the smoother start).
    unmatched : int
        Estimates (after the warm-up) with no truth at their stamp.
    missing : int
        Truth frames (after the first scored stamp) with no estimate.

    """

    path: str
    names: tuple
    eta: np.ndarray
    frames_scored: int
    warmup: int
    unmatched: int
    missing: int

    def as_dict(self):
        """JSON-ready: NaN as None."""
        def num(x):
            return None if not np.isfinite(x) else float(x)
        return {'file': self.path, 'warmup': self.warmup, 'frames_scored': self.frames_scored,
                'unmatched_estimates': self.unmatched, 'truth_without_estimate': self.missing,
                'coordinates': list(self.names),
                'eta_percent': {name: {'q': num(self.eta[0, i]), 'qdot': num(self.eta[1, i]),
                                       'qddot': num(self.eta[2, i])}
                                for i, name in enumerate(self.names)}}

    def format(self):
        """Text table."""
        head = (f'{self.path}: eta (%) of /consistent/coordinates against /truth/coordinates, '
                f'{self.frames_scored} frames matched by stamp, from frame index {self.warmup} '
                f'on (the first {self.warmup} are the smoother start)')
        notes = []
        if self.unmatched:
            notes.append(f'{self.unmatched} estimates without truth')
        if self.missing:
            notes.append(f'{self.missing} truth frames without estimate (dropped frames)')
        rows = [(name, self.eta[:, i]) for i, name in enumerate(self.names)]
        table = format_eta_table(rows, ['q', 'qdot', 'qddot'], 'coordinate')
        return '\n'.join([head] + ([', '.join(notes)] if notes else []) + [table])


def _trajectories(reader, topic):
    """Dict stamp ns -> (q, qd, qdd) and the joint names of a JointTrajectory topic."""
    out, names = {}, None
    for _, msg, _, _ in reader.messages(topic):
        ns = stamp_to_ns(msg.header.stamp)
        try:
            got = estimate_arrays_from_trajectory(msg)
        except FrameError as exc:
            raise BagError(f'{reader.path}: {topic} at stamp {ns / 1e9:.9f} s: {exc}') from exc
        if names is None:
            names = got[0]
        elif got[0] != names:
            raise BagError(f'{reader.path}: {topic} at stamp {ns / 1e9:.9f} s: joint names '
                           f'{list(got[0])} differ from the first message {list(names)}')
        out[ns] = got[1:]
    return out, names


def score(path, warmup=WARMUP):
    """
    Score a processed four-bar bag: eta per coordinate of q, qdot, qddot (eq. 13).

    The estimates of ``/consistent/coordinates`` are sorted by stamp; from index
    ``warmup`` on (the smoother start is left out, as in ``kc_ros.study``) each
    is matched to the ``/truth/coordinates`` message of the same stamp.

    Returns
    -------
    ScoreResult

    """
    reader = BagReader(path)
    topics = reader.topics()
    for topic, hint in (('/consistent/coordinates', 'run kc_bag process first'),
                        ('/truth/coordinates', 'only kc_bag fourbar bags carry ground truth')):
        if topic not in topics:
            raise BagError(f'{path}: no topic {topic} ({hint})')
    est, names = _trajectories(reader, '/consistent/coordinates')
    truth, truth_names = _trajectories(reader, '/truth/coordinates')
    if not est or not truth:
        raise BagError(f'{path}: no messages on /consistent/coordinates or /truth/coordinates')
    if set(truth_names) != set(names):
        raise BagError(f'{path}: coordinates {list(names)} differ from the truth\'s '
                       f'{list(truth_names)}')
    order = [truth_names.index(n) for n in names]
    stamps = sorted(est)[warmup:]
    matched = [ns for ns in stamps if ns in truth]
    if not matched:
        raise BagError(f'{path}: no estimate after the first {warmup} has a truth message '
                       'at its stamp')
    true = [np.array([truth[ns][i][order] for ns in matched]) for i in range(3)]
    got = [np.array([est[ns][i] for ns in matched]) for i in range(3)]
    values = np.array([eta(true[i], got[i]) for i in range(3)])
    missing = sum(1 for ns in truth if ns >= stamps[0] and ns not in est) if stamps else 0
    return ScoreResult(str(path), tuple(names), values, len(matched), warmup,
                       len(stamps) - len(matched), missing)


# -- info ---------------------------------------------------------------------------------
def info(path):
    """
    Describe a bag: header, duration, and per topic its type, count, rate and QoS.

    Returns
    -------
    dict
        ``BagReader.summary()`` plus ``path``, ``duration_s`` and ``topics``: topic ->
        dict of ``type``, ``count``, ``rate_hz`` (messages per second over the bag's
        duration), ``qos`` (reliability/durability of the first offer).

    """
    reader = BagReader(path)
    out = reader.summary()
    duration = (out['end_ns'] - out['start_ns']) / NS_PER_S
    out.update(path=str(path), duration_s=duration, topics={})
    for topic, t in sorted(reader.topics().items()):
        rate = (t.message_count - 1) / duration if duration > 0 and t.message_count > 1 else None
        qos = t.qos_profiles[0] if t.qos_profiles else {}
        out['topics'][topic] = {'type': t.msg_type, 'count': t.message_count, 'rate_hz': rate,
                                'qos': f"{qos.get('reliability', '?')}/"
                                       f"{qos.get('durability', '?')}" if qos else '-'}
    return out


def format_info(d):
    """Text of `info`, like ``ros2 bag info``."""
    lines = [f"Files:       {d['path']}",
             f"Profile:     {d['profile']} ({d['library']})",
             f"Complete:    {'yes' if d['complete'] else 'NO: ' + str(d['error'])}",
             f"Duration:    {d['duration_s']:.3f} s",
             f"Start:       {d['start_ns'] / 1e9:.9f} s",
             f"End:         {d['end_ns'] / 1e9:.9f} s",
             f"Messages:    {d['message_count']}",
             'Topics:']
    width = max([len(t) for t in d['topics']] + [5])
    type_width = max([len(v['type']) for v in d['topics'].values()] + [4])
    lines.append(f"  {'topic':<{width}}  {'type':<{type_width}}  {'count':>8}  "
                 f"{'rate (Hz)':>9}  qos")
    for topic, v in d['topics'].items():
        rate = '-' if v['rate_hz'] is None else f"{v['rate_hz']:.3f}"
        lines.append(f"  {topic:<{width}}  {v['type']:<{type_width}}  {v['count']:>8}  "
                     f"{rate:>9}  {v['qos']}")
    return '\n'.join(lines)


# -- import -------------------------------------------------------------------------------
def import_mocap(src, out_path, model=None, frame_id='world', force=False, topic=INPUT_TOPIC):
    """
    Convert a TRC or C3D file to a bag of PointCloud2 markers.

    Frame k is stamped at the file's time of that frame (``k / rate`` from its
    first frame time), in metres, axes as in the file; a missing sample is a
    point of NaN. With a model, only its markers, selected by name, in model
    order; else every marker of the file in file order.

    Parameters
    ----------
    src : str or Path
        ``.trc`` or ``.c3d`` file.
    out_path : str or Path
    model : Model, str or Path, optional
    frame_id : str
    force : bool
    topic : str

    Returns
    -------
    MocapTrial
        The trial as written (after selection).

    """
    topic = _absolute(topic)
    trial = read_mocap(src)
    if model is not None:
        model = _model(model)
        trial = trial.select(model.marker_names, source_label=f'model {model.source}')
    stamps = np.round(trial.t * NS_PER_S).astype(np.int64)
    if trial.n_frames and stamps[0] < 0:
        raise BagError(f'{src}: the first frame is at {trial.t[0]} s; stamps must not be '
                       'negative')
    names = ','.join(trial.marker_names)
    with BagWriter(out_path, force=force) as writer:
        writer.add_topic(topic, CLOUD, metadata={'kc_ros.marker_names': names,
                                                 'kc_ros.source': str(src)})
        model_like = SimpleNamespace(n_points=trial.n_markers, coordinate_names=(),
                                     angle_names=(), angle_index=())
        encoder = FrameEncoder(model_like)
        for k in range(trial.n_frames):
            ns = int(stamps[k])
            writer.write_serialized(topic, encoder.cloud(encoder.header(ns, frame_id),
                                                         trial.markers[k]), ns, ns)
    return trial


def json_text(obj):
    """JSON with NaN and infinities as null."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x
    return json.dumps(clean(obj), indent=2)


__all__ = ['cloud_from_cdr', 'FrameEncoder', 'fourbar', 'format_info', 'import_mocap', 'info',
           'process', 'ProcessSummary', 'score', 'ScoreResult']
