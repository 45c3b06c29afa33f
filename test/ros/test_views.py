"""
Tests of kc_ros.ros.views (skeleton, body poses, joint states and accelerations), of the
shipped RViz and Foxglove configurations, of ``kc_bag process`` writing the views, and of
the live node publishing them (a ROS_DOMAIN_ID of the block `test_node.new_domain`
reserves, one per node process).
"""

import json
import os
from pathlib import Path
import subprocess
import sys
import time

from geometry_msgs.msg import PoseArray
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64MultiArray, Header
from visualization_msgs.msg import Marker, MarkerArray
import yaml

from kc_ros import load_model, load_params, Pipeline
from kc_ros.bag.common import INPUT_TOPIC, OUTPUT_TOPICS
from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
from kc_ros.ros.views import (body_poses, IDENTITY, LINKS_NS, quaternion_from_matrix,
                              TOPICS, ViewBuilder)

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / 'config'
FOURBAR = CONFIG / 'fourbar.yaml'
GAIT = CONFIG / 'gait2392_lower_calibrated.yaml'
HEADER = Header(stamp=stamp_from_ns(1_700_000_000 * 10**9), frame_id='world')
NODE_TOPICS = {t.lstrip('/') for t in OUTPUT_TOPICS} | {INPUT_TOPIC.lstrip('/')}


class _Est:
    """The fields of an Estimate the views read."""

    def __init__(self, model, points, rng):
        self.points = points
        self.q, self.qd, self.qdd = rng.normal(size=(3, model.n_coords))


def _rows(model, points):
    return np.vstack([points, model.fixed])


def _segments(array, ns=None):
    """{frozenset of two rounded endpoints} of the LINE_LISTs of a MarkerArray."""
    out = set()
    for m in array.markers:
        if m.type == Marker.LINE_LIST and (ns is None or m.ns == ns):
            p = [(round(q.x, 9), round(q.y, 9), round(q.z, 9)) for q in m.points]
            out |= {frozenset(p[i:i + 2]) for i in range(0, len(p), 2)}
    return out


def _model_segments(model, points, source=None):
    rows = _rows(model, points)
    return {frozenset(tuple(np.round(rows[i], 9)) for i in pair)
            for pair, s in zip(model.pairs, model.pair_sources)
            if (source is None or s == source) and np.isfinite(rows[pair]).all()}


def _placed(model, rng):
    """Consistent points of a random configuration of the fourbar-like models (no NaN)."""
    return rng.normal(size=(model.n_points, 3)) * (model.dimension == 3 or
                                                   np.array([1.0, 1.0, 0.0]))


# -- skeleton ----------------------------------------------------------------------------
def test_fourbar_skeleton_lines_are_the_model_links():
    model, rng = load_model(FOURBAR), np.random.default_rng(1)
    points = _placed(model, rng)
    views = ViewBuilder(model)
    first, second = views.skeleton(points, HEADER), views.skeleton(points, HEADER)
    assert first.markers[0].action == Marker.DELETEALL
    assert all(m.action == Marker.ADD for m in second.markers)
    assert _segments(second) == _model_segments(model, points) and len(_segments(second)) == 3
    spheres = [m for m in second.markers if m.type == Marker.SPHERE_LIST]
    assert [m.ns for m in spheres] == [LINKS_NS]   # the four-bar has no bodies
    assert len(spheres[0].points) == model.n_points + len(model.fixed_names)
    for m in second.markers:
        assert m.frame_locked and m.header.frame_id == 'world'
        assert m.header.stamp == HEADER.stamp and m.scale.x > 0 and m.color.a == 1.0


