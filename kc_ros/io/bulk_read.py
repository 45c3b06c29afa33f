"""
Read the messages of an indexed MCAP bag as blocks of arrays, in log-time order.

`blocks` gives the messages `kc_ros.io.bag_reader.BagReader.messages` gives (the order of
``mcap``'s `SeekingReader`: log time, then the chunk's offset in the file, then the
message's place in its chunk), a chunk or so at a time, as `MessageBlock` over the
chunk's decompressed bytes: no Python object per message. Only the record headers are
walked in Python (a few hundred nanoseconds per message). A bag without chunk index
is not read here (`BagReader` reads it in file order).
"""

import struct
import zlib

from mcap.opcode import Opcode
import numpy as np

from kc_ros.core.errors import BagError
from kc_ros.io.mcap_bulk import MessageBlock

try:
    import zstandard
except ImportError:  # pragma: no cover
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover
    lz4_frame = None

_CHUNK_HEAD = struct.Struct('<BQQQQII')   # opcode, length, start, end, size, crc, name length
_RECORD = struct.Struct('<BQ')
_FIELDS = np.dtype([('channel', '<u2'), ('sequence', '<u4'), ('log', '<u8'),
                    ('publish', '<u8')])


def bulk_readable(summary):
    """Whether a bag's ``mcap`` summary lets `blocks` read it (a chunk index, statistics)."""
    return (summary is not None and summary.statistics is not None
            and len(summary.chunk_indexes) > 0)


def blocks(path, summary):
    """
    Iterate `MessageBlock` (channel ids of the file) over all messages, in log-time order.

    Parameters
    ----------
    path : Path
        The bag.
    summary : mcap.summary.Summary
        Its summary (`bulk_readable`).

    Raises
    ------
    BagError
        A chunk that cannot be read (its offset named), a message of a channel the
        summary lacks.

    """
    chunks = sorted(summary.chunk_indexes, key=lambda c: (c.message_start_time,
                                                          c.chunk_start_offset))
    known = np.zeros(1 << 16, bool)
    known[list(summary.channels)] = True
    pending = []   # (buf, fields, chunk offset, record offsets)
    with open(path, 'rb') as f:
        for k, index in enumerate(chunks):
            buf, start, fields = _chunk(f, path, index)
            if not known[fields['channel']].all():
                raise BagError(f'{path}: a message of the chunk at byte '
                               f'{index.chunk_start_offset} has a channel that the summary '
                               'lacks')
            pending.append((buf, start, fields, index.chunk_start_offset))
            if k + 1 < len(chunks):
                nxt = chunks[k + 1]
                bound = (nxt.message_start_time, nxt.chunk_start_offset)
            else:
                bound = None
            block, pending = _ready(pending, bound)
            if block is not None:
                yield block


def _ready(pending, bound):
    """The pending messages before ``bound`` (log time, chunk offset) as one block, sorted."""
    bufs, starts, logs, fields, chunk_at, rank = [], [], [], [], [], []
    base = 0
    for buf, start, fld, offset in pending:
        bufs.append(buf)
        starts.append(start + base)
        fields.append(fld)
        logs.append(fld['log'])
        chunk_at.append(np.full(len(start), offset, np.int64))
        rank.append(start)
        base += len(buf)
    log = np.concatenate(logs)
    chunk_at = np.concatenate(chunk_at)
    rank = np.concatenate(rank)
    if bound is None:
        take = np.ones(len(log), bool)
    else:
        edge = np.uint64(bound[0])
        take = (log < edge) | ((log == edge) & (chunk_at < bound[1]))
    if not take.any():
        return None, pending
    order = np.lexsort((rank, chunk_at, log))
    order = order[take[order]]
    buf = np.concatenate(bufs) if len(bufs) > 1 else bufs[0]
    start = np.concatenate(starts)
    fld = np.concatenate(fields)
    size = np.concatenate([f['size'] for f in fields]).astype(np.int64)
    block = MessageBlock(buf, start[order] + 31, size[order], fld['channel'][order].astype(
        np.int64), fld['log'][order].astype(np.int64), fld['publish'][order].astype(np.int64),
        heads=True)
    if take.all():
        return block, []
    rest, base = [], 0
    for buf, start, fld, offset in pending:
        keep = ~take[base:base + len(start)]
        base += len(start)
        if keep.any():
            rest.append((buf, start[keep], fld[keep], offset))
    return block, rest


