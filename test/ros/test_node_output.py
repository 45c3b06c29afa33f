"""
The node's outputs as serialized bytes (`kc_ros.ros.node_runtime.FrameOutput`).

Published as CDR bytes, received through a real DDS graph (localhost, a ROS_DOMAIN_ID of
its own, 20-28) by typed subscribers: each message equals the one `kc_ros.ros.conversions`
and `kc_ros.ros.views` build for the same estimate, as a subscriber of that message gets it.
"""

import dataclasses
import os
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Header
from trajectory_msgs.msg import JointTrajectory

from kc_ros.core.config_files import config_path
from kc_ros.core.model import load_model
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import Pipeline
from kc_ros.ros.conversions import (cloud_from_points, joint_state_from_estimate,
                                    stamp_from_ns, trajectory_from_estimate)
from kc_ros.ros.node_runtime import FrameOutput
from kc_ros.ros.views import TOPICS as VIEW_TOPICS, ViewBuilder
from kc_ros.studies.synthetic import chain_model, chain_trial

DOMAIN = 20 + (os.getpid() % 3) * 3
KINDS = dict([('consistent/markers', PointCloud2), ('consistent/velocities', PointCloud2),
              ('consistent/accelerations', PointCloud2), ('joint_states', JointState),
              ('consistent/coordinates', JointTrajectory)] + list(VIEW_TOPICS))


def expected(est, model, views):
    """The messages the node built before, in its order (conversions, views)."""
    h = est.tag
    return [('consistent/markers', cloud_from_points(est.points, h, status=est.point_status)),
            ('consistent/velocities', cloud_from_points(est.point_velocities, h)),
            ('consistent/accelerations', cloud_from_points(est.point_accelerations, h)),
            ('joint_states', joint_state_from_estimate(est, model, h)),
            ('consistent/coordinates', trajectory_from_estimate(est, model, h))
            ] + views.messages(est, h)


def as_received(msg):
    """A message as a subscriber gets it (float32 fields rounded, as CDR carries them)."""
    return deserialize_message(serialize_message(msg), type(msg))


def estimates(model, t, markers, frame_ids):
    pipe = Pipeline(model, load_params(None))
    out = []
    for k, (tk, mk) in enumerate(zip(t, markers)):
        est = dataclasses.replace(pipe.step(tk, mk), tag=Header(
            stamp=stamp_from_ns(1_700_000_000 * 10**9 + k * 7_000_001 - (k == 2) * 10**18),
            frame_id=frame_ids[k % len(frame_ids)]))
        if k == 3:   # an unrecoverable point: left out of the skeleton
            points = est.points.copy()
            points[0] = np.nan
            est = dataclasses.replace(est, points=points)
        out.append(est)
    return out


@pytest.fixture(scope='module')
def cases():
    fourbar = load_model(config_path('fourbar.yaml'))
    t = np.arange(6) * 0.01
    m = np.stack([np.array([[2 * np.cos(a), 2 * np.sin(a)], [7.0 + np.cos(a), 4.0]])
                  for a in t * 3])
    chain = chain_model(n_bodies=2, per_body=5)
    tc, mc = chain_trial(duration=0.06, rate=100.0, n_bodies=2, per_body=5)
    return [(fourbar, estimates(fourbar, t, m, ['world', '', 'a_longer_frame_id'])),
            (chain, estimates(chain, tc, mc, ['map', 'x']))]


def test_serialized_messages_equal_the_built_ones(cases):
    """Without DDS: each kind of every frame (first skeleton's DELETEALL included)."""
    for model, ests in cases:
        out, views = FrameOutput(model), ViewBuilder(model)
        for est in ests:
            want, got = expected(est, model, views), out.serialized(est)
            assert [n for n, _ in got] == [n for n, _ in want]
            for (name, data), (_, msg) in zip(got, want):
                assert isinstance(data, bytes)
                assert deserialize_message(data, KINDS[name]) == as_received(msg), name


def test_serialized_topics_wanted_are_those_of_all(cases):
    """Only the topics asked for, the bytes and order of all of them (fresh outputs each)."""
    for model, ests in cases:
        whole = FrameOutput(model)
        everything = [whole.serialized(est) for est in ests]
        for wanted in ({'consistent/coordinates'}, {'consistent/skeleton', 'joint_states'},
                       set(KINDS), set()):
            out = FrameOutput(model)
            for est, full in zip(ests, everything):
                assert out.serialized(est, wanted) == [(n, b) for n, b in full if n in wanted]


def test_serialized_publishing_through_dds(cases):
    model, ests = cases[1]   # 3D: bodies, poses, angles
    pub_ctx, sub_ctx = Context(), Context()
    rclpy.init(context=pub_ctx, domain_id=DOMAIN)
    rclpy.init(context=sub_ctx, domain_id=DOMAIN)
    try:
        sender = rclpy.create_node('kc_test_bytes_out', context=pub_ctx)
        receiver = rclpy.create_node('kc_test_bytes_in', context=sub_ctx)
        qos = QoSProfile(depth=100)
        pubs = {n: sender.create_publisher(k, n, qos) for n, k in KINDS.items()}
        got = {n: [] for n in KINDS}
        subs = [receiver.create_subscription(k, n, got[n].append, qos)
                for n, k in KINDS.items()]
        executor = SingleThreadedExecutor(context=sub_ctx)
        executor.add_node(receiver)

        def spin_until(condition, timeout):
            deadline = time.monotonic() + timeout
            while not condition() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            return condition()
        assert spin_until(lambda: all(p.get_subscription_count() for p in pubs.values())
                          and all(s.get_publisher_count() for s in subs), 20.0)
        time.sleep(0.3)
        out, views = FrameOutput(model), ViewBuilder(model)
        want = {n: [] for n in KINDS}
        for est in ests:
            for name, data in out.serialized(est):
                pubs[name].publish(data)
            for name, msg in expected(est, model, views):
                want[name].append(as_received(msg))
        assert spin_until(lambda: all(len(got[n]) == len(ests) for n in KINDS), 20.0), \
            {n: len(v) for n, v in got.items()}
        for name in KINDS:
            assert got[name] == want[name], name
        executor.shutdown()
    finally:
        rclpy.shutdown(context=pub_ctx)
        rclpy.shutdown(context=sub_ctx)
