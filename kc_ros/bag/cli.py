"""
kc_bag: offline tools for ROS 2 MCAP bags of kc_ros (DESIGN.md, Bag tool).

Subcommands: one module of `kc_ros.bag` each (process, fourbar, score, info, import
(`mocap_import`), calibrate, plot, replay, record); this one parses the command line.
Errors of the input (a `KcError`) print one line to stderr and exit with status 2; an
interrupt (SIGINT, SIGTERM, SIGHUP) discards the output being written and exits with
130, 143 or 129; `process` exits with 1 if a frame failed with an internal
error (the output is written, as the node keeps running).
"""

import argparse
import importlib
import signal
import sys

from kc_ros.core.atomic import interrupt_on_signals, Interrupted
from kc_ros.core.errors import KcError
from kc_ros.studies.benchmark import PATTERNS

WINDOW_HELP = ('{what}: seconds from the first frame of the trial (e.g. 1.5; in a bag from '
               'the log time of its first input frame, not absolute bag time) or frame:N '
               '(0-based index of a frame of the input); frames from --start up to, not '
               'including, --end are {verb}')
EPILOG = ('Exit status: 0 success, 1 process: internal error in some frame, 2 bad input '
          '(message on stderr), 130 / 143 / 129 interrupted by SIGINT / SIGTERM / SIGHUP (the '
          'output being written is discarded).')


def _window(p, verb):
    """The --start / --end options of a verb that reads a trial."""
    p.add_argument('--start', metavar='T|frame:N',
                   help=WINDOW_HELP.format(what='first frame', verb=verb))
    p.add_argument('--end', metavar='T|frame:N',
                   help=WINDOW_HELP.format(what='end of the window', verb=verb))


ROS_ARGS_EPILOG = ('rcl sees only the arguments after --ros-args (last on the line), '
                   'never the options of kc_bag.')


def _ros_args(p):
    """The trailing ``--ros-args ...`` of replay and record: passed to rcl, nothing else is."""
    p.add_argument('--ros-args', nargs=argparse.REMAINDER, default=[], dest='ros_args',
                   metavar='ARG', help='the rest of the line goes to rcl, e.g. --ros-args '
                   '--log-level debug -r __node:=player (-r FROM:=TO remaps there too)')


