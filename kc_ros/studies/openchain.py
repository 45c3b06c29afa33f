"""
A planar open chain (a leg in the sagittal plane) with exact truth, and a side-by-side with biorbd.

The chain is a pelvis that translates and tilts in the x-y plane (x anterior, y up,
z lateral), a thigh hinged to it at the hip joint centre and a shank hinged to the thigh
at the knee joint centre: five joint coordinates, in this order,

* ``pelvis_tx``, ``pelvis_ty`` (metres): the pelvis origin;
* ``pelvis_tilt`` (radians): the pelvis angle about z (anterior tilt negative);
* ``hip`` (radians): thigh from pelvis about z, flexion positive;
* ``knee`` (radians): shank from thigh about z, flexion negative.

Every segment carries three markers at fixed local offsets. The same chain is
described twice: as a kc_ros model (`openchain_model_dict`: markers, the pelvis origin
and the joint centres as unmeasured points, one rigid body per segment, the three angles)
and as a biorbd ``.bioMod`` (`openchain_biomod`: ``translations xy rotations z`` on the
pelvis, ``rotations z`` at hip and knee). The truth (`openchain_truth`) gives the joint
coordinates and the markers with their exact derivatives.

`compare_with_biorbd` runs kc_ros pipelines and biorbd's extended Kalman filter
(``biorbd.KalmanReconsMarkers``: state Q, Qdot, Qddot with a constant-acceleration,
white-jerk process model, markers as measurements) on the same noisy markers and scores
both with the eta of `kc_ros.core.metrics` on the joint coordinates. In biorbd a marker with
any NaN coordinate, or exactly at (0, 0, 0), is treated as occluded: its rows are taken
out of the update, and the filter carries the model's prediction.
"""

from dataclasses import dataclass
import math
from pathlib import Path
import tempfile
import time
from typing import NamedTuple

import numpy as np

from kc_ros.core.autotune import chosen_parameters
from kc_ros.core.metrics import effective_lag, eta
from kc_ros.core.model import model_from_dict
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import Pipeline

DOF_NAMES = ('pelvis_tx', 'pelvis_ty', 'pelvis_tilt', 'hip', 'knee')

# Segment frames (x anterior, y up), metres. The pelvis origin is its frame origin; the
# thigh frame sits at the hip joint centre, the shank frame at the knee joint centre, each
# with its long axis along -y. The markers of a segment are not collinear with its joint
# centres, so every joint centre is pinned down by its distances to the markers.
SEGMENTS = ('pelvis', 'thigh', 'shank')
SEGMENT_MARKERS = {
    'pelvis': {'ASIS': (0.11, 0.02), 'PSIS': (-0.09, 0.02), 'ILC': (0.04, 0.10)},
    'thigh': {'THI1': (0.07, -0.14), 'THI2': (-0.06, -0.22), 'THI3': (0.05, -0.33)},
    'shank': {'TIB1': (0.06, -0.10), 'TIB2': (-0.05, -0.22), 'LMAL': (0.0, -0.40)},
}
HIP_IN_PELVIS = (0.04, -0.08)   # hip joint centre in the pelvis frame
KNEE_IN_THIGH = (0.0, -0.42)    # knee joint centre in the thigh frame
MARKER_NAMES = tuple(m for s in SEGMENTS for m in SEGMENT_MARKERS[s])
POINT_NAMES = ('PEL', 'HJC', 'KJC')   # unmeasured: pelvis origin, hip and knee centres

# kc_ros coordinate of each joint coordinate (the angles keep their names).
KC_COORDINATES = {'pelvis_tx': 'PEL.x', 'pelvis_ty': 'PEL.y', 'pelvis_tilt': 'pelvis_tilt',
                  'hip': 'hip', 'knee': 'knee'}

