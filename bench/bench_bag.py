"""
Throughput and memory of ``kc_bag process`` (kc_ros.bag.process), batch and per message.

* frames per second of ``process`` on a four-bar bag of ``--frames`` (default 40 000)
  frames (``kc_bag fourbar``) past start-up: ``(N - 100) / (T_N - T_100)``, each T the
  wall time of ``process`` in a fresh interpreter, T_100 (a 100-frame bag) the start-up
  (kernels loaded, first frames); the per-message path (``batch=False``) on the small bag
  beside it;
* where the batch path's time goes (read, decode, pipeline, encode, write: timers around
  each stage, one run in a warm interpreter);
* peak memory (``ru_maxrss`` of a fresh process) for the ``--small`` and the long bag;
* the 22-marker gait walk (``../shared/data``, ``config/gait2392_lower_calibrated.yaml``)
  and the synthetic 40-marker chain (``config/chain40.yaml``), warm;
* for reference, a raw copy of the input and of the output bag through the ``mcap``
  library (every message read, then written to a new file, zstd chunks as ours).

    python bench/bench_bag.py [--frames N] [--small N] [--keep DIR]

Times are wall-clock on this machine (shared: repeat to see the spread).
"""

import argparse
import json
from pathlib import Path
import resource
import subprocess
import sys
import tempfile
import time

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

PARAMS = ROOT / 'config' / 'kc_node.yaml'
DATA = ROOT.parent / 'shared' / 'data'
WALK = DATA / 'opensim_gait2392_subject01_walk1.trc'
GAIT = ROOT / 'config' / 'gait2392_lower_calibrated.yaml'
GAIT_PARAMS = ROOT / 'config' / 'gait2392_node.yaml'
CHAIN = ROOT / 'config' / 'chain40.yaml'
TARGET_FPS, TARGET_STARTUP_S, TARGET_REAL_FPS = 50_000, 2.0, 5_000
STARTUP_FRAMES = 100


