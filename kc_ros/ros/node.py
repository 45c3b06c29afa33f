"""
The live node ``kc_node``: a thin shell over `kc_ros.core.stream.Stream` (DESIGN.md, Topics).

Each ``markers`` cloud is converted, pushed through the stream (the per-frame driver that
``kc_bag process`` uses too) and its estimates published with the input's header.
Parameters are the rows of `kc_ros.core.params.TABLE`, declared with the descriptors made
from it and checked by the bag tool's `validate` at start and on every ``set_parameters``.
Every callback (frames, parameter changes, timers) is a boundary: an exception in it is
an internal error that is counted, logged at most once a second and shown in /diagnostics
(``internal_error.last``); it never reaches the executor. A parameter change that fails in
any way is refused with the reason, the old values and pipeline staying.

``kc_node [--debug] --ros-args --params-file config/kc_node.yaml``; exit status 0 after
Ctrl-C or SIGTERM, 2 for invalid parameters, model or command line, 1 for a failure of the
node itself, each with one line ``kc_node: not starting: ...`` (or ``kc_node: stopped:
...``) on stderr; ``--debug`` before ``--ros-args`` (or ``KC_DEBUG=1``) adds the traceback.
"""

import math
import os
from pathlib import Path
import signal
import sys
import traceback
from types import MappingProxyType

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException as TypeRefused
from rclpy.exceptions import InvalidParameterValueException as ValueRefused
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSPolicyKind, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState, PointCloud2
from trajectory_msgs.msg import JointTrajectory

from kc_ros.core.errors import KcError, ModelError, ParamError
from kc_ros.core.model import load_model
from kc_ros.core.params import Params, PARAMS, SPEC, validate
from kc_ros.core.pipeline import Pipeline
from kc_ros.core.stream import Stream
from kc_ros.core.yaml_files import load_yaml_file, short_repr
from kc_ros.core import tuning_worker
from kc_ros.ros.conversions import descriptors, diagnostics_from_stats, stamp_to_ns, stamp_to_sec
from kc_ros.ros.inputs import MarkerInput
from kc_ros.ros.node_runtime import FrameOutput, settle_memory, spin
from kc_ros.ros.views import TOPICS as VIEW_TOPICS

# The /diagnostics timer runs at most every MIN_TICK; with a period shorter than IDLE it
# publishes only after frames came in (at most once per frame), else every IDLE seconds.
MIN_TICK, IDLE = 1e-3, 0.1
# qos_overrides.<topic>.<publisher|subscription>.<policy> of every topic (read at start);
# with_default_policies() would leave durability out
_QOS_OVERRIDES = QoSOverridingOptions([QoSPolicyKind.RELIABILITY, QoSPolicyKind.DURABILITY,
                                       QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH])
USAGE = 'usage: kc_node [--debug] --ros-args [--params-file FILE] [-p NAME:=VALUE ...]'


