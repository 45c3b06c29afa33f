"""
The run time of the live node: its executor, its memory settings, its output messages.

* `spin`: a SingleThreadedExecutor: the node's callbacks never run at the same time.
  (Jazzy's ``rclpy.experimental.EventsExecutor`` was tried: its ``spin`` does not return
  when the context shuts down, so Ctrl-C and SIGTERM would not stop the node.)
* `settle_memory`: what is built at start-up (modules, kernels, the model) stays for the
  whole run: frozen out of the collector's generations, whose full passes over it would
  pause the stream for tens of milliseconds now and then; the young generation is
  collected less often (objects of a frame die by reference counting).
* `FrameOutput`: the per-frame messages of the node as CDR bytes (`kc_ros.io.cdr`,
  `kc_ros.ros.view_cdr`), published as serialized messages (rclpy takes ``bytes``): what
  subscribers receive is the message `kc_ros.ros.conversions` and `kc_ros.ros.views` build
  (test/ros/test_node_output.py checks it through DDS).
"""

import gc

from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from kc_ros.io.cdr import FrameEncoder
from kc_ros.ros.view_cdr import ViewEncoder

# gc thresholds after start-up: young generation, then the older ones (Python's 700, 10, 10)
GC_THRESHOLDS = (20_000, 20, 100)


def spin(node):
    """Serve `node`'s callbacks until its context shuts down (Ctrl-C, SIGTERM)."""
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        while node.context.ok():
            executor.spin_once()
    except ExternalShutdownException:
        pass
    finally:
        executor.remove_node(node)
        executor.shutdown()


def settle_memory():
    """Freeze what start-up built out of the collector; collect young objects less often."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(*GC_THRESHOLDS)


class FrameOutput:
    """
    The (topic, CDR bytes) of one estimate, in the node's publishing order.

    Parameters
    ----------
    model : Model

    """

    def __init__(self, model):
        self.model = model
        self._encoder, self._views = FrameEncoder(model), ViewEncoder(model)
        self._frame_ids = {}   # frame_id -> its bytes with the NUL
        enc = self._encoder
        # the node's own topics: encoder of (est, header bytes), in `serialized` order
        self._topics = (
            ('consistent/markers', lambda e, h: enc.status_cloud(h, e.points, e.point_status)),
            ('consistent/velocities', lambda e, h: enc.cloud(h, e.point_velocities)),
            ('consistent/accelerations', lambda e, h: enc.cloud(h, e.point_accelerations)),
            ('joint_states', lambda e, h: enc.joint_state(h, e.q, e.qd)),
            ('consistent/coordinates', lambda e, h: enc.trajectory(h, e.q, e.qd, e.qdd)))

    def serialized(self, est, wanted=None):
        """
        The messages of `est`, stamped with its tag (the input's header): those of the
        topics in ``wanted`` only, if given (a topic nobody subscribes to is not encoded).
        """
        header = est.tag
        sec, nanosec, frame_id = header.stamp.sec, header.stamp.nanosec, header.frame_id
        enc = self._encoder
        head = enc.header(sec * 1_000_000_000 + nanosec, frame_id)
        fid = self._frame_ids.get(frame_id)
        if fid is None:
            fid = self._frame_ids[frame_id] = frame_id.encode() + b'\x00'
        return [(topic, encode(est, head)) for topic, encode in self._topics
                if wanted is None or topic in wanted] + self._views.serialized(
                    est, sec, nanosec, fid, wanted)
