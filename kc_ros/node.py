"""
The live node ``kc_node``: raw marker clouds in, consistent kinematics out.

A thin shell over `kc_ros.pipeline.Pipeline` (DESIGN.md, Topics): each
``markers`` cloud is converted (`markers_from_cloud`), stepped through the
pipeline and published as clouds, a trajectory and joint states carrying the
input's header. Parameters are those of `kc_ros.params.SPEC`, checked by the
same `validate` as the bag tool's, at start and on every ``set_parameters``.

Run it as ``kc_node --ros-args --params-file config/kc_node.yaml [-p name:=value]``
or ``python -m kc_ros.node ...``. Exit status: 0 after Ctrl-C or SIGTERM, 2 for
invalid parameters or model.
"""

import math
from pathlib import Path
import sys
import time
from types import MappingProxyType

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState, PointCloud2
from trajectory_msgs.msg import JointTrajectory

from kc_ros.conversions import (cloud_from_points, diagnostics_from_stats,
                                joint_state_from_estimate, markers_from_cloud, stamp_to_sec,
                                trajectory_from_estimate)
from kc_ros.errors import FrameError, KcError, ParamError
from kc_ros.model import load_model
from kc_ros.params import Params, SPEC, validate
from kc_ros.pipeline import Pipeline, RECONSTRUCTED, UNRECOVERABLE

INF = float('inf')
_INT_MAX = 2**63 - 1
# Descriptor ranges: never stricter than `validate`, which stays the authority (an open
# bound such as penalty > 0 is checked there).
_RANGES = {'smoother.gamma': (0.5, INF), 'smoother.beta': (0.25, INF),
           'smoother.cutoff_hz': (0.0, INF), 'smoother.damping': (0.0, 1.0),
           'smoother.max_gap': (0.0, INF), 'projection.penalty': (0.0, INF),
           'projection.tolerance': (0.0, INF), 'diagnostics_period': (0.0, INF),
           'projection.max_iterations': (1, _INT_MAX), 'qos_depth': (1, _INT_MAX)}
_READ_ONLY = ('qos_depth',)   # the queues are made once; changing it needs a restart
# Drop reasons always listed in /diagnostics (CloudFormatError reasons, then the pipeline's).
REASONS = ('point_count', 'fields', 'datatype', 'endianness', 'layout', 'truncated',
           'all_missing', 'stamp_order', 'internal_error')


def frame_reason(exc):
    """One-word reason of a dropped frame (the ``dropped.<reason>`` diagnostics key)."""
    reason = getattr(exc, 'reason', None)
    if reason:
        return reason
    text = str(exc)
    for key, reason in (('not after', 'stamp_order'), ('all markers missing', 'all_missing'),
                        ('must have shape', 'point_count')):
        if key in text:
            return reason
    return 'frame'


class FrameStats:
    """Counters of the stream since the node started, published on /diagnostics."""

    def __init__(self):
        self.received = self.published = self.lost = self.restarts = self.changes = 0
        self.dropped = dict.fromkeys(REASONS, 0)
        self.n_ok = self.not_converged = self.iterations_sum = 0
        self.last = None
        self.res_max = [0.0, 0.0, 0.0]
        self.ms_sum = self.ms_max = 0.0
        self.reported = (0, 0)   # (dropped, internal errors) at the last report

    def drop(self, reason):
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def frame(self, est, ms):
        """Account one processed frame (its `Estimate`, compute time in ms)."""
        res = (est.residual, est.velocity_residual, est.acceleration_residual)
        self.res_max = [max(m, r) if math.isfinite(r) else m for m, r in zip(self.res_max, res)]
        self.last = dict(res=res, iterations=int(est.iterations), ms=ms,
                         reconstructed=int(np.sum(est.point_status == RECONSTRUCTED)),
                         unrecoverable=int(np.sum(est.point_status == UNRECOVERABLE)))
        self.n_ok += 1
        self.iterations_sum += int(est.iterations)
        self.not_converged += not est.converged
        self.restarts += bool(est.restarted)
        self.ms_sum += ms
        self.ms_max = max(self.ms_max, ms)

    def report(self, period):
        """Ordered statistics for `diagnostics_from_stats` (level, message, key-values)."""
        n_drop = sum(self.dropped.values())
        new_drop = n_drop - self.reported[0]
        new_err = self.dropped['internal_error'] - self.reported[1]
        self.reported = (n_drop, self.dropped['internal_error'])
        level, message = 'OK', 'processing' if self.received else 'waiting for markers'
        if new_err:
            level, message = 'ERROR', f'{new_err} internal error(s) in the last {period:g} s'
        elif new_drop:
            level, message = 'WARN', f'{new_drop} frame(s) dropped in the last {period:g} s'
        stats = {'level': level, 'message': message, 'frames_received': self.received,
                 'frames_published': self.published, 'frames_dropped': n_drop,
                 'frames_lost_in_transport': self.lost}
        stats.update({f'dropped.{k}': v for k, v in self.dropped.items()})
        last = self.last or dict(res=(math.nan,) * 3, iterations=0, ms=math.nan,
                                 reconstructed=0, unrecoverable=0)
        for i, kind in enumerate(('position', 'velocity', 'acceleration')):
            stats[f'residual.{kind}.last'] = f'{last["res"][i]:.3e}'
            stats[f'residual.{kind}.max'] = f'{self.res_max[i]:.3e}'
        n = max(self.n_ok, 1)
        stats.update({'iterations.last': last['iterations'],
                      'iterations.mean': f'{self.iterations_sum / n:.3f}',
                      'not_converged': self.not_converged,
                      'compute_ms.last': f'{last["ms"]:.3f}',
                      'compute_ms.mean': f'{self.ms_sum / n:.3f}',
                      'compute_ms.max': f'{self.ms_max:.3f}',
                      'points.reconstructed': last['reconstructed'],
                      'points.unrecoverable': last['unrecoverable'],
                      'smoother_restarts': self.restarts, 'parameter_changes': self.changes})
        return stats


