"""
Latency and frame loss of the live node over a real DDS graph.

Starts ``kc_node`` as a subprocess (``config/kc_node.yaml``, one model per
node), then for each rate a publisher process that sends marker clouds at that
rate, stamped with regular capture times, and records when it published each
(CLOCK_REALTIME, ns), while this process receives ``consistent/coordinates``.
Prints, per model and rate, the frames published, received back and lost, and
the median and 99th percentile of the time from publication to reception of
the frame's coordinates (matched by stamp), plus the node's own counts from
/diagnostics: frames it received, and frames it missed (gaps in the
publication sequence numbers: frames its subscription queue of depth
qos_depth discarded, or the transport lost). Models: the four-bar, and a 3D
model of 40 markers from ``config/chain40.yaml`` (skipped with a message if
the file is missing). "step ms" is the node's mean compute time per frame
(conversion and Pipeline.step) since it started, from /diagnostics.

    python bench/bench_node.py [--seconds 5] [--rates 100 500 1000] [--chain-model FILE]
                               [-p NAME:=VALUE ...]   (e.g. -p method:=ekf)

All processes share this machine's CPUs: the figures include that contention.
"""

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402

WARMUP = 1.0   # s of frames sent first and not measured (discovery, first-frame costs)


def _env(domain):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH'))
                                          if p))
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env.setdefault('ROS_LOG_DIR', '/tmp/kc_ros_bench_logs')
    return env


def trial_markers(kind, rate, seconds):
    """Marker frames (n, n_markers, 3) sampled at `rate` for `seconds`."""
    if kind == 'fourbar':
        from kc_ros.studies.benchmark import make_fourbar_trial
        _, markers = make_fourbar_trial('gaussian', duration=seconds, h=1.0 / rate)
        return np.concatenate([markers, np.zeros(markers.shape[:2] + (1,))], axis=2)
    from kc_ros.studies.synthetic import chain_trial
    return chain_trial(duration=seconds, rate=rate, noise=0.002)[1]


def publish(kind, rate, seconds, domain, out):
    """Publisher process: WARMUP + `seconds` of frames; the measured ones go to `out` (JSON)."""
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
    markers = trial_markers(kind, rate, WARMUP + seconds)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node('kc_bench_publisher', context=context)
    pub = node.create_publisher(PointCloud2, '/markers', QoSProfile(depth=10))
    deadline = time.monotonic() + 30.0
    while pub.get_subscription_count() < 1:
        if time.monotonic() > deadline:
            raise SystemExit('the node did not subscribe within 30 s')
        time.sleep(0.01)
    n_warm = int(round(WARMUP * rate))
    frames = []   # (stamp ns, publication ns)
    start, wall = time.monotonic() + 0.1, time.time_ns() + 100_000_000
    for k, m in enumerate(markers):
        wait = start + k / rate - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        header = Header(stamp=stamp_from_ns(wall + round(k * 1e9 / rate)), frame_id='bench')
        cloud = cloud_from_points(m, header)
        ns = time.time_ns()
        pub.publish(cloud)
        if k >= n_warm:
            frames.append((wall + round(k * 1e9 / rate), ns))
    achieved = (len(markers) - 1) / (time.monotonic() - start)
    Path(out).write_text(json.dumps({'frames': frames, 'achieved_hz': achieved}))
    node.destroy_node()
    rclpy.shutdown(context=context)


