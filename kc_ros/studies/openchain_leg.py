"""
The planar open chain (a leg in the sagittal plane): its geometry and exact motion.

The chain is a pelvis that translates and tilts in the x-y plane (x anterior, y up,
z lateral), a thigh hinged to it at the hip joint centre and a shank hinged to the thigh
at the knee joint centre: five joint coordinates, in this order,

* ``pelvis_tx``, ``pelvis_ty`` (metres): the pelvis origin;
* ``pelvis_tilt`` (radians): the pelvis angle about z (anterior tilt negative);
* ``hip`` (radians): thigh from pelvis about z, flexion positive;
* ``knee`` (radians): shank from thigh about z, flexion negative.

Every segment carries three markers at fixed local offsets. The truth (`openchain_truth`)
gives the joint coordinates and the markers with their exact derivatives;
`corrupt_markers` adds noise and occlusions. The chain as a kc_ros model and as a biorbd
``.bioMod`` is `kc_ros.studies.openchain_models`.
"""

from dataclasses import dataclass

import numpy as np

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

# Motion of each joint coordinate: offset and the amplitudes of its sinusoids (metres or
# radians), a gait-like range: pelvis bobbing on a treadmill, hip -0.35..0.65 rad,
# knee -1.15..-0.15 rad (never straight).
MOTION = {'pelvis_tx': (0.0, (0.04, 0.015)), 'pelvis_ty': (0.92, (0.02, 0.008)),
          'pelvis_tilt': (0.05, (0.06, 0.03)), 'hip': (0.15, (0.40, 0.10)),
          'knee': (-0.65, (0.35, 0.15))}
FREQUENCY_RANGE = (0.5, 2.0)    # Hz, of every sinusoid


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


def segment_bodies():
    """Segment -> the names of its points: its markers, then the unmeasured points in it."""
    bodies = {s: list(SEGMENT_MARKERS[s]) for s in SEGMENTS}
    bodies['pelvis'] += ['PEL', 'HJC']
    bodies['thigh'] += ['HJC', 'KJC']
    bodies['shank'] += ['KJC']
    return bodies


def body_shape(members):
    """
    Positions of a body's points in a common frame (the chain at q = 0).

    Parameters
    ----------
    members : sequence of str
        Marker names and unmeasured points (``PEL``, ``HJC``, ``KJC``), e.g. a body of
        `segment_bodies`.

    Returns
    -------
    ndarray, shape (len(members), 3)
        Metres, z = 0.

    """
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
