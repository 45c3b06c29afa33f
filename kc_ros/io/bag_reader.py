"""
Read ROS 2 MCAP bags, streaming; a bag cut short is read up to its break.

Messages are decoded from CDR with ``rclpy.serialization`` into the installed message
classes of the allow-list (`kc_ros.io.bag_types.message_class`: a channel of another
schema is refused with a ``BagError`` naming it, and nothing is imported for it); the
container is read with the ``mcap`` package.
"""

import os
from pathlib import Path
import struct

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Header, Message, Schema
from mcap.stream_reader import StreamReader
from rclpy.serialization import deserialize_message
import yaml

from kc_ros.core.errors import BagError
from kc_ros.io.bag_types import ChannelInfo, message_class, TopicInfo, TypeNotAllowed
from kc_ros.io.qos import qos_profiles_from_metadata

try:
    import zstandard
except ImportError:  # pragma: no cover - mcap then cannot read zstd chunks either
    zstandard = None

_MAGIC = b'\x89MCAP0\r\n'
# what mcap and its decompressors raise on a damaged file
_CORRUPT = (McapError, struct.error, ValueError, KeyError, EOFError, OSError, MemoryError)
if zstandard is not None:
    _CORRUPT += (zstandard.ZstdError,)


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
        self.mcap_summary = summary   # the ``mcap`` summary (None: none), for bulk reads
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
            except TypeNotAllowed as exc:
                raise BagError(f'{where}: schema refused: {exc}; not decoded (its bytes: '
                               'decode=False)') from exc
            except (ImportError, ValueError) as exc:
                raise BagError(f'{where}: type {schema.name} is not installed ({exc}); '
                               'use decode=False') from exc
        try:
            return deserialize_message(data, cls)
        except Exception as exc:  # rclpy raises assorted types on bad CDR
            at = '' if index is None else f' message {index}'
            raise BagError(f'{where}: cannot deserialize{at}: {exc}') from exc