class KcNode(Node):
    """
    The ROS 2 node: subscribes ``markers``, publishes ``consistent/*``, ``joint_states``.

    Parameters
    ----------
    params_dir : Path, optional
        Folder of the parameters file, for a relative ``model`` path.
    **kwargs
        Passed to `rclpy.node.Node` (e.g. ``context``).

    Raises
    ------
    ParamError, ModelError
        Invalid parameters or model; the message names the parameter or file.

    """

    def __init__(self, params_dir=None, **kwargs):
        super().__init__('kc_node', **kwargs)
        try:
            self._params = self._declare(params_dir)
            self._model = load_model(self._params.model_path())
            self._pipeline = Pipeline(self._model, self._params)
        except BaseException:
            self.destroy_node()
            raise
        self._stats = FrameStats()
        self._warn = {}   # reason -> logger: one throttle per reason
        depth = self._params['qos_depth']
        # Best effort accepts both reliable and best-effort publishers.
        qos_in = QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                            reliability=ReliabilityPolicy.BEST_EFFORT,
                            durability=DurabilityPolicy.VOLATILE)
        qos_out = QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
        self._pub = {name: self.create_publisher(kind, name, qos_out) for name, kind in (
            ('consistent/markers', PointCloud2), ('consistent/velocities', PointCloud2),
            ('consistent/accelerations', PointCloud2),
            ('consistent/coordinates', JointTrajectory), ('joint_states', JointState),
            ('/diagnostics', DiagnosticArray))}
        events = SubscriptionEventCallbacks(message_lost=self._on_lost)
        self._sub = self.create_subscription(PointCloud2, 'markers', self._on_markers, qos_in,
                                             event_callbacks=events)
        self._timer = self.create_timer(self._params['diagnostics_period'], self._diagnose)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f'model {self._model.name!r} ({self._model.n_markers} markers) from '
            f'{self._params.model_path()}, method {self._params["method"]}; listening on '
            f'{self._sub.topic_name}')

    def _declare(self, params_dir):
        """Declare every parameter of SPEC; return the validated `Params`."""
        values = {}
        for name, (default, text) in SPEC.items():
            lo_hi = _RANGES.get(name)
            desc = ParameterDescriptor(description=text, read_only=name in _READ_ONLY)
            if isinstance(default, float) and lo_hi:
                desc.floating_point_range = [FloatingPointRange(
                    from_value=lo_hi[0], to_value=lo_hi[1], step=0.0)]
            elif isinstance(default, int) and lo_hi:
                desc.integer_range = [IntegerRange(from_value=lo_hi[0], to_value=lo_hi[1],
                                                   step=1)]
            try:
                values[name] = self.declare_parameter(name, default, desc).value
            except ParameterException as exc:
                raise self._declare_error(name, default, exc) from None
        unknown = sorted(n for n in self._parameter_overrides if not self.has_parameter(n))
        if unknown:
            raise ParamError(f'{self.get_fully_qualified_name()}: unknown parameter '
                             f'{unknown[0]!r} (known: {", ".join(SPEC)})')
        source = self.get_fully_qualified_name()
        return Params(MappingProxyType(validate(values, source)), source, params_dir)

    def _declare_error(self, name, default, exc):
        """Say which override rclpy refused at declaration, and why."""
        value = self._parameter_overrides[name].value
        where = f'{self.get_fully_qualified_name()}: {name}'
        if isinstance(exc, InvalidParameterTypeException):
            hint = ' (write floats with a decimal point, e.g. 40.0)' \
                if isinstance(default, float) and isinstance(value, int) else ''
            return ParamError(f'{where}: must be of type {type(default).__name__}, got '
                              f'{value!r}{hint}')
        if isinstance(exc, InvalidParameterValueException) and name in _RANGES:
            lo, hi = _RANGES[name]
            bound = f'>= {lo}' if hi in (INF, _INT_MAX) else f'in [{lo}, {hi}]'
            return ParamError(f'{where}: must be {bound}, got {value!r}')
        return ParamError(f'{where}: {exc}')

    # -- frames -----------------------------------------------------------------------
    def _on_markers(self, msg):
        self._stats.received += 1
        try:
            start = time.perf_counter()
            markers = markers_from_cloud(msg, self._model.n_markers)
            est = self._pipeline.step(stamp_to_sec(msg.header.stamp), markers)
            ms = 1e3 * (time.perf_counter() - start)
        except FrameError as exc:   # CloudFormatError included
            return self._drop(frame_reason(exc), msg, exc)
        except Exception as exc:   # a bug must not stop the stream
            self.get_logger().error(f'internal error on frame {msg.header.stamp.sec}.'
                                    f'{msg.header.stamp.nanosec:09d}: {exc!r}')
            return self._drop('internal_error', msg, exc)
        header, pub = msg.header, self._pub
        pub['consistent/markers'].publish(cloud_from_points(est.points, header))
        pub['consistent/velocities'].publish(cloud_from_points(est.point_velocities, header))
        pub['consistent/accelerations'].publish(
            cloud_from_points(est.point_accelerations, header))
        pub['joint_states'].publish(joint_state_from_estimate(est, self._model, header))
        pub['consistent/coordinates'].publish(
            trajectory_from_estimate(est, self._model, header))
        self._stats.published += 1
        self._stats.frame(est, ms)

    def _drop(self, reason, msg, exc):
        self._stats.drop(reason)
        if reason not in self._warn:
            self._warn[reason] = rclpy.logging.get_logger(self.get_logger().name)
        stamp = msg.header.stamp
        self._warn[reason].warning(
            f'dropped frame {stamp.sec}.{stamp.nanosec:09d} ({reason}): {exc}',
            throttle_duration_sec=1.0)

    def _on_lost(self, info):
        # Samples the middleware reports as lost before they reached the queue.
        self._stats.lost += int(info.total_count_change)

    def _diagnose(self):
        stats = self._stats.report(self._params['diagnostics_period'])
        stats.update(model=self._model.name, method=self._params['method'])
        self._pub['/diagnostics'].publish(diagnostics_from_stats(
            stats, self.get_clock().now().to_msg(), self.get_fully_qualified_name(),
            self._sub.topic_name))

    # -- parameters -------------------------------------------------------------------
    def _on_set_parameters(self, parameters):
        changes = {p.name: p.value for p in parameters if p.name in SPEC}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            params = self._params.replace(changes)
            model = self._model if params['model'] == self._params['model'] else \
                load_model(params.model_path())
            pipeline = Pipeline(model, params)
        except KcError as exc:
            self.get_logger().warning(f'rejected parameters {changes}: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        if params['diagnostics_period'] != self._params['diagnostics_period']:
            self.destroy_timer(self._timer)
            self._timer = self.create_timer(params['diagnostics_period'], self._diagnose)
        self._params, self._model, self._pipeline = params, model, pipeline
        self._stats.changes += 1
        self.get_logger().info(f'parameters changed: {changes}; stream state reset')
        return SetParametersResult(successful=True)


def params_file_dir(argv):
    """Folder of the last ``--params-file`` among the ROS arguments of `argv`, or None."""
    found, in_ros = None, False
    for i, arg in enumerate(argv):
        if arg == '--ros-args':
            in_ros = True
        elif arg == '--':
            in_ros = False
        elif in_ros and arg == '--params-file' and i + 1 < len(argv):
            found = Path(argv[i + 1]).expanduser().resolve().parent
    return found


def main(argv=None):
    """
    Run the node until Ctrl-C or SIGTERM.

    Parameters
    ----------
    argv : list of str, optional
        Command line (``sys.argv`` by default), with ``--ros-args ...``.

    Returns
    -------
    int
        0 after a clean shutdown, 2 if the parameters or the model are invalid.

    """
    argv = sys.argv if argv is None else list(argv)
    # rclpy's handlers for SIGINT and SIGTERM shut the context down and wake the executor,
    # so spin ends with ExternalShutdownException (or KeyboardInterrupt) and we clean up.
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.ALL)
    node = None
    try:
        node = KcNode(params_dir=params_file_dir(argv))
        rclpy.spin(node)
    except KcError as exc:
        rclpy.logging.get_logger('kc_node').error(f'not starting: {exc}')
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # a signal arrived while the node was being built: nothing to report
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
