"""
``kc_bag replay``: publish a bag on the live graph with its recorded timing (`kc_ros.ros.live`).
"""

from kc_ros.ros import live


def run(args):
    """``kc_bag replay``: exit status 130 if interrupted."""
    result = live.replay(args.input, rate=args.rate, loop=args.loop, topics=args.topics,
                         wait_for_subscribers=args.wait_for_subscribers, delay=args.delay,
                         wait_timeout=args.wait_timeout, clock=args.clock, start=args.start,
                         duration=args.duration, loops=args.loops, remap=args.remap,
                         ros_args=args.ros_args)
    print(result.format())
    return 130 if result.interrupted else 0