def _chunk(f, path, index):
    """The decompressed records of a chunk (its `ChunkIndex`): buffer, message starts, fields."""
    offset = index.chunk_start_offset
    try:
        f.seek(offset)
        head = f.read(_CHUNK_HEAD.size)
        opcode, length, _, _, size, crc, name_len = _CHUNK_HEAD.unpack(head)
        if opcode != Opcode.CHUNK:
            raise ValueError(f'opcode {opcode} where a chunk was indexed')
        rest = f.read(length - (_CHUNK_HEAD.size - 9))
        compression = rest[:name_len].decode()
        (n_data,) = struct.unpack_from('<Q', rest, name_len)
        data = rest[name_len + 8:name_len + 8 + n_data]
        if len(data) != n_data:
            raise ValueError('the chunk runs past the end of the file')
        if compression == 'zstd':
            data = zstandard.decompress(data, size)
        elif compression == 'lz4':
            data = lz4_frame.decompress(data)
        elif compression:
            raise ValueError(f'unknown compression {compression!r}')
        if len(data) != size:
            raise ValueError(f'{len(data)} bytes decompressed, {size} expected')
        if crc and zlib.crc32(data) != crc:
            raise ValueError('chunk CRC mismatch')
        starts = _indexed_starts(f, index, data)
        if starts is None:
            starts = _message_starts(data)
    except (ValueError, struct.error, OSError, EOFError, MemoryError) as exc:
        raise BagError(f'{path}: truncated or corrupt chunk at byte {offset} ({exc})') from exc
    except Exception as exc:   # zstandard's errors
        if zstandard is not None and isinstance(exc, zstandard.ZstdError):
            raise BagError(f'{path}: corrupt chunk at byte {offset} ({exc})') from exc
        raise
    buf = np.frombuffer(data, np.uint8)
    start = np.asarray(starts, np.int64)
    if len(start):
        span = (start[:, None] + np.arange(1, 31)).ravel()
        raw = buf[span].reshape(len(start), 30)
        record_length = raw[:, :8].copy().view('<u8').ravel()
        fields = raw[:, 8:].copy().view(_FIELDS).ravel()
    else:
        record_length = np.zeros(0, np.uint64)
        fields = np.zeros(0, _FIELDS)
    out = np.empty(len(start), _FIELDS.descr + [('size', '<i8')])
    for name in _FIELDS.names:
        out[name] = fields[name]
    out['size'] = record_length.astype(np.int64) - 22
    return buf, start, out


def _indexed_starts(f, index, data):
    """
    The Message record offsets the chunk's MessageIndex records give, if they account for
    every record: from the first indexed message on, each record ends where the next
    indexed one starts and the last ends the chunk, and the records before the first are
    no messages (walked). None: not so (the caller walks all the records).
    """
    if not index.message_index_offsets or not index.message_index_length:
        return None
    begin = min(index.message_index_offsets.values())
    f.seek(begin)
    raw = f.read(index.message_index_length)
    offsets, at = [], 0
    while at + 15 <= len(raw):
        opcode, length, _, n_bytes = struct.unpack_from('<BQHI', raw, at)
        if opcode == Opcode.MESSAGE_INDEX and n_bytes % 16 == 0 and 6 + n_bytes <= length:
            pairs = np.frombuffer(raw, '<u8', n_bytes // 8, at + 15)
            offsets.append(pairs[1::2])
        at += 9 + length
    if not offsets:
        return None
    starts = np.sort(np.concatenate(offsets)).astype(np.int64)
    buf = np.frombuffer(data, np.uint8)
    if starts[0] < 0 or starts[-1] + 9 > len(data):
        return None
    lengths = buf[(starts[:, None] + np.arange(1, 9)).ravel()].reshape(-1, 8).copy().view(
        '<u8').ravel().astype(np.int64)
    ends = starts + 9 + lengths
    if ends[-1] != len(data) or (ends[:-1] != starts[1:]).any():
        return None
    if (buf[starts] != Opcode.MESSAGE).any() or (lengths < 22).any():
        return None
    if _message_starts(data[:int(starts[0])]):
        return None
    return starts


def _message_starts(data):
    """Offsets of the Message records of a chunk's records (other records skipped)."""
    starts, at, end = [], 0, len(data)
    unpack, message = _RECORD.unpack_from, Opcode.MESSAGE
    while at < end:
        opcode, length = unpack(data, at)
        if opcode == message:
            if length < 22:
                raise ValueError(f'a message record of {length} bytes')
            starts.append(at)
        at += 9 + length
    if at != end:
        raise ValueError('a record runs past the end of the chunk')
    return starts