# Motion of each joint coordinate: offset and the amplitudes of its sinusoids (metres or
# radians), a gait-like range: pelvis bobbing on a treadmill, hip -0.35..0.65 rad,
# knee -1.15..-0.15 rad (never straight).
MOTION = {'pelvis_tx': (0.0, (0.04, 0.015)), 'pelvis_ty': (0.92, (0.02, 0.008)),
          'pelvis_tilt': (0.05, (0.06, 0.03)), 'hip': (0.15, (0.40, 0.10)),
          'knee': (-0.65, (0.35, 0.15))}
FREQUENCY_RANGE = (0.5, 2.0)    # Hz, of every sinusoid

PEER_COLUMNS = ('eta q %', 'eta qd %', 'eta qdd %', 'lag q ms', 'lag qd ms', 'ms/frame')
# biorbd noise factors tried (m^2), half-decade steps.
BIORBD_NOISE_FACTORS = tuple(float(x) for x in np.logspace(-10.0, -4.0, 13))


class BiorbdMissingError(ImportError):
    """biorbd, needed for the side-by-side, cannot be imported."""


@dataclass(frozen=True)
class OpenChainTruth:
    """
    Exact motion of the open chain.

    Attributes
    ----------
    t : ndarray, shape (n_frames,)
        Seconds, uniform.
    q, qd, qdd : ndarray, shape (n_frames, 5)
        Joint coordinates in `dof_names` order (metres, radians) and their first and
        second time derivatives.
    markers, marker_velocities, marker_accelerations : ndarray, shape (n_frames, 9, 3)
        Marker positions (metres, z = 0) and their derivatives, `marker_names` order.
    points, point_velocities, point_accelerations : ndarray, shape (n_frames, 3, 3)
        The unmeasured points of `point_names` (pelvis origin, hip and knee centres).
    marker_names, point_names, dof_names : tuple of str

    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    markers: np.ndarray
    marker_velocities: np.ndarray
    marker_accelerations: np.ndarray
    points: np.ndarray
    point_velocities: np.ndarray
    point_accelerations: np.ndarray
    marker_names: tuple = MARKER_NAMES
    point_names: tuple = POINT_NAMES
    dof_names: tuple = DOF_NAMES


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


def _rot(angle):
    """Planar rotation matrices, shape angle.shape + (2, 2)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack((np.stack((c, -s), -1), np.stack((s, c), -1)), -2)


def _sinusoids(t, seed):
    """Joint coordinates and two derivatives, each (n_frames, 5), from the seeded phases."""
    rng = np.random.default_rng(seed)
    w = 2.0 * np.pi * t[:, None]
    q = np.empty((len(t), len(DOF_NAMES)))
    qd, qdd = np.empty_like(q), np.empty_like(q)
    for j, name in enumerate(DOF_NAMES):
        offset, amps = MOTION[name]
        amps = np.asarray(amps)
        f = rng.uniform(*FREQUENCY_RANGE, len(amps))
        phase = rng.uniform(0.0, 2.0 * np.pi, len(amps))
        arg = w * f + phase
        om = 2.0 * np.pi * f
        q[:, j] = offset + np.sin(arg) @ amps
        qd[:, j] = np.cos(arg) @ (amps * om)
        qdd[:, j] = -np.sin(arg) @ (amps * om ** 2)
    return q, qd, qdd


class _Kinematics:
    """Planar forward kinematics of the chain with exact first and second derivatives."""

    def __init__(self, q, qd, qdd):
        # Absolute segment angles: theta_k = tilt + hip + ... (cumulative).
        self.th = np.cumsum(q[:, 2:], axis=1)
        self.w = np.cumsum(qd[:, 2:], axis=1)
        self.a = np.cumsum(qdd[:, 2:], axis=1)
        self.R = _rot(self.th)                       # (n, 3, 2, 2)
        self.origin = [(q[:, :2], qd[:, :2], qdd[:, :2])]
        for k, offset in ((0, HIP_IN_PELVIS), (1, KNEE_IN_THIGH)):
            self.origin.append(self.at(k, offset))

    def at(self, k, local):
        """Position, velocity, acceleration (n, 2) of a point fixed in segment k."""
        p0, v0, a0 = self.origin[k]
        r = self.R[:, k] @ np.asarray(local, float)   # R v
        jr = np.stack((-r[:, 1], r[:, 0]), axis=1)     # R J v, J = rotation by +90 degrees
        w, a = self.w[:, k, None], self.a[:, k, None]
        return p0 + r, v0 + w * jr, a0 + a * jr - w ** 2 * r


