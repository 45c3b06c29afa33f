"""
ROS 2 MCAP bags, written the way rosbag2 (Jazzy, storage ``mcap``) writes them.

Profile ``ros2``; per type a schema with encoding ``ros2msg`` holding rosbag2's
full definition text; per topic a channel with encoding ``cdr`` and the
``offered_qos_profiles`` YAML ``ros2 bag play`` reads; messages in chunks of about
768 KiB (uncompressed), each zstd-compressed, as rosbag2 writes them by default
(`BagWriter` takes ``compression='lz4'`` or ``'none'`` too; every writer of kc_ros keeps
the default). CDR comes from ``rclpy.serialization``, the container from the ``mcap``
package.

This module gathers the names of the modules that implement it:

* `kc_ros.io.bag_writer`: `BagWriter`;
* `kc_ros.io.bag_reader`: `BagReader`;
* `kc_ros.io.bag_types`: type names, message classes and definitions (`type_name`,
  `message_class`, `message_definition`), `TopicInfo` and `ChannelInfo`;
* `kc_ros.io.qos`: the QoS metadata (`qos_yaml`, `qos_profiles_from_metadata`,
  `qos_profile_from_metadata`);
* in bulk, for ``kc_bag process``: `kc_ros.io.bulk_read` (an indexed bag's messages as
  blocks of arrays), `kc_ros.io.mcap_bulk` (`ChunkWriter`, the file of the ``mcap``
  writer from such blocks; ``BagWriter(..., bulk=True)``), `kc_ros.io.cdr_bulk` (clouds
  decoded and outputs encoded many at once) and `kc_ros.io.cdr_diagnostics`.
"""

from kc_ros.io.bag_reader import BagReader
from kc_ros.io.bag_types import ChannelInfo, message_class, message_definition, TopicInfo
from kc_ros.io.bag_types import type_name
from kc_ros.io.bag_writer import BagWriter
from kc_ros.io.qos import qos_profile_from_metadata, qos_profiles_from_metadata, qos_yaml

__all__ = ['BagReader', 'BagWriter', 'ChannelInfo', 'TopicInfo', 'message_class',
           'message_definition', 'qos_profile_from_metadata', 'qos_profiles_from_metadata',
           'qos_yaml', 'type_name']
