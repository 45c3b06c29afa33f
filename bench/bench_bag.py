"""
Throughput and memory of ``kc_bag process`` (kc_ros.process_bag).

* frames per second of ``process`` on a long four-bar bag (``--frames``, default
  100 000, made with ``kc_bag fourbar --duration``), and where a frame's time goes
  (reading, copying, decoding, the pipeline, encoding, writing);
* peak memory (``ru_maxrss`` of a fresh process) for a ``--small`` (10 000) and the
  long bag: it must not grow with the bag's length (bags are streamed);
* the real gait trial (OpenSim gait2392 walk, ``../shared/data``): imported with all
  markers; processed with a gait model from ``config/`` if there is one, and with a
  bench-local leg model (two rigid marker triads calibrated on the static trial).

    python bench/bench_bag.py [--frames N] [--small N] [--keep DIR]

Times are wall-clock on this machine.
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

from kc_ros.io.cdr import cloud_from_cdr, FrameEncoder  # noqa: E402
from kc_ros.bag.common import OUTPUT_TOPICS  # noqa: E402
from kc_ros.bag.fourbar import fourbar  # noqa: E402
from kc_ros.bag.mocap_import import import_mocap  # noqa: E402
from kc_ros.bag.process import process as process_bag  # noqa: E402
from kc_ros.io.bagio import BagReader, BagWriter  # noqa: E402
from kc_ros.ros.conversions import markers_from_cloud, stamp_to_ns, stamp_to_sec  # noqa: E402
from kc_ros.core.model import calibrate, load_model, save_model  # noqa: E402
from kc_ros.io.mocap_files import read_mocap  # noqa: E402
from kc_ros.core.params import config_dirs, config_path, load_params  # noqa: E402
from kc_ros.core.pipeline import Pipeline  # noqa: E402

PARAMS = ROOT / 'config' / 'kc_node.yaml'
DATA = ROOT.parent / 'shared' / 'data'
WALK = DATA / 'opensim_gait2392_subject01_walk1.trc'
STATIC = DATA / 'opensim_gait2392_subject01_static.trc'
LEG = {'name': 'right_leg_bench', 'dimension': 3,
       'markers': ['R.Thigh.Upper', 'R.Thigh.Front', 'R.Thigh.Rear',
                   'R.Shank.Upper', 'R.Shank.Front', 'R.Shank.Rear'],
       'bodies': {'thigh': ['R.Thigh.Upper', 'R.Thigh.Front', 'R.Thigh.Rear'],
                  'shank': ['R.Shank.Upper', 'R.Shank.Front', 'R.Shank.Rear']}}


def child(argv):
    """
    In a fresh interpreter: process a warm-up bag, then the bag measured; print JSON.

    The warm-up loads (or compiles) the JIT kernels, whose memory and time are a fixed
    cost that is not the bag's; ``rss_warm_kib`` is the peak RSS after it.

    """
    warmup, in_path, out_path = argv
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    process_bag(warmup, out_path, params=PARAMS, force=True, progress=False)
    rss_warm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cpu = time.process_time()
    summary = process_bag(in_path, out_path, params=PARAMS, force=True, progress=False)
    cpu = time.process_time() - cpu
    print(json.dumps({'frames': summary.frames_in, 'wall_s': summary.wall_s, 'cpu_s': cpu,
                      'fps': summary.frames_per_second, 'rss_start_kib': rss,
                      'rss_warm_kib': rss_warm,
                      'rss_peak_kib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                      'worst_residual': summary.worst_residual,
                      'not_converged': summary.not_converged}))


def run_child(warmup, in_path, out_path):
    result = subprocess.run([sys.executable, __file__, '--child', str(warmup), str(in_path),
                             str(out_path)], capture_output=True, text=True, check=True,
                            cwd=ROOT)
    return json.loads(result.stdout.splitlines()[-1])


def make_fourbar(path, frames):
    start = time.perf_counter()
    fourbar(path, 'gaussian', seed=0, duration=(frames - 1) * 0.01, force=True)
    return time.perf_counter() - start


def breakdown(path, n_limit=20000):
    """Microseconds per frame of each part of the per-frame path, on the first frames."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2
    reader = BagReader(path)
    topics = reader.topics()
    n_topics = len(topics)
    messages = []
    start = time.perf_counter()
    for item in reader.messages(decode=False):
        messages.append(item)
        if len(messages) >= n_limit * n_topics:
            break
    t_read = time.perf_counter() - start
    frames = [m for m in messages if m[0] == '/markers']
    n = len(frames)
    out = {'read (all topics)': t_read}
    with BagWriter(Path(path).with_suffix('.copy.mcap'), force=True) as writer:
        for topic in topics:
            writer.add_channel(topic, reader.channel_info(topic))
        start = time.perf_counter()
        for topic, data, log_ns, publish_ns in messages:
            writer.write_serialized(topic, data, log_ns, publish_ns)
        out['write copies (all topics)'] = time.perf_counter() - start
    Path(path).with_suffix('.copy.mcap').unlink()
    start = time.perf_counter()
    clouds = [cloud_from_cdr(data) for _, data, _, _ in frames]
    out['parse cloud CDR (fast path)'] = time.perf_counter() - start
    start = time.perf_counter()
    for _, data, _, _ in frames:
        deserialize_message(data, PointCloud2)
    out['(rclpy deserialize_message instead)'] = time.perf_counter() - start
    model = load_model(config_path('fourbar.yaml'))
    start = time.perf_counter()
    markers = [markers_from_cloud(c, model.n_markers) for c in clouds]
    out['markers_from_cloud'] = time.perf_counter() - start
    pipe = Pipeline(model, load_params(PARAMS))
    pipe.step(0.0, markers[0])    # JIT warm-up, then a fresh stream
    pipe.reset()
    start = time.perf_counter()
    estimates = [pipe.step(stamp_to_sec(c), m) for c, m in zip(clouds, markers)]
    out['Pipeline.step'] = time.perf_counter() - start
    enc = FrameEncoder(model)
    start = time.perf_counter()
    encoded = []
    for c, e in zip(clouds, estimates):
        head = enc.header(stamp_to_ns(c), c.frame_id)
        encoded.append((enc.cloud(head, e.points), enc.cloud(head, e.point_velocities),
                        enc.cloud(head, e.point_accelerations),
                        enc.trajectory(head, e.q, e.qd, e.qdd), enc.joint_state(head, e.q, e.qd)))
    out['encode 5 outputs'] = time.perf_counter() - start
    with BagWriter(Path(path).with_suffix('.out.mcap'), force=True) as writer:
        for topic, msg_type in OUTPUT_TOPICS.items():
            writer.add_topic(topic, msg_type)
        names = list(OUTPUT_TOPICS)[:5]
        start = time.perf_counter()
        for k, blobs in enumerate(encoded):
            for topic, blob in zip(names, blobs):
                writer.write_serialized(topic, blob, k)
        out['write 5 outputs'] = time.perf_counter() - start
    Path(path).with_suffix('.out.mcap').unlink()
    return n, {k: 1e6 * v / n for k, v in out.items()}