def _embed(xy):
    out = np.zeros(xy.shape[:-1] + (3,))
    out[..., :2] = xy
    return out


def openchain_truth(duration=4.0, h=0.01, seed=0):
    """
    Exact joint coordinates and markers of the leg chain.

    Every joint coordinate is an offset plus two sinusoids (`MOTION`) whose frequencies
    (0.5-2 Hz) and phases are drawn from ``np.random.default_rng(seed)``.

    Parameters
    ----------
    duration : float
        Seconds (> 0).
    h : float
        Sample interval, seconds (> 0); 0.01 is 100 Hz.
    seed : int
        Seed of the frequencies and phases.

    Returns
    -------
    OpenChainTruth

    Raises
    ------
    ValueError
        If `duration` or `h` is not positive, or the trial has fewer than 3 frames.

    """
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f'duration must be a positive number of seconds, got {duration!r}')
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f'h must be a positive number of seconds, got {h!r}')
    n = int(round(duration / h))
    if n < 3:
        raise ValueError(f'duration {duration!r} s at h = {h!r} s gives {n} frames, need >= 3')
    t = np.arange(n) * h
    q, qd, qdd = _sinusoids(t, seed)
    kin = _Kinematics(q, qd, qdd)
    mk = [kin.at(k, p) for k, s in enumerate(SEGMENTS) for p in SEGMENT_MARKERS[s].values()]
    pts = [kin.origin[0], kin.origin[1], kin.origin[2]]

    def stack(items, i):
        return _embed(np.stack([x[i] for x in items], axis=1))

    return OpenChainTruth(t=t, q=q, qd=qd, qdd=qdd,
                          markers=stack(mk, 0), marker_velocities=stack(mk, 1),
                          marker_accelerations=stack(mk, 2),
                          points=stack(pts, 0), point_velocities=stack(pts, 1),
                          point_accelerations=stack(pts, 2))


def _local_points():
    """Name -> (segment, local (x, y)) of every marker and unmeasured point."""
    out = {m: (s, p) for s in SEGMENTS for m, p in SEGMENT_MARKERS[s].items()}
    out['PEL'] = ('pelvis', (0.0, 0.0))
    out['HJC'] = ('pelvis', HIP_IN_PELVIS)
    out['KJC'] = ('thigh', KNEE_IN_THIGH)
    return out


def _bodies():
    bodies = {s: list(SEGMENT_MARKERS[s]) for s in SEGMENTS}
    bodies['pelvis'] += ['PEL', 'HJC']
    bodies['thigh'] += ['HJC', 'KJC']
    bodies['shank'] += ['KJC']
    return bodies


def _body_shape(members):
    """Positions (n, 3) of a body's points in a common frame (the chain at q = 0)."""
    kin = _Kinematics(np.zeros((1, 5)), np.zeros((1, 5)), np.zeros((1, 5)))
    local = _local_points()
    seg = {'PEL': 0, 'HJC': 1, 'KJC': 2}    # a joint centre is the origin of its child
    out = []
    for name in members:
        if name in seg:
            out.append(kin.origin[seg[name]][0][0])
        else:
            s, p = local[name]
            out.append(kin.at(SEGMENTS.index(s), p)[0][0])
    return _embed(np.array(out))


