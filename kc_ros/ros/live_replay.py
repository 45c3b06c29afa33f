"""
``kc_bag replay``: publish a bag into a ROS graph with its recorded timing.

The recorded CDR bytes go out unchanged, at their log times scaled by the rate, with
the QoS the bag offered (``ros2 bag play``'s rule,
`kc_ros.io.bagio.qos_profile_from_metadata`). Choices beyond ``ros2 bag play``:

- ``remap`` rules are the tool's own (each topic it publishes, ``/clock`` included,
  takes the first rule that names it); a rule that names no published topic, or two
  topics published under one name, is an error. ROS arguments (``ros_args``) reach
  rcl and nothing else does (`kc_ros.ros.live_graph.rcl_args`).
- ``wait_for_subscribers`` counts the subscribers matched on each replayed topic
  (``/clock`` is not waited for); the wait ends with a `SubscriberWait` error after
  ``wait_timeout`` seconds.
- ``clock`` publishes ``/clock`` (best effort, depth 1, as rosbag2): the log time of
  each message just before it, and the replay position between messages at least
  ``clock`` times a second. The bag's own ``/clock`` is then not replayed. Each pass of
  a loop starts the clock again at the window's start.
"""

from dataclasses import dataclass, field
import threading
import time

from builtin_interfaces.msg import Time
from rclpy.duration import Duration
from rclpy.exceptions import InvalidTopicNameException
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.validate_full_topic_name import validate_full_topic_name
from rosgraph_msgs.msg import Clock

from kc_ros.core.errors import BagError, KcError, ParamError
from kc_ros.io.bag_types import TypeNotAllowed
from kc_ros.io.bagio import BagReader, message_class, qos_profile_from_metadata
from kc_ros.io.layout import absolute_topic, NS_PER_S
from kc_ros.ros.live_graph import Graph, qos_from_dict, StopOnSignal

ACK_TIMEOUT_S = 5.0
CLOCK_TOPIC = '/clock'
# rclcpp::ClockQoS, what rosbag2 publishes /clock with (a use_sim_time node takes it)
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
SINGLE_STEP_S = 0.01   # the gap between loop passes of a single message


class SubscriberWait(KcError):
    """The subscribers asked for did not all match before the wait's timeout."""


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
    names: dict = field(default_factory=dict)     # topic -> name published under (remapped)
    clock_messages: int = 0                       # /clock messages published

    def format(self):
        """One-line summary (plus lines: remaps, topics skipped, unacknowledged)."""
        total = sum(self.counts.values())
        how = 'interrupted after' if self.interrupted else 'published'
        text = (f'{self.path}: {how} {total} messages on {len(self.counts)} topics in '
                f'{self.wall_s:.2f} s ({self.loops} pass{"es" if self.loops != 1 else ""})')
        if self.clock_messages:
            text += (f'\n  {self.names.get(CLOCK_TOPIC, CLOCK_TOPIC)}: {self.clock_messages} '
                     'clock messages')
        for topic, name in self.names.items():
            if name != topic and topic != CLOCK_TOPIC:
                text += f'\n  {topic} published as {name}'
        for topic, why in self.skipped.items():
            text += f'\n  skipped {topic}: {why}'
        if self.unacked:
            text += f'\n  not acknowledged by every subscriber: {", ".join(self.unacked)}'
        return text


def remap_names(rules, topics):
    """
    Dict topic -> name to publish it under, from ``FROM:=TO`` rules (first match wins).

    Relative names are taken in the root namespace. ``ParamError`` for a malformed rule
    or name, a rule whose FROM is none of ``topics``, or two topics mapped to one name.

    """
    pairs = []
    for rule in rules or ():
        source, sep, target = str(rule).partition(':=')
        if not sep or not source or not target or ':=' in target:
            raise ParamError(f'--remap {rule}: expected FROM:=TO (two topic names)')
        source, target = absolute_topic(source), absolute_topic(target)
        for name in (source, target):
            try:
                validate_full_topic_name(name)
            except InvalidTopicNameException as exc:
                raise ParamError(f'--remap {rule}: {exc}') from None
        if source not in topics:
            raise ParamError(f'--remap {rule}: {source} is not a topic of the replay '
                             f'({", ".join(topics)})')
        pairs.append((source, target))
    names = {}
    for topic in topics:
        names[topic] = next((t for s, t in pairs if s == topic), topic)
    seen = {}
    for topic, name in names.items():
        if name in seen:
            raise ParamError(f'--remap: {seen[name]} and {topic} would both be published '
                             f'as {name}')
        seen[name] = topic
    return names


