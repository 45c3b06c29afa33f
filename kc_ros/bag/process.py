"""
``kc_bag process``: the node's pipeline over every frame of a bag, outputs written beside
the input (DESIGN.md, Bag tool). Bags are streamed, never loaded whole.
"""

from dataclasses import dataclass, field
from pathlib import Path
import sys
import time

from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from kc_ros.bag.common import (absolute_topic, as_model, as_params, INPUT_TOPIC, NODE_NAME,
                               OUTPUT_TOPICS, Progress, VIEW_TOPICS)
from kc_ros.bag.input_checks import LogOrder, no_frames, NoFramesError
from kc_ros.bag.process_batch import BatchLoop, LogTimes
from kc_ros.core.errors import BagError
from kc_ros.core.pipeline import Pipeline
from kc_ros.core.stats import recovery_report
from kc_ros.core.stream import Stream
from kc_ros.io.bagio import BagReader, BagWriter
from kc_ros.io.bulk_read import bulk_readable
from kc_ros.io.cdr import CdrCloud, cloud_from_cdr, FrameEncoder
from kc_ros.io.cdr_diagnostics import diagnostics_cdr
from kc_ros.io.cdr_message import serialize
from kc_ros.io.mocap_trial import FrameWindow
from kc_ros.ros.conversions import stamp_from_ns, stamp_to_ns, stamp_to_sec
from kc_ros.ros.inputs import MarkerInput, MESSAGE_TYPES, MOCAP4R2, POINTCLOUD
from kc_ros.ros.views import ViewBuilder


