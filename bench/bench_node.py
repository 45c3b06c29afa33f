"""
Latency and frame loss of the live node over a real DDS graph, beside a relay node.

For each model, two subscriber processes are measured in turn with the same publisher
process, rates, messages and QoS: a relay (subscribes ``markers`` and republishes the
very message on ``relay/markers``: the floor of a Python ROS node on this machine, with
the executor and QoS of the node) and ``kc_node`` (``config/kc_node.yaml``, the model).
The publisher sends marker clouds at the rate, stamped with regular capture times, and
records when it published each (CLOCK_REALTIME, ns); this process receives the relay's
clouds or the node's ``consistent/coordinates`` and matches them by stamp. Per model and
rate: frames sent, received back and lost, p50, p99 and max of the time from publication
to reception, the node's own counts from /diagnostics (frames it received, frames its
subscription missed), and the step: the p99 of `Pipeline.step` run offline on the same
frames. The target printed is relay p99 + 2 x step p99, with the node's p99 over it.

Models (``--models``): the four-bar at 500 Hz, the walk (``config/gait2392_lower_calibrated.yaml``,
27 markers, the measured walk of ../shared/data resampled to the rate and played back and
forth) at 250 Hz, and the synthetic 40-marker chain (``config/chain40.yaml``) at 500 Hz.
``--auto`` sets ``smoother.cutoff_hz: auto`` with ``tuning.frames`` such that the search
starts AUTO_START seconds into the measured frames: it runs while they are measured.
Frames held for it (their outputs come when it ends: by design) are counted, not timed:
the held block is the run of frames from the first one later than HELD_MS through the
decreasing latencies of the release.

    python bench/bench_node.py [--seconds 5] [--models fourbar walk] [--rates 500]
                               [--auto] [--no-relay] [-p NAME:=VALUE ...]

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

WARMUP = 1.0       # s of frames sent first and not measured (discovery, first-frame costs)
AUTO_START = 0.3   # s into the measured frames at which the 'auto' search starts (--auto)
HELD_MS = 50.0     # a frame this late starts the block held for the search (--auto)
DATA = ROOT.parent / 'shared' / 'data'
WALK = 'opensim_gait2392_subject01_walk1.trc'
MODELS = {   # name -> (model file, label, default rate)
    'fourbar': ('fourbar.yaml', 'fourbar (2 markers, 2D)', 500.0),
    'walk': ('gait2392_lower_calibrated.yaml', 'walk (27 markers, 3D)', 250.0),
    'chain': ('chain40.yaml', 'chain40 (40 markers, 3D)', 500.0),
}


def _env(domain):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH'))
                                          if p))
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env.setdefault('ROS_LOG_DIR', '/tmp/kc_ros_bench_logs')
    return env


def trial_markers(kind, rate, seconds):
    """Marker frames (n, n_markers, 3) sampled at `rate` for `seconds`."""
    n = int(round(seconds * rate)) + 1
    if kind == 'fourbar':
        from kc_ros.studies.benchmark import make_fourbar_trial
        _, markers = make_fourbar_trial('gaussian', duration=seconds, h=1.0 / rate)
        return np.concatenate([markers, np.zeros(markers.shape[:2] + (1,))], axis=2)
    if kind == 'chain':
        from kc_ros.studies.synthetic import chain_trial
        return chain_trial(duration=seconds, rate=rate, noise=0.002)[1]
    from kc_ros import config_path, load_model
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(config_path(MODELS['walk'][0]))
    trial = read_mocap(DATA / WALK).select(model.marker_names)
    t = trial.t - trial.t[0]
    # played forwards and backwards (continuous positions), linear between samples
    s = np.arange(n) / rate % (2 * t[-1])
    s = np.where(s > t[-1], 2 * t[-1] - s, s)
    flat = trial.markers.reshape(len(t), -1)
    return np.stack([np.interp(s, t, col) for col in flat.T], axis=1).reshape(n, -1, 3)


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
            raise SystemExit('no subscriber within 30 s')
        time.sleep(0.01)
    time.sleep(0.2)   # discovery completes both ways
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


def relay(qos_depth, plain):
    """Relay process: ``markers`` republished as is on ``relay/markers`` (the node's QoS)."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from kc_ros.ros.node_runtime import spin
    spin = rclpy.spin if plain else spin   # plain: as an earlier node spun (--baseline)
    rclpy.init()
    node = rclpy.create_node('kc_bench_relay')
    qos_in = QoSProfile(depth=qos_depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)
    qos_out = QoSProfile(depth=qos_depth, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
    pub = node.create_publisher(PointCloud2, 'relay/markers', qos_out)
    node.create_subscription(PointCloud2, 'markers', pub.publish, qos_in)
    try:
        spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


class Receiver:
    """This process: arrival times of the outputs, and the node's diagnostics."""

    def __init__(self, domain, topic, kind, everything=False):
        from diagnostic_msgs.msg import DiagnosticArray
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('kc_bench_receiver', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.arrivals = {}   # stamp ns -> arrival ns
        self.diagnostics = []
        self.subs = [self.node.create_subscription(kind, topic, self._on_output,
                                                   QoSProfile(depth=10000))]
        if topic != '/relay/markers':
            self.subs.append(self.node.create_subscription(
                DiagnosticArray, '/diagnostics', self._on_diag, QoSProfile(depth=100)))
        if everything and topic != '/relay/markers':   # as a recorder: bytes, not decoded
            from sensor_msgs.msg import JointState, PointCloud2
            from kc_ros.ros.views import TOPICS
            outputs = [('/consistent/markers', PointCloud2),
                       ('/consistent/velocities', PointCloud2),
                       ('/consistent/accelerations', PointCloud2), ('/joint_states', JointState),
                       ('/consistent/coordinates', kind)] + [('/' + t, k) for t, k in TOPICS]
            self.subs += [self.node.create_subscription(k, t, lambda _: None,
                                                        QoSProfile(depth=10000), raw=True)
                          for t, k in outputs if t != topic]

    def _on_output(self, msg):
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
        """The first diagnostics generated after now ({} for the relay)."""
        if len(self.subs) < 2:
            return {}
        t = time.time_ns()
        if not self.spin_until(lambda: any(d['t_ns'] > t for d in self.diagnostics), timeout):
            raise SystemExit('no diagnostics from the node')
        return next(d for d in self.diagnostics if d['t_ns'] > t)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def held_block(lat):
    """Boolean mask of the frames held for the search (see the module); lat in ms."""
    held = np.zeros(len(lat), bool)
    late = np.flatnonzero(lat > HELD_MS)
    if len(late):
        k = late[0]
        while k < len(lat) and (lat[k] > HELD_MS or (k > late[0] and lat[k] < lat[k - 1])):
            held[k] = True
            k += 1
    return held


def run_subject(command, topic, kind, kind_name, rates, seconds, domain, everything=False):
    """
    Start one subscriber process (relay or node), run every rate; return rows.
    ``everything``: the receiver subscribes to every output of the node too.
    """
    from sensor_msgs.msg import PointCloud2
    from trajectory_msgs.msg import JointTrajectory
    env = _env(domain)
    log = tempfile.TemporaryFile('w+')   # not a pipe: a full pipe would block it
    proc = subprocess.Popen(command, env=env, stderr=log)
    rx = Receiver(domain, topic, PointCloud2 if topic == '/relay/markers' else JointTrajectory,
                  everything)
    rows = []
    try:
        if not rx.spin_until(lambda: all(s.get_publisher_count() for s in rx.subs), 120.0):
            proc.terminate()
            proc.wait(timeout=30)
            log.seek(0)
            raise SystemExit(f'{" ".join(command[:3])} did not start:\n{log.read()}')
        for rate in rates:
            before = rx.fresh_diagnostics()
            with tempfile.TemporaryDirectory() as folder:
                path = Path(folder) / 'frames.json'
                pub = subprocess.Popen(
                    [sys.executable, __file__, '--publish', kind_name, '--rate', str(rate),
                     '--seconds', str(seconds), '--domain', str(domain), '--out', str(path)],
                    env=env)
                rx.spin_until(lambda: pub.poll() is not None, WARMUP + seconds + 120.0)
                if pub.wait(timeout=30) != 0:
                    raise SystemExit('the publisher failed')
                out = json.loads(path.read_text())
            while True:   # drain: until no output arrived for 1 s
                n = len(rx.arrivals)
                rx.spin_until(lambda: len(rx.arrivals) > n, 1.0)
                if len(rx.arrivals) == n:
                    break
            after = rx.fresh_diagnostics()
            frames = out['frames']
            lat = np.array([rx.arrivals[s] - p for s, p in frames if s in rx.arrivals]) / 1e6
            delta = {k: int(after[k]) - int(before[k]) for k in
                     ('frames_received', 'frames_missed')} if after else {}
            rows.append(dict(rate=rate, achieved=out['achieved_hz'], sent=len(frames),
                             got=len(lat), lat=lat, node=delta))
    finally:
        rx.close()
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:   # a subscriber stuck in its shutdown: measured
            print(f'  {kind_name}: did not stop within 30 s of SIGTERM; killed', flush=True)
            proc.kill()
            proc.wait(timeout=30)
    return rows


def step_p99(kind, model_path, rate, seconds, params):
    """p99 of Pipeline.step (ms) on the frames, with the 'auto' values the search chose."""
    from kc_ros import load_model, load_params, Pipeline
    from kc_ros.core.autotune import chosen_parameters
    overrides = dict(p.split(':=', 1) for p in params)
    p = load_params(ROOT / 'config' / 'kc_node.yaml', overrides=_typed(overrides))
    model = load_model(model_path)
    markers = trial_markers(kind, rate, WARMUP + seconds)
    t = np.arange(len(markers)) / rate
    pipe = Pipeline(model, p)
    if pipe.auto:
        pipe.run(t, markers)
        pipe = Pipeline(model, p.replace(chosen_parameters(pipe.tuned)))
    times = []
    for k in range(len(markers)):
        start = time.perf_counter()
        pipe.step(t[k], markers[k])
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.percentile(times[int(WARMUP * rate):], 99))


def _typed(overrides):
    """-p values as the ROS parameter types (a number with a point is a float)."""
    out = {}
    for k, v in overrides.items():
        try:
            out[k] = int(v) if v.lstrip('-').isdigit() else float(v)
        except ValueError:
            out[k] = v
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--seconds', type=float, default=5.0, help='measured seconds per rate')
    ap.add_argument('--models', nargs='+', choices=sorted(MODELS), default=['fourbar', 'walk'])
    ap.add_argument('--rates', type=float, nargs='+',
                    help='rates (Hz) of every model (default: 500 four-bar, 250 walk, 500 chain)')
    ap.add_argument('--qos-depth', type=int, default=100, help="the node's qos_depth")
    ap.add_argument('--auto', action='store_true',
                    help="smoother.cutoff_hz: auto, the search during the measured frames")
    ap.add_argument('--no-relay', action='store_true', help='measure the node only')
    ap.add_argument('--all-outputs', action='store_true',
                    help='subscribe to all nine outputs, as a recorder does (the node encodes '
                         'and publishes only the topics with subscribers)')
    ap.add_argument('--baseline', metavar='FILE',
                    help='a node script to run instead of kc_ros.ros.node (an earlier '
                         'version, for a before/after), the relay then on rclpy.spin')
    ap.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                    help='a parameter of the node (e.g. method:=ekf); repeatable')
    ap.add_argument('--domain', type=int, default=10 + os.getpid() % 5 * 3,
                    help='ROS_DOMAIN_ID of the first model; +1 for each next one')
    ap.add_argument('--publish', choices=sorted(MODELS), help=argparse.SUPPRESS)
    ap.add_argument('--relay', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--rate', type=float, help=argparse.SUPPRESS)
    ap.add_argument('--plain', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--out', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.publish:
        return publish(args.publish, args.rate, args.seconds, args.domain, args.out)
    if args.relay:
        return relay(args.qos_depth, args.plain)
    for key, value in _env(args.domain).items():
        os.environ.setdefault(key, value)
    from kc_ros import config_path
    print(f'{os.cpu_count()} CPUs; {args.seconds:g} s per rate after {WARMUP:g} s warm-up; '
          f'qos_depth {args.qos_depth}; latency = publication to reception (relay/markers, '
          'consistent/coordinates)' + (f'; node parameters {" ".join(args.param)}'
                                       if args.param else '')
          + ('; auto search during the measurement' if args.auto else '')
          + ('; every output subscribed' if args.all_outputs else
             '; only consistent/coordinates and /diagnostics subscribed')
          + (f'; node {args.baseline}, relay on rclpy.spin' if args.baseline else ''))
    print(f'{"model":<26}{"Hz":>5}{"who":>6}{"sent":>6}{"back":>6}{"lost":>5}{"held":>5}'
          f'{"p50":>7}{"p99":>7}{"max":>7}{"in":>6}{"miss":>5}  (ms)')
    for i, name in enumerate(args.models):
        file, label, default_rate = MODELS[name]
        path = config_path(file)
        if not Path(path).is_file() or (name == 'walk' and not (DATA / WALK).is_file()):
            print(f'{label}: {path} or {DATA / WALK} not found: skipped')
            continue
        rates = args.rates or [default_rate]
        for rate in rates:
            params = list(args.param)
            if args.auto:
                frames = int(round((WARMUP + AUTO_START) * rate))
                params += ['smoother.cutoff_hz:=auto', f'tuning.frames:={frames}']
            script = [args.baseline] if args.baseline else ['-m', 'kc_ros.ros.node']
            node = [sys.executable, *script, '--ros-args', '--params-file',
                    str(ROOT / 'config' / 'kc_node.yaml'), '-p', f'model:={path}', '-p',
                    'diagnostics_period:=0.25', '-p', f'qos_depth:={args.qos_depth}',
                    *[a for p in params for a in ('-p', p)]]
            relay_cmd = [sys.executable, __file__, '--relay', '--qos-depth',
                         str(args.qos_depth)] + (['--plain'] if args.baseline else [])
            runs = [] if args.no_relay else [('relay', relay_cmd, '/relay/markers')]
            runs.append(('node', node, '/consistent/coordinates'))
            p99 = {}
            for who, command, topic in runs:
                print(f'  {label} at {rate:g} Hz: {who} ...', file=sys.stderr, flush=True)
                r, = run_subject(command, topic, None, name, [rate], args.seconds,
                                 args.domain + i, args.all_outputs)
                lat = r['lat']
                held = held_block(lat) if args.auto and who == 'node' else \
                    np.zeros(len(lat), bool)
                timed = lat[~held]
                stats = (np.median(timed), np.percentile(timed, 99), timed.max()) \
                    if len(timed) else (np.nan,) * 3
                p99[who] = stats[1]
                node_in = r['node'].get('frames_received', '')
                missed = r['node'].get('frames_missed', '')
                print(f'{label:<26}{rate:5.0f}{who:>6}{r["sent"]:6d}{r["got"]:6d}'
                      f'{r["sent"] - r["got"]:5d}{int(held.sum()):5d}'
                      f'{stats[0]:7.2f}{stats[1]:7.2f}{stats[2]:7.2f}{node_in:>6}{missed:>5}')
                if r['achieved'] < 0.95 * rate:
                    print(f'    (the publisher reached only {r["achieved"]:.0f} Hz)')
            step = step_p99(name, path, rate, args.seconds, params)
            line = f'{label:<26}{rate:5.0f}  step p99 {step:.3f} ms'
            if 'relay' in p99:
                target = p99['relay'] + 2 * step
                line += (f'; target relay p99 + 2 x step p99 = {target:.2f} ms; node p99 '
                         f'{p99["node"]:.2f} ms = {p99["node"] / target:.2f} x target')
            print(line, flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