def _window(reader, path, start, duration):
    """Log-time window ``[lo, hi)`` in ns (hi None: to the end) of `replay`."""
    start = 0.0 if start is None else start
    for name, value in (('start', start), ('duration', duration)):
        if value is not None and not value >= 0:
            raise ParamError(f'{name}: must be >= 0 seconds, got {value!r}')
    if duration is not None and not duration > 0:
        raise ParamError(f'duration: must be > 0 seconds, got {duration!r}')
    summary = reader.summary()
    lo = summary['start_ns'] + round(start * NS_PER_S)
    if lo > summary['end_ns']:
        length = (summary['end_ns'] - summary['start_ns']) / NS_PER_S
        raise ParamError(f'start: {start} s is after the end of {path} ({length:.3f} s of '
                         'log time)')
    return lo, None if duration is None else lo + round(duration * NS_PER_S)


def _classes(reader, path, topics, clock):
    """Message classes of the topics to replay; the others skipped, with why."""
    available = reader.topics()
    wanted = sorted(available) if not topics else list(dict.fromkeys(topics))
    missing = [t for t in wanted if t not in available]
    if missing:
        raise BagError(f'{path}: no topic(s) {missing}; it has {sorted(available)}')
    if clock and CLOCK_TOPIC in wanted:
        if topics:
            raise ParamError(f'--clock publishes {CLOCK_TOPIC} from the log times: do not '
                             f'replay the bag\'s {CLOCK_TOPIC} too')
        wanted.remove(CLOCK_TOPIC)
        skipped = {CLOCK_TOPIC: 'replaced by --clock (published from the log times)'}
    else:
        skipped = {}
    classes = {}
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
    return classes, skipped


def replay(path, rate=1.0, loop=False, topics=None, wait_for_subscribers=0, delay=0.0,
           domain_id=None, stop=None, *, wait_timeout=30.0, clock=None, start=0.0,
           duration=None, loops=None, remap=(), ros_args=()):
    """
    Publish the messages of a bag with their recorded timing.

    Parameters
    ----------
    path : str or Path
        The bag.
    rate : float
        Speed factor (> 0): 2 plays twice as fast.
    loop : bool
        Start again after the last message, until stopped. Stamps repeat, so a
        ``kc_node`` drops the repeated frames as not after the previous one.
    topics : sequence of str, optional
        Only these topics (default all). A topic whose type is not one of
        `kc_ros.io.bag_types.MESSAGE_TYPES` (or not installed) is an error when named
        here; by default it is skipped and listed in the result's ``skipped``.
    wait_for_subscribers : int
        Before the first message, wait until each replayed topic has this many
        matched subscribers (0: start at once, as ``ros2 bag play``).
    delay : float
        Seconds to wait after that (``ros2 bag play --delay``), e.g. for the
        subscribers' side of discovery to settle.
    domain_id : int, optional
        ROS domain (default: ``ROS_DOMAIN_ID``).
    stop : threading.Event, optional
        Stops the replay when set (from another thread); Ctrl-C and SIGTERM set it too.
    wait_timeout : float or None
        Seconds the wait for subscribers may take (None: no limit); then
        `SubscriberWait` names the topics and their counts, and nothing is published.
    clock : float, optional
        Publish ``/clock`` from the log times, before each message and at least this
        many times a second (Hz) between messages.
    start, duration : float
        Replay the messages logged from ``start`` seconds after the bag's first log time
        (over all its topics) up to, not including, ``start + duration`` (default: to
        the end). The replay (and ``/clock``) begins at the window's start.
    loops : int, optional
        Number of passes (>= 1; default 1, or until stopped with ``loop``).
    remap : sequence of str
        ``FROM:=TO`` rules for the names the topics (and ``/clock``) are published under.
    ros_args : sequence of str
        ROS arguments for rcl (what follows ``--ros-args`` on a command line).

    Returns
    -------
    ReplayResult

    """
    if not rate > 0:
        raise ParamError(f'rate: must be > 0, got {rate!r}')
    if not delay >= 0:
        raise ParamError(f'delay: must be >= 0 seconds, got {delay!r}')
    if isinstance(wait_for_subscribers, bool) or not isinstance(wait_for_subscribers, int) \
            or wait_for_subscribers < 0:
        raise ParamError('wait_for_subscribers: a number of subscribers per topic (int >= 0),'
                         f' got {wait_for_subscribers!r}; wait_timeout limits the wait')
    if wait_timeout is not None and not wait_timeout > 0:
        raise ParamError(f'wait_timeout: must be > 0 seconds, got {wait_timeout!r}')
    if clock is not None and not clock > 0:
        raise ParamError(f'clock: must be > 0 Hz, got {clock!r}')
    if loops is not None and (loop or isinstance(loops, bool) or not isinstance(loops, int)
                              or loops < 1):
        raise ParamError(f'loops: a number of passes >= 1 (and not with loop), got {loops!r}')
    reader = BagReader(path)
    if reader.error:
        raise BagError(reader.error)
    classes, skipped = _classes(reader, path, topics, clock)
    wanted = list(classes)
    lo, hi = _window(reader, path, start, duration)
    names = remap_names(remap, wanted + ([CLOCK_TOPIC] if clock else []))
    qos = {t: qos_profile_from_metadata(reader.channel_info(t).metadata) for t in wanted}
    result = ReplayResult(str(path), dict.fromkeys(wanted, 0), skipped=skipped, names=names)
    stop = stop if stop is not None else threading.Event()
    passes = None if loop else (loops or 1)
    graph = Graph('kc_bag_replay', domain_id, ros_args)
    begin = time.monotonic()
    try:
        with StopOnSignal(stop):
            pubs = {t: graph.node.create_publisher(classes[t], names[t], qos_from_dict(qos[t]))
                    for t in wanted}
            player = _Player(graph.node.create_publisher(Clock, names[CLOCK_TOPIC], CLOCK_QOS)
                             if clock else None, clock, rate, stop, result)
            _wait_for_subscribers(pubs, names, wait_for_subscribers, wait_timeout, stop, path)
            stop.wait(delay)
            begin = planned = time.monotonic()
            while not stop.is_set() and (passes is None or result.loops < passes):
                span = player.run_pass(reader.messages(wanted, decode=False), pubs, lo, hi,
                                       planned)
                result.loops += 1
                if span is None:   # nothing in the window
                    break
                planned = player.pass_start + span / NS_PER_S / rate
            for topic, pub in pubs.items():
                if stop.is_set():   # interrupted: do not wait for acknowledgements
                    break
                if qos[topic]['reliability'] == 'reliable' and pub.get_subscription_count():
                    if not pub.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S)):
                        result.unacked.append(topic)
    finally:
        result.wall_s = time.monotonic() - begin
        result.interrupted = stop.is_set()
        graph.close()
    return result


