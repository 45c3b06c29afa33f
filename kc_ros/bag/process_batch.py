"""
``kc_bag process`` in blocks: the messages of a chunk or so at a time, as arrays.

`BatchLoop` does what the per-message loop of `kc_ros.bag.process.process` does, with the
same messages, log times and order in the output (``test/bag/test_process_bulk.py``
compares the two files): the input is read in blocks (`kc_ros.io.bulk_read.blocks`), the
clouds of the common layouts decoded together (`kc_ros.io.cdr_bulk.decode_clouds`), runs
of frames pushed with `kc_ros.core.stream.Stream.push_batch`, their outputs encoded
together (`kc_ros.io.cdr_bulk.BulkEncoder`) and each block written at once
(`kc_ros.io.bag_writer.BagWriter.write_block`).

Where the per-message loop writes a frame's outputs: right after the input message whose
push gave them, at the log time of the input ``smoother.lag_frames`` after their frame
(`kc_ros.bag.process._Run`). A run of frames pushed together does not say which push gave
which estimate; in a stream in its steady state it is the push ``lag_frames`` accepted
frames later (causal: its own), and that is where they are written. Frames where that
may not hold go through the per-message path one at a time (`_Run.frame`'s steps): a
cloud of another layout or that cannot be decoded, a stamp that does not follow the
previous one by a step within ``input.max_stamp_jump`` and ``smoother.max_gap``, and
every frame while the pipeline holds frames for its 'auto' values, calibrates, or while
the stamp check counts a run of jumps. ``inexact`` counts the estimates that came out of
a run where the rule did not place them (none in the tests).
"""

import bisect

import numpy as np
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2

from kc_ros.bag.common import OUTPUT_TOPICS
from kc_ros.core.estimates import Trajectory
from kc_ros.io.bulk_read import blocks
from kc_ros.io.cdr import CdrCloud, cloud_from_cdr
from kc_ros.io.cdr_bulk import BulkEncoder, cloud_spec, decode_clouds, markers_from_points
from kc_ros.io.layout import NS_PER_S
from kc_ros.io.mcap_bulk import MessageBlock, records_block
from kc_ros.ros.conversions import stamp_to_ns

FRAME_TOPICS = tuple(OUTPUT_TOPICS)[:5]   # what `_Run._encode` writes per estimate
DIAGNOSTICS = '/diagnostics'
NEW_LAYOUTS = 4    # layouts tried per block before the rest goes message by message


KEEP_FRAMES = 1000  # log times kept before the oldest frame held (`BatchLoop._prune`)


class FrameTag(tuple):
    """A frame's tag ``(stamp ns, frame id)``; ``pos``: its index among the frames pushed."""


class LogTimes:
    """
    The log ns of the input frames pushed, by their index (`_Run._logs`); the batch loop
    forgets those long done (`drop_before`), so that memory does not grow with the bag.
    """

    def __init__(self):
        self._items, self._first = [], 0

    def __len__(self):
        return self._first + len(self._items)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self._items[index.start - self._first:]
        return self._items[index - self._first]

    def append(self, value):
        self._items.append(value)

    def extend(self, values):
        self._items.extend(values)

    def drop_before(self, index):
        """Forget the log times of the frames before ``index``."""
        if index > self._first:
            del self._items[:index - self._first]
            self._first = index


