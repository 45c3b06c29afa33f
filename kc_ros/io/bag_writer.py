"""
Write ROS 2 MCAP bags the way rosbag2 (Jazzy, storage ``mcap``) writes them.

Profile ``ros2``; per type a schema with encoding ``ros2msg`` holding rosbag2's full
definition text (`kc_ros.io.bag_types.message_definition`); per topic a channel with
encoding ``cdr`` and the ``offered_qos_profiles`` YAML ``ros2 bag play`` reads
(`kc_ros.io.qos.qos_yaml`); zstd chunks; on close, the ``rosbag2`` metadata record
(`kc_ros.io.bag_metadata`: rosbag2's bag metadata YAML, ``ros_distro`` included). CDR
comes from ``rclpy.serialization``, the container from the ``mcap`` package, or with
``bulk=True`` from `kc_ros.io.mcap_bulk.ChunkWriter` (the same bytes, and `write_block`
for many messages at once).
"""

import json
from pathlib import Path

from mcap import __version__ as _mcap_version
from mcap.writer import CompressionType, Writer
import numpy as np
from rclpy.serialization import serialize_message

from kc_ros.core.atomic import AtomicFile
from kc_ros.core.errors import BagError
from kc_ros.io.bag_metadata import METADATA_KEY, METADATA_NAME, rosbag2_metadata
from kc_ros.io.bag_types import ChannelInfo, interface_file, message_definition, type_name
from kc_ros.io.mcap_bulk import ChunkWriter
from kc_ros.io.qos import qos_yaml


