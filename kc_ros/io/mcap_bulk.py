"""
MCAP records written many messages at a time: the file `mcap.writer.Writer` writes.

`ChunkWriter` takes blocks of messages (`MessageBlock`: one byte buffer, and per message
its channel, times and the place of its bytes in the buffer) and builds their Message
records, the chunks and their MessageIndex records with numpy, where the ``mcap``
package's writer spends tens of microseconds of Python per message. Everything else
(header, schemas, channels, chunk records, statistics, summary, footer) is written with
the ``mcap`` package's own record classes, in the same order and with the same rules
(schemas and channels inside the first chunk, a chunk closed by the first message that
takes it past ``chunk_size``, the metadata record where `add_metadata` is called, CRCs of
the chunks and of the summary): given the same messages it writes the same bytes
(``test/io/test_bulk.py`` checks it against the ``mcap`` writer).
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
import struct
import zlib

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)
import numpy as np

try:
    import zstandard
except ImportError:  # pragma: no cover - the mcap writer needs it as well
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover
    lz4_frame = None

MAGIC = b'\x89MCAP0\r\n'
# opcode, record length, channel id, sequence, log time, publish time: 31 bytes
_MESSAGE_HEAD = np.dtype([('op', 'u1'), ('length', '<u8'), ('channel', '<u2'),
                          ('sequence', '<u4'), ('log', '<u8'), ('publish', '<u8')])
HEAD_BYTES = _MESSAGE_HEAD.itemsize
_HEAD_RANGE = np.arange(HEAD_BYTES)
_CHANNEL_SEQUENCE = np.dtype([('channel', '<u2'), ('sequence', '<u4')])
_IDS_RANGE = np.arange(9, 15)    # where they are in a head


@dataclass
class MessageBlock:
    """
    Messages as arrays over one byte buffer.

    Attributes
    ----------
    buf : ndarray of uint8
        The bytes of all the messages (and possibly others between them).
    start, size : ndarray of int64, shape (n,)
        Where each message's serialized bytes are in ``buf``.
    channel : ndarray of int, shape (n,)
        Channel id of each message (the writer's ids).
    log, publish : ndarray of int64, shape (n,)
        Log and publish times, ns.
    heads : bool
        The 31 bytes before each message in ``buf`` are its Message record head already
        (opcode, length, log and publish times right; channel and sequence are written
        anyway), as in a chunk: only channel and sequence are then written.

    """

    buf: np.ndarray
    start: np.ndarray
    size: np.ndarray
    channel: np.ndarray
    log: np.ndarray
    publish: np.ndarray
    heads: bool = False

    def __len__(self):
        return len(self.start)

    def take(self, index):
        """The messages of ``index`` (a slice or an index array), same buffer."""
        return MessageBlock(self.buf, self.start[index], self.size[index],
                            self.channel[index], self.log[index], self.publish[index],
                            self.heads)

    def with_channels(self, table):
        """The same messages with their channel ids mapped through ``table`` (an array)."""
        return MessageBlock(self.buf, self.start, self.size, table[self.channel], self.log,
                            self.publish, self.heads)


def message_records(block, sequence):
    """
    The Message records of ``block`` (sequence numbers given), one uint8 array, and the
    offset of each record in it.

    The block's messages must be records already (``buf`` holds 31 bytes before each
    message's bytes, whatever they are, as in a chunk): records that follow each other in
    ``buf`` are copied as one slice, then every record's head is written.
    """
    n = len(block)
    rec = HEAD_BYTES + block.size
    src = block.start - HEAD_BYTES
    if n and src.min() < 0:
        raise ValueError('a message without room for its record head')
    offsets = np.cumsum(rec) - rec
    cut = np.flatnonzero(src[1:] != src[:-1] + rec[:-1]) + 1
    first = np.concatenate(([0], cut)).tolist()
    last = np.concatenate((cut, [n])) - 1
    ends = (src[last] + rec[last]).tolist()
    view = memoryview(block.buf)
    src = src.tolist()
    out = np.frombuffer(bytearray(b''.join([view[src[i]:e] for i, e in zip(first, ends)])),
                        np.uint8)
    if block.heads:
        ids = np.empty(n, _CHANNEL_SEQUENCE)
        ids['channel'], ids['sequence'] = block.channel, sequence
        out[(offsets[:, None] + _IDS_RANGE).ravel()] = ids.view(np.uint8)
        return out, offsets
    out[(offsets[:, None] + _HEAD_RANGE).ravel()] = message_heads(
        block.size, block.channel, block.log, block.publish, sequence).view(np.uint8)
    return out, offsets


def message_heads(size, channel, log, publish, sequence=0):
    """The Message record heads (31 bytes each) of messages of ``size`` bytes."""
    head = np.empty(len(size), _MESSAGE_HEAD)
    head['op'] = Opcode.MESSAGE
    head['length'] = np.asarray(size) + 22
    head['channel'] = channel
    head['sequence'] = sequence
    head['log'] = log
    head['publish'] = publish
    return head


def records_block(items, channels):
    """
    A `MessageBlock` of ``(topic, bytes, log ns, publish ns)`` (its own buffer, a record
    head's room before each message); ``channels`` maps topic -> channel id.
    """
    datas = [bytes(item[1]) for item in items]
    size = np.array([len(d) for d in datas], np.int64)
    start = np.cumsum(size + HEAD_BYTES) - size
    channel = np.array([channels[i[0]] for i in items], np.int64)
    log = np.array([i[2] for i in items], np.int64)
    publish = np.array([i[3] for i in items], np.int64)
    heads = message_heads(size, channel, log, publish).tobytes()
    buf = np.frombuffer(b''.join(heads[HEAD_BYTES * k:HEAD_BYTES * (k + 1)] + d
                                 for k, d in enumerate(datas)), np.uint8)
    return MessageBlock(buf, start, size, channel, log, publish, True)


class ChunkWriter:
    """
    Write an MCAP file to a binary stream, as `mcap.writer.Writer` does, in blocks.

    Parameters
    ----------
    stream : binary file
    chunk_size : int
        A chunk is closed by the first record that takes it past this many bytes.
    compression : str
        'zstd', 'lz4' or '' (none).
    threaded : bool
        Compress and write the chunks in a thread of their own (`close` ends it).

    """

    def __init__(self, stream, chunk_size=1024 * 1024, compression='zstd', threaded=True):
        if compression == 'zstd' and zstandard is None:
            raise ValueError('zstd compression needs the zstandard package')
        if compression == 'lz4' and lz4_frame is None:
            raise ValueError('lz4 compression needs the lz4 package')
        self._stream, self._chunk_size, self._compression = stream, chunk_size, compression
        self._schemas, self._channels = {}, {}
        self._chunk_indexes, self._metadata_indexes = [], []
        self._counts = {}        # channel id -> messages (first message's order)
        self._sequence = {}      # channel id -> next sequence number
        self._n_messages, self._times = 0, None
        self._n_chunks = self._n_metadata = 0
        # chunks are compressed and written by a thread (zstandard and lz4 release the GIL)
        # while the caller builds the next ones; in order, at most two waiting
        self._pool = ThreadPoolExecutor(1, 'kc_ros-mcap') if threaded else None
        self._jobs = []
        self._open_chunk()

    # -- the mcap.writer.Writer calls --------------------------------------------------
    def start(self, profile='', library=''):
        """Magic and Header record."""
        self._stream.write(MAGIC)
        self._stream.write(self._record(Header(profile, library)))

    def register_schema(self, name, encoding, data):
        """A Schema record (into the open chunk); its id."""
        schema_id = len(self._schemas) + 1
        self._schemas[schema_id] = Schema(id=schema_id, data=data, encoding=encoding,
                                          name=name)
        self._chunk_record(self._record(self._schemas[schema_id]))
        return schema_id

    def register_channel(self, topic, message_encoding, schema_id, metadata=None):
        """A Channel record (into the open chunk); its id."""
        channel_id = len(self._channels) + 1
        self._channels[channel_id] = Channel(id=channel_id, topic=topic,
                                             message_encoding=message_encoding,
                                             schema_id=schema_id, metadata=metadata or {})
        self._sequence[channel_id] = 0
        self._chunk_record(self._record(self._channels[channel_id]))
        return channel_id

    def add_message(self, channel_id, log_time, data, publish_time, sequence=0):
        """One message (`add_block` of one; the sequence number given)."""
        data = np.frombuffer(bytes(HEAD_BYTES) + bytes(data), np.uint8)
        one = np.array
        self._sequence[channel_id] = sequence + 1
        self._add(MessageBlock(data, one([HEAD_BYTES]), one([len(data) - HEAD_BYTES]),
                               one([channel_id]), one([log_time], np.uint64),
                               one([publish_time], np.uint64)), one([sequence]))

    def add_block(self, block):
        """
        Messages of a `MessageBlock`, in its order; each channel's sequence numbers count
        on from the last message written on it (0 for its first).
        """
        if not len(block):
            return
        channel = np.asarray(block.channel)
        sequence = np.empty(len(channel), np.int64)
        for ch in np.unique(channel).tolist():
            mask = channel == ch
            n = int(mask.sum())
            sequence[mask] = self._sequence[ch] + np.arange(n)
            self._sequence[ch] += n
        self._add(block, sequence)

    def add_metadata(self, name, data):
        """A Metadata record, written at once (before the open chunk, as mcap does)."""
        self._drain()
        offset = self._stream.tell()
        record = self._record(Metadata(name=name, metadata=data))
        self._stream.write(record)
        self._n_metadata += 1
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record),
                                                    name=name))

    def finish(self):
        """The last chunk, DataEnd, the summary (schemas, channels, statistics, indexes)."""
        self._close_chunk()
        self._drain()
        self._stream.write(self._record(DataEnd(0)))
        summary_start = self._stream.tell()
        builder, offsets = RecordBuilder(), []
        stats = Statistics(attachment_count=0, channel_count=len(self._channels),
                           channel_message_counts=dict(self._counts),
                           chunk_count=self._n_chunks, message_count=self._n_messages,
                           metadata_count=self._n_metadata,
                           message_start_time=self._times[0] if self._times else 0,
                           message_end_time=self._times[1] if self._times else 0,
                           schema_count=len(self._schemas))
        groups = [(Opcode.SCHEMA, self._schemas.values()),
                  (Opcode.CHANNEL, self._channels.values()), (Opcode.STATISTICS, [stats]),
                  (Opcode.CHUNK_INDEX, self._chunk_indexes), (Opcode.ATTACHMENT_INDEX, []),
                  (Opcode.METADATA_INDEX, self._metadata_indexes)]
        for opcode, records in groups:
            begin = builder.count
            for record in records:
                record.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + begin,
                                         group_length=builder.count - begin))
        offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 20, summary_start, offset_start),
                         zlib.crc32(summary))
        self._stream.write(summary)
        self._stream.write(self._record(Footer(summary_start=summary_start,
                                               summary_offset_start=offset_start,
                                               summary_crc=crc)))
        self._stream.write(MAGIC)
        self.close()

    # -- inside --------------------------------------------------------------------------
    @staticmethod
    def _record(record):
        builder = RecordBuilder()
        record.write(builder)
        return builder.end()

    def _open_chunk(self):
        self._parts, self._count = [], 0
        self._index_parts = []   # (channel, log, offset) arrays of the messages
        self._chunk_times = None

    def _chunk_record(self, data):
        self._parts.append(data)
        self._count += len(data)
        if self._count > self._chunk_size:
            self._close_chunk()

    def _add(self, block, sequence):
        rec = HEAD_BYTES + block.size
        begin = 0
        while begin < len(block):
            filled = self._count + np.cumsum(rec[begin:])
            # the first message that takes the chunk past chunk_size closes it
            end = begin + int(np.searchsorted(filled, self._chunk_size, side='right')) + 1
            end = min(end, len(block))
            part = block.take(slice(begin, end))
            data, offsets = message_records(part, sequence[begin:end])
            self._note(part, offsets + self._count)
            self._parts.append(data)
            self._count += len(data)
            if self._count > self._chunk_size:
                self._close_chunk()
            begin = end

    def _note(self, part, offsets):
        """Statistics and message index entries of the messages just added."""
        log = part.log.astype(np.uint64)
        lo, hi = int(log.min()), int(log.max())
        for times in ('_times', '_chunk_times'):
            now = getattr(self, times)
            setattr(self, times, (lo, hi) if now is None else (min(now[0], lo), max(now[1], hi)))
        self._n_messages += len(part)
        channel = np.asarray(part.channel)
        for ch, count in _by_first(channel):
            self._counts[ch] = self._counts.get(ch, 0) + count
        self._index_parts.append((channel, log, offsets.astype(np.uint64)))

    def _close_chunk(self):
        """Hand the open chunk to the compressing thread (at most two wait), open another."""
        if not self._index_parts:     # no message yet: schemas and channels wait
            return
        data = b''.join(p if isinstance(p, bytes) else p.tobytes() for p in self._parts)
        channel = np.concatenate([p[0] for p in self._index_parts])
        log = np.concatenate([p[1] for p in self._index_parts])
        offset = np.concatenate([p[2] for p in self._index_parts])
        entries = []
        for ch, _ in _by_first(channel):
            mask = channel == ch
            pairs = np.empty((int(mask.sum()), 2), '<u8')
            pairs[:, 0], pairs[:, 1] = log[mask], offset[mask]
            entries.append((ch, pairs.tobytes()))
        job = (data, self._chunk_times, entries)
        self._n_chunks += 1
        self._open_chunk()
        if self._pool is None:
            self._write_chunk(*job)
            return
        while len(self._jobs) >= 2:
            self._jobs.pop(0).result()
        self._jobs.append(self._pool.submit(self._write_chunk, *job))

    def _drain(self):
        """Wait for the chunks being compressed (their errors raised here)."""
        while self._jobs:
            self._jobs.pop(0).result()

    def _write_chunk(self, data, times, entries):
        """Compress a chunk, write it and its MessageIndex records, note its ChunkIndex."""
        if self._compression == 'zstd':
            packed = zstandard.compress(data)
        elif self._compression == 'lz4':
            packed = lz4_frame.compress(data)
        else:
            packed = data
        start, end = times
        chunk = Chunk(compression=self._compression, data=packed, message_start_time=start,
                      message_end_time=end, uncompressed_crc=zlib.crc32(data),
                      uncompressed_size=len(data))
        chunk_offset = self._stream.tell()
        record = self._record(chunk)
        self._stream.write(record)
        index = ChunkIndex(message_start_time=start, message_end_time=end,
                           chunk_start_offset=chunk_offset, chunk_length=len(record),
                           message_index_offsets={}, message_index_length=0,
                           compression=self._compression, compressed_size=len(packed),
                           uncompressed_size=len(data))
        at = self._stream.tell()
        out = []
        for ch, pairs in entries:
            index.message_index_offsets[ch] = at + sum(len(x) for x in out)
            out.append(struct.pack('<BQHI', Opcode.MESSAGE_INDEX, 6 + len(pairs), ch,
                                   len(pairs)) + pairs)
        blob = b''.join(out)
        index.message_index_length = len(blob)
        self._stream.write(blob)
        self._chunk_indexes.append(index)

    def close(self):
        """Stop the compressing thread (after `finish`, or to give up the file)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool, self._jobs = None, []


def _by_first(channel):
    """(channel id, count) of the ids in ``channel``, in the order they first appear."""
    counts = np.bincount(channel)
    ids = np.flatnonzero(counts)
    if len(ids) == 1:
        return [(int(ids[0]), int(counts[ids[0]]))]
    first = [int(np.argmax(channel == ch)) for ch in ids.tolist()]
    return [(int(ids[k]), int(counts[ids[k]])) for k in np.argsort(first).tolist()]