def _parser():
    ap = argparse.ArgumentParser(prog='kc_bag', description=__doc__.split('\n\n')[0],
                                 epilog=EPILOG)
    sub = ap.add_subparsers(dest='command', required=True, metavar='COMMAND')

    p = sub.add_parser('process', help='run the pipeline over a bag (the node, offline)')
    p.add_argument('paths', nargs='+', metavar='IN [OUT]',
                   help='input bag (.mcap) and output bag (input topics plus the outputs); '
                   'with -o DIR: every argument is an input (bags, folders of .mcap, glob '
                   'patterns) and each output is DIR/<input name>')
    p.add_argument('-o', '--output-dir', metavar='DIR',
                   help='process several trials, writing DIR/<input name> for each')
    p.add_argument('--jobs', type=int, default=None, metavar='N',
                   help='with -o: trials processed at a time (a process pool; default 1)')
    p.add_argument('--scheduler', metavar='ADDRESS',
                   help="with -o: run the trials on a dask.distributed cluster at ADDRESS "
                   "('local': an embedded LocalCluster of --jobs workers)")
    p.add_argument('--params', metavar='FILE',
                   help='ROS parameters file (config/kc_node.yaml); defaults if omitted')
    p.add_argument('--model', metavar='FILE', help='model file (overrides the model parameter)')
    p.add_argument('--input-topic', default='/markers', help='PointCloud2 topic (/markers)')
    p.add_argument('--zero-lag', action='store_true',
                   help='smooth the whole trial both ways (RTS) before the projection')
    p.add_argument('--views', action='store_true',
                   help='also write the views for RViz/Foxglove (consistent/skeleton, poses, '
                   'joint_states, joint_accelerations)')
    p.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                   help='override one parameter (ROS style, e.g. -p method:=ekf); repeatable')
    p.add_argument('--force', action='store_true', help='overwrite OUT')
    p.add_argument('--progress', action=argparse.BooleanOptionalAction, default=None,
                   help='progress bar on stderr (default: when stderr is a terminal)')
    _window(p, 'processed; the output holds only the window (its frames, their outputs '
            'and the messages of other topics logged from its first frame up to the next '
            'frame after it)')

    p = sub.add_parser('fourbar', help='the four-bar benchmark as a bag, with ground truth')
    p.add_argument('output', metavar='OUT')
    p.add_argument('--noise', choices=PATTERNS, required=True, help='corruption pattern')
    p.add_argument('--seed', type=int, default=0, help='seed of the corruption (0)')
    p.add_argument('--duration', type=float, default=2.0, help='seconds (2: 201 frames)')
    p.add_argument('--frame-id', default='world')
    p.add_argument('--force', action='store_true', help='overwrite OUT')

    p = sub.add_parser('score', help='eta (%%) of /consistent/coordinates against the truth')
    p.add_argument('input', metavar='OUT', help='a processed four-bar bag')
    p.add_argument('--json', action='store_true', help='print JSON')

    sub.add_parser('warm', help="compile the kernels into numba's cache (once per install)")
    p = sub.add_parser('info', help='topics, types, counts, duration, rate')
    p.add_argument('input', metavar='FILE')
    p.add_argument('--json', action='store_true', help='print JSON')

    p = sub.add_parser('import', help='TRC or C3D file to a bag of /markers')
    p.add_argument('source', metavar='FILE', help='.trc or .c3d')
    p.add_argument('output', metavar='OUT')
    p.add_argument('--model', metavar='M', help="the model's markers by name, in model order")
    p.add_argument('--frame-id', default='world')
    p.add_argument('--topic', default='/markers')
    p.add_argument('--force', action='store_true', help='overwrite OUT')
    _window(p, 'imported, stamped at their times in the file')

    p = sub.add_parser('plot', help='raw vs consistent kinematics and segment errors (PNG)')
    p.add_argument('input', metavar='FILE', help='a processed bag')
    p.add_argument('--coordinates', nargs='+', required=True, metavar='NAME',
                   help='coordinate names, e.g. P1.x crank')
    p.add_argument('-o', '--output', required=True, metavar='FIG.png')
    p.add_argument('--model', metavar='FILE', help='the model the bag was processed with')
    p.add_argument('--params', metavar='FILE', help='parameters file naming the model')
    p.add_argument('--input-topic', default='/markers')

    p = sub.add_parser('calibrate',
                       help='fill a model\'s open lengths and body shapes from a trial')
    p.add_argument('input', metavar='TRIAL',
                   help='static or moving trial: a bag of /markers (kc_bag import), TRC or C3D')
    p.add_argument('--model', required=True, metavar='M', help='model file with open lengths')
    p.add_argument('-o', '--output', required=True, metavar='M_calibrated.yaml')
    p.add_argument('--input-topic', default='/markers')
    p.add_argument('--frames', type=int, metavar='N',
                   help='use only the first N frames (of the window)')
    p.add_argument('--min-frames', type=int, metavar='N',
                   help='frames that must see a whole body (its shape) or both ends of an '
                   'open link; fewer refuse it (default 20, or half the frames used when '
                   'fewer than 40)')
    _window(p, 'used')
    p.add_argument('--force', action='store_true', help='overwrite the output')

    p = sub.add_parser('replay', help='publish a bag with its recorded timing',
                       epilog=ROS_ARGS_EPILOG)
    p.add_argument('input', metavar='IN')
    p.add_argument('--rate', type=float, default=1.0, help='speed factor (1)')
    g = p.add_mutually_exclusive_group()
    g.add_argument('--loop', action='store_true', help='start again at the end, until Ctrl-C')
    g.add_argument('--loops', type=int, metavar='N', help='replay N times')
    p.add_argument('--topics', nargs='+', metavar='TOPIC', help='only these topics')
    p.add_argument('--start', type=float, default=0.0, metavar='S',
                   help="begin S seconds after the bag's first log time (0)")
    p.add_argument('--duration', type=float, metavar='S',
                   help='replay only the messages logged in the S seconds from --start')
    p.add_argument('--clock', type=float, nargs='?', const=100.0, metavar='HZ',
                   help='publish /clock (rosgraph_msgs/msg/Clock) from the log times: before '
                   'every message and at least HZ times a second between (100); the '
                   "bag's own /clock is then not replayed")
    p.add_argument('--remap', action='extend', nargs='+', default=[], metavar='FROM:=TO',
                   help='publish topic FROM (or /clock) as TO; repeatable')
    p.add_argument('--wait-for-subscribers', type=int, nargs='?', const=1, default=0,
                   metavar='N', help='first wait until every replayed topic has N matched '
                   'subscribers (bare: 1)')
    p.add_argument('--wait-timeout', type=float, default=30.0, metavar='S',
                   help='the wait for subscribers fails after S seconds (30; inf: no limit)')
    p.add_argument('--delay', type=float, default=0.0, metavar='S',
                   help='then wait S seconds more before the first message')
    _ros_args(p)

    p = sub.add_parser('record', help='record topics of the live graph to a bag',
                       epilog=ROS_ARGS_EPILOG)
    p.add_argument('output', metavar='OUT')
    p.add_argument('--topics', nargs='+', required=True, metavar='TOPIC')
    p.add_argument('--duration', type=float, metavar='S', help='stop after S seconds')
    p.add_argument('--force', action='store_true', help='overwrite OUT')
    _ros_args(p)
    return ap