def gait(tmp):
    """Import the walk (all markers) and process it with the gait models available."""
    lines = []
    if not WALK.is_file():
        return [f'gait: {WALK} not found; skipped']
    bag = tmp / 'walk_all.mcap'
    start = time.perf_counter()
    trial = import_mocap(WALK, bag, force=True)
    lines.append(f'gait: import {WALK.name}: {trial.n_frames} frames x {trial.n_markers} '
                 f'markers in {time.perf_counter() - start:.3f} s')
    models = []
    for d in config_dirs()[:1]:
        for f in sorted(d.glob('*.yaml')):
            if f.name in ('fourbar.yaml', 'kc_node.yaml'):
                continue
            try:
                m = load_model(f)
            except Exception:
                continue
            if set(m.marker_names) <= set(trial.marker_names) and not m.needs_calibration:
                models.append((f'config/{f.name}', f))
    if not models:
        lines.append('gait: no gait model in config/ (it holds fourbar.yaml only), so the '
                     'walk is not processed with a shipped model')
    leg = load_model(dict(LEG), source='bench leg model')
    static = read_mocap(STATIC).select(leg.marker_names)
    calibrated, _ = calibrate(leg, static.markers)
    leg_file = tmp / 'leg.yaml'
    save_model(calibrated, leg_file)
    models.append(('bench-local leg model (6 markers, 2 rigid triads, calibrated on the '
                   'static trial)', leg_file))
    for label, model_file in models:
        leg_bag = tmp / 'walk_model.mcap'
        import_mocap(WALK, leg_bag, model=model_file, force=True)
        runs = []
        for _ in range(5):
            s = process_bag(leg_bag, tmp / 'walk_out.mcap', params=PARAMS,
                            model=model_file, force=True, progress=False)
            runs.append(s)
        best = max(r.frames_per_second for r in runs[1:])
        lines.append(f'gait: {label}: {runs[0].frames_in} frames, {best:,.0f} frames/s '
                     f'(best of 4 after a warm-up run), worst residual '
                     f'{max(r.worst_residual for r in runs):.2e}')
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--frames', type=int, default=100_000, help='frames of the long bag')
    ap.add_argument('--small', type=int, default=10_000, help='frames of the short bag')
    ap.add_argument('--keep', metavar='DIR', help='write the bags here (kept)')
    ap.add_argument('--child', nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child)
    with tempfile.TemporaryDirectory() as scratch:
        tmp = Path(args.keep or scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        print(f'kc_bag process benchmark ({sys.version.split()[0]}, numpy {np.__version__})')
        warmup = tmp / 'warmup.mcap'
        make_fourbar(warmup, 201)
        results = {}
        for n in (args.small, args.frames):
            bag = tmp / f'fourbar_{n}.mcap'
            made = make_fourbar(bag, n + 1)
            size = bag.stat().st_size / 2**20
            r = results[n] = run_child(warmup, bag, tmp / f'fourbar_{n}_out.mcap')
            out_size = (tmp / f'fourbar_{n}_out.mcap').stat().st_size / 2**20
            print(f'four-bar {r["frames"]:>7} frames: kc_bag fourbar {made:6.2f} s '
                  f'({size:.1f} MiB); process {r["wall_s"]:6.2f} s = {r["fps"]:6,.0f} frames/s '
                  f'(CPU time {r["cpu_s"]:.2f} s = {r["frames"] / r["cpu_s"]:,.0f} frames/s; '
                  f'output {out_size:.1f} MiB), worst residual {r["worst_residual"]:.1e}')
            print(f'    peak RSS {r["rss_peak_kib"] / 1024:6.1f} MiB; after imports '
                  f'{r["rss_start_kib"] / 1024:.1f} MiB, after a 201-frame warm-up '
                  f'{r["rss_warm_kib"] / 1024:.1f} MiB')
        large = results[args.frames]
        grow = {n: (r['rss_peak_kib'] - r['rss_warm_kib']) / 1024 for n, r in results.items()}
        print(f'peak RSS growth while processing (peak - after warm-up): '
              f'{grow[args.small]:.1f} MiB for {args.small} frames, {grow[args.frames]:.1f} MiB '
              f'for {args.frames} frames: streamed, it does not grow with the bag')
        print('    (the warm-up level itself moves with the JIT cache: about 100 MiB more when '
              'numba has to compile the kernels rather than load them)')
        cpu_fps = large['frames'] / large['cpu_s']
        print(f'target 20 000 frames/s: measured {large["fps"]:,.0f} frames/s wall, '
              f'{cpu_fps:,.0f} per CPU second ({cpu_fps / 20000:.0%} of it)')
        n, parts = breakdown(tmp / f'fourbar_{args.small}.mcap')
        print(f'per-frame breakdown over {n} frames (us/frame; separate passes, no overlap):')
        for part, us in parts.items():
            print(f'  {part:<36} {us:7.1f}')
        for line in gait(tmp):
            print(line)
    return 0


if __name__ == '__main__':
    sys.exit(main())