def test_gait2392_skeleton_has_a_namespace_per_body_with_its_distances():
    model, rng = load_model(GAIT), np.random.default_rng(2)
    points = rng.normal(size=(model.n_points, 3))
    array = ViewBuilder(model).skeleton(points, HEADER)
    adds = [m for m in array.markers if m.action == Marker.ADD]
    assert {m.ns for m in adds} == set(model.bodies)
    assert len({(m.ns, m.id) for m in adds}) == len(adds)
    for body, names in model.bodies.items():
        assert _segments(array, body) == _model_segments(model, points, body)
        sphere = next(m for m in adds if m.ns == body and m.type == Marker.SPHERE_LIST)
        assert len(sphere.points) == len(names)
    assert _segments(array) == _model_segments(model, points)
    colours = {(m.color.r, m.color.g, m.color.b) for m in adds}
    assert len(colours) == len(model.bodies)


def test_skeleton_leaves_out_nan_points_and_their_lines():
    model, rng = load_model(GAIT), np.random.default_rng(3)
    points = rng.normal(size=(model.n_points, 3))
    gone = model.point_names.index('RKJC')   # in r_thigh and r_shank
    points[gone] = np.nan
    array = ViewBuilder(model).skeleton(points, HEADER)
    for m in array.markers:
        assert all(np.isfinite([p.x, p.y, p.z]).all() for p in m.points)
    n_pairs = sum(gone not in pair for pair in model.pairs)
    assert len(_segments(array)) == n_pairs == len(_model_segments(model, points))
    spheres = sum(len(m.points) for m in array.markers if m.type == Marker.SPHERE_LIST)
    assert spheres == sum(len(p) for p in model.bodies.values()) - 2


# -- poses -------------------------------------------------------------------------------
def _pose_maps(pose, shape):
    R = Rotation.from_quat(pose[3:]).as_matrix()
    return shape @ R.T + pose[:3]


@pytest.mark.parametrize('missing', [0, 1, 2])
def test_gait2392_poses_map_each_shape_onto_its_points(missing):
    """Each body placed alone (the others NaN: identity), with 0-2 of its points missing."""
    model, rng = load_model(GAIT), np.random.default_rng(4 + missing)
    index = {n: i for i, n in enumerate(model.point_names)}
    names = tuple(model.bodies)
    for k, body in enumerate(names):
        R = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
        t = rng.normal(size=3)
        target = model.shapes[body] @ R.T + t
        points = np.full((model.n_points, 3), np.nan)
        rows = [index[p] for p in model.bodies[body]]
        points[rows] = target
        points[rows[:missing]] = np.nan
        got_names, poses, valid = body_poses(model, points)
        assert got_names == names
        assert valid.tolist() == [j == k for j in range(len(names))]
        assert np.abs(_pose_maps(poses[k], model.shapes[body]) - target).max() < 1e-9
        others = np.delete(poses, k, axis=0)
        assert (others == np.array(IDENTITY)).all()
        msg = ViewBuilder(model).poses(points, HEADER)
        assert len(msg.poses) == len(names) and msg.header.frame_id == 'world'
        p = msg.poses[k]
        assert np.allclose([p.position.x, p.position.y, p.position.z, p.orientation.x,
                            p.orientation.y, p.orientation.z, p.orientation.w], poses[k])


def test_bodies_with_fewer_than_three_points_or_collinear_ones_get_the_identity():
    model = load_model(GAIT)
    index = {n: i for i, n in enumerate(model.point_names)}
    points = np.full((model.n_points, 3), np.nan)
    pelvis = [index[p] for p in model.bodies['pelvis']]
    points[pelvis[:2]] = model.shapes['pelvis'][:2]
    _, poses, valid = body_poses(model, points)
    assert not valid.any() and (poses == np.array(IDENTITY)).all()
    assert body_poses(load_model(FOURBAR), np.zeros((2, 3)))[0] == ()   # 2D: none


def test_quaternion_from_matrix_matches_scipy_also_near_half_turns():
    rng = np.random.default_rng(5)
    rotations = list(Rotation.random(200, random_state=6)) + [
        Rotation.from_rotvec(np.pi * (1 - 1e-12) * axis / np.linalg.norm(axis))
        for axis in rng.normal(size=(20, 3))] + [Rotation.identity()]
    for r in rotations:
        q = quaternion_from_matrix(r.as_matrix())
        assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0
        assert np.abs(Rotation.from_quat(q).as_matrix() - r.as_matrix()).max() < 1e-12