def openchain_model_dict(angle_weight=1.0):
    """
    Return the kc_ros model dictionary (dimension 2) of the chain, lengths known.

    Markers in `MARKER_NAMES` order; unmeasured points ``PEL`` (pelvis origin), ``HJC``,
    ``KJC``; one body per segment (its markers and joint centres); the angles

    * ``pelvis_tilt``: ``PSIS -> ASIS`` from the x axis (the pelvis x axis);
    * ``hip``: ``HJC -> KJC`` from ``ILC -> HJC`` (both along -y of their segment);
    * ``knee``: ``KJC -> LMAL`` from ``HJC -> KJC``.

    They equal the truth's ``pelvis_tilt``, ``hip`` and ``knee`` exactly, and ``PEL.x``,
    ``PEL.y`` equal ``pelvis_tx``, ``pelvis_ty`` (`KC_COORDINATES`). The body distances and
    shapes come from the segment geometry in the ``calibration`` section, so the model
    needs no calibration.

    Parameters
    ----------
    angle_weight : float
        Weight (``weights``) of the three raw angles in the projection. 1.0 is the model
        file default; 0 lets the projected markers alone set the angles (a raw angle is a
        function of raw markers already in the fit, so weighting it counts them twice).

    """
    bodies = _bodies()
    distances, shapes = [], {}
    for bname, members in bodies.items():
        shape = _body_shape(members)
        shapes[bname] = shape.tolist()
        for i in range(len(members)):
            for j in range(i + 1, len(members)):
                distances.append([members[i], members[j],
                                  float(np.linalg.norm(shape[i] - shape[j]))])
    return {'name': 'openchain_leg', 'dimension': 2, 'markers': list(MARKER_NAMES),
            'points': {p: None for p in POINT_NAMES}, 'links': [], 'bodies': bodies,
            'angles': {'pelvis_tilt': {'vector': ['PSIS', 'ASIS']},
                       'hip': {'vector': ['HJC', 'KJC'], 'reference': ['ILC', 'HJC']},
                       'knee': {'vector': ['KJC', 'LMAL'], 'reference': ['HJC', 'KJC']}},
            'drivers': ['pelvis_tilt', 'hip', 'knee'],
            'weights': {} if angle_weight == 1.0 else
            {a: float(angle_weight) for a in ('pelvis_tilt', 'hip', 'knee')},
            'calibration': {'distances': distances, 'shapes': shapes}}


def openchain_model(angle_weight=1.0):
    """The kc_ros `Model` of the chain (`openchain_model_dict`)."""
    return model_from_dict(openchain_model_dict(angle_weight), '<openchain>')


def truth_coordinates(truth, model, derivative=0):
    """
    Return the kc_ros generalized coordinates of the truth, shape (n_frames, n_coords).

    Markers, then the unmeasured points, then the angles, as in ``model.coordinate_names``
    (the layout of `kc_ros.core.pipeline.Pipeline` outputs); `derivative` 0, 1 or 2 gives the
    positions, the velocities or the accelerations.
    """
    if derivative not in (0, 1, 2):
        raise ValueError(f'derivative must be 0, 1 or 2, got {derivative!r}')
    markers, points, joint = ((truth.markers, truth.points, truth.q),
                              (truth.marker_velocities, truth.point_velocities, truth.qd),
                              (truth.marker_accelerations, truth.point_accelerations,
                               truth.qdd))[derivative]
    dim, n = model.dimension, len(truth.t)
    P = np.concatenate((markers, points), axis=1)
    index = {name: i for i, name in enumerate(truth.marker_names + truth.point_names)}
    Q = np.empty((n, model.n_coords))
    Q[:, :model.n_points * dim] = P[:, [index[p] for p in model.point_names], :dim] \
        .reshape(n, -1)
    Q[:, model.n_points * dim:] = joint[:, [truth.dof_names.index(a)
                                            for a in model.angle_names]]
    return Q


def kc_columns(model):
    """Indices into a kc_ros q of the joint coordinates, in `DOF_NAMES` order."""
    names = model.coordinate_names
    return np.array([names.index(KC_COORDINATES[d]) for d in DOF_NAMES], int)


