"""
ROS 2 MCAP bags, written the way rosbag2 (Jazzy, storage ``mcap``) writes them.

Profile ``ros2``; per type a schema with encoding ``ros2msg`` holding rosbag2's
full definition text; per topic a channel with encoding ``cdr`` and the
``offered_qos_profiles`` YAML ``ros2 bag play`` reads; zstd chunks. CDR comes
from ``rclpy.serialization``, the container from the ``mcap`` package.
"""

import importlib
import json
import os
from pathlib import Path
import re
import struct
import sys
from typing import NamedTuple

from mcap import __version__ as _mcap_version
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Header, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from rclpy.serialization import deserialize_message, serialize_message
import yaml

from kc_ros.core.errors import BagError

try:
    import zstandard
except ImportError:  # pragma: no cover - mcap then cannot read zstd chunks either
    zstandard = None

_MAGIC = b'\x89MCAP0\r\n'
# rosbag2's dependency scan of .msg text (rosbag2_cpp local_message_definition_source.cpp)
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVES = frozenset('bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 '
                        'int64 uint64 string wstring'.split())
# RMW_DURATION_INFINITE: what the graph reports for an unset deadline, lifespan, lease
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}
_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')
# integer policies of bags before metadata version 9 (Humble)
_OLD_ENUMS = {'history': ('system_default', 'keep_last', 'keep_all'),
              'reliability': ('system_default', 'reliable', 'best_effort'),
              'durability': ('system_default', 'transient_local', 'volatile')}
# what mcap and its decompressors raise on a damaged file
_CORRUPT = (McapError, struct.error, ValueError, KeyError, EOFError, OSError, MemoryError)
if zstandard is not None:
    _CORRUPT += (zstandard.ZstdError,)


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


def message_class(msg_type):
    """Python class of a message type name; ``ImportError`` if it is not installed."""
    pkg, namespace, name = type_name(msg_type).split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.{namespace}'), name)
    except AttributeError:
        raise ImportError(f'package {pkg} has no message {name}') from None


def _interface_file(msg_type, suffix):
    """``share/<pkg>/msg/<Type><suffix>`` from the ament index, else under sys.prefix."""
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
        path = _interface_file(name, '.msg')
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


def qos_yaml(qos='reliable', depth=10):
    """
    ``offered_qos_profiles`` YAML of one publisher, in the layout of rosbag2 Jazzy.

    ``qos`` is ``'reliable'`` or ``'best_effort'`` (volatile, keep_last ``depth``),
    or a profile (dict, or an ``rclpy.qos.QoSProfile``) with any of its keys;
    durations as ``{'sec', 'nsec'}`` (or rclpy Durations), unset = infinite.

    """
    if isinstance(qos, str):
        if qos not in ('reliable', 'best_effort'):
            raise ValueError(f"qos must be 'reliable', 'best_effort' or a profile, got {qos!r}")
        qos = {'reliability': qos}
    values = {'history': 'keep_last', 'depth': depth, 'reliability': 'reliable',
              'durability': 'volatile', 'deadline': None, 'lifespan': None,
              'liveliness': 'automatic', 'liveliness_lease_duration': None,
              'avoid_ros_namespace_conventions': False}
    for key in values:
        value = qos.get(key) if isinstance(qos, dict) else getattr(qos, key, None)
        values[key] = values[key] if value is None else value
    lines = []
    for key, value in values.items():
        if key in _DURATIONS:
            ns = getattr(value, 'nanoseconds', None)
            if ns is not None:  # rclpy Duration; 0 means unset
                value = dict(zip(('sec', 'nsec'), divmod(ns, 10**9))) if ns > 0 else None
            value = value or _INFINITE
            lines += [f'{key}:', f"  sec: {int(value['sec'])}", f"  nsec: {int(value['nsec'])}"]
        elif key == 'depth':
            lines.append(f'depth: {int(value)}')
        elif key == 'avoid_ros_namespace_conventions':
            lines.append(f'{key}: {str(bool(value)).lower()}')
        else:  # enum name of rclpy policies, e.g. ReliabilityPolicy.BEST_EFFORT
            lines.append(f"{key}: {str(getattr(value, 'name', value)).lower()}")
    return '- ' + '\n  '.join(lines)


def qos_profiles_from_metadata(metadata):
    """List of profile dicts from channel metadata (dict) or ``offered_qos_profiles`` text."""
    text = metadata.get('offered_qos_profiles', '') if isinstance(metadata, dict) else metadata
    profiles = yaml.safe_load(text) if text else []
    if not isinstance(profiles, list) or not all(isinstance(p, dict) for p in profiles):
        raise ValueError('offered_qos_profiles is not a list of QoS profiles')
    for profile in profiles:
        for key, names in _OLD_ENUMS.items():
            if isinstance(profile.get(key), int):
                profile[key] = names[profile[key]] if profile[key] < 3 else 'unknown'
    return profiles


