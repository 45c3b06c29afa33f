"""kc_ros.io.cdr_message.serialize: rclpy reads it back, the same message gives the same bytes."""

import subprocess
import sys

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseArray
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState, PointCloud2, PointField
from std_msgs.msg import Float64MultiArray, Header
from visualization_msgs.msg import Marker, MarkerArray

from kc_ros.io.cdr_message import serialize


def header(frame='world'):
    return Header(stamp=Time(sec=12, nanosec=345), frame_id=frame)


def messages():
    m = Marker(header=header(), ns='pelvis', id=1, type=Marker.LINE_LIST, frame_locked=True)
    m.points = [Pose().position, Pose().position]
    m.points[1].x = 1.5
    cloud = PointCloud2(header=header('lab'), height=1, width=2, point_step=12, row_step=24,
                        fields=[PointField(name=n, offset=4 * i, datatype=7, count=1)
                                for i, n in enumerate('xyz')], is_dense=True,
                        data=np.arange(24, dtype=np.uint8).tobytes())
    return [
        MarkerArray(markers=[Marker(header=header(), action=Marker.DELETEALL), m]),
        PoseArray(header=header('a'), poses=[Pose(), Pose()]),
        JointState(header=header('ab'), name=['q1', 'theta'], position=[0.5, -1.0],
                   velocity=[2.0, 3.0]),
        Float64MultiArray(data=[1.0, 2.0, 3.5]),
        Float64MultiArray(),
        DiagnosticArray(header=header(), status=[DiagnosticStatus(
            level=DiagnosticStatus.WARN, name='kc', message='m',
            values=[KeyValue(key='k', value='v')])]),
        cloud,
    ]


@pytest.mark.parametrize('msg', messages(), ids=lambda m: type(m).__name__)
def test_rclpy_reads_it_back(msg):
    data = serialize(msg)
    assert len(data) == len(serialize_message(msg))
    assert deserialize_message(data, type(msg)) == msg


SCRIPT = '''
import hashlib, importlib.util
spec = importlib.util.spec_from_file_location('cases', {path!r})
cases = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cases)
messages = cases.messages
from kc_ros.io.cdr_message import serialize
from rclpy.serialization import serialize_message
ours = b''.join(serialize(m) for m in messages())
theirs = b''.join(serialize_message(m) for m in messages())
print(hashlib.sha256(ours).hexdigest(), hashlib.sha256(theirs).hexdigest())
'''


def test_same_bytes_in_every_process():
    """The same messages in two processes: the same bytes (rclpy's own padding varies)."""
    runs = [subprocess.run([sys.executable, '-c', SCRIPT.format(path=__file__)], check=True,
                           capture_output=True, text=True).stdout.split() for _ in range(2)]
    assert runs[0][0] == runs[1][0]
