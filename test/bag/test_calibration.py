"""kc_bag calibrate: model files with open lengths filled from a trial (bag, TRC, C3D)."""

from pathlib import Path

import numpy as np
import pytest
from std_msgs.msg import Header
import yaml

from kc_ros import bag, load_model, Pipeline
from kc_ros.core.model import model_from_dict
from kc_ros.io.bagio import BagWriter
from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns
from kc_ros.studies.synthetic import chain_model_dict, chain_motion

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / 'shared' / 'data'


def write_bag(path, markers, names=None, rate=100.0):
    with BagWriter(path) as w:
        meta = {'kc_ros.marker_names': ','.join(names)} if names else None
        w.add_topic('/markers', 'sensor_msgs/msg/PointCloud2', metadata=meta)
        for k, frame in enumerate(markers):
            ns = int(round(k / rate * 1e9))
            header = Header(frame_id='world', stamp=stamp_from_ns(ns))
            w.write('/markers', cloud_from_points(frame, header), ns)


@pytest.fixture
def chain(tmp_path):
    d = chain_model_dict(n_bodies=3)
    path = tmp_path / 'chain.yaml'
    path.write_text(yaml.safe_dump(d))
    markers, joints = chain_motion(np.arange(0.0, 1.0, 0.01), n_bodies=3)
    return path, model_from_dict(d), markers


def true_lengths(model, markers):
    """Distances of the exact (rigid) motion in its first frame, joint centres by rule."""
    from kc_ros.core.model import point_table
    P = point_table(model, markers[:1])[0]
    return np.linalg.norm(P[model.pairs[:, 0]] - P[model.pairs[:, 1]], axis=1)


def test_calibrate_bag_with_names(chain, tmp_path, capsys):
    path, model, markers = chain
    rng = np.random.default_rng(4)
    shuffled = rng.permutation(model.n_markers)      # the bag's own order, with names
    names = [model.marker_names[i] for i in shuffled]
    write_bag(tmp_path / 'static.mcap', markers[:, shuffled], names)
    out = tmp_path / 'chain_calibrated.yaml'
    assert bag.main(['calibrate', str(tmp_path / 'static.mcap'), '--model', str(path),
                     '-o', str(out)]) == 0
    text = capsys.readouterr().out
    assert 'calibrated on 100 frames' in text and 'body0' in text
    calibrated = load_model(out)
    assert not calibrated.needs_calibration
    np.testing.assert_allclose(calibrated.lengths, true_lengths(model, markers), atol=1e-9)
    assert set(calibrated.shapes) == set(model.bodies)
    assert out.read_text().startswith('# ')
    # the calibrated model runs: every frame consistent
    traj = Pipeline(calibrated).run(np.arange(len(markers)) * 0.01, markers)
    assert traj.converged.all() and traj.residual.max() < 1e-10


def test_calibrate_bag_without_names_in_model_order(chain, tmp_path):
    path, model, markers = chain
    write_bag(tmp_path / 'static.mcap', markers)
    out = tmp_path / 'out.yaml'
    assert bag.main(['calibrate', str(tmp_path / 'static.mcap'), '--model', str(path),
                     '-o', str(out), '--frames', '10']) == 0
    np.testing.assert_allclose(load_model(out).lengths, true_lengths(model, markers),
                               atol=1e-9)


def test_calibrate_refuses_overwrite_and_bad_inputs(chain, tmp_path, capsys):
    path, model, markers = chain
    write_bag(tmp_path / 'static.mcap', markers[:, :5], list(model.marker_names[:5]))
    out = tmp_path / 'out.yaml'
    out.write_text('keep me')
    assert bag.main(['calibrate', str(tmp_path / 'static.mcap'), '--model', str(path),
                     '-o', str(out)]) == 2
    assert 'exists; use --force' in capsys.readouterr().err
    assert out.read_text() == 'keep me'
    code = bag.main(['calibrate', str(tmp_path / 'static.mcap'), '--model', str(path),
                     '-o', str(out), '--force'])
    err = capsys.readouterr().err
    assert code == 2 and 'B1M0' in err and 'the file has 5' in err
    write_bag(tmp_path / 'nameless.mcap', markers[:, :5])
    code = bag.main(['calibrate', str(tmp_path / 'nameless.mcap'), '--model', str(path),
                     '-o', str(out), '--force'])
    assert code == 2 and 'no names' in capsys.readouterr().err


@pytest.mark.skipif(not DATA.is_dir(), reason=f'the measured trials are not in {DATA}')
def test_shipped_gait_model_is_the_static_trial_calibration(tmp_path):
    out = tmp_path / 'gait.yaml'
    assert bag.main(['calibrate', str(DATA / 'opensim_gait2392_subject01_static.trc'),
                     '--model', 'gait2392_lower.yaml', '-o', str(out)]) == 0
    shipped = load_model(ROOT / 'config' / 'gait2392_lower_calibrated.yaml')
    fresh = load_model(out)
    np.testing.assert_allclose(fresh.lengths, shipped.lengths, rtol=0, atol=1e-12)
    assert fresh.coordinate_names == shipped.coordinate_names
    # the static trial is nearly rigid: every body's distances vary by well under 1 mm
    spread = np.array(yaml.safe_load(out.read_text())['calibration']['spread'])
    assert spread.max() < 1e-3
