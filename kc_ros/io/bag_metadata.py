"""
The ``rosbag2`` metadata record of a ROS 2 MCAP bag, as rosbag2 Jazzy writes it.

rosbag2_storage_mcap (Jazzy) writes an MCAP Metadata record named ``rosbag2`` whose
one key, ``serialized_metadata``, holds the YAML of ``rosbag2_storage::BagMetadata``
(version 9: what ``metadata.yaml`` holds under ``rosbag2_bagfile_information``),
``ros_distro`` included; ``ros2 bag info`` and ``play`` read it back. rosbag2 writes it
when the bag is opened and again when it is closed (the last one counts); a bag here
is complete only once closed, so it gets the closing one alone. The layout follows
yaml-cpp's output (indented sequences, ``""`` and ``~``).
"""

import copy
import functools
import os

import yaml

from kc_ros.io.qos import qos_profiles_from_metadata, qos_yaml

METADATA_NAME = 'rosbag2'
METADATA_KEY = 'serialized_metadata'
VERSION = 9              # rosbag2_storage::BagMetadata of Jazzy
DEFAULT_DISTRO = 'jazzy'  # the layout written, when ROS_DISTRO is not set
NO_MESSAGE_NS = 2**63 - 1   # rosbag2's starting time of a bag without messages
# rmw liveliness policies of metadata before version 9 (integers)
_LIVELINESS = ('system_default', 'automatic', 'manual_by_node', 'manual_by_topic')


class _Dumper(yaml.SafeDumper):
    """yaml-cpp's block layout: sequences indented under their key."""

    def increase_indent(self, flow=False, indentless=False):
        return super().increase_indent(flow, False)

    def ignore_aliases(self, data):
        return True


def _str(dumper, value):
    return dumper.represent_scalar('tag:yaml.org,2002:str', value, style='"' if not value
                                   else None)


_Dumper.add_representer(str, _str)
_Dumper.add_representer(type(None),
                        lambda dumper, _: dumper.represent_scalar('tag:yaml.org,2002:null', '~'))


def _profiles(metadata):
    """The channel's offered QoS profiles as version 9 lists them (every key, names)."""
    text = metadata.get('offered_qos_profiles', '')
    return copy.deepcopy(_profiles_of(text if isinstance(text, str) else ''))


@functools.lru_cache(maxsize=64)
def _profiles_of(text):
    """`_profiles` of an ``offered_qos_profiles`` text (topics of a bag share a few)."""
    try:
        offers = qos_profiles_from_metadata(text)
    except (ValueError, yaml.YAMLError):   # unreadable: rosbag2 lists none then
        return []
    out = []
    for offer in offers:
        liveliness = offer.get('liveliness')
        if isinstance(liveliness, int):
            offer['liveliness'] = (_LIVELINESS[liveliness] if 0 <= liveliness < 4
                                   else 'unknown')
        out.extend(yaml.safe_load(qos_yaml(offer, int(offer.get('depth') or 0))))
    return out


def rosbag2_metadata(file_name, topics, times, distro=None):
    """
    The ``serialized_metadata`` YAML text of a bag.

    Parameters
    ----------
    file_name : str
        The bag file's name (rosbag2's ``relative_file_paths``: no folder).
    topics : sequence of (str, ChannelInfo, int)
        Each topic's name, channel (``kc_ros.io.bag_types.ChannelInfo``) and message count.
    times : (int, int) or None
        First and last log time (ns); None for a bag without messages.
    distro : str, optional
        ``ros_distro``; default the ``ROS_DISTRO`` variable, else ``'jazzy'``.

    """
    start, end = times if times is not None else (NO_MESSAGE_NS, NO_MESSAGE_NS)
    duration = {'nanoseconds': end - start}
    count = sum(n for _, _, n in topics)
    data = {
        'version': VERSION,
        'storage_identifier': 'mcap',
        'duration': duration,
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [
            {'topic_metadata': {
                'name': name, 'type': info.schema_name,
                'serialization_format': info.message_encoding,
                'offered_qos_profiles': _profiles(info.metadata),
                'type_description_hash': str(info.metadata.get('topic_type_hash', ''))},
             'message_count': n}
            for name, info, n in topics],
        'compression_format': '',   # rosbag2's own file or message compression: none
        'compression_mode': '',
        'relative_file_paths': [file_name],
        'files': [{'path': file_name, 'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': dict(duration), 'message_count': count}],
        'custom_data': None,
        'ros_distro': distro or os.environ.get('ROS_DISTRO') or DEFAULT_DISTRO,
    }
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=False,
                     allow_unicode=True, width=10**6)
