"""
The shipped cluster model of opensim_walking5.c3d: it loads, its markers are in the trial,
and one second of the walk goes through the KCP pipeline with rigid bodies held.
"""

from pathlib import Path

import numpy as np
import pytest

from kc_ros import config_path, load_model, load_params, Pipeline
from kc_ros.io.mocap_files import read_mocap

ROOT = Path(__file__).resolve().parents[2]
TRIAL = ROOT.parent / 'shared' / 'data' / 'opensim_walking5.c3d'
needs_trial = pytest.mark.skipif(not TRIAL.is_file(), reason=f'the measured trial {TRIAL} '
                                 'is absent')
# the lower-limb segments of the model, each a rigid cluster with its joint centres
BODIES = ('pelvis', 'r_thigh', 'r_shank', 'r_foot', 'l_thigh', 'l_shank', 'l_foot')


@pytest.fixture(scope='module')
def models():
    return (load_model(config_path('walking5_clusters.yaml')),
            load_model(config_path('walking5_clusters_calibrated.yaml')))


def test_models_load_and_agree(models):
    """The open model has its lengths to calibrate; the calibrated one has them all."""
    open_model, calibrated = models
    assert open_model.needs_calibration
    assert not calibrated.needs_calibration
    assert calibrated.marker_names == open_model.marker_names
    assert set(calibrated.bodies) == set(BODIES)
    assert set(calibrated.shapes) == set(BODIES)
    # trunk markers and the lab's computed landmarks are left out of the model
    assert not {'C7', 'T10', 'CLAV', 'STRN', 'RLFC', 'RMMAL'} & set(calibrated.point_names)
    params = load_params(config_path('walking5_node.yaml'))
    assert params['model'] == 'walking5_clusters_calibrated.yaml'
    assert 0 < params['smoother.cutoff_hz'] < 125.0      # below Nyquist at 250 Hz


@needs_trial
def test_markers_are_in_the_trial(models):
    _, calibrated = models
    trial = read_mocap(TRIAL)
    assert trial.rate_hz == pytest.approx(250.0)
    missing = set(calibrated.marker_names) - set(trial.marker_names)
    assert not missing, f'{TRIAL.name} lacks {sorted(missing)}'


@needs_trial
def test_one_second_of_walking_is_consistent(models):
    """KCP on 250 frames of the walk: finite where all is seen, bodies rigid to 0.01 mm."""
    _, model = models
    params = load_params(config_path('walking5_node.yaml'))
    trial = read_mocap(TRIAL).select(model.marker_names)
    seen = np.isfinite(trial.markers).all(axis=(1, 2))
    start = int(np.flatnonzero(seen)[0]) + 40          # past the first frames of full view
    window = slice(start, start + int(trial.rate_hz))  # one second
    assert seen[window].mean() > 0.5
    pipe = Pipeline(model, params)
    estimates = []
    for t, frame in zip(trial.t[window], trial.markers[window]):
        estimates += pipe.push(t, frame)
    estimates += pipe.flush()
    assert len(estimates) == window.stop - window.start
    points = np.array([e.points for e in estimates])
    all_seen = seen[window]
    assert np.isfinite(points[all_seen]).all()
    assert np.mean([e.converged for e in estimates]) > 0.9
    bodies = np.array([src != 'link' for src in model.pair_sources])
    a, b = model.pairs[bodies].T
    d = np.linalg.norm(points[:, a] - points[:, b], axis=2)
    error = np.abs(d - model.lengths[bodies])[all_seen]
    assert error.max() < 1e-5, f'a body distance is off by {error.max() * 1e3:.3g} mm'
    # the raw markers are not rigid (skin motion): the test can tell the two apart
    raw = trial.markers[window][all_seen]
    markers = (a < model.n_markers) & (b < model.n_markers)
    d_raw = np.linalg.norm(raw[:, a[markers]] - raw[:, b[markers]], axis=2)
    assert np.abs(d_raw - model.lengths[bodies][markers]).max() > 1e-3


@needs_trial
def test_entering_the_volume_every_frame_converges(models):
    """
    The subject walks in (one marker per body at first): every frame converges, and a
    body that sees three of its markers has finite points whatever the others see.
    """
    _, model = models
    params = load_params(config_path('walking5_node.yaml'))
    trial = read_mocap(TRIAL).select(model.marker_names)
    seen = np.isfinite(trial.markers).all(axis=2)
    first_full = int(np.flatnonzero(seen.all(axis=1))[0])
    window = slice(max(0, first_full - 120), first_full + 10)
    assert seen[window].all(axis=1).mean() < 0.5        # mostly partial frames
    pipe = Pipeline(model, params)
    estimates = []
    for t, frame in zip(trial.t[window], trial.markers[window]):
        estimates += pipe.push(t, frame)
    estimates += pipe.flush()
    assert len(estimates) > 100
    assert all(e.converged for e in estimates)
    index = {name: i for i, name in enumerate(model.point_names)}
    times = {round(float(t), 6): k for k, t in enumerate(trial.t)}
    for e in estimates:
        k = times[round(e.t, 6)]
        for body, names in model.bodies.items():
            markers = [index[n] for n in names if n in model.marker_names]
            if seen[k, markers].sum() >= 3:
                rows = [index[n] for n in names]
                assert np.isfinite(e.points[rows]).all(), f'{body} at frame {k}'
