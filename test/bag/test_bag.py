"""
Tests of the offline kc_bag verbs (kc_ros.bag), without a ROS graph.

Every bag the tool writes is read back with the independent decoder of
mcap-ros2-support (`decoded`) and its values are checked against oracles: the
benchmark generator, a direct `Pipeline` run, the core study's scores and the
mocap readers.
"""

import dataclasses
import json
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState, PointCloud2, PointField
from std_msgs.msg import Header
from trajectory_msgs.msg import JointTrajectory
import yaml

from kc_ros import load_model, load_params, Pipeline
from kc_ros.bag import main
from kc_ros.bag import plot as plotting
from kc_ros.bag.common import OUTPUT_TOPICS, Progress, VIEW_TOPICS
from kc_ros.core.errors import FrameError
from kc_ros.core.model import calibrate, save_model
from kc_ros.core.params import config_path, parse_override
from kc_ros.core.smoother import WARMUP
from kc_ros.io.bagio import BagWriter
from kc_ros.io.cdr import cloud_from_cdr, FrameEncoder
from kc_ros.io.mocap_files import read_mocap
from kc_ros.ros.conversions import (cloud_from_points, joint_state_from_estimate,
                                    markers_from_cloud, stamp_from_ns, trajectory_from_estimate)
from kc_ros.studies import study as study_module
from kc_ros.studies.benchmark import COORDINATE_NAMES, make_fourbar_trial
from kc_ros.studies.study import study

# lark (under rosidl type support) imports the deprecated sre_parse/sre_constants
pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / 'config' / 'kc_node.yaml'
DATA = ROOT.parent / 'shared' / 'data'
WALK = DATA / 'opensim_gait2392_subject01_walk1.trc'
STATIC = DATA / 'opensim_gait2392_subject01_static.trc'
C3D = DATA / 'c3dorg_Sample01_Eb015pr.c3d'
needs_data = pytest.mark.skipif(
    not (WALK.is_file() and STATIC.is_file() and C3D.is_file()),
    reason=f'real mocap files not found in {DATA} (../shared/data beside the project)')
OUTPUTS = ('/consistent/markers', '/consistent/velocities', '/consistent/accelerations',
           '/consistent/coordinates', '/joint_states')
CLOUDS = {'/consistent/markers': 'points', '/consistent/velocities': 'point_velocities',
          '/consistent/accelerations': 'point_accelerations'}
# Leg triads of the gait2392 marker set (names from the TRC header), not in file order.
LEG_MODEL = {'name': 'right_leg', 'dimension': 3,
             'markers': ['R.Shank.Upper', 'R.Shank.Front', 'R.Shank.Rear',
                         'R.Thigh.Upper', 'R.Thigh.Front', 'R.Thigh.Rear'],
             'bodies': {'thigh': ['R.Thigh.Upper', 'R.Thigh.Front', 'R.Thigh.Rear'],
                        'shank': ['R.Shank.Upper', 'R.Shank.Front', 'R.Shank.Rear']}}