# -- coordinates ---------------------------------------------------------------------------
@pytest.mark.parametrize('path', [FOURBAR, GAIT])
def test_joint_state_and_accelerations_hold_all_coordinates(path):
    model, rng = load_model(path), np.random.default_rng(7)
    est = _Est(model, rng.normal(size=(model.n_points, 3)), rng)
    msgs = dict(ViewBuilder(model).messages(est, HEADER))
    assert list(msgs) == [t for t, _ in TOPICS]
    js, acc = msgs['consistent/joint_states'], msgs['consistent/joint_accelerations']
    assert isinstance(js, JointState) and isinstance(acc, Float64MultiArray)
    assert list(js.name) == list(model.coordinate_names) and js.header.frame_id == 'world'
    assert np.array_equal(js.position, est.q) and np.array_equal(js.velocity, est.qd)
    assert len(js.effort) == 0
    assert np.array_equal(acc.data, est.qdd) and acc.layout.data_offset == 0
    (dim,) = acc.layout.dim
    assert dim.label.split(',') == list(model.coordinate_names)
    assert dim.size == dim.stride == model.n_coords


# -- shipped configurations ----------------------------------------------------------------
def _rviz_topics():
    data = yaml.safe_load((CONFIG / 'kc_ros.rviz').read_text())
    return {d['Class']: d for d in data['Visualization Manager']['Displays']}, [
        d['Topic']['Value'] for d in data['Visualization Manager']['Displays'] if 'Topic' in d]


def test_rviz_config_shows_the_node_topics():
    displays, topics = _rviz_topics()
    assert {t.lstrip('/') for t in topics} <= NODE_TOPICS
    assert {'consistent/skeleton', 'consistent/poses', 'markers', 'consistent/markers'} <= \
        {t.lstrip('/') for t in topics}
    assert displays['rviz_default_plugins/MarkerArray']['Topic']['Value'] == \
        '/consistent/skeleton'
    assert displays['rviz_default_plugins/PoseArray']['Topic']['Value'] == '/consistent/poses'


def test_foxglove_layout_shows_the_node_topics():
    data = json.loads((CONFIG / 'kc_ros.foxglove.json').read_text())
    panels = data['configById']
    three_d = next(v for k, v in panels.items() if k.startswith('3D!'))
    plot = next(v for k, v in panels.items() if k.startswith('Plot!'))
    named = set(three_d['topics']) | {p['value'].split('.')[0] for p in plot['paths']}
    named |= {v[key] for v in panels.values() for key in ('topicPath', 'topicToRender')
              if key in v}
    assert {t.lstrip('/') for t in named} <= NODE_TOPICS
    assert {'/consistent/skeleton', '/consistent/poses', '/markers',
            '/consistent/markers'} <= set(three_d['topics'])
    assert {p['value'].split('.')[0] for p in plot['paths']} == {'/joint_states'}
    ids = json.dumps(data['layout'])
    assert all(k in ids for k in panels)   # every panel is placed


