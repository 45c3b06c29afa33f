"""
Start-up of ``kc_bag process`` and of ``kc_node`` in fresh processes, cold vs warm cache.

Cold: an empty numba cache (``NUMBA_CACHE_DIR`` a new folder: every kernel is compiled on
first use, as on the first run after an install without ``kc_bag warm``). Warm: the cache
that ``kc_bag warm`` filled (tools/env.sh runs it once per install). Prints the time of
``kc_bag warm`` itself, then per case:

* ``kc_bag process``: the wall time of processing the four-bar demo bag (201 frames,
  ``config/kc_node.yaml``), start of the process to its exit, and its frames per second;
* ``kc_node``: the time from starting the process to the first ``consistent/coordinates``
  received here, clouds being published to it every 20 ms from the moment it subscribes.

    python bench/bench_startup.py [--domain 29]

All processes share this machine's CPUs: the figures include that contention.
"""

import argparse
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
FRAMES = 201   # of the demo bag (kc_bag fourbar, 2 s at 100 Hz)


def _env(cache, domain):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), ROS_DOMAIN_ID=str(domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH'))
                                          if p))
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env.setdefault('ROS_LOG_DIR', '/tmp/kc_ros_bench_logs')
    return env


def kc_bag(args, env):
    """Run ``kc_bag ARGS`` in a fresh process; its wall time (s)."""
    start = time.perf_counter()
    subprocess.run([sys.executable, '-m', 'kc_ros.bag', *args], env=env, check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def first_node_frame(env, domain):
    """Start kc_node (the four-bar); seconds until its first consistent/coordinates here."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header
    from trajectory_msgs.msg import JointTrajectory

    from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node('kc_bench_startup', context=context)
    pub = node.create_publisher(PointCloud2, '/markers', QoSProfile(depth=10))
    got = []
    node.create_subscription(JointTrajectory, '/consistent/coordinates',
                             lambda msg: got.append(time.perf_counter()), QoSProfile(depth=10))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, '-m', 'kc_ros.ros.node', '--ros-args',
                             '--params-file', str(ROOT / 'config' / 'kc_node.yaml'), '-p',
                             'model:=fourbar.yaml'], env=env, stderr=subprocess.DEVNULL)
    try:
        k, deadline = 0, start + 600.0
        while not got and time.perf_counter() < deadline:
            executor.spin_once(timeout_sec=0.02)
            if pub.get_subscription_count():
                a = 0.3 * k
                m = np.array([[2 * np.cos(a), 2 * np.sin(a), 0.0], [7.0, 4.0, 0.0]])
                pub.publish(cloud_from_points(m, Header(
                    stamp=stamp_from_ns(time.time_ns()), frame_id='world')))
                k += 1
        return got[0] - start if got else float('nan')
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--domain', type=int, default=29, help='ROS_DOMAIN_ID of the node runs')
    args = ap.parse_args(argv)
    print(f'{os.cpu_count()} CPUs; fresh processes; NUMBA_CACHE_DIR a new folder per cold case')
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        bag, out = folder / 'fourbar.mcap', folder / 'out.mcap'
        params = str(ROOT / 'config' / 'kc_node.yaml')
        caches = {name: folder / name for name in ('cold_process', 'cold_node', 'warm')}
        for cache in caches.values():
            cache.mkdir()
        kc_bag(['fourbar', str(bag), '--noise', 'sinusoidal', '--force'],
               _env(folder / 'scratch', args.domain))
        warm = kc_bag(['warm'], _env(caches['warm'], args.domain))
        print(f'kc_bag warm (an empty cache): {warm:.1f} s')
        print(f'{"case":<8}{"kc_bag process s":>18}{"frames/s":>10}{"kc_node first frame s":>23}')
        rows = {}
        for case, (pcache, ncache) in (('cold', (caches['cold_process'], caches['cold_node'])),
                                       ('warm', (caches['warm'], caches['warm']))):
            seconds = kc_bag(['process', str(bag), str(out), '--params', params, '--force'],
                             _env(pcache, args.domain))
            first = first_node_frame(_env(ncache, args.domain), args.domain)
            rows[case] = (seconds, first)
            print(f'{case:<8}{seconds:18.1f}{FRAMES / seconds:10.0f}{first:23.1f}', flush=True)
        (pc, nc), (pw, nw) = rows['cold'], rows['warm']
        print(f'warm / cold: kc_bag process {pw / pc:.2f}, kc_node first frame {nw / nc:.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
