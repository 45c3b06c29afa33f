"""
Shared parts of the kc_bag verbs: topic names and types, the progress bar, and how a
model, a parameters file and a topic name given on the command line are resolved.
"""

import json
import math
import sys
import time

from kc_ros.core.model import load_model, Model
from kc_ros.core.params import load_params, Params
from kc_ros.io.layout import absolute_topic  # noqa: F401 (the verbs' import of it)


CLOUD = 'sensor_msgs/msg/PointCloud2'
TRAJECTORY = 'trajectory_msgs/msg/JointTrajectory'
JOINT_STATE = 'sensor_msgs/msg/JointState'
DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
INPUT_TOPIC = '/markers'
# The node's outputs (DESIGN.md, Topics), in the root namespace.
OUTPUT_TOPICS = {'/consistent/markers': CLOUD, '/consistent/velocities': CLOUD,
                 '/consistent/accelerations': CLOUD, '/consistent/coordinates': TRAJECTORY,
                 '/joint_states': JOINT_STATE, '/diagnostics': DIAGNOSTICS,
                 # the views of kc_ros.ros.views
                 '/consistent/skeleton': 'visualization_msgs/msg/MarkerArray',
                 '/consistent/poses': 'geometry_msgs/msg/PoseArray',
                 '/consistent/joint_states': JOINT_STATE,
                 '/consistent/joint_accelerations': 'std_msgs/msg/Float64MultiArray'}
VIEW_TOPICS = ('/consistent/skeleton', '/consistent/poses', '/consistent/joint_states',
               '/consistent/joint_accelerations')
TRUTH_TOPICS = {'/truth/markers': CLOUD, '/truth/velocities': CLOUD,
                '/truth/accelerations': CLOUD, '/truth/coordinates': TRAJECTORY}
NODE_NAME = 'kc_node'


def as_params(params):
    return params if isinstance(params, Params) else load_params(params)


def as_model(model, params=None):
    """A `Model` from a Model, a path, or the ``model`` parameter."""
    if isinstance(model, Model):
        return model
    if model is None:
        return load_model(as_params(params).model_path())
    return load_model(model)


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
