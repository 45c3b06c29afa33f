"""
What `kc_bag replay` and `record` share: a graph of their own, stop on signal, QoS dicts.

A tool's graph is an rclpy context initialised with only the ROS arguments it was given
(``--ros-args ...``), never with ``sys.argv``: rcl would otherwise read the tool's own
command line too, and take a ``FROM:=TO`` there (rcl's old remap syntax) as a global
remap.
"""

import signal
import threading

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from kc_ros.core.errors import ParamError


def qos_from_dict(profile):
    """An rclpy ``QoSProfile`` from the dict of `qos_profile_from_metadata`."""
    return QoSProfile(
        history=HistoryPolicy[profile['history'].upper()], depth=int(profile['depth']),
        reliability=ReliabilityPolicy[profile['reliability'].upper()],
        durability=DurabilityPolicy[profile['durability'].upper()])


def rcl_args(ros_args):
    """
    The argument list for ``rclpy.init``: ``['--ros-args', *ros_args]``, or ``[]``.

    ``ros_args`` are the arguments that follow ``--ros-args`` (a leading ``--ros-args``
    is accepted too). A ``--`` among them is refused: rcl takes what follows it as
    non-ROS arguments and would read an old-style ``FROM:=TO`` there as a remap.

    """
    ros_args = [str(a) for a in ros_args or ()]
    if ros_args[:1] == ['--ros-args']:
        ros_args = ros_args[1:]
    if '--' in ros_args:
        raise ParamError(f'--ros-args {" ".join(ros_args)}: "--" would end the ROS '
                         'arguments and hand the rest to rcl as non-ROS arguments; put '
                         '--ros-args ... last, without "--"')
    return ['--ros-args', *ros_args] if ros_args else []


class Graph:
    """An rclpy context, node and executor of their own; signals left to Python."""

    def __init__(self, name, domain_id=None, ros_args=()):
        args = rcl_args(ros_args)
        self.context = Context()
        try:
            rclpy.init(args=args, context=self.context, domain_id=domain_id,
                       signal_handler_options=SignalHandlerOptions.NO)
        except (_rclpy.RCLError, _rclpy.UnknownROSArgsError) as exc:
            self.context.try_shutdown()
            raise ParamError(f'{" ".join(args)}: rcl refused the ROS arguments: '
                             f'{exc}') from None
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


class StopOnSignal:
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