def decoded(path, topics=None):
    """``{topic: [(decoded message, log time, publish time)]}`` by mcap_ros2."""
    out = {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages(topics=topics):
            out.setdefault(channel.topic, []).append((msg, message.log_time,
                                                      message.publish_time))
    return out


def raw_messages(path):
    """``{topic: [(bytes, log time, publish time)]}`` without decoding."""
    out = {}
    with open(path, 'rb') as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append((bytes(message.data), message.log_time,
                                                      message.publish_time))
    return out


def stamp_ns(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def cloud_array(msg):
    """
    (n, 3) float64 of a decoded cloud written by kc_ros: float64 x, y, z, no padding, or
    (consistent/markers) with a UINT8 status after z and point_step 32.
    """
    fields = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    xyz = [('x', 0, 8, 1), ('y', 8, 8, 1), ('z', 16, 8, 1)]
    assert fields in (xyz, xyz + [('status', 24, 2, 1)])
    step = 24 if len(fields) == 3 else 32
    assert (msg.height, msg.point_step, msg.row_step) == (1, step, step * msg.width)
    assert msg.is_bigendian is False
    raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.width, step)
    if step == 32:
        assert (raw[:, 24] <= 4).all() and not raw[:, 25:].any()
    return raw[:, :24].copy().view('<f8').reshape(msg.width, 3)


def run(capsys, *argv):
    """main(argv) -> (exit status, stdout, stderr)."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope='module')
def fourbar_bags(tmp_path_factory):
    """A gaussian four-bar bag (seed 3) and its processed bag."""
    d = tmp_path_factory.mktemp('fourbar')
    raw, out = d / 'raw.mcap', d / 'out.mcap'
    assert main(['fourbar', str(raw), '--noise', 'gaussian', '--seed', '3']) == 0
    assert main(['process', str(raw), str(out), '--params', str(PARAMS)]) == 0
    return raw, out


def fourbar_model():
    return load_model(config_path('fourbar.yaml'))


# ------------------------------------------------------------------------ fourbar

def test_fourbar_bag_holds_the_benchmark_and_its_truth(fourbar_bags):
    truth, markers = make_fourbar_trial('gaussian', seed=3)
    got = decoded(fourbar_bags[0])
    assert set(got) == {'/markers', '/truth/markers', '/truth/velocities',
                        '/truth/accelerations', '/truth/coordinates'}
    want = {'/markers': markers, '/truth/markers': truth.markers,
            '/truth/velocities': truth.marker_velocities,
            '/truth/accelerations': truth.marker_accelerations}
    for topic, values in want.items():
        assert len(got[topic]) == truth.n_frames == 201
        for k, (msg, log_time, publish_time) in enumerate(got[topic]):
            assert stamp_ns(msg) == log_time == publish_time == round(truth.t[k] * 1e9)
            assert msg.header.frame_id == 'world'
            xyz = cloud_array(msg)
            np.testing.assert_array_equal(xyz[:, :2], values[k])
            np.testing.assert_array_equal(xyz[:, 2], 0.0)
    for k, (msg, log_time, _) in enumerate(got['/truth/coordinates']):
        assert stamp_ns(msg) == log_time == round(truth.t[k] * 1e9)
        assert tuple(msg.joint_names) == COORDINATE_NAMES
        (point,) = msg.points
        for key, values in (('positions', truth.q), ('velocities', truth.qd),
                            ('accelerations', truth.qdd)):
            np.testing.assert_array_equal(getattr(point, key), values[k])
        assert list(point.effort) == []


def test_fourbar_duration_and_noise_are_checked(tmp_path, capsys):
    code, out, err = run(capsys, 'fourbar', tmp_path / 'a.mcap', '--noise', 'none',
                         '--duration', '0.5')
    assert code == 0 and '51 frames' in out
    assert len(decoded(tmp_path / 'a.mcap')['/markers']) == 51
    code, _, err = run(capsys, 'fourbar', tmp_path / 'b.mcap', '--noise', 'none',
                       '--duration', '-1')
    assert code == 2 and 'duration' in err and not (tmp_path / 'b.mcap').exists()
    code, _, err = run(capsys, 'fourbar', tmp_path / 'c.mcap', '--noise', 'pink')
    assert code == 2 and 'invalid choice' in err


# ------------------------------------------------------------------------ process

def direct_run(model, params, clouds):
    """A direct Pipeline run over decoded clouds: {stamp ns: Estimate}; drops skipped."""
    pipe = Pipeline(model, params)
    out = {}
    for msg in clouds:
        t = msg.header.stamp.sec + msg.header.stamp.nanosec / 1e9
        try:
            markers = np.frombuffer(bytes(msg.data), '<f8').reshape(-1, 3)
            out[stamp_ns(msg)] = pipe.step(t, markers)
        except (FrameError, ValueError):
            continue
    return out


def check_outputs_equal_direct_run(out_bag, model, estimates):
    got = decoded(out_bag, OUTPUTS)
    for topic in OUTPUTS:
        assert [stamp_ns(m) for m, _, _ in got[topic]] == list(estimates), topic
    for topic, attr in CLOUDS.items():
        for msg, _, _ in got[topic]:
            np.testing.assert_array_equal(cloud_array(msg),
                                          getattr(estimates[stamp_ns(msg)], attr))
    for msg, _, _ in got['/consistent/coordinates']:
        est = estimates[stamp_ns(msg)]
        assert tuple(msg.joint_names) == model.coordinate_names
        (point,) = msg.points
        np.testing.assert_array_equal(point.positions, est.q)
        np.testing.assert_array_equal(point.velocities, est.qd)
        np.testing.assert_array_equal(point.accelerations, est.qdd)
        assert list(point.effort) == []
        assert (point.time_from_start.sec, point.time_from_start.nanosec) == (0, 0)
    for msg, _, _ in got['/joint_states']:
        est = estimates[stamp_ns(msg)]
        assert list(msg.name) == list(model.angle_names)
        np.testing.assert_array_equal(msg.position, est.q[model.angle_index])
        np.testing.assert_array_equal(msg.velocity, est.qd[model.angle_index])
        assert list(msg.effort) == []
    return got


def test_process_equals_a_direct_pipeline_run(fourbar_bags):
    raw, out = fourbar_bags
    model = fourbar_model()
    clouds = [m for m, _, _ in decoded(raw, ['/markers'])['/markers']]
    estimates = direct_run(model, load_params(PARAMS), clouds)
    assert len(estimates) == 201
    got = check_outputs_equal_direct_run(out, model, estimates)
    # log times (and publish times) equal the input's; the frame id is kept
    for topic in OUTPUTS:
        assert [(stamp_ns(m), lt, pt) for m, lt, pt in got[topic]] == [
            (ns, ns, ns) for ns in estimates]
        assert {m.header.frame_id for m, _, _ in got[topic]} == {'world'}


EKF_FIXED = ['-p', 'method:=ekf', '-p', 'kalman.measurement_noise:=0.05',
             '-p', 'kalman.process_noise:=1.2']


@pytest.mark.parametrize('argv, zero_lag, lag_line', [
    (['--zero-lag'] + EKF_FIXED, True, 'outputs zero-lag (whole trial smoothed)'),
    (['-p', 'smoother.lag_frames:=5'] + EKF_FIXED, False,
     'outputs 5 frames behind (fixed-lag smoother)'),
    (['-p', 'smoother.cutoff_hz:=auto'], False, 'outputs causal')])
def test_process_with_lag_zero_lag_or_auto_equals_a_direct_pipeline_run(
        tmp_path, capsys, fourbar_bags, argv, zero_lag, lag_line):
    raw = fourbar_bags[0]
    out = tmp_path / 'o.mcap'
    code, text, err = run(capsys, 'process', raw, out, '--params', PARAMS, *argv)
    assert code == 0, err
    assert '201 frames in (/markers), 201 out, 0 dropped' in text
    assert lag_line in text
    overrides = dict(parse_override(a) for a in argv if ':=' in a)
    model = fourbar_model()
    pipe = Pipeline(model, load_params(PARAMS, overrides), zero_lag=zero_lag)
    clouds = [m for m, _, _ in decoded(raw, ['/markers'])['/markers']]
    estimates = {}
    for msg in clouds:
        t = msg.header.stamp.sec + msg.header.stamp.nanosec / 1e9
        markers = np.frombuffer(bytes(msg.data), '<f8').reshape(-1, 3)
        for est in pipe.push(t, markers, tag=stamp_ns(msg)):
            estimates[est.tag] = est
    for est in pipe.flush():
        estimates[est.tag] = est
    # every frame once, in stamp order, each output stamped with its own input frame
    assert list(estimates) == [stamp_ns(m) for m in clouds]
    check_outputs_equal_direct_run(out, model, estimates)
    if overrides.get('method') == 'ekf':
        assert 'ekf: 0 repartitions, 0 projected updates, 0 restarts' in text
    if 'smoother.cutoff_hz' in overrides:
        assert 'auto values: frames 100' in text
        assert f"smoother.cutoff_hz {pipe.tuned['smoother.cutoff_hz']:.4g}" in text
        assert f"smoother.damping {pipe.tuned['smoother.damping']:.4g}" in text


def test_process_copies_every_input_topic_unchanged(fourbar_bags):
    raw, out = fourbar_bags
    before, after = raw_messages(raw), raw_messages(out)
    for topic, messages in before.items():
        assert after[topic] == messages
    with open(raw, 'rb') as f:
        channels_in = {c.topic: c for c in make_reader(f).get_summary().channels.values()}
    with open(out, 'rb') as f:
        summary = make_reader(f).get_summary()
    channels_out = {c.topic: c for c in summary.channels.values()}
    for topic, channel in channels_in.items():
        assert channels_out[topic].metadata == channel.metadata
        assert channels_out[topic].message_encoding == 'cdr'
    assert set(channels_out) == set(channels_in) | (set(OUTPUT_TOPICS) - set(VIEW_TOPICS))


def test_process_writes_node_diagnostics_about_once_a_second(fourbar_bags):
    diags = decoded(fourbar_bags[1], ['/diagnostics'])['/diagnostics']
    assert [stamp_ns(m) for m, _, _ in diags] == [10**9, 2 * 10**9]   # 2 s of bag time
    (status,) = diags[-1][0].status
    values = {kv.key: kv.value for kv in status.values}
    assert status.name == '/kc_node: kinematic consistency'
    assert status.hardware_id == '/markers'
    assert values['frames_received'] == values['frames_published'] == '201'
    assert values['frames_dropped'] == '0' and values['model'] == 'fourbar'
    assert float(values['residual.position.max']) >= 0.0


def test_process_summary(tmp_path, capsys, fourbar_bags):
    code, out, err = run(capsys, 'process', fourbar_bags[0], tmp_path / 'o.mcap',
                         '--params', PARAMS)
    assert code == 0
    assert '201 frames in (/markers), 201 out, 0 dropped' in out
    assert 'frames/s' in out and 'worst constraint residual' in out
    assert err == ''   # not a terminal: no progress bar


def test_progress_bar_draws_on_a_terminal():
    class Tty:
        text = ''

        def isatty(self):
            return True

        def write(self, s):
            self.text += s

        def flush(self):
            pass

    tty = Tty()
    bar = Progress(10, stream=tty)
    bar.update(5)
    bar.close()
    assert '50.0% 5/10 frames' in tty.text
    quiet = Tty()
    quiet.isatty = lambda: False
    Progress(10, stream=quiet).update(5)
    assert quiet.text == ''


def write_cloud_bag(path, frames):
    """A /markers bag from a list of (stamp ns, CDR bytes or PointCloud2)."""
    with BagWriter(path) as bag:
        bag.add_topic('/markers', PointCloud2, qos='best_effort')
        for ns, msg in frames:
            data = msg if isinstance(msg, bytes) else serialize_message(msg)
            bag.write_serialized('/markers', data, ns)
    return path


def test_bad_frames_are_dropped_with_reasons_and_later_frames_processed(tmp_path, capsys):
    _, markers = make_fourbar_trial('gaussian', seed=1, duration=0.3)
    frames, dt = [], 10_000_000
    for k in range(len(markers)):
        header = Header(stamp=stamp_from_ns(k * dt), frame_id='lab')
        xyz = np.column_stack([markers[k], np.zeros(2)])
        if k == 5:
            xyz = np.vstack([xyz, xyz[:1]])                    # three points
        if k == 9:
            xyz[:] = np.nan                                    # all missing
        msg = cloud_from_points(xyz, header, dtype=np.float32 if k % 2 else np.float64)
        if k == 12:
            msg.header.stamp = stamp_from_ns(11 * dt)          # not after the previous
        if k == 15:
            msg.fields = msg.fields[:2]                        # no z field
        frames.append((k * dt, msg))
    frames.append((31 * dt, b'\x00\x01\x00\x00\xff'))         # not CDR of a cloud
    raw = write_cloud_bag(tmp_path / 'bad.mcap', frames)
    code, out, err = run(capsys, 'process', raw, tmp_path / 'out.mcap', '--params', PARAMS)
    assert code == 0, err
    assert '32 frames in (/markers), 27 out, 5 dropped' in out
    for reason in ('point_count', 'all_missing', 'stamp_order', 'fields', 'undecodable'):
        assert f'dropped 1 x {reason}' in out
    model = fourbar_model()
    pipe = Pipeline(model, load_params(PARAMS))
    estimates = {}
    for k, (ns, msg) in enumerate(frames):
        if k in (5, 9, 12, 15, 31):
            continue
        xyz = np.frombuffer(bytes(msg.data), '<f4' if k % 2 else '<f8').reshape(-1, 3)
        estimates[ns] = pipe.step(ns / 1e9, xyz)
    got = check_outputs_equal_direct_run(tmp_path / 'out.mcap', model, estimates)
    assert {m.header.frame_id for m, _, _ in got['/consistent/markers']} == {'lab'}


def test_reprocessing_replaces_the_old_outputs(tmp_path, capsys, fourbar_bags):
    code, out, _ = run(capsys, 'process', fourbar_bags[1], tmp_path / 'again.mcap',
                       '--params', PARAMS)
    assert code == 0 and 'old output messages replaced' in out
    assert raw_messages(tmp_path / 'again.mcap')['/consistent/coordinates'] == \
        raw_messages(fourbar_bags[1])['/consistent/coordinates']


def test_frame_encoder_bytes_decode_like_conversions(tmp_path):
    """Every kind of CDR the encoder writes, against rclpy and mcap_ros2, for many layouts."""
    rng = np.random.default_rng(7)
    model_2d = fourbar_model()
    model_3d = load_model(dict(LEG_MODEL, markers=LEG_MODEL['markers'][:3],
                               bodies={'shank': LEG_MODEL['markers'][:3]}))
    path = tmp_path / 'enc.mcap'
    written = []
    with BagWriter(path) as bag:
        for topic, kind in (('/c', PointCloud2), ('/s', PointCloud2), ('/t', JointTrajectory),
                            ('/j', JointState)):
            bag.add_topic(topic, kind)
        for k, frame_id in enumerate(['', 'w', 'wo', 'wor', 'worl', 'world', 'mocap_lab7',
                                      'ü-frame']):
            for model in (model_2d, model_3d):
                enc = FrameEncoder(model)
                ns = int(rng.integers(0, 2**31 * 10**9))
                header = Header(stamp=stamp_from_ns(ns), frame_id=frame_id)
                points = rng.normal(size=(model.n_points, 3))
                if k % 3 == 0:
                    points[0] = np.nan
                est = type('E', (), dict(q=rng.normal(size=model.n_coords),
                                         qd=rng.normal(size=model.n_coords),
                                         qdd=rng.normal(size=model.n_coords)))
                head = enc.header(ns, frame_id)
                status = rng.integers(0, 5, model.n_points)
                msgs = {'/c': (enc.cloud(head, points), cloud_from_points(points, header)),
                        '/s': (enc.status_cloud(head, points, status),
                               cloud_from_points(points, header, status=status)),
                        '/t': (enc.trajectory(head, est.q, est.qd, est.qdd),
                               trajectory_from_estimate(est, model, header)),
                        '/j': (enc.joint_state(head, est.q, est.qd),
                               joint_state_from_estimate(est, model, header))}
                for topic, (data, want) in msgs.items():
                    assert deserialize_message(data, type(want)) == want
                    bag.write_serialized(topic, data, len(written))   # log time: order
                    written.append((topic, want))
    got = decoded(path)
    index = {t: 0 for t in ('/c', '/s', '/t', '/j')}
    for topic, want in written:
        msg = got[topic][index[topic]][0]
        index[topic] += 1
        assert stamp_ns(msg) == stamp_ns(want) and msg.header.frame_id == want.header.frame_id
        if topic in ('/c', '/s'):
            assert bytes(msg.data) == bytes(want.data) and msg.is_dense == want.is_dense
            assert (msg.width, msg.row_step) == (want.width, want.row_step)
            assert [f.name for f in msg.fields] == [f.name for f in want.fields]
        elif topic == '/t':
            assert list(msg.joint_names) == list(want.joint_names)
            for key in ('positions', 'velocities', 'accelerations', 'effort'):
                assert list(getattr(msg.points[0], key)) == list(getattr(want.points[0], key))
        else:
            assert list(msg.name) == list(want.name)
            for key in ('position', 'velocity', 'effort'):
                assert list(getattr(msg, key)) == list(getattr(want, key))


def test_cloud_from_cdr_reads_what_rclpy_reads():
    """The fast input path against deserialize_message, on every layout the node accepts."""
    rng = np.random.default_rng(5)
    cases = []
    for frame_id in ('', 'w', 'wor', 'worl', 'ü', 'mocap_room'):
        for dtype in (np.float32, np.float64):
            header = Header(stamp=stamp_from_ns(int(rng.integers(0, 2**31 * 10**9))),
                            frame_id=frame_id)
            pts = rng.normal(size=(4, 3))
            pts[1] = np.nan
            cases.append(cloud_from_points(pts, header, dtype=dtype))
    # extra fields, padding, two rows with row padding, fields out of order
    msg = cloud_from_points(rng.normal(size=(4, 3)), Header(frame_id='x'))
    msg.fields = [PointField(name='intensity', offset=0, datatype=PointField.FLOAT32, count=1),
                  PointField(name='z', offset=20, datatype=PointField.FLOAT32, count=1),
                  PointField(name='x', offset=4, datatype=PointField.FLOAT64, count=1),
                  PointField(name='y', offset=12, datatype=PointField.FLOAT64, count=1)]
    msg.height, msg.width, msg.point_step, msg.row_step = 2, 2, 28, 60
    msg.data = rng.bytes(120)
    cases.append(msg)
    for msg in cases:
        data = serialize_message(msg)
        fast = cloud_from_cdr(data)
        assert fast is not None
        assert (fast.sec, fast.nanosec, fast.frame_id) == (
            msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id)
        full = deserialize_message(data, PointCloud2)
        n = full.width * full.height
        np.testing.assert_array_equal(markers_from_cloud(fast, n), markers_from_cloud(full, n))
        assert bytes(fast.data) == bytes(full.data)
    data = serialize_message(cases[0])
    for bad in (data[:30], data[:-2], b'\x00\x00' + data[2:], b'\x00\x01\x00\x00\xff'):
        assert cloud_from_cdr(bad) is None
    big = cases[0]
    big.is_bigendian = True
    with pytest.raises(FrameError, match='big-endian'):
        markers_from_cloud(cloud_from_cdr(serialize_message(big)), 4)


# ------------------------------------------------------------------------ score

def stamp_times(truth):
    """The frame times a node computes from the bag's stamps: sec + nanosec / 1e9."""
    ns = [round(t * 1e9) for t in truth.t]
    return np.array([ns_ // 10**9 + (ns_ % 10**9) / 1e9 for ns_ in ns])


@pytest.mark.parametrize('pattern', ['gaussian', 'sinusoidal', 'nonstationary'])
def test_score_equals_the_core_study(tmp_path, capsys, monkeypatch, pattern):
    raw, out = tmp_path / 'raw.mcap', tmp_path / 'out.mcap'
    assert main(['fourbar', str(raw), '--noise', pattern, '--seed', '11']) == 0
    # no --params: the defaults, which the study uses too
    assert main(['process', str(raw), str(out)]) == 0
    capsys.readouterr()
    code, text, _ = run(capsys, 'score', out, '--json')
    assert code == 0
    result = json.loads(text)
    assert result['warmup'] == WARMUP and result['frames_scored'] == 201 - WARMUP
    assert result['coordinates'] == list(COORDINATE_NAMES)
    got = np.array([[np.nan if result['eta_percent'][name][key] is None else
                     result['eta_percent'][name][key] for name in COORDINATE_NAMES]
                    for key in ('q', 'qdot', 'qddot')])
    want = study(pattern, seed=11)['Newmark (3.5, 40)']['kcp']
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    # The study steps the pipeline at t = 0.01 k; a bag carries integer ns, and the time a
    # node (and process) takes from a stamp, sec + nanosec / 1e9, is 1 ulp off 0.01 k for
    # 27 of the 201 frames. The agreement above holds while the pipeline is insensitive to
    # that; with the study given the stamps' times it is exact by construction:
    original = study_module.make_fourbar_trial

    def trial_at_stamp_times(*args, **kwargs):
        truth, markers = original(*args, **kwargs)
        return dataclasses.replace(truth, t=stamp_times(truth)), markers

    monkeypatch.setattr(study_module, 'make_fourbar_trial', trial_at_stamp_times)
    want = study(pattern, seed=11)['Newmark (3.5, 40)']['kcp']
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_score_text_names_the_warmup(capsys, fourbar_bags):
    code, out, _ = run(capsys, 'score', fourbar_bags[1])
    assert code == 0
    assert f'199 frames matched by stamp, from frame index {WARMUP} on' in out
    assert 'smoother start' in out and 'crank' in out and 'n/a' in out


def test_score_needs_truth_and_estimates(capsys, fourbar_bags):
    code, _, err = run(capsys, 'score', fourbar_bags[0])
    assert code == 2 and 'no topic /consistent/coordinates (run kc_bag process first)' in err


# ------------------------------------------------------------------------ failures

def test_truncated_input_fails_naming_the_file_and_leaves_no_output(tmp_path, capsys,
                                                                    fourbar_bags):
    data = fourbar_bags[0].read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) * 6 // 10])
    out = tmp_path / 'out.mcap'
    code, _, err = run(capsys, 'process', cut, out, '--params', PARAMS)
    assert code == 2
    assert str(cut) in err and 'truncated or corrupt near byte' in err and 'not written' in err
    assert 'Traceback' not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ['cut.mcap']


def test_corrupt_chunk_fails_and_leaves_no_output(tmp_path, capsys, fourbar_bags):
    data = bytearray(fourbar_bags[0].read_bytes())
    for i in range(len(data) // 3, len(data) // 3 + 64):
        data[i] ^= 0x5A
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    code, _, err = run(capsys, 'process', bad, tmp_path / 'out.mcap', '--params', PARAMS)
    assert code == 2 and str(bad) in err and 'not written' in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bad.mcap']


def test_existing_output_is_not_overwritten_without_force(tmp_path, capsys, fourbar_bags):
    out = tmp_path / 'out.mcap'
    out.write_bytes(b'keep me')
    for argv in (('process', fourbar_bags[0], out, '--params', PARAMS),
                 ('fourbar', out, '--noise', 'none')):
        code, _, err = run(capsys, *argv)
        assert code == 2 and 'file exists' in err
        assert out.read_bytes() == b'keep me'
    code, _, err = run(capsys, 'process', fourbar_bags[0], out, '--params', PARAMS, '--force')
    assert code == 0, err
    assert len(decoded(out)['/consistent/coordinates']) == 201


def test_bad_input_exits_2_with_one_line_and_no_traceback(tmp_path, capsys, fourbar_bags):
    params = tmp_path / 'p.yaml'
    params.write_text(yaml.safe_dump({'kc_node': {'ros__parameters': {
        'smoother': {'gamma': 0.1}}}}))
    code, _, err = run(capsys, 'process', fourbar_bags[0], tmp_path / 'o.mcap',
                       '--params', params)
    assert code == 2 and 'smoother.gamma' in err and 'Traceback' not in err
    code, _, err = run(capsys, 'process', tmp_path / 'none.mcap', tmp_path / 'o.mcap')
    assert code == 2 and 'none.mcap' in err
    code, _, err = run(capsys, 'process', fourbar_bags[0], tmp_path / 'o.mcap',
                       '--input-topic', '/truth/coordinates')
    assert code == 2 and 'not sensor_msgs/msg/PointCloud2' in err
    code, _, err = run(capsys, 'process', fourbar_bags[0], fourbar_bags[0], '--force')
    assert code == 2 and 'must not be the input' in err
    assert not (tmp_path / 'o.mcap').exists()
    assert run(capsys, 'info')[0] == 2                                  # usage error
    assert run(capsys, '--help')[0] == 0


# ------------------------------------------------------------------------ info

def test_info_lists_topics_counts_and_rates(capsys, fourbar_bags):
    code, out, _ = run(capsys, 'info', fourbar_bags[1])
    assert code == 0
    assert 'Duration:    2.000 s' in out and 'Complete:    yes' in out
    for topic in ('/markers', '/truth/coordinates', '/consistent/coordinates', '/diagnostics'):
        assert topic in out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith('/joint_states'))
    assert line.split()[1:4] == ['sensor_msgs/msg/JointState', '201', '100.000']
    code, out, _ = run(capsys, 'info', fourbar_bags[1], '--json')
    d = json.loads(out)
    assert d['topics']['/markers'] == {'type': 'sensor_msgs/msg/PointCloud2', 'count': 201,
                                       'rate_hz': 100.0, 'qos': 'reliable/volatile'}
    assert d['message_count'] == 201 * 10 + 2


def test_info_reports_a_truncated_file(tmp_path, capsys, fourbar_bags):
    data = fourbar_bags[0].read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) // 2])
    code, out, _ = run(capsys, 'info', cut)
    assert code == 0 and 'Complete:    NO' in out and 'truncated or corrupt near byte' in out


# ------------------------------------------------------------------------ import

def check_imported(path, trial, frame_id='world'):
    msgs = decoded(path)['/markers']
    assert len(msgs) == trial.n_frames
    for k, (msg, log_time, _) in enumerate(msgs):
        assert stamp_ns(msg) == log_time == round(trial.t[k] * 1e9)
        assert msg.header.frame_id == frame_id
        np.testing.assert_array_equal(cloud_array(msg), trial.markers[k])   # NaN kept
        assert msg.is_dense == bool(np.isfinite(trial.markers[k]).all())


@needs_data
def test_import_trc_takes_every_marker(tmp_path, capsys):
    out = tmp_path / 'walk.mcap'
    code, text, err = run(capsys, 'import', WALK, out)
    assert code == 0, err
    trial = read_mocap(WALK)
    assert trial.n_markers == 41 and '151 frames of 41 markers at 60 Hz' in text
    check_imported(out, trial)
    np.testing.assert_allclose(np.diff(trial.t), 1 / 60, rtol=1e-12)   # from the file rate
    with open(out, 'rb') as f:
        (channel,) = make_reader(f).get_summary().channels.values()
    assert channel.metadata['kc_ros.marker_names'].split(',') == list(trial.marker_names)


@needs_data
def test_import_c3d_keeps_missing_samples_as_nan(tmp_path, capsys):
    out = tmp_path / 'c3d.mcap'
    code, _, err = run(capsys, 'import', C3D, out, '--frame-id', 'lab')
    assert code == 0, err
    trial = read_mocap(C3D)
    assert np.isnan(trial.markers).any()
    check_imported(out, trial, 'lab')


def write_leg_model(tmp_path, **changes):
    path = tmp_path / 'leg.yaml'
    # written out in full: model files refuse YAML anchors and aliases
    dumper = type('NoAliases', (yaml.SafeDumper,), {'ignore_aliases': lambda self, data: True})
    path.write_text(yaml.dump(dict(LEG_MODEL, **changes), Dumper=dumper))
    return path


@needs_data
def test_import_with_a_model_selects_its_markers_in_model_order(tmp_path, capsys):
    out = tmp_path / 'leg.mcap'
    code, text, err = run(capsys, 'import', WALK, out, '--model', write_leg_model(tmp_path))
    assert code == 0, err
    trial = read_mocap(WALK)
    columns = [trial.marker_names.index(n) for n in LEG_MODEL['markers']]
    check_imported(out, type(trial)(trial.source, LEG_MODEL['markers'], trial.rate_hz,
                                    trial.t, trial.markers[:, columns], trial.units,
                                    trial.first_frame))
    assert 'R.Shank.Upper, R.Shank.Front' in text


@needs_data
def test_import_with_a_marker_the_file_lacks_lists_what_it_has(tmp_path, capsys):
    names = LEG_MODEL['markers'][:2] + ['R.Knee.Lat']
    model = write_leg_model(tmp_path, markers=names, bodies={'b': names})
    code, _, err = run(capsys, 'import', WALK, tmp_path / 'x.mcap', '--model', model)
    assert code == 2 and "['R.Knee.Lat']" in err and 'R.Thigh.Front' in err
    assert 'the file has 41' in err and not (tmp_path / 'x.mcap').exists()


@needs_data
def test_real_gait_import_process_plot(tmp_path, capsys):
    """The walk, with a leg model calibrated on the static trial: rigid triads hold."""
    model = load_model(write_leg_model(tmp_path))
    static = read_mocap(STATIC).select(model.marker_names)
    calibrated, _ = calibrate(model, static.markers)
    model_file = tmp_path / 'leg_calibrated.yaml'
    save_model(calibrated, model_file)
    bag, out = tmp_path / 'walk.mcap', tmp_path / 'walk_out.mcap'
    assert run(capsys, 'import', WALK, bag, '--model', model_file)[0] == 0
    code, text, err = run(capsys, 'process', bag, out, '--model', model_file,
                          '--params', PARAMS)
    assert code == 0, err
    assert '151 frames in (/markers), 151 out, 0 dropped' in text
    model = load_model(model_file)
    points = np.array([cloud_array(m) for m, _, _ in decoded(out)['/consistent/markers']])
    assert np.abs(plotting.segment_errors(model, points)).max() < 1e-5   # 0.01 mm
    png = tmp_path / 'walk.png'
    code, _, err = run(capsys, 'plot', out, '--model', model_file,
                       '--coordinates', 'R.Shank.Upper.y', 'R.Thigh.Front.x', '-o', png)
    assert code == 0, err
    assert png.stat().st_size > 20_000


# ------------------------------------------------------------------------ plot

def test_plot_writes_a_nontrivial_figure(tmp_path, capsys, fourbar_bags):
    from matplotlib.image import imread
    png = tmp_path / 'fig.png'
    code, out, err = run(capsys, 'plot', fourbar_bags[1], '--coordinates', 'P1.x', 'crank',
                         '-o', png, '--params', PARAMS)
    assert code == 0, err
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and png.stat().st_size > 30_000
    image = imread(png)
    assert image.shape[0] > 600 and image.shape[1] > 1000
    colours = {tuple(px) for px in (image[::7, ::7, :3] * 255).astype(int).reshape(-1, 3)}
    assert len(colours) > 50 and image[..., :3].std() > 0.05


def test_plot_refuses_unknown_coordinates(tmp_path, capsys, fourbar_bags):
    code, _, err = run(capsys, 'plot', fourbar_bags[1], '--coordinates', 'knee', '-o',
                       tmp_path / 'f.png')
    assert code == 2 and "['knee']" in err and 'P1.x' in err
    assert not (tmp_path / 'f.png').exists()


def test_raw_coordinates_and_segment_errors():
    model = fourbar_model()
    truth, markers = make_fourbar_trial('none')
    xyz = np.concatenate([markers, np.zeros((len(markers), 2, 1))], axis=2)
    # clean markers: the raw coordinates are the truth, the angles unwrapped past 2 pi
    np.testing.assert_allclose(plotting.raw_coordinates(model, xyz), truth.q, rtol=0,
                               atol=1e-12)
    holes = xyz.copy()
    holes[5, 1] = np.nan                      # P2 missing: its coordinates and the rocker
    raw = plotting.raw_coordinates(model, holes)
    assert np.isnan(raw[5, [2, 3, 5]]).all() and np.isfinite(raw[5, [0, 1, 4]]).all()
    np.testing.assert_allclose(np.delete(raw, 5, axis=0), np.delete(truth.q, 5, axis=0),
                               rtol=0, atol=1e-12)
    true_points = np.concatenate([truth.markers, np.zeros((truth.n_frames, 2, 1))], axis=2)
    assert np.abs(plotting.segment_errors(model, true_points)).max() < 1e-12
    shifted = true_points.copy()
    shifted[:, 0, 0] += 0.5    # P1 moved along x: A-P1 and P1-P2 change, B-P2 does not
    err = plotting.segment_errors(model, shifted)
    assert np.abs(err[:, 0]).max() > 0.1 and np.abs(err[:, 2]).max() < 1e-12
