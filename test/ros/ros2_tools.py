"""
What the tests of the real ROS 2 tools share: the reason to skip, a package prefix, domains
(and, for every test of a live graph, `call_answered`).

The ``ros2`` command line and ``launch``/``launch_ros`` are not on PyPI; tools/test.sh
adds them from ../shared/ros2 (``bash ../shared/ros2/setup.sh .venv``) and tools/env.sh
sources their workspace. `MISSING` says why these tests cannot run, or is None.

``ros2 run``, ``ros2 launch kc_ros ...`` and ``launch_ros.actions.Node(package='kc_ros',
executable='kc_node')`` look the package up in the ament index of ``AMENT_PREFIX_PATH``
and the executable in ``<prefix>/lib/kc_ros``, the layout of a colcon install, which
``pip install -e`` does not make. `make_prefix` builds that layout in a folder: the index
marker, ``share/kc_ros`` (copies of package.xml and launch/, a link to config/) and
``lib/kc_ros/kc_node``, a wrapper of the venv's ``kc_node``.
"""

import itertools
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from kc_ros.ros.conversions import cloud_from_points, markers_from_cloud, stamp_from_ns
from kc_ros.ros.conversions import stamp_to_ns

ROOT = Path(__file__).resolve().parents[2]
SHARED_ROS2 = ROOT.parent / 'shared' / 'ros2'
FRAME_ID = 'mocap'
DT_NS = 10_000_000   # 100 Hz
# Domain ids 40-69 (the node tests use 100-195, the live tools 200-232): 10 per session.
_DOMAINS = itertools.count(40 + (os.getpid() % 3) * 10)


def _missing():
    try:   # launch_ros needs composition_interfaces, which the workspace has
        import launch_ros.actions  # noqa: F401
        have = shutil.which('ros2') is not None
    except ImportError:
        have = False
    if have:
        return None
    if not SHARED_ROS2.is_dir():
        return (f'the ros2 command line and launch are not installed, and {SHARED_ROS2} '
                f'(where tools/test.sh takes them from) is absent')
    return (f'the ros2 tools of {SHARED_ROS2} are not set up in this environment: run '
            f'bash tools/test.sh (it runs bash ../shared/ros2/setup.sh .venv once) or '
            f'source tools/env.sh after it')


MISSING = _missing()


def new_domain():
    """A ROS_DOMAIN_ID of its own for one graph (one launch, its nodes, the test side)."""
    return next(_DOMAINS)


def kc_node_command():
    """The venv's ``kc_node`` script; ``python -m kc_ros.ros.node`` without it."""
    script = Path(sys.executable).parent / 'kc_node'
    return [str(script)] if script.is_file() else [sys.executable, '-m', 'kc_ros.ros.node']


def make_prefix(folder):
    """
    An install prefix holding the package kc_ros as colcon installs it; return its path.

    Parameters
    ----------
    folder : Path
        Created if needed; the prefix is ``folder / 'prefix'``.

    """
    prefix = Path(folder) / 'prefix'
    index = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True, exist_ok=True)
    (index / 'kc_ros').write_text('')
    share = prefix / 'share' / 'kc_ros'
    share.mkdir(exist_ok=True)
    shutil.copy(ROOT / 'package.xml', share / 'package.xml')
    # ros2 launch finds launch files by a walk of share/kc_ros that does not follow links
    shutil.copytree(ROOT / 'launch', share / 'launch', dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns('__pycache__'))
    if not (share / 'config').exists():
        (share / 'config').symlink_to(ROOT / 'config', target_is_directory=True)
    lib = prefix / 'lib' / 'kc_ros'
    lib.mkdir(parents=True, exist_ok=True)
    quoted = ' '.join(f"'{part}'" for part in kc_node_command())
    (lib / 'kc_node').write_text(f'#!/bin/sh\nexec {quoted} "$@"\n')
    (lib / 'kc_node').chmod(0o755)
    return prefix