def qos_profile_from_metadata(metadata):
    """
    The QoS to replay a topic with, as a plain dict for an rclpy ``QoSProfile``.

    As ``ros2 bag play``: the recorded offer if all publishers agree on
    reliability and durability, else reliable and volatile; depth 10 unless the
    offer is keep_last with a positive depth. Keys: ``reliability``
    ('reliable' | 'best_effort'), ``durability`` ('volatile' | 'transient_local'),
    ``history`` ('keep_last' | 'keep_all'), ``depth``.

    """
    profile = {'reliability': 'reliable', 'durability': 'volatile', 'history': 'keep_last',
               'depth': 10}
    offers = qos_profiles_from_metadata(metadata)
    if not offers:
        return profile
    for key, allowed in (('reliability', ('reliable', 'best_effort')),
                         ('durability', ('volatile', 'transient_local'))):
        found = {p.get(key) for p in offers}
        if len(found) == 1 and found <= set(allowed):
            profile[key] = found.pop()
    history, depth = offers[0].get('history'), offers[0].get('depth')
    if history == 'keep_all':
        profile['history'] = 'keep_all'
    elif history == 'keep_last' and isinstance(depth, int) and depth > 0:
        profile['depth'] = depth
    return profile


class BagWriter:
    """
    Write a ROS 2 MCAP bag to a hidden temporary file beside ``path``, renamed on close.

    As a context manager, an exception inside the ``with`` removes the temporary
    file and leaves ``path`` untouched. An existing ``path`` is refused unless
    ``force``. ``compression``: 'zstd' (rosbag2's default), 'lz4' or 'none';
    ``chunk_size`` in bytes (rosbag2's default 768 KiB).

    """

    def __init__(self, path, *, force=False, compression='zstd', chunk_size=768 * 1024):
        kinds = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                 'none': CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
        self.path, self._force = Path(path), force
        self._check_target()
        self._tmp = self.path.with_name(f'.{self.path.name}.{os.getpid()}.partial')
        try:
            self._file = open(self._tmp, 'wb')
        except OSError as exc:
            raise BagError(f'{self.path}: cannot write: {exc.strerror or exc}') from exc
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=kinds[compression])
        self._writer.start(profile='ros2', library=f'kc_ros bagio; mcap-python {_mcap_version}')
        self._schemas = {}   # (name, encoding, data) -> schema id
        self._channels = {}  # topic -> [channel id, type name, next sequence number]
        self._open = True

    def _check_target(self):
        if self.path.exists() and not self._force:
            raise BagError(f'{self.path}: file exists (use force to overwrite it)')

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
        hash_file = _interface_file(name, '.json')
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
        self._writer.add_message(entry[0], log_time, bytes(data), publish_time, entry[2])
        entry[2] += 1

    def _entry(self, topic):
        self._check_open()
        if topic not in self._channels:
            raise BagError(f'{self.path}: topic {topic} was not added before writing')
        return self._channels[topic]

    def _check_open(self):
        if not self._open:
            raise BagError(f'{self.path}: the bag writer is closed')

    def close(self):
        """Finish the file (summary, footer) and rename it onto ``path``."""
        if not self._open:
            return
        try:
            self._writer.finish()
            self._file.close()
            self._open = False
            self._check_target()
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise

    def abort(self):
        """Discard the bag: close and remove the temporary file; ``path`` is not touched."""
        self._open = False
        self._file.close()
        self._tmp.unlink(missing_ok=True)