class Receiver:
    """This process: consistent/coordinates arrival times and the node's diagnostics."""

    def __init__(self, domain):
        from diagnostic_msgs.msg import DiagnosticArray
        from trajectory_msgs.msg import JointTrajectory
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('kc_bench_receiver', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.arrivals = {}   # stamp ns -> arrival ns
        self.diagnostics = []
        self.subs = [
            self.node.create_subscription(JointTrajectory, '/consistent/coordinates',
                                          self._on_coordinates, QoSProfile(depth=10000)),
            self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag,
                                          QoSProfile(depth=100))]

    def _on_coordinates(self, msg):
        now = time.time_ns()
        self.arrivals[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = now

    def _on_diag(self, msg):
        for status in msg.status:
            if status.name.endswith('kinematic consistency'):
                values = {kv.key: kv.value for kv in status.values}
                values['t_ns'] = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                self.diagnostics.append(values)

    def spin_until(self, condition, timeout):
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def fresh_diagnostics(self, timeout=10.0):
        """The first diagnostics generated after now."""
        t = time.time_ns()
        if not self.spin_until(lambda: any(d['t_ns'] > t for d in self.diagnostics), timeout):
            raise SystemExit('no diagnostics from the node')
        return next(d for d in self.diagnostics if d['t_ns'] > t)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def run_model(label, kind, model_path, rates, seconds, domain, qos_depth=10, params=()):
    """Start one node for the model, run every rate; return rows of figures."""
    env = _env(domain)
    log = tempfile.TemporaryFile('w+')   # not a pipe: a full pipe would block the node
    node = subprocess.Popen(
        [sys.executable, '-m', 'kc_ros.ros.node', '--ros-args', '--params-file',
         str(ROOT / 'config' / 'kc_node.yaml'), '-p', f'model:={model_path}', '-p',
         'diagnostics_period:=0.25', '-p', f'qos_depth:={qos_depth}',
         *[a for p in params for a in ('-p', p)]], env=env, stderr=log)
    rx = Receiver(domain)
    rows = []
    try:
        if not rx.spin_until(lambda: all(s.get_publisher_count() for s in rx.subs), 120.0):
            node.terminate()
            node.wait(timeout=30)
            log.seek(0)
            raise SystemExit(f'kc_node did not start:\n{log.read()}')
        for rate in rates:
            print(f'  {label} at {rate:g} Hz ...', file=sys.stderr, flush=True)
            before = rx.fresh_diagnostics()
            with tempfile.TemporaryDirectory() as folder:
                path = Path(folder) / 'frames.json'
                pub = subprocess.Popen(
                    [sys.executable, __file__, '--publish', kind, '--rate', str(rate),
                     '--seconds', str(seconds), '--domain', str(domain), '--out', str(path)],
                    env=env)
                rx.spin_until(lambda: pub.poll() is not None, WARMUP + seconds + 120.0)
                if pub.wait(timeout=30) != 0:
                    raise SystemExit('the publisher failed')
                out = json.loads(path.read_text())
            # drain: until no output arrived for 0.5 s
            while True:
                n = len(rx.arrivals)
                rx.spin_until(lambda: len(rx.arrivals) > n, 0.5)
                if len(rx.arrivals) == n:
                    break
            after = rx.fresh_diagnostics()
            frames = out['frames']
            lat = np.array([rx.arrivals[s] - p for s, p in frames if s in rx.arrivals]) / 1e6
            delta = {k: int(after[k]) - int(before[k]) for k in
                     ('frames_received', 'frames_published', 'frames_missed', 'frames_dropped')}
            rows.append(dict(label=label, rate=rate, achieved=out['achieved_hz'],
                             sent=len(frames), got=len(lat), lat=lat, node=delta,
                             compute_ms=after['compute_ms.mean']))
    finally:
        rx.close()
        node.terminate()
        node.wait(timeout=30)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--seconds', type=float, default=5.0, help='measured seconds per rate')
    ap.add_argument('--rates', type=float, nargs='+', default=[100.0, 500.0, 1000.0])
    ap.add_argument('--chain-model', default=str(ROOT / 'config' / 'chain40.yaml'),
                    help='model file of the 40-marker chain (default config/chain40.yaml)')
    ap.add_argument('--qos-depth', type=int, default=100, help="the node's qos_depth")
    ap.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                    help='a parameter of the node (e.g. method:=ekf); repeatable')
    ap.add_argument('--domain', type=int, default=200 + os.getpid() % 10,
                    help='ROS_DOMAIN_ID of the four-bar run; +15 for the chain')
    ap.add_argument('--publish', choices=('fourbar', 'chain'), help=argparse.SUPPRESS)
    ap.add_argument('--rate', type=float, help=argparse.SUPPRESS)
    ap.add_argument('--out', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.publish:
        return publish(args.publish, args.rate, args.seconds, args.domain, args.out)
    for key, value in _env(args.domain).items():
        os.environ.setdefault(key, value)
    from kc_ros import config_path, load_model
    models = [('fourbar (2 markers, 2D)', 'fourbar', str(config_path('fourbar.yaml')))]
    chain = Path(args.chain_model)
    if not chain.is_file():
        print(f'{chain} not found: skipping the 40-marker 3D model')
    else:
        from kc_ros.studies.synthetic import chain_model_dict
        names = load_model(chain).marker_names
        if list(names) != chain_model_dict()['markers']:
            print(f'{chain}: its markers are not those of kc_ros.studies.synthetic: skipping it')
        else:
            models.append((f'{chain.stem} ({len(names)} markers, 3D)', 'chain', str(chain)))
    print(f'{os.cpu_count()} CPUs; {args.seconds:g} s per rate after {WARMUP:g} s warm-up; '
          f'qos_depth {args.qos_depth}; latency = publication to reception of '
          'consistent/coordinates' + (f'; node parameters {" ".join(args.param)}'
                                      if args.param else ''))
    print(f'{"model":<28}{"rate Hz":>8}{"sent":>7}{"back":>7}{"lost %":>8}{"median ms":>10}'
          f'{"p99 ms":>9}{"node in":>9}{"missed":>8}{"step ms":>9}')
    for i, (label, kind, path) in enumerate(models):
        for r in run_model(label, kind, path, args.rates, args.seconds, args.domain + 15 * i,
                           args.qos_depth, args.param):
            lost = 100.0 * (r['sent'] - r['got']) / max(r['sent'], 1)
            med, p99 = (np.median(r['lat']), np.percentile(r['lat'], 99)) if r['got'] else \
                (np.nan, np.nan)
            print(f'{r["label"]:<28}{r["rate"]:8.0f}{r["sent"]:7d}{r["got"]:7d}{lost:8.1f}'
                  f'{med:10.2f}{p99:9.2f}{r["node"]["frames_received"]:9d}'
                  f'{r["node"]["frames_missed"]:8d}{float(r["compute_ms"]):9.3f}')
            if r['achieved'] < 0.95 * r['rate']:
                print(f'    (the publisher reached only {r["achieved"]:.0f} Hz)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