def ros_env(domain, prefix):
    """The environment of a process in `domain` that finds kc_ros in `prefix` first."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH')) if p)
    ament = os.pathsep.join(p for p in (str(prefix), os.environ.get('AMENT_PREFIX_PATH'))
                            if p)
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), AMENT_PREFIX_PATH=ament,
                PYTHONPATH=path, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')


def fourbar_markers():
    """Four-bar markers with Gaussian noise, shape (201, 2, 3), z = 0 (2 s at 100 Hz)."""
    from kc_ros.studies.benchmark import make_fourbar_trial
    _, markers = make_fourbar_trial('gaussian')
    return np.concatenate([markers, np.zeros(markers.shape[:2] + (1,))], axis=2)


def warm_kernels():
    """Compile (or load) the numba kernels here, so that node processes start in about 1 s."""
    from kc_ros import load_model, load_params, Pipeline
    params = load_params(ROOT / 'config' / 'kc_node.yaml')
    Pipeline(load_model(params.model_path()), params).warm_up()


class Side:
    """
    The test side of a graph: an rclpy Context in `domain`, one node and its executor.

    `listen` records the PointCloud2 messages of a topic in ``clouds[topic]``; `stream`
    publishes frames to several namespaces and waits for their outputs; every wait spins
    the executor until a condition holds or a deadline passes.

    """

    def __init__(self, domain, name='kc_tools_test'):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.clouds = {}

    def listen(self, topic):
        self.clouds[topic] = []
        return self.node.create_subscription(PointCloud2, topic, self.clouds[topic].append,
                                             QoSProfile(depth=1000))

    def spin_until(self, condition, timeout):
        """Spin until condition() is true (return True) or `timeout` seconds pass (False)."""
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def stream(self, namespaces, markers, start_ns, n_counted=60, timeout=30.0):
        """
        Publish `markers` (n_frames, n_markers, 3) on NS/markers of every namespace.

        The first frames go out every 20 ms until every NS/consistent/markers has answered
        (until then a best-effort subscription may miss frames: discovery is not
        symmetric); the next `n_counted` follow at once. Then waits until at least 90 % of
        those have come out everywhere (`timeout` s in all). Returns their stamps (ns).

        """
        deadline = time.monotonic() + timeout
        outputs = [f'{ns}/consistent/markers' for ns in namespaces]
        for topic in outputs:
            self.listen(topic)
        pubs = [self.node.create_publisher(PointCloud2, f'{ns}/markers', QoSProfile(depth=100))
                for ns in namespaces]
        if not self.spin_until(lambda: all(p.get_subscription_count() for p in pubs),
                               timeout):
            raise AssertionError(f'no kc_node subscribed to NS/markers of {namespaces} '
                                 f'within {timeout} s')
        frames = iter(enumerate(markers))

        def publish():
            k, frame = next(frames)
            header = Header(stamp=stamp_from_ns(start_ns + k * DT_NS), frame_id=FRAME_ID)
            for pub in pubs:
                pub.publish(cloud_from_points(frame, header))
            return start_ns + k * DT_NS

        while not all(self.clouds[t] for t in outputs):
            if time.monotonic() > deadline:
                raise AssertionError(f'no output on {outputs} within {timeout} s')
            publish()
            self.spin_until(lambda: False, 0.02)
        stamps = []
        for _ in range(n_counted):
            try:
                stamps.append(publish())
            except StopIteration:
                break
            self.executor.spin_once(timeout_sec=0.002)
        if len(stamps) < 10:
            raise AssertionError(f'{len(markers)} frames: too few left after the first answers')
        self.spin_until(lambda: all(len({stamp_to_ns(c.header.stamp) for c in self.clouds[t]}
                                        & set(stamps)) >= 0.9 * len(stamps) for t in outputs),
                        max(deadline - time.monotonic(), 1.0))
        return stamps

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def check_fourbar_outputs(clouds, stamps, first_ns):
    """
    The consistent/markers clouds of a four-bar stream: its frames, on the model's links.

    At least 90 % of the frames `stamps` (published once the node answered) come out,
    every output has the stamp of a frame published (`first_ns` on) and the input's frame
    id, and the two markers keep the link lengths of config/fourbar.yaml (A = (0, 0),
    B = (10, 0); |A P1| = 2, |P1 P2| = 8, |B P2| = 5) within 1e-6.

    """
    out = {stamp_to_ns(c.header.stamp) for c in clouds}
    assert len(out & set(stamps)) >= 0.9 * len(stamps), \
        f'{len(out & set(stamps))} outputs for {len(stamps)} frames'
    assert all(first_ns <= t <= stamps[-1] and (t - first_ns) % DT_NS == 0 for t in out)
    assert {c.header.frame_id for c in clouds} == {FRAME_ID}
    p = np.array([markers_from_cloud(c, 2) for c in clouds])   # (n, 2, 3)
    lengths = np.stack([np.linalg.norm(p[:, 0, :2], axis=1),
                        np.linalg.norm(p[:, 1, :2] - p[:, 0, :2], axis=1),
                        np.linalg.norm(p[:, 1, :2] - [10.0, 0.0], axis=1)], axis=1)
    np.testing.assert_allclose(lengths, np.broadcast_to([2.0, 8.0, 5.0], lengths.shape),
                               atol=1e-6)


class Launch:
    """``ros2 launch ARGS`` as a subprocess in its own session; its output in a file."""

    def __init__(self, args, env, folder):
        self.log = Path(folder) / 'ros2_launch.log'
        with open(self.log, 'w') as out:
            self.proc = subprocess.Popen(['ros2', 'launch', *map(str, args)], env=env,
                                         cwd=folder, stdin=subprocess.DEVNULL, stdout=out,
                                         stderr=subprocess.STDOUT, start_new_session=True)

    def output(self):
        return self.log.read_text()

    def stop(self, timeout=20.0):
        """Ctrl-C (SIGINT) as a user stops it; return its exit status and output."""
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=timeout), self.output()
        finally:
            self.kill()

    def kill(self):
        """Whatever of the session is left (the launch and its nodes) is killed."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(timeout=30.0)


def call_answered(client, request, spin_until, timeout=10.0, attempts=3):
    """
    The response to ``request`` on a ready service ``client``, asked again where unanswered.

    A ready service has matched our requests, not yet always our side of its responses (DDS
    discovers the two topics apart): a request answered into the void is sent again, as a
    client that waits for its answer would. ``spin_until(condition, timeout)`` spins the
    client's node and says whether ``condition()`` came true in time.
    """
    for _ in range(attempts):
        future = client.call_async(request)
        if spin_until(future.done, timeout):
            return future.result()
        client.remove_pending_request(future)
    raise AssertionError(f'{client.srv_name}: no answer to {attempts} requests of {timeout} s')
