"""
The four-bar crank-rocker of the benchmark: its geometry and exact kinematics.

Reference: "An Integrated Differentiation-Projection Approach for the Kinematic Data
Consistency of Biomechanical Systems", section Results (four-bar crank-rocker, crank speed
2 pi rad/s, L1 = 2 m, L2 = 8 m, L3 = 5 m, h = 0.01 s, 2 s), with the details the paper leaves
open fixed as in METHOD.md section 6: fixed points A = (0, 0) and B = (10, 0), the
coupler-rocker joint P2 assembled above the ground line.

Generalized coordinates, in the order of the model file ``config/fourbar.yaml``::

    q = (P1.x, P1.y, P2.x, P2.y, crank, rocker)

where ``crank`` is the angle of A->P1 and ``rocker`` the angle of B->P2, both from the x axis,
in radians, continuous in time (the crank angle grows past 2 pi). The truth is exact: positions
from the closed-form loop closure, velocities and accelerations from the velocity and
acceleration constraint equations, never from differencing.
"""

from dataclasses import dataclass, fields

import numpy as np

COORDINATE_NAMES = ('P1.x', 'P1.y', 'P2.x', 'P2.y', 'crank', 'rocker')
MARKER_NAMES = ('P1', 'P2')

DEFAULT_DURATION = 2.0
DEFAULT_STEP = 0.01


@dataclass(frozen=True)
class FourBarGeometry:
    """
    Dimensions and crank law of a planar four-bar.

    Attributes
    ----------
    pivot_a : tuple of float
        Crank pivot A (x, y), metres.
    pivot_b : tuple of float
        Rocker pivot B (x, y), metres.
    crank_length : float
        L1 = |P1 - A|, metres.
    coupler_length : float
        L2 = |P2 - P1|, metres.
    rocker_length : float
        L3 = |P2 - B|, metres.
    crank_speed : float
        omega, rad/s: the crank angle is ``crank_phase + crank_speed * t``.
    crank_phase : float
        theta0, rad: the crank angle at t = 0.

    Notes
    -----
    P2 is taken on the assembly branch to the left of the direction P1->B (above the ground
    line when B is to the right of A). The constructor refuses dimensions for which the
    mechanism cannot be assembled, or reaches a toggle position, at some crank angle.

    """

    pivot_a: tuple = (0.0, 0.0)
    pivot_b: tuple = (10.0, 0.0)
    crank_length: float = 2.0
    coupler_length: float = 8.0
    rocker_length: float = 5.0
    crank_speed: float = 2.0 * np.pi
    crank_phase: float = 0.0

    def __post_init__(self):
        for name in ('pivot_a', 'pivot_b'):
            value = getattr(self, name)
            if np.shape(value) != (2,) or not np.all(np.isfinite(value)):
                raise ValueError(f'{name} must be two finite numbers (x, y), got {value!r}')
            object.__setattr__(self, name, tuple(float(v) for v in value))
        for name in ('crank_length', 'coupler_length', 'rocker_length'):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f'{name} must be positive and finite, got {value!r}')
        for name in ('crank_speed', 'crank_phase'):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f'{name} must be finite, got {getattr(self, name)!r}')
        # |B - P1| sweeps [L0 - L1, L0 + L1] over a crank turn; the circle-circle intersection
        # exists, and is not a double point, only strictly inside (|L2 - L3|, L2 + L3).
        ground = self.ground_length
        lo, hi = abs(ground - self.crank_length), ground + self.crank_length
        if not (abs(self.coupler_length - self.rocker_length) < lo
                and hi < self.coupler_length + self.rocker_length):
            raise ValueError(
                f'the four-bar with ground {ground:g}, crank {self.crank_length:g}, coupler '
                f'{self.coupler_length:g}, rocker {self.rocker_length:g} is not a crank-rocker '
                'that assembles without toggle at every crank angle')

    @property
    def ground_length(self):
        """L0 = |B - A|, metres."""
        return float(np.hypot(self.pivot_b[0] - self.pivot_a[0],
                              self.pivot_b[1] - self.pivot_a[1]))