@dataclass
class ProcessSummary:
    """
    What `process` did; the frame counters come from the stream driver
    (`kc_ros.core.stream.Stream`).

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
    recovery : dict
        `kc_ros.core.stats.recovery_report`: resets, implausible markers, replaced warm
        starts (printed when any is not 0).
    window : str
        The frames processed with ``--start`` / ``--end`` ('' for all).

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
    recovery: dict = field(default_factory=dict)
    window: str = ''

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
        if self.window:
            lines.append(f'  window {self.window}')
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
        if any(v != '0' for v in self.recovery.values()):
            lines.append('  recovery: ' + ', '.join(f'{k} {v}' for k, v in self.recovery.items()))
        if self.filter_events:
            lines.append('  ekf: ' + ', '.join(f'{v} {k}' for k, v in self.filter_events.items()))
        extra = f', {self.replaced} old output messages replaced' if self.replaced else ''
        lines.append(f'  {self.messages_copied} input messages copied, '
                     f'{self.diagnostics} /diagnostics written{extra}')
        return '\n'.join(lines)


def process(in_path, out_path, params=None, model=None, input_topic=INPUT_TOPIC, force=False,
            progress=None, zero_lag=False, start=None, end=None, views=False, batch=True):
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
        The marker topic: PointCloud2 (``input.marker_names`` applies) or
        mocap4r2_msgs/Markers (``input.mapping_file`` applies), whatever ``input.type``.
    force : bool
        Overwrite an existing ``out_path``.
    progress : bool, optional
        Progress bar on stderr; by default when stderr is a terminal.
    zero_lag : bool
        Smooth the whole trial both ways (RTS smoother for ekf, a constant-acceleration
        RTS smoother per coordinate otherwise) before the projection; every output is
        written after the last input frame is read.
    start, end : str or float, optional
        Only the frames from `start` up to (not including) `end`: seconds from the first
        frame of the input topic (its log time), or ``'frame:N'`` (0-based index of its
        messages). The output then holds only that window: its frames, their outputs and
        the messages of other topics logged from its first frame up to the next frame
        after it (`kc_ros.io.mocap_trial.FrameWindow.messages`).
    views : bool
        Also write the node's views (`kc_ros.ros.views`: consistent/skeleton, poses,
        joint_states, joint_accelerations); off by default: they cost more per frame
        than the pipeline.
    batch : bool
        Read, decode, push, encode and write in blocks (`kc_ros.bag.process_batch`; the same
        output), where it applies: a PointCloud2 input topic in an indexed bag, no window,
        no views. False: message by message.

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
    window = FrameWindow(start, end)
    params = as_params(params)
    model = as_model(model, params)
    input_topic = absolute_topic(input_topic)
    in_path, out_path = Path(in_path), Path(out_path)
    if in_path.resolve() == out_path.resolve():
        raise BagError(f'{out_path}: the output must not be the input bag')
    if input_topic in OUTPUT_TOPICS:
        raise BagError(f'{in_path}: the input topic {input_topic} is an output topic')
    reader = BagReader(in_path)
    topics = reader.topics()
    if reader.error and input_topic not in topics:   # cut before its channel
        raise BagError(f'{reader.error}; {out_path} not written')
    if input_topic not in topics:
        raise BagError(f'{in_path}: no topic {input_topic}; it has {sorted(topics)}')
    kinds = {t: k for k, t in MESSAGE_TYPES.items()}
    if topics[input_topic].msg_type not in kinds:
        raise BagError(f'{in_path}: topic {input_topic} has type '
                       f'{topics[input_topic].msg_type}, not {" or ".join(kinds)}')
    if reader.error:
        raise BagError(f'{reader.error}; {out_path} not written')
    if not topics[input_topic].message_count:
        raise NoFramesError(no_frames(in_path, input_topic, topics))
    window.check(topics[input_topic].message_count)   # frame:N now, seconds when read
    run = _Run(model, params, input_topic, zero_lag=zero_lag,
               kind=kinds[topics[input_topic].msg_type], views=views)
    summary = run.summary
    lag = params['smoother.lag_frames']
    summary.lag = 'zero-lag (whole trial smoothed)' if zero_lag else (
        f'{lag} frames behind (fixed-lag smoother)' if lag else 'causal')
    summary.input, summary.output = str(in_path), str(out_path)
    bar = Progress(topics[input_topic].message_count, enabled=progress)
    start = time.perf_counter()
    bulk = (batch and not views and run.input.kind == POINTCLOUD and window.whole
            and params['input.labelling'] != 'full' and bulk_readable(reader.mcap_summary))
    writer = BagWriter(out_path, force=force, bulk=bulk)
    try:
        for topic in topics:
            if topic not in OUTPUT_TOPICS:
                writer.add_channel(topic, reader.channel_info(topic))
        for topic, msg_type in OUTPUT_TOPICS.items():
            if views or topic not in VIEW_TOPICS:
                writer.add_topic(topic, msg_type, depth=params['qos_depth'])
        write = writer.write_serialized
        log_ns = 0
        order = LogOrder(in_path, input_topic, reader.summary()['indexed'])
        loop = BatchLoop(run, writer, in_path, reader.mcap_summary, {
            t: 'replace' if t in OUTPUT_TOPICS else 'frame' if t == input_topic else 'copy'
            for t in topics}, params) if bulk else None
        if bulk:
            log_ns = loop.messages(bar)
            summary.replaced, summary.messages_copied = loop.replaced, loop.copied
        for topic, data, log_ns, publish_ns in () if bulk else window.messages(
                reader.messages(decode=False), input_topic):
            if topic in OUTPUT_TOPICS:
                summary.replaced += 1
                continue
            write(topic, data, log_ns, publish_ns)
            summary.messages_copied += 1
            if topic == input_topic:
                order.check(log_ns)
                for out_topic, out_data, out_ns in run.frame(data, log_ns):
                    write(out_topic, out_data, out_ns, out_ns)
                bar.update(run.stream.frames_in)
        if not run.stream.frames_in:
            raise NoFramesError(no_frames(in_path, input_topic, topics))
        for out_topic, out_data, log_ns in loop.finish(log_ns) if bulk else run.finish(log_ns):
            write(out_topic, out_data, log_ns, log_ns)
        summary.wall_s = time.perf_counter() - start
        summary.window = window.report()
        writer.close()
    except BaseException as exc:
        writer.abort()
        bar.close()
        if isinstance(exc, BagError) and str(exc).startswith(str(in_path)):
            raise type(exc)(f'{exc}; {out_path} not written') from exc
        raise
    bar.close()
    return summary


class _Run:
    """
    ``kc_bag process`` around the stream driver: serialized clouds in, CDR outputs out.

    ``frame(data, log_ns)`` returns the (topic, CDR bytes, log ns) to write for one input
    message; /diagnostics come about once per ``diagnostics_period`` of bag time
    (`kc_ros.core.stream.Stream` with the stamps as its clock). A frame's outputs are logged
    when a stream without holds would have given them: at the log time of the input
    ``smoother.lag_frames`` after it (its own, causal), the current one at the latest. So
    the frames held for the 'auto' values, released together, keep their own log times.

    """

    def __init__(self, model, params, input_topic, zero_lag=False, kind=POINTCLOUD,
                 views=False):
        self.model = model
        self.input = MarkerInput(params, kind)   # the topic's type decides, not input.type
        self.input.check(model)
        self.stream = Stream(Pipeline(model, params, zero_lag=zero_lag), clock=_stamp_ns)
        self.encoder = FrameEncoder(model)
        # skeleton, poses, joint_states, accelerations (kc_bag process --views)
        self.views = ViewBuilder(model) if views else None
        self.summary = ProcessSummary('', '', input_topic)
        self.input_topic = input_topic
        self._last_log = 0   # log ns of the last frame with outputs
        self._lag = None if zero_lag else params['smoother.lag_frames']
        self._logs = LogTimes()   # log ns of each input frame pushed
        self._index = {}     # its stamp (ns) -> position in _logs

    def frame(self, data, log_ns):
        msg = cloud_from_cdr(data) if self.input.kind == POINTCLOUD else None
        if self.input.kind == MOCAP4R2:
            try:
                msg = deserialize_message(data, self.input.msg_class)
            except Exception as exc:  # rclpy raises assorted types on bad CDR
                return self._encode(self.stream.refuse(
                    'undecodable', f'cannot deserialize: {exc}', (log_ns, None)), log_ns)
        elif msg is None:
            try:
                full = deserialize_message(data, PointCloud2)
            except Exception as exc:  # rclpy raises assorted types on bad CDR
                return self._encode(self.stream.refuse(
                    'undecodable', f'cannot deserialize: {exc}', (log_ns, None)), log_ns)
            stamp = full.header.stamp
            msg = CdrCloud(stamp.sec, stamp.nanosec, full.header.frame_id, full.height,
                           full.width, tuple(full.fields), full.is_bigendian, full.point_step,
                           full.row_step, full.data)
        # a CdrCloud has the stamp's sec and nanosec
        tag = (stamp_to_ns(_stamp(msg)), _stamp(msg, 'frame_id'))
        before = self._index.get(tag[0])
        self._index[tag[0]] = len(self._logs)
        self._logs.append(log_ns)
        step = self.stream.push_message(msg, self._arrays, tag)
        if step.drops and step.drops[0].tag is tag and before is not None:
            self._index[tag[0]] = before    # a refused repeat: the stamp stays its first's
        return self._encode(step, log_ns)

    def _log_time(self, tag, log_ns):
        """Log ns of a frame's outputs (see the class): ``log_ns`` is the current one."""
        i = self._index.get(tag[0])
        if i is None or self._lag is None or i + self._lag >= len(self._logs):
            return log_ns
        return min(self._logs[i + self._lag], log_ns)

    def _arrays(self, msg):
        return stamp_to_sec(_stamp(msg)), self.input.markers(msg, self.model)

    def _encode(self, step, log_ns):
        """
        The output messages of a step's estimates (stamp and frame id from their tags), as
        (topic, bytes, log ns).
        """
        enc, out = self.encoder, []
        for item in step.outputs:
            est = item.estimate
            head = enc.header(*est.tag)
            at = self._log_time(est.tag, log_ns)
            out += [('/consistent/markers', enc.status_cloud(head, est.points,
                                                             est.point_status), at),
                    ('/consistent/velocities', enc.cloud(head, est.point_velocities), at),
                    ('/consistent/accelerations', enc.cloud(head, est.point_accelerations),
                     at),
                    ('/consistent/coordinates', enc.trajectory(head, est.q, est.qd, est.qdd),
                     at),
                    ('/joint_states', enc.joint_state(head, est.q, est.qd), at)]
            if self.views is not None:
                header = Header(stamp=stamp_from_ns(est.tag[0]), frame_id=est.tag[1])
                out += [(absolute_topic(topic), serialize(msg), at)
                        for topic, msg in self.views.messages(est, header)]
            self._last_log = max(self._last_log, at)
            if item.diagnostics is not None:
                out.append(('/diagnostics', self._diagnostics(item.diagnostics, est.tag), at))
        return out

    def _diagnostics(self, values, tag):
        values = dict(values, **self.input.report())
        self.summary.diagnostics += 1   # the bytes of diagnostics_from_stats's message
        return diagnostics_cdr(values, tag[0], '/' + NODE_NAME, self.input_topic)

    def finish(self, log_ns=None):
        """
        The frames still held (lag, zero-lag, tuning), then the closing /diagnostics.

        Returns (topic, bytes, log ns); the frames held to the end are logged at ``log_ns``
        (the last input message's), or earlier by the rule of the class.
        """
        step = self.stream.flush()
        out = self._encode(step, log_ns)
        self._summarize()
        if step.diagnostics is None:
            return out
        return out + [('/diagnostics', self._diagnostics(step.diagnostics, self.stream.last_tag),
                       max(self._last_log, log_ns or 0))]

    def _summarize(self):
        """The stream's counters, 'auto' values and filter events into the summary."""
        summary, stream, pipe = self.summary, self.stream, self.stream.pipeline
        summary.frames_in, summary.frames_out = stream.frames_in, stream.frames_out
        summary.dropped, summary.not_converged = stream.dropped, stream.not_converged
        summary.first_drops = {reason: (_stamp_ns(tag), message)
                               for reason, (tag, message) in stream.first_drops.items()}
        if stream.worst is not None:
            summary.worst_residual = stream.worst[0]
            summary.worst_residual_stamp_ns = _stamp_ns(stream.worst[1])
        summary.tuned = dict(pipe.tuned)
        summary.recovery = recovery_report(pipe, stream.stamp_restarts)
        if pipe.ekf is not None:
            summary.filter_events = {
                'repartitions': pipe.ekf.repartitions,
                'projected updates': pipe.ekf.nearest_frames,
                'restarts': pipe.ekf_restarts}
            if pipe.lag != 0:
                summary.filter_events['smoothed frames that kept their filtered '
                                      'estimate'] = pipe.smoothing_fallbacks