def _biomod_segment(name, parent, offset, dofs, mass, length):
    """One bioMod segment block: frame offset from the parent, dofs, rough inertia."""
    lines = [f'segment {name}']
    if parent:
        lines.append(f'    parent {parent}')
    lines += ['    RTinMatrix 1', '    RT',
              f'        1 0 0 {offset[0]:.17g}', f'        0 1 0 {offset[1]:.17g}',
              '        0 0 1 0', '        0 0 0 1']
    lines += [f'    {d}' for d in dofs]
    # A slender rod about its centre (kg m^2): irrelevant to kinematics, plausible values.
    i_t = mass * length ** 2 / 12.0
    lines += [f'    mass {mass:g}', f'    com 0 {-length / 2:g} 0', '    inertia',
              f'        {i_t:.6g} 0 0', f'        0 {mass * 0.002:.6g} 0',
              f'        0 0 {i_t:.6g}', 'endsegment', '']
    for m, (x, y) in SEGMENT_MARKERS[name].items():
        lines += [f'marker {m}', f'    parent {name}', f'    position {x:.17g} {y:.17g} 0',
                  'endmarker', '']
    return lines


def openchain_biomod(path):
    """
    Write the biorbd ``.bioMod`` of the chain; return the path.

    Segments ``pelvis`` (``translations xy``, ``rotations z``: Q = tx, ty, tilt), ``thigh``
    (``rotations z`` at the hip centre) and ``shank`` (``rotations z`` at the knee centre),
    so biorbd's Q is the truth's q in `DOF_NAMES` order; the markers are declared in
    `MARKER_NAMES` order (biorbd's technical-marker order). Masses and inertias are
    plausible leg values; they do not enter the kinematics.
    """
    path = Path(path)
    lines = ['version 4', '',
             '// Planar leg of kc_ros.studies.openchain (x anterior, y up, z lateral).', '']
    lines += _biomod_segment('pelvis', None, (0.0, 0.0),
                             ['translations xy', 'rotations z'], 11.0, 0.2)
    lines += _biomod_segment('thigh', 'pelvis', HIP_IN_PELVIS, ['rotations z'], 8.0,
                             -KNEE_IN_THIGH[1])
    lines += _biomod_segment('shank', 'thigh', KNEE_IN_THIGH, ['rotations z'], 3.5, 0.42)
    path.write_text('\n'.join(lines))
    return path


def corrupt_markers(truth, sigma=0.005, seed=0, occlusions=()):
    """
    Noisy (and optionally occluded) copy of the truth's markers.

    Parameters
    ----------
    truth : OpenChainTruth
    sigma : float
        Standard deviation of the white Gaussian noise on x and y, metres (>= 0); z stays 0.
    seed : int
        Seed of ``np.random.default_rng``.
    occlusions : sequence of (str, float, float)
        Marker name, start and end time (seconds): the marker is NaN (all three
        coordinates) for start <= t < end.

    Returns
    -------
    ndarray, shape (n_frames, n_markers, 3)

    Raises
    ------
    ValueError
        On a negative sigma, an unknown marker name or an interval that ends before it
        starts.

    """
    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f'sigma must be a non-negative number of metres, got {sigma!r}')
    rng = np.random.default_rng(seed)
    out = truth.markers.copy()
    out[..., :2] += sigma * rng.standard_normal(out[..., :2].shape)
    for k, item in enumerate(occlusions):
        try:
            name, start, end = item
        except (TypeError, ValueError):
            raise ValueError(f'occlusions[{k}] must be (marker, start, end), '
                             f'got {item!r}') from None
        if name not in truth.marker_names:
            raise ValueError(f'occlusions[{k}]: unknown marker {name!r} '
                             f'(markers: {", ".join(truth.marker_names)})')
        if not end >= start:
            raise ValueError(f'occlusions[{k}]: end {end!r} s is before start {start!r} s')
        rows = (truth.t >= start) & (truth.t < end)
        out[rows, truth.marker_names.index(name)] = np.nan
    return out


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
