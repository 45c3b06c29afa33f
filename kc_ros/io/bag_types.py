"""
ROS message types in a bag: type names, message classes and definitions, topic records.

A bag names each type ``pkg/msg/Type`` and stores, as its schema, the type's full
``ros2msg`` definition text, built from the installed ``.msg`` files as rosbag2 builds
it. Message classes are looked up in an allow-list (`MESSAGE_TYPES`): a type name read
from a file or a graph never chooses which module is imported. `TopicInfo` and
`ChannelInfo` are what a bag tells of a topic and of a channel.
"""

import importlib
from pathlib import Path
import re
import sys
from typing import NamedTuple

# rosbag2's dependency scan of .msg text (rosbag2_cpp local_message_definition_source.cpp)
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVES = frozenset('bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 '
                        'int64 uint64 string wstring'.split())


# The message types the tools read and write; `message_class` imports no other module.
MESSAGE_TYPES = (
    'sensor_msgs/msg/PointCloud2',            # markers in, consistent points out
    'sensor_msgs/msg/PointField',
    'sensor_msgs/msg/JointState',             # joint_states
    'trajectory_msgs/msg/JointTrajectory',    # consistent/coordinates, truth/coordinates
    'trajectory_msgs/msg/JointTrajectoryPoint',
    'diagnostic_msgs/msg/DiagnosticArray',    # /diagnostics
    'diagnostic_msgs/msg/DiagnosticStatus', 'diagnostic_msgs/msg/KeyValue',
    'rosgraph_msgs/msg/Clock',
    'std_msgs/msg/Header',
    'std_msgs/msg/Float32MultiArray', 'std_msgs/msg/Float64MultiArray',
    'std_msgs/msg/Int32MultiArray', 'std_msgs/msg/Int64MultiArray',
    'std_msgs/msg/UInt8MultiArray', 'std_msgs/msg/UInt32MultiArray',
    'visualization_msgs/msg/MarkerArray',     # consistent/skeleton
    'visualization_msgs/msg/Marker', 'geometry_msgs/msg/Point',
    'geometry_msgs/msg/PoseArray',            # consistent/poses
    'geometry_msgs/msg/Pose', 'std_msgs/msg/ColorRGBA',
    'std_msgs/msg/MultiArrayLayout', 'std_msgs/msg/MultiArrayDimension',
    'mocap4r2_msgs/msg/Markers',              # optional: may not be installed
)
_ALLOWED = {t: (t.rsplit('/', 1)[0].replace('/', '.'), t.rsplit('/', 1)[1])
            for t in MESSAGE_TYPES}


class TopicInfo(NamedTuple):
    """A topic of a bag: ROS type name, number of messages, offered QoS profiles (dicts)."""

    msg_type: str
    message_count: int
    qos_profiles: list


class ChannelInfo(NamedTuple):
    """What a channel declares; enough to copy a topic into another bag unchanged."""

    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    metadata: dict


def type_name(msg_type):
    """Full type name ``pkg/msg/Type`` from ``pkg/Type``, ``pkg/msg/Type`` or a message class."""
    if not isinstance(msg_type, str):
        pkg, namespace = msg_type.__module__.split('.')[:2]
        return f'{pkg}/{namespace}/{msg_type.__name__}'
    parts = msg_type.split('/')
    if len(parts) == 2:
        parts.insert(1, 'msg')
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'not a ROS message type name: {msg_type!r}')
    return '/'.join(parts)


class TypeNotAllowed(ValueError):
    """A message type name that is not in `MESSAGE_TYPES`: its module is never imported."""


def message_class(msg_type):
    """
    Python class of a message type name of `MESSAGE_TYPES`.

    The name (from a bag's schema, a graph's topic type) only selects an entry of the
    allow-list; the module imported is the entry's, never one the name spells.
    ``TypeNotAllowed`` (a ``ValueError``) for any other name, ``ImportError`` if an
    allowed type is not installed (``mocap4r2_msgs`` is optional).

    """
    name = type_name(msg_type)
    entry = _ALLOWED.get(name)
    if entry is None:
        raise TypeNotAllowed(f'type {name} is not one kc_ros reads or writes (the '
                             'allow-list kc_ros.io.bag_types.MESSAGE_TYPES)')
    module, cls = entry
    try:
        return getattr(importlib.import_module(module), cls)
    except AttributeError:
        raise ImportError(f'{module} has no message {cls}') from None


def interface_file(msg_type, suffix):
    """
    Path of an installed interface file, ``share/<pkg>/msg/<Type><suffix>``, or None.

    Looked up in the ament index, else under ``sys.prefix``; ``suffix`` is e.g. ``'.msg'``
    or ``'.json'`` (rosbag2 Jazzy's type hashes).

    """
    pkg, namespace, name = type_name(msg_type).split('/')
    roots = [Path(sys.prefix) / 'share' / pkg]
    try:
        from ament_index_python.packages import get_package_share_directory
        roots.insert(0, Path(get_package_share_directory(pkg)))
    except (ImportError, LookupError, ValueError, OSError):
        pass
    paths = [root / namespace / (name + suffix) for root in roots]
    return next((p for p in paths if p.is_file()), None)


def message_definition(msg_type):
    """
    Full ``ros2msg`` text of a message type, built as rosbag2 builds it.

    The type's ``.msg`` text; then, depth first, for each type it uses (sorted
    per file, each once) a newline, 80 ``=``, ``MSG: pkg/Type`` and its text.
    Raises ``LookupError`` if a ``.msg`` file is not installed.

    """
    seen = set()

    def text_of(name):
        path = interface_file(name, '.msg')
        if path is None:
            raise LookupError(f'no .msg definition installed for {name}')
        text = path.read_bytes().decode()  # verbatim, as rosbag2 reads it
        pkg = type_name(name).split('/')[0]
        deps = {d if '/' in d else f'{pkg}/{d}' for d in _FIELD_TYPE.findall(text)
                if d not in _PRIMITIVES}
        for dep in sorted(deps - seen):
            if dep not in seen:  # a sibling's recursion may have added it meanwhile
                seen.add(dep)
                text += f'\n{"=" * 80}\nMSG: {dep}\n' + text_of(dep)
        return text

    return text_of(msg_type)