FOURBAR = FourBarGeometry()


@dataclass(frozen=True, eq=False)
class Truth:
    """
    Exact kinematics of the four-bar at the frame times (arrays are read-only).

    Attributes
    ----------
    t : ndarray, shape (n_frames,)
        Frame times, seconds.
    q, qd, qdd : ndarray, shape (n_frames, 6)
        Generalized coordinates in ``COORDINATE_NAMES`` order (metres, radians) and their
        first and second time derivatives.
    markers, marker_velocities, marker_accelerations : ndarray, shape (n_frames, 2, 2)
        Positions, velocities and accelerations of the markers P1, P2 (x, y).
    geometry : FourBarGeometry
        The mechanism that produced them.

    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    markers: np.ndarray
    marker_velocities: np.ndarray
    marker_accelerations: np.ndarray
    geometry: FourBarGeometry = FOURBAR

    def __post_init__(self):
        for field in fields(self):
            if field.name == 'geometry':
                continue
            array = np.array(getattr(self, field.name), dtype=float)
            array.flags.writeable = False
            object.__setattr__(self, field.name, array)

    @property
    def n_frames(self):
        """Number of frames."""
        return self.t.shape[0]


def frame_times(duration=DEFAULT_DURATION, h=DEFAULT_STEP):
    """
    Return the frame times 0, h, 2 h, ..., up to and including ``duration``.

    Parameters
    ----------
    duration : float
        Length of the record, seconds (>= 0). When it is not a whole number of steps the last
        frame is the last multiple of ``h`` not after it.
    h : float
        Sampling step, seconds (> 0).

    Returns
    -------
    t : ndarray, shape (n_frames,)
        ``h * arange(n_frames)``; 201 frames for the defaults (2 s at 0.01 s).

    """
    if not np.isfinite(h) or h <= 0.0:
        raise ValueError(f'h must be positive and finite, got {h!r}')
    if not np.isfinite(duration) or duration < 0.0:
        raise ValueError(f'duration must be non-negative and finite, got {duration!r}')
    n_frames = int(np.floor(duration / h + 1e-9)) + 1   # tolerate 2.0 / 0.01 = 199.999...
    return h * np.arange(n_frames)


def _cross(a, b):
    """Return the z component of the planar cross product, over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a, b):
    return np.sum(a * b, axis=-1)


def _solve_joint(r_coupler, r_rocker, rhs_coupler, rhs_rocker):
    """
    Solve [r_coupler^T; r_rocker^T] x = [rhs_coupler; rhs_rocker], a 2x2 system per frame.

    The matrix is the P2 block of Phi_q (halved): rows d|P2 - P1|^2 / dP2 and d|P2 - B|^2 / dP2.
    Cramer's rule; its determinant, the cross product of the coupler and rocker vectors, is
    bounded away from zero because the geometry has no toggle position.

    """
    det = _cross(r_coupler, r_rocker)
    x = (rhs_coupler * r_rocker[:, 1] - r_coupler[:, 1] * rhs_rocker) / det
    y = (r_coupler[:, 0] * rhs_rocker - r_rocker[:, 0] * rhs_coupler) / det
    return np.stack([x, y], axis=-1)