class BatchLoop:
    """
    The frame loop of `process` over an indexed bag, in blocks (see the module).

    Parameters
    ----------
    run : kc_ros.bag.process._Run
    writer : BagWriter
        Made with ``bulk=True``; every topic of the output added.
    path : Path
        The input bag.
    mcap_summary : mcap.summary.Summary
        Its summary (`kc_ros.io.bulk_read.bulk_readable`).
    topics : dict
        Input topic -> what to do: 'frame' (the input topic), 'copy' or 'replace'.
    params : Params
        ``input.max_stamp_jump`` and ``smoother.max_gap`` (the steps a run may take).

    """

    def __init__(self, run, writer, path, mcap_summary, topics, params):
        self.run, self.writer, self.path, self.mcap_summary = run, writer, path, mcap_summary
        self.encoder = BulkEncoder(run.model)
        kinds = {'copy': 0, 'frame': 1, 'replace': 2}
        self._code = np.full(1 << 16, 2, np.int8)
        self._out_channel = np.zeros(1 << 16, np.int64)
        for channel_id, channel in mcap_summary.channels.items():
            what = topics.get(channel.topic, 'replace')
            self._code[channel_id] = kinds[what]
            if what != 'replace':
                self._out_channel[channel_id] = writer.channel_id(channel.topic)
        self._frame_channels = np.array([writer.channel_id(t) for t in FRAME_TOPICS])
        self._channels = {t: writer.channel_id(t) for t in OUTPUT_TOPICS
                          if writer.has_topic(t)}
        self._specs = []       # (CloudSpec, usable) learned from the messages
        self._accepted = []    # pos of the frames the pipeline took, in order
        self._prev_t = None    # time of the last input frame decoded in bulk (None: not)
        self._minor = 0        # order of the outputs written after one input message
        self._limit = min(params['input.max_stamp_jump'], params['smoother.max_gap'])
        lag = run._lag
        self.lag = None if lag is None else int(lag)
        self.inexact = 0
        self.copied = self.replaced = 0
        self.last_log = 0

    # -- the loop ------------------------------------------------------------------------
    def messages(self, progress=None):
        """Read, process and write every block; returns the log time of the last message."""
        for block in blocks(self.path, self.mcap_summary):
            self._block(block)
            self._prune()
            if progress is not None:
                progress.update(self.run.stream.frames_in)
        return self.last_log

    def _prune(self):
        """Forget what no frame still held can need: log times, stamps, accepted frames."""
        run = self.run
        held = getattr(run.stream, '_pending', None)   # tags of the frames it holds
        if held is None:
            return
        pos = getattr(held[0], 'pos', None) if held else len(run._logs)
        if pos is None or not isinstance(run._logs, LogTimes):
            return
        cut = pos - KEEP_FRAMES
        if cut <= 0:
            return
        run._logs.drop_before(cut)
        run._index = {k: v for k, v in run._index.items() if v >= cut}
        del self._accepted[:bisect.bisect_left(self._accepted, cut)]

    def _block(self, block):
        code = self._code[block.channel]
        keep = np.flatnonzero(code != 2)
        self.replaced += len(block) - len(keep)
        self.copied += len(keep)
        self.last_log = int(block.log[-1])
        frames = np.flatnonzero(code == 1)
        self._parts = [(block.take(keep).with_channels(self._out_channel),
                        keep, np.full(len(keep), -1, np.int64))]
        if len(frames):
            self._frames(block, frames)
        self._write(self._parts)

    def _write(self, parts):
        bufs, base = [], 0
        starts, sizes, channels, logs, pubs, majors, minors = ([] for _ in range(7))
        for blk, major, minor in parts:
            if not len(blk):
                continue
            bufs.append(blk.buf)
            starts.append(blk.start + base)
            base += len(blk.buf)
            sizes.append(blk.size)
            channels.append(blk.channel)
            logs.append(blk.log)
            pubs.append(blk.publish)
            majors.append(major)
            minors.append(minor)
        if not bufs:
            return
        order = np.lexsort((np.concatenate(minors), np.concatenate(majors)))
        out = MessageBlock(np.concatenate(bufs), *(np.concatenate(a)[order] for a in (
            starts, sizes, channels, logs, pubs)), all(p[0].heads for p in parts))
        self.writer.write_block(out)

    # -- frames ------------------------------------------------------------------------
    def _frames(self, block, frames):
        ok, ns, fids, markers = self._decode(block, frames)
        t = np.full(len(frames), np.nan)
        t[ok] = [n / NS_PER_S for n in ns[ok].tolist()]
        prev = np.concatenate(([np.nan if self._prev_t is None else self._prev_t], t[:-1]))
        step = t - prev
        regular = ok & (step > 0) & (step <= self._limit)   # NaN compares False
        self._prev_t = float(t[-1]) if ok[-1] else None
        logs = block.log[frames]
        k, n = 0, len(frames)
        while k < n:
            if not (regular[k] and self._steady()):
                i = int(frames[k])
                data = block.buf[block.start[i]:block.start[i] + block.size[i]].tobytes()
                self._single(data, int(logs[k]), i)
                k += 1
                continue
            j = k + 1
            while j < n and regular[j]:
                j += 1
            tags = []
            for q in range(k, j):
                tag = FrameTag((int(ns[q]), fids[q]))
                tags.append(tag)
            self._run(t[k:j], markers[k:j], tags, logs[k:j], frames[k:j])
            k = j

    def _steady(self):
        """Whether the stream is where a run's estimates come out by the module's rule."""
        stream = self.run.stream
        pipe = stream.pipeline
        guard = getattr(stream, '_guard', None)   # its run of jumps (`StampGuard.run`)
        return (pipe.held == 0 and getattr(pipe, '_tuned_now', True) and not pipe.searching
                and pipe.projector is not None and getattr(guard, 'run', 1) == 0)

    def _decode(self, block, frames):
        """Bulk-decode the input frames: ok (n,), stamps ns, frame ids, markers."""
        run, n = self.run, len(frames)
        ok = np.zeros(n, bool)
        ns = np.zeros(n, np.int64)
        fids = [None] * n
        markers = np.full((n, run.model.n_markers, 3), np.nan)
        left = np.arange(n)
        tried = 0
        specs = list(range(len(self._specs)))
        while len(left):
            if specs:
                number = specs.pop(0)
            elif tried < NEW_LAYOUTS:
                tried += 1
                i = int(frames[left[0]])
                data = block.buf[block.start[i]:block.start[i] + block.size[i]].tobytes()
                self._specs.append((cloud_spec(data), self._usable(data)))
                number = len(self._specs) - 1
                if self._specs[number][0] is None or not self._specs[number][1]:
                    left = left[1:]     # this one message by message
                    continue
            else:
                break
            spec, usable = self._specs[number]
            if spec is None or not usable:
                continue
            got = decode_clouds(block.buf, block.start[frames[left]], block.size[frames[left]],
                                spec)
            if not len(got.index):
                continue
            rows = left[got.index]
            ok[rows] = True
            ns[rows] = got.stamp_ns
            for row, fid in zip(rows.tolist(), got.frame_ids):
                fids[row] = fid
            order = run.input._order(run.model) if run.input.names else None
            markers[rows] = markers_from_points(got.points, run.model.n_markers, order)
            left = np.delete(left, got.index)
        return ok, ns, fids, markers

    def _usable(self, data):
        """Whether the per-message path reads this cloud's markers (its layout is fine)."""
        msg = cloud_from_cdr(data)
        if msg is None:
            return False
        try:
            self.run.input.markers(msg, self.run.model)
        except Exception:   # any refusal: such clouds go message by message
            return False
        return True

    def _single(self, data, log_ns, major):
        """One input message by `_Run.frame`'s rules (with a `FrameTag`)."""
        run = self.run
        msg = cloud_from_cdr(data)
        if msg is None:
            try:
                full = deserialize_message(data, PointCloud2)
            except Exception as exc:  # rclpy raises assorted types on bad CDR
                out = run._encode(run.stream.refuse(
                    'undecodable', f'cannot deserialize: {exc}', (log_ns, None)), log_ns)
                return self._extras(out, major)
            stamp = full.header.stamp
            msg = CdrCloud(stamp.sec, stamp.nanosec, full.header.frame_id, full.height,
                           full.width, tuple(full.fields), full.is_bigendian, full.point_step,
                           full.row_step, full.data)
        tag = FrameTag((stamp_to_ns(msg), msg.frame_id))
        tag.pos = len(run._logs)
        before = run._index.get(tag[0])
        run._index[tag[0]] = tag.pos
        run._logs.append(log_ns)
        step = run.stream.push_message(msg, run._arrays, tag)
        if step.drops and step.drops[0].tag is tag:
            if before is not None:
                run._index[tag[0]] = before
        else:
            self._accepted.append(tag.pos)
        self._extras(run._encode(step, log_ns), major)

    def _extras(self, items, major):
        """Messages encoded one by one, written after the input message ``major``."""
        if not items:
            return
        blk = records_block([(topic, data, at, at) for topic, data, at in items],
                            self._channels)
        minor = self._minor + np.arange(len(items))
        self._minor += len(items)
        self._parts.append((blk, np.full(len(items), major, np.int64), minor))

    def _run(self, t, markers, tags, logs, reads):
        """Push a run of frames; place and encode its estimates (see the module)."""
        run = self.run
        base = len(run._logs)
        befores = []
        for q, tag in enumerate(tags):
            tag.pos = base + q
            befores.append(run._index.get(tag[0]))
            run._index[tag[0]] = base + q
        run._logs.extend(logs.tolist())
        step = run.stream.push_batch(t, markers, tags)
        dropped = set()
        for drop in step.drops:
            pos = getattr(drop.tag, 'pos', None)
            if pos is not None and base <= pos < base + len(tags) and drop.tag is tags[pos - base]:
                dropped.add(pos)
                if befores[pos - base] is not None:
                    run._index[drop.tag[0]] = befores[pos - base]
        self._accepted.extend(p for p in range(base, base + len(tags)) if p not in dropped)
        if step.outputs is None:
            return
        pos = np.array([tag.pos for tag in step.tags], np.int64)
        release = self._release(pos, base, base + len(tags) - 1)
        all_logs = np.asarray(run._logs[int(pos.min()):], np.int64)
        first = int(pos.min())
        at_index = release if self.lag is None else np.minimum(pos + self.lag, release)
        at = all_logs[at_index - first]
        major = np.asarray(reads)[release - base]
        self._emit(step, at, major)

    def _release(self, pos, first, last):
        """The pos of the frame whose push gave each estimate, by the module's rule."""
        if self.lag is None:
            release = np.full(len(pos), last)
        else:
            lo = bisect.bisect_left(self._accepted, int(pos.min()))
            tail = np.asarray(self._accepted[lo:], np.int64)
            rank = np.searchsorted(tail, pos) + self.lag
            release = np.where(rank < len(tail), tail[np.minimum(rank, len(tail) - 1)], last)
        wrong = (release < first) | (release > last) | (release < pos)
        if wrong.any():
            self.inexact += int(wrong.sum())
            release = np.clip(np.maximum(release, pos), first, last)
        return release

    def _emit(self, step, at, major):
        """The outputs of a `BatchStep` (log times ``at``) after the input messages ``major``."""
        run, traj = self.run, step.outputs
        n = len(at)
        run._last_log = max(run._last_log, int(at.max()))
        rows = np.arange(n)
        fids = [tag[1] for tag in step.tags]
        stamps = np.array([tag[0] for tag in step.tags], np.int64)
        groups = {}
        for j, fid in enumerate(fids):
            groups.setdefault(fid, []).append(j)
        for fid, members in groups.items():
            sel = rows if len(members) == n else np.array(members)
            buf, start, size = self.encoder.encode(stamps[sel], fid, traj, sel, at[sel])
            blk = MessageBlock(buf, start.ravel(), size.ravel(),
                               np.tile(self._frame_channels, len(sel)), np.repeat(at[sel], 5),
                               np.repeat(at[sel], 5), True)
            minor = (self._minor + 6 * sel[:, None] + np.arange(5)).ravel()
            self._parts.append((blk, np.repeat(major[sel], 5), minor))
        if step.diagnostics:
            items = [(DIAGNOSTICS, run._diagnostics(values, step.tags[row]), int(at[row]),
                      int(at[row])) for row, values in step.diagnostics]
            blk = records_block(items, self._channels)
            index = np.array([row for row, _ in step.diagnostics], np.int64)
            self._parts.append((blk, major[index], self._minor + 6 * index + 5))
        self._minor += 6 * n

    # -- the end -------------------------------------------------------------------------
    def finish(self, log_ns):
        """
        `_Run.finish` in bulk: the frames still held, then the closing /diagnostics, written
        (returns no message left to write).
        """
        run = self.run
        step = run.stream.flush()
        self._parts = []
        ests = [item.estimate for item in step.outputs]
        if ests:
            at = np.array([run._log_time(e.tag, log_ns) for e in ests], np.int64)
            diags = [(j, item.diagnostics) for j, item in enumerate(step.outputs)
                     if item.diagnostics is not None]
            batch = _Batch(Trajectory.from_estimates(ests), [e.tag for e in ests], diags)
            self._emit(batch, at, np.zeros(len(ests), np.int64))
        run._summarize()
        if step.diagnostics is not None:
            data = run._diagnostics(step.diagnostics, run.stream.last_tag)
            self._extras([(DIAGNOSTICS, data, max(run._last_log, log_ns or 0))], 0)
        self._write(self._parts)
        return ()


class _Batch:
    """The parts of a `BatchStep` that `BatchLoop._emit` reads, from a `Step`."""

    def __init__(self, outputs, tags, diagnostics):
        self.outputs, self.tags, self.diagnostics = outputs, tags, diagnostics
