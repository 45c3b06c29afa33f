"""
``kc_bag record``: record topics of the live graph to a bag (`kc_ros.ros.live`).
"""

import sys

from kc_ros.ros import live


def run(args):
    """``kc_bag record``: the bag is complete when this returns."""
    def ready(topics):
        print(f'kc_bag record: recording {", ".join(topics)}', file=sys.stderr, flush=True)
    result = live.record(args.output, args.topics, duration=args.duration, force=args.force,
                         on_ready=ready, ros_args=args.ros_args)
    print(result.format())
    return 0
