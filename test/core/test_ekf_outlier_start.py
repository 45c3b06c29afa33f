"""
The EKF's outlier test (``outliers.threshold``) projects each frame's markers alone: its
start is the last frame's projection of the markers alone, not the filter's points.

On the walking5 trial (its model calibrated on the trial) the filter's knee centre drifted
9 cm from where the thigh and shank markers put it; projected from there, the markers of a
frame fell into a far minimum (ten times the merit) or did not converge in 50 iterations,
and clean markers were down-weighted.
"""

from pathlib import Path

import numpy as np
import pytest

from kc_ros.core.errors import KcError
from kc_ros.core.model import load_model
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import Pipeline

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / 'shared' / 'data'
WALK = DATA / 'c3dorg_Sample01_Eb015pr.c3d'


@pytest.fixture(scope='module')
def walk():
    if not WALK.is_file():
        pytest.skip(f'no measured data at {WALK} (../shared/data next to the project)')
    pytest.importorskip('ezc3d', reason='reading C3D needs ezc3d')
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(ROOT / 'config' / 'c3d_sample01_clusters_calibrated.yaml')
    return model, read_mocap(WALK).select(model.marker_names)


def ekf_after(model, trial, k):
    """An EKF pipeline (the shipped threshold, fixed noise) after frames 0..k-1."""
    pipe = Pipeline(model, load_params(None, {
        'method': 'ekf', 'outliers.threshold': 0.015, 'kalman.measurement_noise': 0.004165,
        'kalman.process_noise': 74.8}))
    for i in range(k):
        pipe.push(trial.t[i], trial.markers[i])
    return pipe


WALKING5 = DATA / 'opensim_walking5.c3d'


def test_the_outlier_test_converges_on_the_frames_in_view_of_walking5():
    # The corpus setting: the model calibrated on the trial itself (kc_bag calibrate's
    # rule), the trial's parameter file with method ekf and its 'auto' noise. Measured:
    # the outlier test's projection converged on 98.7 % of the 478 frames that see every
    # marker (and the filter restarted 42 times); started from the filter's points it
    # converged on 46.9 % (121 restarts).
    if not WALKING5.is_file():
        pytest.skip(f'no measured data at {WALKING5} (../shared/data next to the project)')
    pytest.importorskip('ezc3d', reason='reading C3D needs ezc3d')
    from kc_ros.bag.calibrate import calibrate_trial
    from kc_ros.core.config_files import config_path
    from kc_ros.io.mocap_files import read_mocap
    trial = read_mocap(WALKING5)
    model = calibrate_trial(load_model(config_path('walking5_clusters.yaml')), trial,
                            min_frames=20)[0]
    trial = trial.select(model.marker_names)
    pipe = Pipeline(model, load_params(config_path('walking5_node.yaml'), {'method': 'ekf'}))
    in_view = np.isfinite(trial.markers).all(axis=(1, 2))
    converged = []
    for k in range(len(trial.t)):
        try:
            pipe.push(trial.t[k], trial.markers[k])
        except KcError:        # the frames before the subject enters: no marker
            continue
        if in_view[k]:
            converged.append(pipe.estimator._alone is not None)
    assert len(converged) > 300
    assert np.mean(converged) > 0.9, np.mean(converged)


def test_the_first_frame_after_a_restart_starts_from_the_markers(walk):
    model, trial = walk
    pipe = ekf_after(model, trial, 60)
    path = pipe.estimator
    q_start = path._alone.copy()
    path._alone = np.full_like(q_start, 1e3)   # no start: must not be used after a restart
    frame = pipe._frames.prepare(trial.t[60], trial.markers[60], None, None)
    frame.restart = True
    path._inconsistent_markers(frame)
    assert path._alone is not None
    P = path._alone[:model.n_markers * model.dimension].reshape(-1, model.dimension)
    seen = np.isfinite(trial.markers[60]).all(axis=1)
    # the markers' own consistent frame: within centimetres of them, not 1 km away
    assert np.linalg.norm(P[seen] - trial.markers[60][seen], axis=1).max() < 0.05