class BagReader:
    """
    Read a ROS 2 MCAP bag, streaming.

    A complete file is read through its summary: messages in log-time order, a
    chunk at a time. A file without summary (a recording cut off, a file cut
    short) is read linearly, in file order, up to the break: ``summary()`` has
    ``complete`` False and the ``error``; ``messages()`` yields every message
    before the break, then raises ``BagError``.

    """

    def __init__(self, path):
        self.path, self._classes, self.error, self._header = Path(path), {}, None, None
        summary = None
        try:
            with open(self.path, 'rb') as f:
                if f.read(8) != _MAGIC:
                    raise BagError(f'{self.path}: not an MCAP file')
                f.seek(-8, os.SEEK_END)
                if f.read(8) == _MAGIC:  # else cut short: no footer, no summary
                    f.seek(0)
                    reader = SeekingReader(f, validate_crcs=True)
                    self._header, summary = reader.get_header(), reader.get_summary()
        except OSError as exc:
            raise BagError(f'{self.path}: cannot read: {exc.strerror or exc}') from exc
        except _CORRUPT as exc:
            raise BagError(f'{self.path}: corrupt MCAP header or summary: {exc}') from exc
        self._indexed = summary is not None and summary.statistics is not None
        if self._indexed:
            stats = summary.statistics
            self._schemas, self._channels = summary.schemas, summary.channels
            self._counts = dict(stats.channel_message_counts)
            self._times = (stats.message_start_time, stats.message_end_time)
            return
        self._schemas, self._channels, self._counts, times = {}, {}, {}, []
        with open(self.path, 'rb') as f:
            try:
                for record in self._guarded(StreamReader(f, validate_crcs=True).records, f):
                    if isinstance(record, Header):
                        self._header = record
                    elif isinstance(record, (Schema, Channel)):
                        (self._schemas if isinstance(record, Schema) else
                         self._channels)[record.id] = record
                    elif isinstance(record, Message):
                        self._counts[record.channel_id] = self._counts.get(
                            record.channel_id, 0) + 1
                        t = record.log_time
                        times = [min(times[0], t), max(times[1], t)] if times else [t, t]
            except BagError as exc:
                self.error = str(exc)  # reported by summary(), raised again by messages()
        self._times = tuple(times) or (0, 0)

    def _guarded(self, items, f):
        """Pass ``items`` through; a damaged file raises ``BagError`` naming where it broke."""
        n = 0
        while True:
            offset = f.tell()
            try:
                item = next(items)
            except StopIteration:
                return
            except _CORRUPT as exc:
                raise BagError(f'{self.path}: truncated or corrupt near byte {offset}, after '
                               f'{n} messages ({exc or type(exc).__name__})') from exc
            n += isinstance(item, (Message, tuple))
            yield item

    def _channel(self, topic):
        for channel in self._channels.values():
            if channel.topic == topic:
                return channel
        raise BagError(f'{self.path}: no topic {topic}; it has {sorted(self.topics())}')

    def topics(self):
        """Dict topic -> ``TopicInfo(msg_type, message_count, qos_profiles)``."""
        out = {}
        for channel_id, channel in self._channels.items():
            try:
                profiles = qos_profiles_from_metadata(channel.metadata)
            except (ValueError, yaml.YAMLError) as exc:
                raise BagError(f'{self.path}: topic {channel.topic}: bad '
                               f'offered_qos_profiles ({exc})') from exc
            schema = self._schemas.get(channel.schema_id)
            count = self._counts.get(channel_id, 0)
            if channel.topic in out:  # several channels of one topic: add up
                count += out[channel.topic].message_count
            out[channel.topic] = TopicInfo(schema.name if schema else '', count, profiles)
        return out

    def channel_info(self, topic):
        """``ChannelInfo`` of a topic, for ``BagWriter.add_channel``."""
        channel = self._channel(topic)
        schema = self._schemas.get(channel.schema_id) or Schema(0, b'', '', '')
        return ChannelInfo(schema.name, schema.encoding, schema.data, channel.message_encoding,
                           dict(channel.metadata))

    def summary(self):
        """
        Dict of ``start_ns``, ``end_ns`` (log times), ``message_count``, ``topic_counts``.

        Also the header's ``profile`` and ``library``, ``indexed`` (read through
        the summary section), ``complete`` (False if the file breaks off) and
        ``error`` (where it breaks, or None).

        """
        counts = {topic: info.message_count for topic, info in self.topics().items()}
        header = self._header
        return {'start_ns': self._times[0], 'end_ns': self._times[1],
                'message_count': sum(counts.values()), 'topic_counts': counts,
                'profile': header.profile if header else '',
                'library': header.library if header else '', 'indexed': self._indexed,
                'complete': self.error is None, 'error': self.error}

    def messages(self, topics=None, decode=True):
        """
        Iterate ``(topic, message, log_time_ns, publish_time_ns)``.

        ``topics``: a name or names to read (default all). ``decode``: message
        objects (default) or the CDR bytes. ``BagError`` names the file and where
        it breaks if it is truncated or corrupt, or the message that cannot be
        decoded.

        """
        wanted = None if topics is None else {topics} if isinstance(topics, str) else set(topics)
        with open(self.path, 'rb') as f:
            if self._indexed:
                items = SeekingReader(f, validate_crcs=True).iter_messages(topics=wanted)
            else:
                items = ((None, self._channels[r.channel_id], r)
                         for r in StreamReader(f, validate_crcs=True).records
                         if isinstance(r, Message) and r.channel_id in self._channels
                         and (wanted is None or self._channels[r.channel_id].topic in wanted))
            for index, (_, channel, message) in enumerate(self._guarded(items, f)):
                data = self._decode(channel, message.data, index) if decode else message.data
                yield channel.topic, data, message.log_time, message.publish_time

    def decode(self, topic, data):
        """Deserialize CDR bytes of ``topic`` (e.g. from ``messages(decode=False)``)."""
        return self._decode(self._channel(topic), data, None)

    def _decode(self, channel, data, index):
        where = f'{self.path}: topic {channel.topic}'
        cls = self._classes.get(channel.id)
        if cls is None:
            schema = self._schemas.get(channel.schema_id)
            if channel.message_encoding != 'cdr' or schema is None:
                raise BagError(f'{where}: cannot decode message encoding '
                               f'{channel.message_encoding!r}; use decode=False')
            try:
                cls = self._classes[channel.id] = message_class(schema.name)
            except (ImportError, ValueError) as exc:
                raise BagError(f'{where}: type {schema.name} is not installed ({exc}); '
                               'use decode=False') from exc
        try:
            return deserialize_message(data, cls)
        except Exception as exc:  # rclpy raises assorted types on bad CDR
            at = '' if index is None else f' message {index}'
            raise BagError(f'{where}: cannot deserialize{at}: {exc}') from exc