def _wait_for_subscribers(pubs, names, need, timeout, stop, path):
    """Wait until every publisher has ``need`` subscribers; `SubscriberWait` on timeout."""
    if not need:
        return
    deadline = None if timeout is None else time.monotonic() + timeout
    while not stop.is_set():
        counts = {t: p.get_subscription_count() for t, p in pubs.items()}
        if all(n >= need for n in counts.values()):
            return
        if deadline is not None and time.monotonic() >= deadline:
            short = ', '.join(f'{names[t]} has {n}' for t, n in counts.items() if n < need)
            raise SubscriberWait(f'{path}: waited {timeout:g} s for {need} subscriber'
                                 f'{"s" if need != 1 else ""} on each topic; {short} '
                                 '(nothing was published; --wait-timeout sets the limit)')
        time.sleep(0.01)


class _Player:
    """One pass of the replay at a time; the /clock publisher and its ticks."""

    def __init__(self, clock_pub, clock_hz, rate, stop, result):
        self.clock_pub, self.rate, self.stop, self.result = clock_pub, rate, stop, result
        self.period = 1.0 / clock_hz if clock_hz else None
        self.pass_start, self.lo, self.last_clock, self.next_tick = None, 0, 0, 0.0

    def publish_clock(self, ns):
        if self.clock_pub is None:
            return
        ns = max(int(ns), self.last_clock)   # never backwards within a pass
        self.clock_pub.publish(Clock(clock=Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)))
        self.last_clock, self.next_tick = ns, time.monotonic() + self.period
        self.result.clock_messages += 1

    def wait_until(self, due, tick=True):
        """Sleep until ``due`` (monotonic s) or a stop; /clock ticks meanwhile."""
        while not self.stop.is_set():
            now = time.monotonic()
            left = due - now
            if left <= 0:
                return
            if tick and self.clock_pub is not None:
                if now >= self.next_tick:   # the replay position, before the next message
                    self.publish_clock(self.lo + (now - self.pass_start) * self.rate * NS_PER_S)
                left = min(left, self.next_tick - time.monotonic())
            time.sleep(max(min(left, 0.1), 0.0))

    def run_pass(self, messages, pubs, lo, hi, planned):
        """
        Publish the messages logged in ``[lo, hi)``, the pass starting at ``planned``.

        Returns the pass's span in log ns (to the next pass's start: the last message
        plus one mean message interval, at most the window), or None if it had none.

        """
        self.pass_start, self.lo = None, lo
        first = last = None
        n = 0
        for topic, data, log_ns, _ in messages:
            if log_ns < lo:
                continue
            if hi is not None and log_ns >= hi:
                break
            if self.pass_start is None:   # skipping to the window may take a while
                self.pass_start = max(planned, time.monotonic())
                self.wait_until(self.pass_start, tick=False)
                self.last_clock = lo
                self.publish_clock(lo)
            self.wait_until(self.pass_start + (log_ns - lo) / NS_PER_S / self.rate)
            if self.stop.is_set():
                break
            self.publish_clock(log_ns)
            pubs[topic].publish(bytes(data))
            self.result.counts[topic] += 1
            first = log_ns if first is None else first
            last, n = log_ns, n + 1
        if first is None:
            return None
        step = (last - first) / (n - 1) if n > 1 else SINGLE_STEP_S * NS_PER_S
        span = last - lo + step
        return span if hi is None else min(span, hi - lo)