def fourbar_kinematics(t, geometry):
    """
    Return the exact coordinates and derivatives of the four-bar at ``t``; no validation.

    The computation of `fourbar_truth`, without its checks of ``t`` and without building a
    `Truth` (the lumped-mass integration calls it at every step).

    Parameters
    ----------
    t : ndarray, shape (n,)
        Times, seconds.
    geometry : FourBarGeometry

    Returns
    -------
    q, qd, qdd : ndarray, shape (n, 6)
        In ``COORDINATE_NAMES`` order (metres, radians).

    """
    g = geometry
    a = np.array(g.pivot_a)
    b = np.array(g.pivot_b)
    l1, l2, l3 = g.crank_length, g.coupler_length, g.rocker_length

    theta = g.crank_phase + g.crank_speed * t
    thetad = np.full_like(t, g.crank_speed)
    thetadd = np.zeros_like(t)     # constant crank speed
    e = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    e_perp = np.stack([-e[:, 1], e[:, 0]], axis=-1)
    p1 = a + l1 * e
    p1d = l1 * thetad[:, None] * e_perp
    p1dd = l1 * thetadd[:, None] * e_perp - l1 * thetad[:, None] ** 2 * e

    # Circle-circle intersection: along P1->B by `along`, then `across` to its left.
    to_b = b - p1
    dist = np.hypot(to_b[:, 0], to_b[:, 1])
    u = to_b / dist[:, None]
    along = (l2 ** 2 - l3 ** 2 + dist ** 2) / (2.0 * dist)
    across = np.sqrt(l2 ** 2 - along ** 2)
    p2 = p1 + along[:, None] * u + across[:, None] * np.stack([-u[:, 1], u[:, 0]], axis=-1)

    r_coupler = p2 - p1
    r_rocker = p2 - b
    # Phi_q qdot = 0, rows of the coupler and rocker constraints, with P1' known
    p2d = _solve_joint(r_coupler, r_rocker, _dot(r_coupler, p1d), np.zeros_like(t))
    # Phi_q qddot = -Phidot_q qdot
    p2dd = _solve_joint(r_coupler, r_rocker,
                        _dot(r_coupler, p1dd) - _dot(p2d - p1d, p2d - p1d),
                        -_dot(p2d, p2d))

    rocker = np.unwrap(np.arctan2(r_rocker[:, 1], r_rocker[:, 0]))
    rockerd = _cross(r_rocker, p2d) / l3 ** 2
    rockerdd = _cross(r_rocker, p2dd) / l3 ** 2   # d/dt (r x r') = r x r''

    return (np.column_stack([p1, p2, theta, rocker]),
            np.column_stack([p1d, p2d, thetad, rockerd]),
            np.column_stack([p1dd, p2dd, thetadd, rockerdd]))


def fourbar_truth(t, geometry=FOURBAR):
    """
    Compute the exact positions, velocities and accelerations of the four-bar at ``t``.

    Parameters
    ----------
    t : array_like, shape (n_frames,)
        Times, seconds, increasing (the rocker angle is unwrapped along them).
    geometry : FourBarGeometry
        The mechanism and its crank law.

    Returns
    -------
    Truth
        Coordinates, derivatives and marker arrays.

    Notes
    -----
    With theta the crank angle and e(theta) = (cos theta, sin theta):

    - P1 = A + L1 e(theta), P1' = L1 theta' e_perp, P1'' = L1 theta'' e_perp - L1 theta'^2 e;
    - P2 is the intersection of the circles (P1, L2) and (B, L3) on the chosen branch;
    - P2' solves the velocity equations of the coupler and rocker constraints,
      (P2 - P1).(P2' - P1') = 0 and (P2 - B).P2' = 0;
    - P2'' solves the acceleration equations,
      (P2 - P1).(P2'' - P1'') = -|P2' - P1'|^2 and (P2 - B).P2'' = -|P2'|^2;
    - rocker' = (r x r') / L3^2 and rocker'' = (r x r'') / L3^2 with r = P2 - B.

    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    if t.ndim != 1:
        raise ValueError(f't must be one-dimensional, got shape {t.shape}')
    if not np.all(np.isfinite(t)):
        raise ValueError('t must be finite')
    if np.any(np.diff(t) <= 0.0):
        raise ValueError('t must be strictly increasing')
    q, qd, qdd = fourbar_kinematics(t, geometry)
    marker_shape = (t.shape[0], len(MARKER_NAMES), 2)
    return Truth(t=t, q=q, qd=qd, qdd=qdd,
                 markers=q[:, :4].reshape(marker_shape),
                 marker_velocities=qd[:, :4].reshape(marker_shape),
                 marker_accelerations=qdd[:, :4].reshape(marker_shape),
                 geometry=geometry)
