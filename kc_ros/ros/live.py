"""
The live side of the bag tool: replay a bag into a ROS graph, record topics to a bag.

A pip install has no ``ros2 bag``; these two do what the tool needs of it.
`replay` (`kc_ros.ros.live_replay`) publishes the recorded CDR bytes unchanged with the
recorded timing (log times) and the QoS the bag offered, optionally with ``/clock``
from the log times, a window, loops and remapped names. `record` finds the types of
the named topics in the graph, subscribes with ``raw=True`` (no deserialization)
with a QoS adapted to the publishers' offers as ``ros2 bag record`` does, and
writes a bag that `kc_bag process` and ``score`` accept (``/clock`` too, like any
topic of `kc_ros.io.bag_types.MESSAGE_TYPES`). Both stop cleanly on Ctrl-C (and
SIGTERM): the recording is finished and renamed into place. Each initialises rcl
with only the ROS arguments it is given (`kc_ros.ros.live_graph.rcl_args`).
"""

from dataclasses import dataclass, field
import threading
import time

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from kc_ros.core.errors import ParamError
from kc_ros.io.bagio import BagWriter, message_class, qos_yaml
from kc_ros.io.layout import absolute_topic, NS_PER_S  # noqa: F401 (the one definition)
from kc_ros.ros.live_graph import Graph, qos_from_dict, StopOnSignal
from kc_ros.ros.live_replay import remap_names, replay, ReplayResult, SubscriberWait

__all__ = ['record', 'RecordResult', 'replay', 'ReplayResult', 'SubscriberWait',
           'qos_from_dict', 'remap_names']

# Deep enough that a recorder busy writing a chunk loses nothing at mocap rates.
RECORD_DEPTH = 1000


@dataclass
class RecordResult:
    """What `record` wrote: per-topic counts and types, topics never seen, wall time."""

    path: str
    counts: dict = field(default_factory=dict)
    types: dict = field(default_factory=dict)
    never_seen: list = field(default_factory=list)
    wall_s: float = 0.0
    interrupted: bool = False
    refused: dict = field(default_factory=dict)   # topic -> its type, why not recorded

    def format(self):
        """Summary lines."""
        lines = [f'{self.path}: {sum(self.counts.values())} messages in {self.wall_s:.2f} s']
        for topic, n in self.counts.items():
            lines.append(f'  {topic} ({self.types[topic]}): {n}')
        if self.never_seen:
            lines.append(f'  never published: {", ".join(self.never_seen)}')
        for topic, why in self.refused.items():
            lines.append(f'  not recorded: {topic} ({why})')
        return '\n'.join(lines)


def _adapted_qos(infos):
    """Subscription QoS accepting every publisher's offer (rosbag2's rule)."""
    offers = [i.qos_profile for i in infos]
    reliable = bool(offers) and all(o.reliability == ReliabilityPolicy.RELIABLE
                                    for o in offers)
    latched = bool(offers) and all(o.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                   for o in offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=RECORD_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def record(path, topics, duration=None, force=False, domain_id=None, stop=None,
           on_ready=None, discovery_period=0.1, *, ros_args=()):
    """
    Record named topics of the live graph to a bag until Ctrl-C, ``duration`` or ``stop``.

    Topics are subscribed as soon as they appear in the graph, with the type
    the graph reports (the first one if publishers disagree); a topic whose type is
    not one of `kc_ros.io.bag_types.MESSAGE_TYPES` (or not installed) is not subscribed
    and is listed in the result's ``refused``. Log and publish times are the receive
    time (system clock, ns), as ``ros2 bag record``.

    Parameters
    ----------
    path : str or Path
        The bag to write (temporary file until the end).
    topics : sequence of str
        Topic names (relative names are taken in the root namespace).
    duration : float, optional
        Seconds of recording, counted from the start of the command.
    force : bool
        Overwrite an existing ``path``.
    domain_id : int, optional
        ROS domain (default: ``ROS_DOMAIN_ID``).
    stop : callable, optional
        ``stop(counts)`` with the per-topic counts so far; recording ends when it
        returns True (for tests and programs).
    on_ready : callable, optional
        Called once with the list of topics when every topic is subscribed and
        matched to a publisher (the CLI prints a line to stderr then).
    discovery_period : float
        Seconds between looks at the graph for topics not found yet.
    ros_args : sequence of str
        ROS arguments for rcl (what follows ``--ros-args`` on a command line); rcl reads
        nothing else.

    Returns
    -------
    RecordResult

    """
    wanted = list(dict.fromkeys(absolute_topic(t) for t in topics))
    if not wanted:
        raise ParamError('topics: give at least one topic to record')
    if duration is not None and not duration > 0:
        raise ParamError(f'duration: must be > 0 seconds, got {duration!r}')
    writer = BagWriter(path, force=force)
    result = RecordResult(str(path))
    start = time.monotonic()
    try:
        graph = Graph('kc_bag_record', domain_id, ros_args)
    except BaseException:
        writer.abort()
        raise
    subs = {}
    announced = False

    def on_message(topic):
        write, counts = writer.write_serialized, result.counts

        def callback(data):
            now = time.time_ns()
            write(topic, data, now, now)
            counts[topic] += 1
        return callback

    def discover():
        found = dict(graph.node.get_topic_names_and_types())
        for topic in wanted:
            if topic in subs or topic in result.refused or not found.get(topic):
                continue
            infos = graph.node.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            msg_type = found[topic][0]
            try:
                cls = message_class(msg_type)
            except (ImportError, ValueError) as exc:   # not subscribed, not looked at again
                result.refused[topic] = f'{msg_type}: {exc}'
                continue
            offered = '\n'.join(qos_yaml(i.qos_profile) for i in infos)
            writer.add_topic(topic, msg_type, metadata={'offered_qos_profiles': offered})
            result.types[topic], result.counts[topic] = msg_type, 0
            subs[topic] = graph.node.create_subscription(
                cls, topic, on_message(topic), _adapted_qos(infos), raw=True)

    signalled = threading.Event()
    try:
        with StopOnSignal(signalled):
            next_look = 0.0
            while not signalled.is_set():
                now = time.monotonic()
                if duration is not None and now - start >= duration:
                    break
                if stop is not None and stop(result.counts):
                    break
                if len(subs) + len(result.refused) < len(wanted) and now >= next_look:
                    discover()
                    next_look = now + discovery_period
                if not announced and len(subs) + len(result.refused) == len(wanted) and all(
                        sub.get_publisher_count() for sub in subs.values()):
                    announced = True
                    if on_ready is not None:
                        on_ready(list(subs))
                graph.executor.spin_once(timeout_sec=0.05)
            result.interrupted = signalled.is_set()
            _drain(graph, result.counts, signalled)
    except BaseException:
        graph.close()
        writer.abort()
        raise
    graph.close()
    result.never_seen = [t for t in wanted if t not in subs and t not in result.refused]
    result.wall_s = time.monotonic() - start
    writer.close()
    return result


def _drain(graph, counts, signalled, quiet_s=0.2, limit_s=5.0):
    """Take what the middleware already holds: spin until nothing came for ``quiet_s``."""
    end = time.monotonic() + limit_s
    last, quiet_since = sum(counts.values()), time.monotonic()
    signalled.clear()   # from here a signal cuts the drain short
    while (time.monotonic() < end and time.monotonic() - quiet_since < quiet_s
           and not signalled.is_set()):
        graph.executor.spin_once(timeout_sec=0.02)
        total = sum(counts.values())
        if total != last:
            last, quiet_since = total, time.monotonic()
