"""
The live side of the bag tool: replay a bag into a ROS graph, record topics to a bag.

A pip install has no ``ros2 bag``; these two do what the tool needs of it.
``replay`` publishes the recorded CDR bytes unchanged with the recorded timing
(log times) and the QoS the bag offered (``ros2 bag play``'s rule,
`kc_ros.io.bagio.qos_profile_from_metadata`). ``record`` finds the types of the
named topics in the graph, subscribes with ``raw=True`` (no deserialization)
with a QoS adapted to the publishers' offers as ``ros2 bag record`` does, and
writes a bag that `kc_bag process` and ``score`` accept. Both stop cleanly
on Ctrl-C (and SIGTERM): the recording is finished and renamed into place.
"""

from dataclasses import dataclass, field
import signal
import threading
import time

import rclpy
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from kc_ros.core.errors import BagError, ParamError
from kc_ros.io.bagio import BagReader, BagWriter, message_class, qos_profile_from_metadata
from kc_ros.io.bagio import qos_yaml
from kc_ros.io.bag_types import TypeNotAllowed
from kc_ros.io.layout import absolute_topic, NS_PER_S

# Deep enough that a recorder busy writing a chunk loses nothing at mocap rates.
RECORD_DEPTH = 1000
ACK_TIMEOUT_S = 5.0


def qos_from_dict(profile):
    """An rclpy ``QoSProfile`` from the dict of `qos_profile_from_metadata`."""
    return QoSProfile(
        history=HistoryPolicy[profile['history'].upper()], depth=int(profile['depth']),
        reliability=ReliabilityPolicy[profile['reliability'].upper()],
        durability=DurabilityPolicy[profile['durability'].upper()])


class _Graph:
    """An rclpy context, node and executor of their own; signals left to Python."""

    def __init__(self, name, domain_id=None):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = rclpy.create_node(name, context=self.context,
                                          start_parameter_services=False)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except BaseException:
            self.context.try_shutdown()
            raise

    def close(self):
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


class _StopOnSignal:
    """
    In the main thread, make SIGINT and SIGTERM set ``event`` instead of raising.

    The loops check the event between messages, so a signal never lands in the
    middle of writing a bag; a second signal raises KeyboardInterrupt.

    """

    def __init__(self, event):
        self.event = event
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.event.is_set():
            raise KeyboardInterrupt
        self.event.set()

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


@dataclass
class ReplayResult:
    """What `replay` published: per-topic counts, wall time, interrupted or not."""

    path: str
    counts: dict = field(default_factory=dict)
    wall_s: float = 0.0
    loops: int = 0
    interrupted: bool = False
    unacked: list = field(default_factory=list)
    skipped: dict = field(default_factory=dict)   # topic -> why it was not replayed

    def format(self):
        """One-line summary (plus warning lines: topics skipped, unacknowledged)."""
        total = sum(self.counts.values())
        how = 'interrupted after' if self.interrupted else 'published'
        text = (f'{self.path}: {how} {total} messages on {len(self.counts)} topics in '
                f'{self.wall_s:.2f} s ({self.loops} pass{"es" if self.loops != 1 else ""})')
        for topic, why in self.skipped.items():
            text += f'\n  skipped {topic}: {why}'
        if self.unacked:
            text += f'\n  not acknowledged by every subscriber: {", ".join(self.unacked)}'
        return text