class KcNode(Node):
    """
    Subscribes ``markers``; publishes ``consistent/*``, ``joint_states``, ``/diagnostics``.

    Parameters
    ----------
    params_dir : Path, optional
        Folder of the parameters file, for a relative ``model`` path.
    **kwargs
        Passed to `rclpy.node.Node` (e.g. ``context``).

    Raises
    ------
    ParamError, ModelError
        Invalid parameters or model.

    """

    def __init__(self, params_dir=None, **kwargs):
        super().__init__('kc_node', **kwargs)
        try:
            self._params = self._declare(params_dir)
            self._model = _load_model(self._params.model_path())
            pipeline = _pipeline(self._model, self._params)
            self._input = MarkerInput(self._params)   # input.*: the subscription's type
            self._input.check(self._model)
        except BaseException:
            self.destroy_node()
            raise
        self._stream, self._warn = Stream(pipeline), {}   # reason -> logger: a throttle each
        self._fault = None                                  # text of the last internal error
        self._diag_received, self._idle = -1, 0             # frames in at the last, ticks since
        depth = self._params['qos_depth']
        # keep-last, volatile; a best-effort reader matches reliable writers too
        qos_in = QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                            durability=DurabilityPolicy.VOLATILE)

        def qos_out():   # one per publisher: rclpy applies a qos_overrides to it in place
            return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        self._pub = {name: self.create_publisher(kind, name, qos_out(),
                                                 qos_overriding_options=_QOS_OVERRIDES)
                     for name, kind in (
            ('consistent/markers', PointCloud2), ('consistent/velocities', PointCloud2),
            ('consistent/accelerations', PointCloud2),
            ('consistent/coordinates', JointTrajectory), ('joint_states', JointState),
            ('/diagnostics', DiagnosticArray)) + VIEW_TOPICS}   # kc_ros.ros.views
        self._output = None   # the FrameOutput of the model last published
        # outputs published only with subscribers, but those kept for late joiners always
        self._outputs = [(n, p) for n, p in self._pub.items() if n != '/diagnostics']
        self._kept = {n for n, p in self._outputs
                      if p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL}
        self._sub = self.create_subscription(self._input.msg_class, 'markers',
                                             self._on_markers, qos_in,
                                             qos_overriding_options=_QOS_OVERRIDES)
        # the timers run on the steady clock, as the periods' statistics: with use_sim_time
        # and no /clock (or a paused one) /diagnostics still comes, and says STALE
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer, self._idle_ticks = self._diagnostics_timer(self._params['diagnostics_period'])
        # releases the frames held for 'auto' when its background search ends between frames
        self._collector = self.create_timer(0.05, self._collect, clock=self._steady)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._warn_unknown()   # after the entities: their qos_overrides.* are declared now
        self.get_logger().info(f'model {self._params.model_path()}, method '
                               f'{self._params["method"]}, input {self._sub.topic_name}')

    def _declare(self, params_dir):
        """Declare every parameter of the table (`descriptors`); return the validated `Params`."""
        values = {}
        for name, desc in descriptors().items():
            try:
                default = PARAMS[name].default
                if default == []:   # an empty list has no ROS type: declared typed, then set
                    default = Parameter.Type.STRING_ARRAY
                values[name] = self.declare_parameter(name, default, desc).value
                if values[name] is None:
                    self.set_parameters([Parameter(name, default, [])])
                    values[name] = []
            except ParameterException as exc:
                raise self._declare_error(name, exc) from None
        source = self.get_fully_qualified_name()
        if 'model' not in self._parameter_overrides:   # the table's default is kc_bag's
            raise ParamError("parameter 'model' is required (e.g. -p model:=config/fourbar.yaml)")
        return Params(MappingProxyType(validate(values, source)), source, params_dir)

    def _warn_unknown(self):
        """Warn once of the overrides no parameter takes (a shared ``/**`` file has others')."""
        unknown = sorted(n for n in self._parameter_overrides if not self.has_parameter(n))
        if unknown:   # rclpy ignores them (load_params, kc_bag's reader, refuses them)
            self.get_logger().warning(f'ignoring {len(unknown)} undeclared parameter(s): '
                                      f'{short_repr(", ".join(unknown), 500)}')

    def _declare_error(self, name, exc):
        """The ParamError for an override rclpy refused (a float needs a point: 40.0)."""
        value = self._parameter_overrides[name].value
        why = f'must be of type {PARAMS[name].type.__name__}' if isinstance(exc, TypeRefused) \
            else str(exc)
        if isinstance(exc, ValueRefused):   # outside the descriptor's range: the table's words
            why = f'must be {PARAMS[name].must_be()}'
        return ParamError(f'{self.get_fully_qualified_name()}: {name}: {why}, '
                          f'got {short_repr(value)}')

    # -- callbacks: each catches everything, an exception must not reach the executor -------
    def _on_markers(self, msg, info):
        stream = self._stream
        try:
            stream.stats.latency(_latency_ms(self.get_clock().now().nanoseconds, msg))
            model, convert = self._model, self._input.markers
            stream.stats.sequence(info.get('publication_sequence_number'))
            step = stream.push_message(msg, lambda m: (
                stamp_to_sec(m.header.stamp), convert(m, model)), msg.header)
        except Exception as exc:   # the stream catches its own; this is a bug around it
            step = stream.refuse('internal_error', repr(exc), getattr(msg, 'header', None))
        self._publish(step)

    def _collect(self):
        try:
            step = self._stream.collect()
        except Exception as exc:
            self._internal('collecting held frames', exc)
            return
        self._publish(step)

    def _publish(self, step):
        """Log a step's drops; publish its estimates with their input's header (the tag)."""
        for drop in step.drops:
            try:
                self._drop(drop)
            except Exception as exc:
                self._internal('logging a dropped frame', exc)
        if not step.outputs:
            return
        # a topic without subscribers is neither encoded nor published (0.5 us to ask)
        wanted = {name for name, pub in self._outputs if pub.get_subscription_count()}
        wanted |= self._kept
        for item in step.outputs:
            try:
                messages = self._messages(item.estimate, wanted)   # all first: a frame whole
                for name, message in messages:
                    self._pub[name].publish(message)
            except Exception as exc:   # counted as the frame's drop, published or not
                self._stream.stats.dropped['internal_error'] += 1
                self._internal('publishing a frame', exc)

    def _messages(self, est, wanted=None):
        """
        The output messages of one estimate, (topic, bytes), of the topics ``wanted`` (all
        if None); a new model, a new encoder.
        """
        model = self._stream.pipeline.model
        if self._output is None or self._output.model is not model:
            self._output = FrameOutput(model)
        return self._output.serialized(est, wanted)

    def _drop(self, drop):
        """Log a dropped frame: a warning per reason at most once a second."""
        reason, stamp = drop.reason, getattr(drop.tag, 'stamp', None)
        if reason == 'internal_error':
            self._internal('frame', drop.message)
        where = '' if stamp is None else f' {stamp.sec}.{stamp.nanosec:09d}'
        self._log(reason).warning(f'dropped frame{where} ({reason}): {drop.message}',
                                  throttle_duration_sec=1.0)

    def _internal(self, where, exc):
        """An internal error: kept for /diagnostics, logged at most once a second per kind."""
        self._fault = _clip(f'{where}: {exc if isinstance(exc, str) else repr(exc)}')
        self._log('internal ' + where).error(f'internal error: {self._fault}',
                                             throttle_duration_sec=1.0)

    def _log(self, kind):
        """A logger of the node's name per kind: rclpy throttles per logger and call site."""
        return self._warn.setdefault(kind, rclpy.logging.get_logger(self.get_logger().name))

    def _diagnostics_timer(self, period):
        """The /diagnostics timer of a period, and the ticks after which an idle one publishes."""
        tick = max(period, MIN_TICK)
        return self.create_timer(tick, self._diagnose, clock=self._steady), \
            max(1, math.ceil(IDLE / tick - 1e-9))

    def _diagnose(self):
        """Publish /diagnostics (after frames, or when idle long enough; see MIN_TICK)."""
        try:
            received, self._idle = self._stream.frames_in, self._idle + 1
            if received == self._diag_received and self._idle < self._idle_ticks:
                return
            self._diag_received, self._idle = received, 0
            stats = self._stream.diagnostics()
            stats.update(self._input.report())   # driver names that match no marker
            if self._fault is not None:
                stats['internal_error.last'] = self._fault
            self._pub['/diagnostics'].publish(diagnostics_from_stats(
                stats, self.get_clock().now().to_msg(), self.get_fully_qualified_name(),
                self._sub.topic_name))
        except Exception as exc:
            self._internal('diagnostics', exc)

    def _on_set_parameters(self, parameters):
        changes = {p.name: p.value for p in parameters if p.name in SPEC}
        if not changes:
            return SetParametersResult(successful=True)
        timer = None
        try:
            params = self._params.replace(changes)
            model = self._model if params['model'] == self._params['model'] else \
                _load_model(params.model_path())
            pipeline = _pipeline(model, params)
            inputs = MarkerInput(params)
            inputs.check(model)
            if params['diagnostics_period'] != self._params['diagnostics_period']:
                timer = self._diagnostics_timer(params['diagnostics_period'])   # the last step
        except Exception as exc:   # a KcError says why; anything else is refused as well
            reason = str(exc) if isinstance(exc, KcError) else \
                f'{", ".join(changes)}: cannot be applied ({exc!r})'
            reason = _clip(reason, 1000)
            self._log('set_parameters').warning(
                f'rejected parameters {short_repr(changes, 300)}: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        if timer is not None:
            self.destroy_timer(self._timer)
            self._timer, self._idle_ticks = timer
        self._params, self._model, self._input = params, model, inputs
        self._stream.restart(pipeline)
        self.get_logger().info(f'parameters changed: {short_repr(changes, 300)}; '
                               f'stream state reset')
        return SetParametersResult(successful=True)


def _load_model(path):
    """`load_model`, any exception of it a ModelError naming the file (the file is bad)."""
    try:
        return load_model(path)
    except KcError:
        raise
    except Exception as exc:   # a case the model validation does not foresee
        raise ModelError(f'{path}: not a valid model file ({exc!r})') from exc


def _pipeline(model, params):
    """The node's pipeline: kernels loaded, the 'auto' search in a worker process (started)."""
    pipeline = Pipeline(model, params, background_tuning='process')
    pipeline.warm_up()
    if pipeline.auto:
        tuning_worker.start(pipeline)
    return pipeline


def _latency_ms(now_ns, msg):
    """Receive time minus the message's stamp, ms; None without a usable stamp."""
    try:
        return (now_ns - stamp_to_ns(msg.header.stamp)) * 1e-6
    except (AttributeError, TypeError, ValueError):
        return None


def _clip(text, limit=500):
    """A message on one line of at most `limit` characters (a value in it can be huge)."""
    text = ' '.join(str(text).split())
    return text if len(text) <= limit else f'{text[:limit - 3]}...'


def main(argv=None):
    """
    Run the node until Ctrl-C or SIGTERM; return the exit status.

    0 after Ctrl-C or SIGTERM; 2 for invalid parameters, model or command line; 1 for a
    failure of the node itself. A failure prints one line, ``kc_node: not starting: ...``
    (``kc_node: stopped: ...`` once running), and the traceback too with ``--debug``
    before ``--ros-args`` or the environment variable ``KC_DEBUG=1``.

    Parameters
    ----------
    argv : list of str, optional
        Command line (``sys.argv`` by default), with ``--ros-args ...``.

    """
    argv = sys.argv if argv is None else list(argv)
    at = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    own, ros = argv[1:at], argv[at:]
    debug = '--debug' in own or os.environ.get('KC_DEBUG', '') not in ('', '0')
    if '-h' in own or '--help' in own:
        print(f'{USAGE}\n(parameters: config/kc_node.yaml, DESIGN.md)')
        return 0
    unknown = [a for a in own if a != '--debug']
    if unknown:
        return _fail(f'unknown argument {short_repr(unknown[0])} ({USAGE})', None, debug, 2)
    try:   # rclpy's SIGINT and SIGTERM handlers shut the context down: spin ends, we clean up
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.ALL)
    except Exception as exc:   # a bad --ros-args or --params-file (rcl's own parser)
        return _fail(exc, exc, debug, 2)
    node, running = None, False
    try:
        files = [v for a, v in zip(ros, ros[1:]) if a == '--params-file']
        for path in files:   # rcl read them; the bounds of every kc_ros YAML file apply too
            load_yaml_file(path, ParamError, 'parameters file')
        node = KcNode(params_dir=Path(files[-1]).resolve().parent if files else None)
        settle_memory()   # what start-up built, out of the collector (node_runtime)
        running = True
        spin(node)
    except KcError as exc:
        return _fail(exc, exc, debug, 2)
    except (KeyboardInterrupt, ExternalShutdownException):
        _ignore_signals()
    except Exception as exc:
        if rclpy.ok():   # else a signal came while the node was being built
            return _fail(f'{type(exc).__name__}: {exc}', exc, debug, 1, running)
    finally:
        _clean_up(node)
    return 0


def _ignore_signals():
    """From now on SIGINT and SIGTERM do nothing (ros2 launch repeats the terminal's)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def _clean_up(node):
    """Destroy the node and shut rclpy down, deaf to a further Ctrl-C or SIGTERM."""
    try:
        _ignore_signals()
        tuning_worker.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    except KeyboardInterrupt:   # came before the signals were ignored: the end all the same
        rclpy.try_shutdown()


def _fail(message, exc, debug, status, running=False):
    """Print the one line of a failure (and the traceback with --debug); return `status`."""
    if debug and exc is not None:
        traceback.print_exception(exc)
    print(f'kc_node: {"stopped" if running else "not starting"}: {_clip(message, 2000)}',
          file=sys.stderr)
    return status


if __name__ == '__main__':
    sys.exit(main())