# -- the bag tool ------------------------------------------------------------------------
def test_process_writes_the_views(tmp_path):
    from kc_ros.bag.fourbar import fourbar
    from kc_ros.bag.process import process
    bag, out = tmp_path / 'in.mcap', tmp_path / 'out.mcap'
    fourbar(bag, 'gaussian', duration=0.5)
    process(bag, out, params=CONFIG / 'kc_node.yaml', views=True)
    got = {}
    with open(out, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages():
            got.setdefault(channel.topic, []).append(msg)
    n = len(got['/consistent/markers'])
    assert n > 10 and all(len(got['/' + t]) == n for t, _ in TOPICS)
    model = load_model(FOURBAR)
    first, last = got['/consistent/skeleton'][0], got['/consistent/skeleton'][-1]
    assert first.markers[0].action == Marker.DELETEALL
    assert all(m.action == Marker.ADD for m in last.markers)
    cloud = got['/consistent/markers'][-1]
    pts = np.frombuffer(bytes(cloud.data), np.uint8).reshape(cloud.width, -1)[:, :24]
    pts = pts.copy().view('<f8').reshape(-1, 3)
    assert _segments(last) == _model_segments(model, pts)
    js = got['/consistent/joint_states'][-1]
    assert list(js.name) == list(model.coordinate_names)
    assert (js.header.stamp.sec, js.header.stamp.nanosec) == \
        (cloud.header.stamp.sec, cloud.header.stamp.nanosec)


# -- the live node -------------------------------------------------------------------------
def test_node_publishes_the_views_with_their_types(tmp_path):
    from test_node import new_domain    # the locked block of the node tests (100-199)
    domain = new_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH'))
                                          if p))
    params = load_params(CONFIG / 'kc_node.yaml')
    pipe = Pipeline(load_model(params.model_path()), params)   # numba cache for the node
    pipe.step(0.0, np.array([[2.0, 0.0, 0.0], [7.0, 4.0, 0.0]]))
    log = tmp_path / 'kc_node.stderr'
    with open(log, 'w') as err:
        proc = subprocess.Popen([sys.executable, '-m', 'kc_ros.ros.node', '--ros-args',
                                 '--params-file', str(CONFIG / 'kc_node.yaml')],
                                cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=err)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = rclpy.create_node('kc_views_test', context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        got = {t: [] for t, _ in TOPICS}
        subs = [node.create_subscription(kind, topic, got[topic].append, QoSProfile(depth=100))
                for topic, kind in TOPICS]
        pub = node.create_publisher(PointCloud2, 'markers', QoSProfile(depth=100))
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() == 0 or any(s.get_publisher_count() == 0
                                                       for s in subs):
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            executor.spin_once(timeout_sec=0.1)
        t0 = 1_700_000_000 * 10**9
        # Our readers see the node's writers before its writers always see our readers (DDS
        # matches the two ends apart): the first outputs of a topic may be lost, so clouds
        # go on (at most 200) until every topic has had 15.
        for k in range(200):
            theta = 0.1 * k
            markers = np.array([[2 * np.cos(theta), 2 * np.sin(theta), 0.0], [7.0, 4.0, 0.0]])
            pub.publish(cloud_from_points(markers, Header(stamp=stamp_from_ns(t0 + k * 10**7),
                                                          frame_id='world')))
            executor.spin_once(timeout_sec=0.01)
            if k >= 19 and all(len(v) >= 15 for v in got.values()) \
                    or time.monotonic() > deadline:
                break
        while any(len(v) < 15 for v in got.values()) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        types = dict(TOPICS)
        for topic, messages in got.items():
            assert len(messages) >= 15, (topic, log.read_text())
            assert all(isinstance(m, types[topic]) for m in messages)
        assert isinstance(got['consistent/skeleton'][0], MarkerArray)
        # DELETEALL opens the node's stream: only in the first array it sent (which this
        # test may miss, and the node may not get the first clouds, if matching is late)
        for arr in got['consistent/skeleton'][1:]:
            assert not any(m.action == Marker.DELETEALL for m in arr.markers)
        assert not any(m.action == Marker.DELETEALL
                       for m in got['consistent/skeleton'][0].markers[1:])
        assert all(m.header.frame_id == 'world' for m in got['consistent/skeleton'][-1].markers)
        assert isinstance(got['consistent/poses'][0], PoseArray)
        js = got['consistent/joint_states'][-1]
        assert list(js.name) == list(load_model(FOURBAR).coordinate_names)
        assert len(got['consistent/joint_accelerations'][-1].data) == len(js.name)
        advertised = {name.lstrip('/') for name, _ in node.get_topic_names_and_types()}
        assert {t.lstrip('/') for t in _rviz_topics()[1]} <= advertised | {'markers'}
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        proc.terminate()
        proc.wait(timeout=30)
