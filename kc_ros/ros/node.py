"""
The live node ``kc_node``: a thin shell over `kc_ros.core.stream.Stream` (DESIGN.md, Topics).

Each ``markers`` cloud is converted, pushed through the stream (the per-frame driver that
``kc_bag process`` uses too) and its estimates published with the input's header.
Parameters are the rows of `kc_ros.core.params.TABLE`, declared with the descriptors made
from it and checked by the bag tool's `validate` at start and on every ``set_parameters``.
``kc_node --ros-args --params-file config/kc_node.yaml``; exit status 0 after Ctrl-C or
SIGTERM, 2 for invalid parameters or model.
"""

import gc
from pathlib import Path
import sys
from types import MappingProxyType

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.exceptions import InvalidParameterTypeException as TypeRefused
from rclpy.exceptions import InvalidParameterValueException as ValueRefused
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState, PointCloud2
from trajectory_msgs.msg import JointTrajectory

from kc_ros.core.errors import KcError, ParamError
from kc_ros.core.model import load_model
from kc_ros.core.params import Params, PARAMS, SPEC, validate
from kc_ros.core.pipeline import Pipeline
from kc_ros.core.stream import Stream
from kc_ros.ros.conversions import (cloud_from_points, descriptor_range_text, descriptors,
                                    diagnostics_from_stats, joint_state_from_estimate,
                                    markers_from_cloud, stamp_to_sec, trajectory_from_estimate)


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
            self._model = load_model(self._params.model_path())
            pipeline = Pipeline(self._model, self._params, background_tuning=True)
            pipeline.warm_up()
        except BaseException:
            self.destroy_node()
            raise
        self._stream, self._warn = Stream(pipeline), {}   # reason -> logger: a throttle each
        depth = self._params['qos_depth']
        # keep-last, volatile; a best-effort reader matches reliable writers too
        qos_in = QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                            durability=DurabilityPolicy.VOLATILE)
        qos_out = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
        self._pub = {name: self.create_publisher(kind, name, qos_out) for name, kind in (
            ('consistent/markers', PointCloud2), ('consistent/velocities', PointCloud2),
            ('consistent/accelerations', PointCloud2),
            ('consistent/coordinates', JointTrajectory), ('joint_states', JointState),
            ('/diagnostics', DiagnosticArray))}
        self._sub = self.create_subscription(PointCloud2, 'markers', self._on_markers, qos_in)
        self._timer = self.create_timer(self._params['diagnostics_period'], self._diagnose)
        # releases the frames held for 'auto' when its background search ends between frames
        self._collector = self.create_timer(0.05, self._collect)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(f'model {self._params.model_path()}, method '
                               f'{self._params["method"]}, input {self._sub.topic_name}')

    def _declare(self, params_dir):
        """Declare every parameter of the table (`descriptors`); return the validated `Params`."""
        values = {}
        for name, desc in descriptors().items():
            try:
                values[name] = self.declare_parameter(name, PARAMS[name].default, desc).value
            except ParameterException as exc:
                raise self._declare_error(name, desc, exc) from None
        source = self.get_fully_qualified_name()
        unknown = sorted(n for n in self._parameter_overrides if not self.has_parameter(n))
        if unknown:   # rclpy ignores them; load_params refuses them
            raise ParamError(f'{source}: unknown parameter {unknown[0]!r} '
                             f'(known: {", ".join(SPEC)})')
        return Params(MappingProxyType(validate(values, source)), source, params_dir)

    def _declare_error(self, name, desc, exc):
        """The ParamError for an override rclpy refused (a float needs a point: 40.0)."""
        value = self._parameter_overrides[name].value
        why = f'must be of type {PARAMS[name].type.__name__}' if isinstance(exc, TypeRefused) \
            else str(exc)
        if isinstance(exc, ValueRefused):
            why = f'must be {descriptor_range_text(desc)}'
        return ParamError(f'{self.get_fully_qualified_name()}: {name}: {why}, got {value!r}')

    def _on_markers(self, msg, info):
        stream, n_markers = self._stream, self._model.n_markers
        stream.stats.sequence(info.get('publication_sequence_number'))
        self._publish(stream.push_message(msg, lambda m: (
            stamp_to_sec(m.header.stamp), markers_from_cloud(m, n_markers)), msg.header))

    def _collect(self):
        self._publish(self._stream.collect())

    def _publish(self, step):
        """Log a step's drops; publish its estimates with their input's header (the tag)."""
        for drop in step.drops:
            self._drop(drop)
        pub, model = self._pub, self._stream.pipeline.model
        for item in step.outputs:
            est, header = item.estimate, item.estimate.tag
            pub['consistent/markers'].publish(cloud_from_points(est.points, header,
                                                                status=est.point_status))
            pub['consistent/velocities'].publish(cloud_from_points(est.point_velocities,
                                                                   header))
            pub['consistent/accelerations'].publish(
                cloud_from_points(est.point_accelerations, header))
            pub['joint_states'].publish(joint_state_from_estimate(est, model, header))
            pub['consistent/coordinates'].publish(trajectory_from_estimate(est, model, header))

    def _drop(self, drop):
        """Log a dropped frame: a warning per reason at most once a second."""
        reason, stamp = drop.reason, getattr(drop.tag, 'stamp', None)
        if reason == 'internal_error':
            self.get_logger().error(f'internal error: {drop.message}')
        logger = self._warn.setdefault(reason, rclpy.logging.get_logger(self.get_logger().name))
        where = '' if stamp is None else f' {stamp.sec}.{stamp.nanosec:09d}'
        logger.warning(f'dropped frame{where} ({reason}): {drop.message}',
                       throttle_duration_sec=1.0)

    def _diagnose(self):
        self._pub['/diagnostics'].publish(diagnostics_from_stats(
            self._stream.diagnostics(), self.get_clock().now().to_msg(),
            self.get_fully_qualified_name(), self._sub.topic_name))

    def _on_set_parameters(self, parameters):
        changes = {p.name: p.value for p in parameters if p.name in SPEC}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            params = self._params.replace(changes)
            model = self._model if params['model'] == self._params['model'] else \
                load_model(params.model_path())
            pipeline = Pipeline(model, params, background_tuning=True)
            pipeline.warm_up()
        except KcError as exc:
            self.get_logger().warning(f'rejected parameters {changes}: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        if params['diagnostics_period'] != self._params['diagnostics_period']:
            self.destroy_timer(self._timer)
            self._timer = self.create_timer(params['diagnostics_period'], self._diagnose)
        self._params, self._model = params, model
        self._stream.restart(pipeline)
        self.get_logger().info(f'parameters changed: {changes}; stream state reset')
        return SetParametersResult(successful=True)


def main(argv=None):
    """
    Run the node until Ctrl-C or SIGTERM; return the exit status (0, or 2: bad parameters).

    Parameters
    ----------
    argv : list of str, optional
        Command line (``sys.argv`` by default), with ``--ros-args ...``.

    """
    argv = sys.argv if argv is None else list(argv)
    log = rclpy.logging.get_logger('kc_node')
    try:   # rclpy's SIGINT and SIGTERM handlers shut the context down: spin ends, we clean up
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.ALL)
    except Exception as exc:   # a bad --params-file
        log.error(f'not starting: {exc}')
        return 2
    node = None
    try:
        ros = argv[argv.index('--ros-args'):] if '--ros-args' in argv else []
        files = [v for a, v in zip(ros, ros[1:]) if a == '--params-file']
        node = KcNode(params_dir=Path(files[-1]).resolve().parent if files else None)
        # Everything built so far (modules, kernels, the model) lives for the whole run:
        # keep it out of the collector's generations, whose full passes over it would
        # otherwise pause the stream for tens of milliseconds now and then.
        gc.collect()
        gc.freeze()
        rclpy.spin(node)
    except KcError as exc:
        log.error(f'not starting: {exc}')
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():   # else a signal came while the node was being built
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