VERBS = {'process': 'process', 'fourbar': 'fourbar', 'score': 'score', 'info': 'info',
         'import': 'mocap_import', 'plot': 'plot', 'calibrate': 'calibrate',
         'replay': 'replay', 'record': 'record', 'warm': 'warm'}


def _process_form(args, parser):
    """``process IN OUT`` or ``process IN... -o DIR``: which, and its arguments checked."""
    if args.output_dir is None:
        if len(args.paths) != 2 or args.jobs is not None or args.scheduler:
            parser.error('process: give IN OUT, or several inputs with -o DIR '
                         '(--jobs and --scheduler need -o)')
        args.input, args.output = args.paths
        return 'process'
    if args.jobs is not None and not 1 <= args.jobs <= 1024:
        parser.error(f'process: --jobs must be in [1, 1024], got {args.jobs}')
    return 'batch'


def _run(args):
    """Run the verb's module (imported on use: replay and record need an rclpy graph)."""
    verb = VERBS[args.command] if args.command != 'process' else args.form
    module = importlib.import_module(f'kc_ros.bag.{verb}')
    return module.run(args)


def main(argv=None):
    """
    Run kc_bag with ``argv`` (default ``sys.argv[1:]``); return the exit status.

    SIGINT, SIGTERM and SIGHUP interrupt the verb (`kc_ros.core.atomic.interrupt_on_signals`):
    the output being written is discarded (its temporary file removed, an existing
    output left as it was) and the status is 128 + the signal's number.

    Returns
    -------
    int
        0 on success, 2 on bad input or usage, 130 / 143 / 129 if interrupted by SIGINT /
        SIGTERM / SIGHUP.

    """
    try:
        parser = _parser()
        args = parser.parse_args(argv)
        if args.command == 'process':
            args.form = _process_form(args, parser)
    except SystemExit as exc:   # --help (0) or a usage error (2, message printed)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        with interrupt_on_signals():
            return _run(args)
    except KcError as exc:
        print(f'kc_bag {args.command}: error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        print(f'kc_bag {args.command}: interrupted ({signal.Signals(signum).name})',
              file=sys.stderr)
        return 128 + signum


if __name__ == '__main__':
    sys.exit(main())