def replay(path, rate=1.0, loop=False, topics=None, wait_for_subscribers=0.0, delay=0.0,
           domain_id=None, stop=None):
    """
    Publish the messages of a bag with their recorded timing.

    Parameters
    ----------
    path : str or Path
        The bag.
    rate : float
        Speed factor (> 0): 2 plays twice as fast.
    loop : bool
        Start again after the last message (until interrupted). Stamps repeat, so a
        ``kc_node`` drops the repeated frames as not after the previous one.
    topics : sequence of str, optional
        Only these topics (default all). A topic whose type is not one of
        `kc_ros.io.bag_types.MESSAGE_TYPES` (or not installed) is an error when named
        here; by default it is skipped and listed in the result's ``skipped``.
    wait_for_subscribers : float
        Seconds to wait, before the first message, for every publisher to
        have a subscriber (0: start at once, as ``ros2 bag play``).
    delay : float
        Seconds to wait after that (``ros2 bag play --delay``), e.g. for the
        subscribers' side of discovery to settle.
    domain_id : int, optional
        ROS domain (default: ``ROS_DOMAIN_ID``).
    stop : threading.Event, optional
        Stops the replay when set (from another thread); Ctrl-C and SIGTERM set it too.

    Returns
    -------
    ReplayResult

    """
    if not rate > 0:
        raise ParamError(f'rate: must be > 0, got {rate!r}')
    if not delay >= 0 or not wait_for_subscribers >= 0:
        raise ParamError('delay and wait_for_subscribers: must be >= 0 seconds')
    reader = BagReader(path)
    available = reader.topics()
    wanted = sorted(available) if not topics else list(topics)
    missing = [t for t in wanted if t not in available]
    if missing:
        raise BagError(f'{path}: no topic(s) {missing}; it has {sorted(available)}')
    if reader.error:
        raise BagError(reader.error)
    classes, skipped = {}, {}
    for topic in list(wanted):
        msg_type = available[topic].msg_type
        try:
            classes[topic] = message_class(msg_type)
        except (ImportError, ValueError) as exc:
            why = (f'schema refused: {exc}' if isinstance(exc, TypeNotAllowed)
                   else f'type {msg_type} is not installed ({exc})')
            if topics:   # asked for by name: an error
                raise BagError(f'{path}: topic {topic}: {why}') from exc
            skipped[topic] = why   # every topic: replay the others
            wanted.remove(topic)
    if skipped and not wanted:
        raise BagError(f'{path}: no topic to replay: '
                       + '; '.join(f'{t}: {w}' for t, w in skipped.items()))
    qos = {t: qos_profile_from_metadata(reader.channel_info(t).metadata) for t in wanted}
    result = ReplayResult(str(path), dict.fromkeys(wanted, 0), skipped=skipped)
    stop = stop if stop is not None else threading.Event()
    graph = _Graph('kc_bag_replay', domain_id)
    start = time.monotonic()
    try:
        with _StopOnSignal(stop):
            pubs = {t: graph.node.create_publisher(classes[t], t, qos_from_dict(qos[t]))
                    for t in wanted}
            deadline = time.monotonic() + wait_for_subscribers
            while (time.monotonic() < deadline and not _stopped(stop)
                   and not all(p.get_subscription_count() for p in pubs.values())):
                time.sleep(0.01)
            stop.wait(delay)
            start = time.monotonic()
            offset = 0.0   # seconds of replay time before this pass
            while not _stopped(stop):
                first = last = None
                for topic, data, log_ns, _ in reader.messages(wanted, decode=False):
                    if first is None:
                        first = log_ns
                    last = log_ns
                    due = start + offset + (log_ns - first) / NS_PER_S / rate
                    while True:
                        if _stopped(stop):
                            break
                        left = due - time.monotonic()
                        if left <= 0:
                            break
                        time.sleep(min(left, 0.1))
                    if _stopped(stop):
                        break
                    pubs[topic].publish(bytes(data))
                    result.counts[topic] += 1
                result.loops += 1
                if not loop or first is None:
                    break
                # the next pass starts one mean message interval after this one ended
                n = sum(result.counts.values()) / result.loops
                step = (last - first) / NS_PER_S / max(n - 1, 1)
                offset += ((last - first) / NS_PER_S + step) / rate
            for topic, pub in pubs.items():
                if _stopped(stop):   # interrupted: do not wait for acknowledgements
                    break
                if qos[topic]['reliability'] == 'reliable' and pub.get_subscription_count():
                    if not pub.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S)):
                        result.unacked.append(topic)
    finally:
        result.wall_s = time.monotonic() - start
        result.interrupted = stop.is_set()
        graph.close()
    return result


def _stopped(stop):
    return stop.is_set()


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
           on_ready=None, discovery_period=0.1):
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
        graph = _Graph('kc_bag_record', domain_id)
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
        with _StopOnSignal(signalled):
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
