"""
CPU time per frame of the live node's frame callback, against Pipeline.step alone.

A figure that contention on a shared machine leaves alone (thread CPU time, not wall
time): ``KcNode._on_markers`` (conversion, the stream, the output messages, publishing;
one process) fed the clouds of bench/bench_node.py, and `Pipeline.step` on the same
frames. The node encodes and publishes only the outputs with subscribers:
``--subscribed`` says which count as subscribed (default all nine, as a recorder of every
topic; ``coordinates``: consistent/coordinates alone; ``none``). ``--node FILE``
measures the node class of another node module (an earlier version, for a before/after).

    python bench/bench_node_cpu.py [--models fourbar walk] [--node FILE]
                                   [--subscribed all|coordinates|none]
"""

import argparse
import importlib.util
from pathlib import Path
import sys
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

from bench_node import MODELS, trial_markers  # noqa: E402


def node_class(path):
    if path is None:
        from kc_ros.ros.node import KcNode
        return KcNode
    spec = importlib.util.spec_from_file_location('kc_node_other', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.KcNode


class Subscribers:
    """Stands for a publisher in the node's subscriber check."""

    def __init__(self, subscribed):
        self.count = int(subscribed)

    def get_subscription_count(self):
        return self.count


def cpu_ms(fn, items, skip):
    out = []
    for item in items:
        start = time.thread_time_ns()
        fn(item)
        out.append(time.thread_time_ns() - start)
    return np.array(out[skip:]) * 1e-6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--models', nargs='+', choices=sorted(MODELS), default=['fourbar', 'walk'])
    ap.add_argument('--seconds', type=float, default=4.0)
    ap.add_argument('--node', metavar='FILE', help='another node module (its KcNode)')
    ap.add_argument('--domain', type=int, default=33)
    ap.add_argument('--subscribed', choices=('all', 'coordinates', 'none'), default='all',
                    help='the outputs counted as subscribed')
    args = ap.parse_args(argv)
    import rclpy
    from std_msgs.msg import Header

    from kc_ros import config_path, load_model, load_params, Pipeline
    from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
    cls = node_class(args.node)
    print(f'thread CPU ms per frame (p50 / p99){" of " + args.node if args.node else ""}; '
          f'outputs subscribed: {args.subscribed}')
    for name in args.models:
        file, label, rate = MODELS[name]
        path = config_path(file)
        markers = trial_markers(name, rate, args.seconds)
        skip = int(rate)   # the first second: not measured
        rclpy.init(args=['kc_node', '--ros-args', '-p', f'model:={path}'],
                   domain_id=args.domain)
        try:
            node = cls()
            if hasattr(node, '_outputs'):     # the subscribers the node sees
                node._outputs = [(n, Subscribers(args.subscribed == 'all' or (
                    args.subscribed == 'coordinates' and n == 'consistent/coordinates')))
                    for n, _ in node._outputs]
            clouds = [cloud_from_points(m, Header(stamp=stamp_from_ns(
                10**18 + round(k * 1e9 / rate)), frame_id='bench'))
                for k, m in enumerate(markers)]
            frame = cpu_ms(lambda c: node._on_markers(c, {}), clouds, skip)
            node.destroy_node()
        finally:
            rclpy.shutdown()
        pipe = Pipeline(load_model(path), load_params(ROOT / 'config' / 'kc_node.yaml'))
        t = np.arange(len(markers)) / rate
        step = cpu_ms(lambda k: pipe.step(t[k], markers[k]), range(len(markers)), skip)
        print(f'{label:<26} node frame {np.median(frame):6.3f} / {np.percentile(frame, 99):6.3f}'
              f'   step {np.median(step):6.3f} / {np.percentile(step, 99):6.3f}'
              f'   node - step (p50) {np.median(frame) - np.median(step):6.3f}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
