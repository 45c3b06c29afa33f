"""
The side-by-side of kc_ros and biorbd on the open chain, scored against its exact truth.

`compare_with_biorbd` runs kc_ros pipelines and biorbd's extended Kalman filter
(``biorbd.KalmanReconsMarkers``: state Q, Qdot, Qddot with a constant-acceleration,
white-jerk process model, markers as measurements) on the same noisy markers and scores
both with the eta of `kc_ros.core.metrics` on the joint coordinates. In biorbd a marker with
any NaN coordinate, or exactly at (0, 0, 0), is treated as occluded: its rows are taken
out of the update, and the filter carries the model's prediction.
"""

import math
from pathlib import Path
import tempfile
import time
from typing import NamedTuple

import numpy as np

from kc_ros.core.autotune import chosen_parameters
from kc_ros.core.metrics import effective_lag, eta
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import Pipeline
from kc_ros.studies.openchain_leg import corrupt_markers, openchain_truth
from kc_ros.studies.openchain_models import kc_columns, openchain_biomod, openchain_model

PEER_COLUMNS = ('eta q %', 'eta qd %', 'eta qdd %', 'lag q ms', 'lag qd ms', 'ms/frame')
# biorbd noise factors tried (m^2), half-decade steps.
BIORBD_NOISE_FACTORS = tuple(float(x) for x in np.logspace(-10.0, -4.0, 13))


class BiorbdMissingError(ImportError):
    """biorbd, needed for the side-by-side, cannot be imported."""


class PeerRow(NamedTuple):
    """
    One line of the side-by-side.

    ``eta_*`` are the means over the joint coordinates of eta per coordinate (percent),
    after the warm-up (NaN if a method leaves a coordinate undetermined); ``lag_q_ms`` and
    ``lag_qd_ms`` the mean effective lags (`kc_ros.core.metrics.effective_lag`, up to 100 ms)
    of positions and velocities; ``ms_per_frame`` the wall-clock time of the run divided
    by its frames.
    """

    label: str
    eta_q: float
    eta_qd: float
    eta_qdd: float
    lag_q_ms: float
    lag_qd_ms: float
    ms_per_frame: float


def _import_biorbd():
    try:
        import biorbd
    except ImportError as exc:
        raise BiorbdMissingError(f'biorbd is not installed: pip install biorbd ({exc})') \
            from None
    if not hasattr(biorbd, 'KalmanReconsMarkers'):
        raise BiorbdMissingError('biorbd is installed without its Kalman filter '
                                 '(KalmanReconsMarkers; MODULE_KALMAN=ON): pip install biorbd')
    return biorbd


def biorbd_model(path):
    """Load a ``.bioMod`` with biorbd (`BiorbdMissingError` if biorbd is missing)."""
    return _import_biorbd().Model(str(path))


def run_biorbd(model, t, markers, noise_factor=1e-8, error_factor=1e-5, repeats=1):
    """
    Run biorbd's marker Kalman filter over a trial, frame by frame.

    ``KalmanParam(frequency, noiseFactor, errorFactor)``: the measurement covariance is
    ``noiseFactor * I`` (m^2) against a unit white-jerk process noise, so `noise_factor`
    sets the smoothing (in biorbd's source); `error_factor` is the initial state
    covariance (it no longer matters after 0.5 s here). The first frame also fits the
    initial pose (biorbd iterates on it, root markers first).

    Parameters
    ----------
    model : biorbd.Model
        From `openchain_biomod` (or any model whose technical markers match).
    t : ndarray, shape (n_frames,)
        Uniform times, seconds (the filter takes a frequency, not stamps).
    markers : ndarray, shape (n_frames, n_markers, 3)
        Metres, NaN = occluded.
    noise_factor, error_factor : float
    repeats : int
        Times the trial is run (a new filter each time); `seconds` is the fastest.

    Returns
    -------
    q, qd, qdd : ndarray, shape (n_frames, n_dof)
    seconds : float
        Wall-clock time of the frame loop (the filter constructed, the model loaded).

    """
    biorbd = _import_biorbd()
    t = np.asarray(t, float)
    markers = np.asarray(markers, float)
    if markers.ndim != 3 or markers.shape[0] != len(t) or markers.shape[2] != 3:
        raise ValueError(f'markers must have shape ({len(t)}, n_markers, 3), '
                         f'got {markers.shape}')
    h = float(np.mean(np.diff(t)))
    if not h > 0 or np.max(np.abs(np.diff(t) - h)) > 1e-6 * h:
        raise ValueError('biorbd needs uniformly spaced, increasing times')
    if markers.shape[1] != model.nbTechnicalMarkers():
        raise ValueError(f'markers has {markers.shape[1]} markers, the biorbd model '
                         f'{model.nbTechnicalMarkers()} technical markers')
    param = biorbd.KalmanParam(1.0 / h, noise_factor, error_factor)
    Q = biorbd.GeneralizedCoordinates(model)
    Qd = biorbd.GeneralizedVelocity(model)
    Qdd = biorbd.GeneralizedAcceleration(model)
    n, n_dof = len(t), model.nbQ()
    out = np.empty((3, n, n_dof))
    # The overload taking the stacked (x, y, z) of all markers (utils::Vector) is the one
    # that the list-of-NodeSegment overload calls; it skips building 9 NodeSegment objects
    # per frame (half the time per frame here), with identical results.
    flat = np.ascontiguousarray(markers, float).reshape(n, -1)
    seconds = math.inf
    for _ in range(max(1, int(repeats))):
        kalman = biorbd.KalmanReconsMarkers(model, param)
        start = time.perf_counter()
        for k in range(n):
            kalman.reconstructFrame(model, flat[k], Q, Qd, Qdd)
            out[0, k], out[1, k], out[2, k] = Q.to_array(), Qd.to_array(), Qdd.to_array()
        seconds = min(seconds, time.perf_counter() - start)
    return out[0], out[1], out[2], seconds


