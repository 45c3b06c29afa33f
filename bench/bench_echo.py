"""
Baseline for the node's latency: a do-nothing rclpy echo node against kc_node.

Publishes four-bar marker clouds at one rate from this process (busy-wait
pacing), and receives ``consistent/coordinates`` from either a minimal rclpy
node that only copies the header into an empty JointTrajectory (``echo``) or
kc_node, in a subprocess, on its own ROS_DOMAIN_ID. The difference between
the two is what kc_ros costs; what they share is rclpy, the DDS and this
machine.

    python bench/bench_echo.py [--rate 500] [--frames 2500]
"""

import argparse
import os
from pathlib import Path
import subprocess
import sys
import threading
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def echo():
    """The do-nothing node: markers in, the same header out on consistent/coordinates."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from trajectory_msgs.msg import JointTrajectory
    rclpy.init()
    node = rclpy.create_node('echo')
    pub = node.create_publisher(JointTrajectory, 'consistent/coordinates',
                                QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))

    def copy(msg):
        out = JointTrajectory()
        out.header = msg.header
        pub.publish(out)
    node.create_subscription(PointCloud2, 'markers', copy,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    try:
        rclpy.spin(node)
    except BaseException:
        pass


def drive(cmd, rate, frames, domain):
    """Start `cmd`, publish `frames` clouds at `rate`; return latencies (ms) of the replies."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header
    from trajectory_msgs.msg import JointTrajectory

    from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns, stamp_to_ns
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.DEVNULL)
    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node('drive', context=context)
    pub = node.create_publisher(PointCloud2, 'markers',
                                QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    arrivals = {}
    node.create_subscription(
        JointTrajectory, 'consistent/coordinates',
        lambda m: arrivals.__setitem__(stamp_to_ns(m.header.stamp), time.time_ns()),
        QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    try:
        deadline = time.time() + 120.0
        while pub.get_subscription_count() == 0 and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(2.0)                       # the node's start, then a quiet moment
        points = np.array([[2.0, 0.0, 0.0], [8.4375, 4.74, 0.0]])
        sent = {}
        start = time.perf_counter()
        period_ns = int(round(1e9 / rate))
        for k in range(frames):
            while time.perf_counter() < start + k / rate:
                pass
            stamp = 10**9 + k * period_ns
            msg = cloud_from_points(points + 1e-4 * k,
                                    Header(frame_id='world', stamp=stamp_from_ns(stamp)))
            sent[stamp] = time.time_ns()
            pub.publish(msg)
        time.sleep(1.0)
        return np.array([arrivals[s] - p for s, p in sent.items() if s in arrivals]) / 1e6
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        proc.terminate()
        proc.wait(timeout=30)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--rate', type=float, default=500.0)
    ap.add_argument('--frames', type=int, default=2500)
    ap.add_argument('--echo', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo:
        echo()
        return 0
    domain = 150 + os.getpid() % 30
    runs = (('rclpy echo (no processing)', [sys.executable, __file__, '--echo']),
            ('kc_node, four-bar', [sys.executable, '-m', 'kc_ros.ros.node', '--ros-args',
                                   '--params-file', str(ROOT / 'config' / 'kc_node.yaml')]))
    print(f'{args.frames} frames at {args.rate:g} Hz; latency = publication to reception')
    for label, cmd in runs:
        lat = drive(cmd, args.rate, args.frames, domain)
        print(f'{label:<28} received {len(lat)} of {args.frames}: median {np.median(lat):.2f} '
              f'ms, p99 {np.percentile(lat, 99):.2f} ms, max {lat.max():.1f} ms')
    return 0


if __name__ == '__main__':
    sys.exit(main())