def _stamp(msg, what='stamp'):
    """The stamp (or frame id) of a CdrCloud (its own) or of a message with a header."""
    header = getattr(msg, 'header', None)
    if header is None:
        return msg if what == 'stamp' else msg.frame_id
    return getattr(header, what)


def _stamp_ns(tag):
    """Stamp of a frame's tag, integer ns (0 for none)."""
    return 0 if tag is None else tag[0]


def run(args):
    """
    ``kc_bag process``: exit status 1 if a frame failed with an internal error, or if the
    input topic holds no message (the error lists the topics the bag holds; no output).
    """
    from kc_ros.core.params import load_params, parse_override
    params = args.params
    if args.param:
        params = load_params(params, dict(parse_override(o) for o in args.param))
    try:
        summary = process(args.input, args.output, params=params, model=args.model,
                          input_topic=args.input_topic, force=args.force,
                          progress=args.progress, zero_lag=args.zero_lag, views=args.views,
                          start=args.start, end=args.end)
    except NoFramesError as exc:
        print(f'kc_bag process: error: {exc}', file=sys.stderr)
        return 1
    print(summary.format())
    if summary.dropped.get('internal_error'):
        print(f'kc_bag process: {summary.dropped["internal_error"]} frames failed with an '
              'internal error (a bug; see the summary)', file=sys.stderr)
        return 1
    return 0