def _score(label, t, truth, keep, q, qd, qdd, seconds):
    """A PeerRow from estimates aligned with the truth, scored on the frames `keep`."""
    scores = [float(np.mean(eta(true[keep], est[keep])))
              for true, est in ((truth.q, q), (truth.qd, qd), (truth.qdd, qdd))]
    lags = []
    for true, est in ((truth.q, q), (truth.qd, qd)):
        if np.isfinite(est[keep]).all():
            lag = effective_lag(t[keep], true[keep], est[keep], 0.1)
            lags.append(1e3 * float(np.mean(lag)))
        else:
            lags.append(float('nan'))
    return PeerRow(label, *scores, *lags, 1e3 * seconds / len(t))


def _run_kc(model, t, markers, overrides, repeats=1):
    """
    Joint coordinates of a kc_ros run, aligned with `t` (NaN on dropped frames).

    The time is that of the run with any 'auto' values fixed at what the first run chose
    (the same estimates; the one-off search on the first frames is not a per-frame cost).
    """
    pipe = Pipeline(model, load_params(None, overrides))
    pipe.warm_up()
    traj = pipe.run(t, markers)
    fixed = dict(overrides)
    fixed.update(chosen_parameters(pipe.tuned))
    if fixed != overrides:
        pipe = Pipeline(model, load_params(None, fixed))
        pipe.warm_up()
    seconds = math.inf
    for _ in range(max(1, int(repeats))):     # `run` resets the stream: same result
        start = time.perf_counter()
        traj = pipe.run(t, markers)
        seconds = min(seconds, time.perf_counter() - start)
    cols = kc_columns(model)
    rows = np.searchsorted(t, traj.t)
    out = np.full((3, len(t), len(cols)), np.nan)
    for i, x in enumerate((traj.q, traj.qd, traj.qdd)):
        out[i, rows] = x[:, cols]
    return out[0], out[1], out[2], seconds


def _geometric_mean(row):
    return float(np.exp(np.mean(np.log([row.eta_q, row.eta_qd, row.eta_qdd]))))


def compare_with_biorbd(runs, seed=0, sigma=0.005, duration=4.0, *, warmup=0.5,
                        noise_factors=BIORBD_NOISE_FACTORS, error_factor=1e-5,
                        occlusions=(), angle_weight=1.0, timing_repeats=3,
                        biorbd_sweep=False):
    """
    Score kc_ros runs and biorbd's Kalman filter on the same noisy trial of the chain.

    Parameters
    ----------
    runs : sequence of (str, dict)
        Label and kc_ros parameter overrides (dotted names, `kc_ros.core.params.load_params`),
        e.g. ``('kcp 6 Hz', {'method': 'kcp', 'smoother.cutoff_hz': 6.0})``. Any method
        the parameters accept is run the same way.
    seed : int
        Seed of the truth (frequencies, phases) and of the noise (``seed + 1``).
    sigma : float
        Marker noise, metres.
    duration : float
        Seconds, at 100 Hz.
    warmup : float
        Seconds at the start left out of every score (both filters start cold).
    noise_factors : sequence of float
        biorbd noise factors tried; the row reports the best one, by the geometric mean
        of its three eta (so each of q, qd, qdd counts by its relative improvement).
    error_factor : float
        biorbd's initial state covariance.
    occlusions : sequence of (str, float, float)
        Passed to `corrupt_markers`.
    angle_weight : float
        Of the kc_ros model (`openchain_model_dict`).
    timing_repeats : int
        Every run is timed this many times and the fastest kept (others may share the
        machine); the estimates are the same each time.
    biorbd_sweep : bool
        Also return one row per noise factor, after the best one.

    Returns
    -------
    list of PeerRow
        One per run, in order, then biorbd's best (label ``biorbd EKF nf=...``), then the
        sweep if asked. Times per frame exclude model loading and kc_ros's kernel
        compilation (`Pipeline.warm_up` before the timed run); biorbd's include its
        first-frame pose initialisation, which is part of its filter.

    Raises
    ------
    BiorbdMissingError
        An ImportError: "biorbd is not installed: pip install biorbd".

    """
    _import_biorbd()
    if not noise_factors:
        raise ValueError('noise_factors must list at least one biorbd noise factor')
    truth = openchain_truth(duration, 0.01, seed)
    markers = corrupt_markers(truth, sigma, seed + 1, occlusions)
    t = truth.t
    keep = t >= warmup
    if keep.sum() < 3:
        raise ValueError(f'warmup {warmup!r} s leaves fewer than 3 frames of {duration!r} s')
    model = openchain_model(angle_weight)
    rows = []
    for label, overrides in runs:
        estimates = _run_kc(model, t, markers, overrides, timing_repeats)
        rows.append(_score(label, t, truth, keep, *estimates))
    with tempfile.TemporaryDirectory() as tmp:
        bmodel = biorbd_model(openchain_biomod(Path(tmp) / 'openchain.bioMod'))
    sweep = [_score(f'biorbd EKF nf={nf:.1e}', t, truth, keep,
                    *run_biorbd(bmodel, t, markers, nf, error_factor, timing_repeats))
             for nf in noise_factors]
    finite = [r for r in sweep if np.isfinite([r.eta_q, r.eta_qd, r.eta_qdd]).all()]
    best = min(finite, key=_geometric_mean) if finite else sweep[0]
    rows.append(best._replace(label=f'{best.label} (best of {len(sweep)})'))
    if biorbd_sweep:
        rows += sweep
    return rows