def child_process(in_path, out_path, batch):
    """In a fresh interpreter: one ``process`` call; its wall time (imports excluded)."""
    from kc_ros.bag.process import process
    start = time.perf_counter()
    summary = process(in_path, out_path, params=PARAMS, force=True, progress=False,
                      batch=batch == 'batch')
    wall = time.perf_counter() - start
    print(json.dumps({'frames': summary.frames_in, 'wall_s': wall, 'loop_s': summary.wall_s,
                      'rss_peak_kib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))


def run_child(*argv):
    result = subprocess.run([sys.executable, __file__, '--child', *map(str, argv)],
                            capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(result.stdout.splitlines()[-1])


def stages(in_path, out_path, warmup):
    """Seconds in each stage of the batch path (timers around them), one warm run."""
    from kc_ros.bag import process as process_module, process_batch
    from kc_ros.bag.process import process
    from kc_ros.core.stream import Stream
    from kc_ros.io import bag_writer, bulk_read, cdr_bulk
    spent = dict.fromkeys(('read (decompress, index)', 'decode clouds', 'pipeline (push_batch)',
                           'encode outputs', '/diagnostics', 'write (records, zstd, file)'),
                          0.0)

    def timed(owner, name, label):
        original = getattr(owner, name)

        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                spent[label] += time.perf_counter() - start
        setattr(owner, name, wrapper)
        return original

    def timed_blocks(path, summary, _original=bulk_read.blocks):
        items = _original(path, summary)
        while True:
            start = time.perf_counter()
            try:
                item = next(items)
            except StopIteration:
                spent['read (decompress, index)'] += time.perf_counter() - start
                return
            spent['read (decompress, index)'] += time.perf_counter() - start
            yield item

    process(warmup, out_path, params=PARAMS, force=True, progress=False)
    process_batch.blocks = timed_blocks
    timed(process_batch.BatchLoop, '_decode', 'decode clouds')
    timed(Stream, 'push_batch', 'pipeline (push_batch)')
    timed(cdr_bulk.BulkEncoder, 'encode', 'encode outputs')
    timed(process_module._Run, '_diagnostics', '/diagnostics')
    timed(bag_writer.BagWriter, 'write_block', 'write (records, zstd, file)')
    timed(bag_writer.BagWriter, 'close', 'write (records, zstd, file)')
    start = time.perf_counter()
    summary = process(in_path, out_path, params=PARAMS, force=True, progress=False)
    total = time.perf_counter() - start
    spent['other (block loop, placement, copies)'] = total - sum(spent.values())
    print(json.dumps({'frames': summary.frames_in, 'total_s': total, 'spent': spent}))


def mcap_copy(in_path, out_path):
    """Seconds to read every message of a bag and write it to a new one with ``mcap``."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    start = time.perf_counter()
    n = 0
    with open(in_path, 'rb') as f, open(out_path, 'wb') as g:
        reader = make_reader(f)
        writer = Writer(g, chunk_size=768 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile='ros2', library='bench')
        summary = reader.get_summary()
        ids = {}
        for sid, schema in summary.schemas.items():
            ids[sid] = writer.register_schema(schema.name, schema.encoding, schema.data)
        channels = {c.id: writer.register_channel(c.topic, c.message_encoding,
                                                  ids.get(c.schema_id, 0), c.metadata)
                    for c in summary.channels.values()}
        for _, channel, msg in reader.iter_messages():
            writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time,
                               msg.sequence)
            n += 1
        writer.finish()
    return n, time.perf_counter() - start


def real_trials(tmp):
    """Warm frames per second of the walk and chain40 (batch path), as lines."""
    from kc_ros.bag.mocap_import import import_mocap
    from kc_ros.bag.process import process
    from kc_ros.core.params import load_params
    lines = []
    runs = []
    if WALK.is_file():
        bag = tmp / 'walk.mcap'
        import_mocap(WALK, bag, model=GAIT, force=True)
        runs.append(('gait walk (22 markers)', bag, GAIT, load_params(GAIT_PARAMS)))
    else:
        lines.append(f'gait walk: {WALK} not found; skipped')
    bag = tmp / 'chain40.mcap'
    chain_bag(bag, 20.0)
    runs.append(('chain40 (40 markers)', bag, CHAIN, load_params(PARAMS, {'model': str(CHAIN)})))
    for label, bag, model, params in runs:
        best = {}
        for batch in (True, False):
            walls = []
            for _ in range(3):
                s = process(bag, tmp / 'real_out.mcap', params=params, model=model, force=True,
                            progress=False, batch=batch)
                walls.append(s.wall_s)
            best[batch] = s.frames_in / min(walls[1:])
        lines.append(f'{label}: {s.frames_in} frames, batch {best[True]:,.0f} frames/s, '
                     f'per message {best[False]:,.0f} frames/s (best of 2 warm runs); target '
                     f'{TARGET_REAL_FPS:,}: {best[True] / TARGET_REAL_FPS:.0%}')
    return lines


def chain_bag(path, duration):
    """A /markers bag of the synthetic chain (100 Hz, 2 mm noise)."""
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header
    from kc_ros.io.bagio import BagWriter
    from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
    from kc_ros.studies.synthetic import chain_trial
    t, markers = chain_trial(duration=duration)
    with BagWriter(path, force=True) as bag:
        bag.add_topic('/markers', PointCloud2)
        for k in range(len(t)):
            ns = int(round(t[k] * 1e9))
            bag.write('/markers', cloud_from_points(
                markers[k], Header(stamp=stamp_from_ns(ns), frame_id='world')), ns)


def make_fourbar(path, frames):
    from kc_ros.bag.fourbar import fourbar
    fourbar(path, 'gaussian', seed=0, duration=(frames - 1) * 0.01, force=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--frames', type=int, default=40_000, help='frames of the long bag')
    ap.add_argument('--small', type=int, default=4_000, help='frames of the short bag')
    ap.add_argument('--keep', metavar='DIR', help='write the bags here (kept)')
    ap.add_argument('--child', nargs='+', help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        kind, *rest = args.child
        return child_process(*rest) if kind == 'process' else stages(*rest)
    with tempfile.TemporaryDirectory() as scratch:
        tmp = Path(args.keep or scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        print(f'kc_bag process benchmark ({sys.version.split()[0]}, numpy {np.__version__})')
        bags = {}
        for n in (STARTUP_FRAMES, args.small, args.frames):
            bags[n] = tmp / f'fourbar_{n}.mcap'
            make_fourbar(bags[n], n)
        out = tmp / 'out.mcap'
        res = {n: run_child('process', bags[n], out, 'batch') for n in bags}
        startup = res[STARTUP_FRAMES]['wall_s']
        for n in (args.small, args.frames):
            r = res[n]
            fps = (r['frames'] - STARTUP_FRAMES) / (r['wall_s'] - startup)
            res[n]['fps'] = fps
            print(f'four-bar {r["frames"]:>6} frames, batch: process {r["wall_s"]:6.2f} s, '
                  f'{fps:8,.0f} frames/s past start-up; peak RSS '
                  f'{r["rss_peak_kib"] / 1024:.1f} MiB')
        long = res[args.frames]
        print(f'start-up (a {STARTUP_FRAMES}-frame run in a fresh process): {startup:.2f} s; '
              f'target <= {TARGET_STARTUP_S} s')
        print(f'target {TARGET_FPS:,} frames/s past start-up: measured {long["fps"]:,.0f} '
              f'({long["fps"] / TARGET_FPS:.0%} of it)')
        grow = (long['rss_peak_kib'] - res[args.small]['rss_peak_kib']) / 1024
        print(f'peak RSS: {res[args.small]["rss_peak_kib"] / 1024:.1f} MiB for {args.small} '
              f'frames, {long["rss_peak_kib"] / 1024:.1f} MiB for {args.frames} ({grow:+.1f} '
              'MiB)')
        slow = run_child('process', bags[args.small], out, 'per-message')
        slow0 = run_child('process', bags[STARTUP_FRAMES], out, 'per-message')['wall_s']
        slow_fps = (slow['frames'] - STARTUP_FRAMES) / (slow['wall_s'] - slow0)
        print(f'per-message path (batch=False), {args.small} frames: {slow_fps:,.0f} frames/s '
              f'past start-up ({slow0:.2f} s); batch/per-message '
              f'{res[args.small]["fps"] / slow_fps:.1f}x')
        result = subprocess.run([sys.executable, __file__, '--child', 'stages',
                                 bags[args.frames], out, bags[STARTUP_FRAMES]],
                                capture_output=True, text=True, check=True, cwd=ROOT)
        st = json.loads(result.stdout.splitlines()[-1])
        print(f'where the batch path\'s time goes ({st["frames"]} frames, warm, '
              f'{st["total_s"]:.2f} s = {st["frames"] / st["total_s"]:,.0f} frames/s):')
        for label, s in st['spent'].items():
            print(f'  {label:<40} {s:6.3f} s {1e6 * s / st["frames"]:7.2f} us/frame '
                  f'{s / st["total_s"]:6.1%}')
        for label, path in (('input', bags[args.frames]), ('output', out)):
            n, secs = mcap_copy(path, tmp / 'copy.mcap')
            print(f'mcap library raw copy of the {label} bag: {n} messages in {secs:.2f} s '
                  f'({n / secs:,.0f} messages/s); process (warm) takes '
                  f'{st["total_s"] / secs:.2f}x that')
        for line in real_trials(tmp):
            print(line)
    return 0


if __name__ == '__main__':
    sys.exit(main())
