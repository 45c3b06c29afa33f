"""
``kc_bag process`` with ``input.labelling:=full`` on a bag of unlabelled clouds.

Oracle: the same clouds through `Pipeline.push` with the same parameters in process (the
bag tool runs the same pipeline: equal outputs), and the labelled run of all the markers
(close to it once the bodies are found: the clouds miss a few markers).
"""

from pathlib import Path

from mcap.reader import make_reader
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from kc_ros import load_params, Pipeline
from kc_ros.bag import main
from kc_ros.bag.process import process
from kc_ros.core.model import save_model
from kc_ros.io.bagio import BagWriter
from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
from kc_ros.studies.synthetic import chain_model, chain_trial

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')
PARAMS = Path(__file__).resolve().parents[2] / 'config' / 'kc_node.yaml'
OVERRIDES = {'smoother.cutoff_hz': 6.0, 'outliers.threshold': 0.015,
             'labelling.distance_tolerance': 0.005}
DT = 10_000_000     # ns, 100 Hz


def positions(path):
    """{stamp ns: q} of /consistent/coordinates, read with mcap_ros2."""
    from mcap_ros2.decoder import DecoderFactory
    out = {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, msg in reader.iter_decoded_messages(topics=['/consistent/coordinates']):
            ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            out[ns] = np.array(msg.points[0].positions)
    return out


@pytest.fixture(scope='module')
def unlabelled(tmp_path_factory):
    """(folder, model, t, markers, clouds): a bag of shuffled clouds with 3 ghosts each."""
    folder = tmp_path_factory.mktemp('unlabelled')
    t, markers = chain_trial(duration=0.25, rate=100.0, noise=0.001, n_bodies=5, per_body=7)
    model = chain_model(5, 7)
    save_model(model, folder / 'chain.yaml')
    rng = np.random.default_rng(7)
    low, high = markers.min(axis=(0, 1)), markers.max(axis=(0, 1))
    clouds = []
    for k, m in enumerate(markers):
        seen = m[rng.permutation(len(m))[:len(m) - k % 3]]   # 0-2 markers occluded
        pts = np.concatenate([seen, rng.uniform(low, high, (3, 3))])
        clouds.append(pts[rng.permutation(len(pts))])
    with BagWriter(folder / 'unlabelled.mcap') as bag:
        bag.add_topic('/markers', PointCloud2)
        for k, pts in enumerate(clouds):
            header = Header(stamp=stamp_from_ns(k * DT), frame_id='lab')
            bag.write_serialized('/markers', serialize_message(cloud_from_points(pts, header)),
                                 k * DT)
    return folder, model, t, markers, clouds


def check_output(out, unlabelled):
    folder, model, t, markers, clouds = unlabelled
    got = positions(out)
    params = load_params(PARAMS, dict(OVERRIDES, model=str(folder / 'chain.yaml')))
    pipe = Pipeline(model, params.replace({'input.labelling': 'full'}))
    want = {}
    for k, pts in enumerate(clouds):
        want.update({e.tag: e.q for e in pipe.push(k * DT / 1e9, pts, tag=k * DT)})
    assert got.keys() == want.keys() and len(got) >= len(t) - 2
    for ns in want:
        np.testing.assert_allclose(got[ns], want[ns], rtol=0, atol=1e-9)
    labelled = Pipeline(model, params).run(t, markers)
    n = model.n_markers * 3
    late = [ns for ns in got if ns >= 5 * DT]
    error = max(np.nanmax(np.abs(got[ns][:n] - labelled.q[ns // DT][:n])) for ns in late)
    assert error < 0.01, error       # occlusions differ from the labelled run's: 1 cm


def test_process_frame_by_frame_labels_an_unlabelled_bag(tmp_path, unlabelled):
    folder = unlabelled[0]
    params = load_params(PARAMS, dict(OVERRIDES, **{'input.labelling': 'full'}))
    process(folder / 'unlabelled.mcap', tmp_path / 'out.mcap', params,
            model=folder / 'chain.yaml', batch=False)
    check_output(tmp_path / 'out.mcap', unlabelled)


def test_kc_bag_process_labels_an_unlabelled_bag(tmp_path, capsys, unlabelled):
    folder = unlabelled[0]
    out = tmp_path / 'out.mcap'
    argv = ['process', folder / 'unlabelled.mcap', out, '--params', PARAMS,
            '--model', folder / 'chain.yaml', '-p', 'input.labelling:=full']
    for name, value in OVERRIDES.items():
        argv += ['-p', f'{name}:={value}']
    code = main([str(a) for a in argv])
    _, err = capsys.readouterr()
    assert code == 0, err
    check_output(out, unlabelled)