class BagWriter:
    """
    Write a ROS 2 MCAP bag to a hidden temporary file beside ``path``, renamed on close.

    The temporary is a `kc_ros.core.atomic.AtomicFile` (random name, ``fsync`` then
    ``os.replace``; a symlink at ``path`` is replaced, not written through). As a
    context manager, an exception inside the ``with`` removes the temporary file and
    leaves ``path`` untouched; so does a failing write or `close` (a full disk: a
    ``BagError``). An existing ``path`` (or a symlink there) is refused unless ``force``.
    ``compression``: 'zstd' (rosbag2's default), 'lz4' or 'none'; ``chunk_size`` in
    bytes (rosbag2's default 768 KiB). ``bulk``: write with `kc_ros.io.mcap_bulk.ChunkWriter`
    (the file the ``mcap`` writer gives for the same messages), which adds `write_block`.

    """

    def __init__(self, path, *, force=False, compression='zstd', chunk_size=768 * 1024,
                 bulk=False):
        kinds = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                 'none': CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
        self.path = Path(path)
        self._open = False
        try:
            self._out = AtomicFile(self.path, 'wb', overwrite=force)
        except OSError as exc:
            raise self._error(exc) from exc
        self._file = self._out.file
        try:
            if bulk:
                self._writer = ChunkWriter(self._file, chunk_size=chunk_size,
                                           compression='' if compression == 'none'
                                           else compression)
            else:
                self._writer = Writer(self._file, chunk_size=chunk_size,
                                      compression=kinds[compression])
            self._writer.start(profile='ros2',
                               library=f'kc_ros bagio; mcap-python {_mcap_version}')
        except BaseException as exc:
            self._out.abort()
            if isinstance(exc, OSError):
                raise self._error(exc) from exc
            raise
        self._schemas = {}   # (name, encoding, data) -> schema id
        self._channels = {}  # topic -> [channel id, type name, next sequence number]
        self._infos = {}     # topic -> ChannelInfo, for the rosbag2 metadata
        self._times = None   # [first, last] log time written (ns)
        self._open = True

    def _error(self, exc):
        if isinstance(exc, FileExistsError):
            return BagError(f'{self.path}: file exists (use force to overwrite it)')
        return BagError(f'{self.path}: cannot write: {exc.strerror or exc}')

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False

    def add_topic(self, topic, msg_type, qos='reliable', depth=10, *, definition=None,
                  encoding='ros2msg', metadata=None):
        """
        Register a topic of a message type (again with the same type: no-op).

        ``msg_type`` as ``sensor_msgs/msg/PointCloud2`` or the class; ``qos`` and
        ``depth`` as in ``qos_yaml``. ``definition`` (with schema ``encoding``)
        replaces the text built from the installed ``.msg`` files; ``metadata``
        adds channel metadata.

        """
        name = type_name(msg_type)
        if definition is None:
            try:
                definition = message_definition(name)
            except LookupError as exc:
                raise BagError(f'{self.path}: topic {topic}: {exc}') from exc
        meta = {'offered_qos_profiles': qos_yaml(qos, depth)}
        hash_file = interface_file(name, '.json')
        if hash_file is not None:  # rosbag2 Jazzy also stores the RIHS01 type hash
            for entry in json.loads(hash_file.read_text()).get('type_hashes', []):
                if entry.get('type_name') == name:
                    meta['topic_type_hash'] = entry['hash_string']
        meta.update(metadata or {})
        if isinstance(definition, str):
            definition = definition.encode()
        self.add_channel(topic, ChannelInfo(name, encoding, definition, 'cdr', meta))

    def add_channel(self, topic, info):
        """Register a topic from a ``ChannelInfo`` (``BagReader.channel_info``), unchanged."""
        self._check_open()
        if topic in self._channels:
            if self._channels[topic][1] != info.schema_name:
                raise BagError(f'{self.path}: topic {topic} already has type '
                               f'{self._channels[topic][1]}, not {info.schema_name}')
            return
        key = (info.schema_name, info.schema_encoding, bytes(info.schema_data))
        if key not in self._schemas:
            self._schemas[key] = self._writer.register_schema(*key)
        channel_id = self._writer.register_channel(
            topic, info.message_encoding, self._schemas[key], dict(info.metadata))
        self._channels[topic] = [channel_id, info.schema_name, 0]
        self._infos[topic] = info

    def write(self, topic, msg, log_time_ns, publish_time_ns=None):
        """Serialize ``msg`` to CDR and write it; times in integer ns (publish = log if None)."""
        wanted, got = self._entry(topic)[1], type_name(type(msg))
        if got != wanted:
            raise BagError(f'{self.path}: topic {topic} has type {wanted}, not {got}')
        self.write_serialized(topic, serialize_message(msg), log_time_ns, publish_time_ns)

    def write_serialized(self, topic, data, log_time_ns, publish_time_ns=None):
        """Write serialized message bytes (e.g. copied from another bag) unchanged."""
        entry = self._entry(topic)
        log_time = int(log_time_ns)
        publish_time = log_time if publish_time_ns is None else int(publish_time_ns)
        if log_time < 0 or publish_time < 0:
            raise ValueError(f'times must be non-negative ns, got {log_time}, {publish_time}')
        try:
            self._writer.add_message(entry[0], log_time, bytes(data), publish_time, entry[2])
        except OSError as exc:   # a chunk written out: e.g. the disk is full
            self.abort()
            raise self._error(exc) from exc
        entry[2] += 1
        times = self._times
        if times is None:
            self._times = [log_time, log_time]
        else:
            times[0], times[1] = min(times[0], log_time), max(times[1], log_time)

    def has_topic(self, topic):
        """Whether ``topic`` was added."""
        return topic in self._channels

    def channel_id(self, topic):
        """The channel id of a topic added (for the `MessageBlock` of `write_block`)."""
        return self._entry(topic)[0]

    def write_block(self, block):
        """
        Write a `kc_ros.io.mcap_bulk.MessageBlock` (channel ids of `channel_id`; serialized
        bytes, each with a record head's room before it) in its order (``bulk`` only).
        """
        self._check_open()
        if not isinstance(self._writer, ChunkWriter):
            raise BagError(f'{self.path}: write_block needs a bag writer made with bulk=True')
        if not len(block):
            return
        if block.log.min() < 0 or block.publish.min() < 0:
            raise ValueError('times must be non-negative ns')
        try:
            self._writer.add_block(block)
        except OSError as exc:
            self.abort()
            raise self._error(exc) from exc
        by_id = {entry[0]: entry for entry in self._channels.values()}
        ids, counts = np.unique(block.channel, return_counts=True)
        for ch, n in zip(ids.tolist(), counts.tolist()):
            by_id[ch][2] += n
        lo, hi = int(block.log.min()), int(block.log.max())
        times = self._times
        self._times = [lo, hi] if times is None else [min(times[0], lo), max(times[1], hi)]

    def _entry(self, topic):
        self._check_open()
        if topic not in self._channels:
            raise BagError(f'{self.path}: topic {topic} was not added before writing')
        return self._channels[topic]

    def _check_open(self):
        if not self._open:
            raise BagError(f'{self.path}: the bag writer is closed')

    def close(self):
        """Write the rosbag2 metadata, finish the file (summary, footer), rename it."""
        if not self._open:
            return
        self._open = False
        try:
            topics = [(t, self._infos[t], entry[2]) for t, entry in self._channels.items()]
            self._writer.add_metadata(METADATA_NAME, {METADATA_KEY: rosbag2_metadata(
                self.path.name, topics, self._times)})
            self._writer.finish()
            self._out.commit()   # flush, fsync, rename; removes the temporary if it fails
        except BaseException as exc:
            self._out.abort()
            if isinstance(exc, OSError):
                raise self._error(exc) from exc
            raise

    def abort(self):
        """Discard the bag: close and remove the temporary file; ``path`` is not touched."""
        self._open = False
        if isinstance(getattr(self, '_writer', None), ChunkWriter):
            self._writer.close()    # its thread stops writing first
        self._out.abort()
