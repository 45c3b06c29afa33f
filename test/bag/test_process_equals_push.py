"""
``kc_bag process`` gives what `Pipeline.push` gives on the same frames, for every method and
lag, whatever conversion of the stamps the direct run uses; and the frames held for the
'auto' values keep their own log times in the output bag.

The output bag is read back with the independent decoder of mcap-ros2-support.
"""

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest

from kc_ros.bag import main
from kc_ros.core.model import load_model
from kc_ros.core.params import config_path, load_params, parse_override

TOLERANCE = 1e-9          # m (and m/s, m/s^2)
FIXED_NOISE = ['-p', 'kalman.measurement_noise:=0.05', '-p', 'kalman.process_noise:=1.2']
CLOUDS = ('/consistent/markers', '/consistent/velocities', '/consistent/accelerations')


@pytest.fixture(scope='module')
def fourbar_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('bags') / 'in.mcap'
    assert main(['fourbar', str(path), '--noise', 'gaussian', '--seed', '3',
                 '--duration', '1']) == 0
    return path


def read(path, topics):
    """Topic -> list of (message, log ns), in the bag's log-time order."""
    got = {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages(topics=list(topics)):
            got.setdefault(channel.topic, []).append((msg, message.log_time))
    return got


def stamp_ns(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def xyz(msg):
    raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.width, msg.point_step)
    return raw[:, :24].copy().view('<f8').reshape(msg.width, 3)


def process(tmp_path, raw, argv):
    out = tmp_path / 'out.mcap'
    assert main(['process', str(raw), str(out), '--no-progress', *argv]) == 0
    return out


def direct(raw, argv, zero_lag):
    """`Pipeline.push` over the bag's frames, stamps as ``ns * 1e-9``: stamp ns -> Estimate."""
    from kc_ros.core.pipeline import Pipeline
    model = load_model(config_path('fourbar.yaml'))
    overrides = dict(parse_override(a) for a in argv if ':=' in a)
    pipe = Pipeline(model, load_params(None, overrides), zero_lag=zero_lag)
    out = {}
    for msg, _ in read(raw, ['/markers'])['/markers']:
        ns = stamp_ns(msg)
        for est in pipe.push(ns * 1e-9, xyz(msg), tag=ns):
            out[est.tag] = est
    for est in pipe.flush():
        out[est.tag] = est
    return out


@pytest.mark.parametrize('method', ['kcp', 'kc', 'raw', 'ekf'])
@pytest.mark.parametrize('lag, zero_lag', [(0, False), (5, False), (0, True)])
def test_process_equals_push(tmp_path, fourbar_bag, method, lag, zero_lag):
    argv = ['-p', f'method:={method}', '-p', f'smoother.lag_frames:={lag}'] + FIXED_NOISE
    out = process(tmp_path, fourbar_bag, argv + (['--zero-lag'] if zero_lag else []))
    want = direct(fourbar_bag, argv, zero_lag)
    got = read(out, [*CLOUDS, '/consistent/coordinates'])
    assert len(want) == 101
    assert [stamp_ns(m) for m, _ in got['/consistent/markers']] == list(want)
    for topic, name in zip(CLOUDS, ('points', 'point_velocities', 'point_accelerations')):
        for msg, _ in got[topic]:
            ref = getattr(want[stamp_ns(msg)], name)
            value = xyz(msg)
            np.testing.assert_array_equal(np.isnan(value), np.isnan(ref), err_msg=topic)
            np.testing.assert_allclose(value, ref, rtol=0, atol=TOLERANCE, err_msg=topic)
    for msg, _ in got['/consistent/coordinates']:
        est = want[stamp_ns(msg)]
        (point,) = msg.points
        for key, ref in (('positions', est.q), ('velocities', est.qd),
                         ('accelerations', est.qdd)):
            np.testing.assert_allclose(getattr(point, key), ref, rtol=0, atol=TOLERANCE,
                                       err_msg=key)


@pytest.mark.parametrize('lag, auto', [(0, 'smoother.cutoff_hz'), (3, 'kalman.process_noise')])
def test_frames_held_for_tuning_keep_their_own_log_times(tmp_path, fourbar_bag, lag, auto):
    argv = ['-p', 'kalman.measurement_noise:=0.05', '-p', f'{auto}:=auto',
            '-p', 'tuning.frames:=40', '-p', f'smoother.lag_frames:={lag}']
    out = process(tmp_path, fourbar_bag, argv)
    log_of = {stamp_ns(m): t for m, t in read(fourbar_bag, ['/markers'])['/markers']}
    inputs = list(log_of)
    got = read(out, [*CLOUDS, '/consistent/coordinates', '/joint_states'])
    for topic, items in got.items():
        assert [stamp_ns(m) for m, _ in items] == inputs, topic
        # each frame is logged when an unheld stream gives it: its own input's log time,
        # or that of the frame `lag` after it; the last `lag` frames at the end
        want = [log_of[inputs[min(i + lag, len(inputs) - 1)]] for i in range(len(inputs))]
        assert [t for _, t in items] == want, topic
        # the 40 held frames do not share one log time
        assert len({t for _, t in items[:40]}) == 40, topic
