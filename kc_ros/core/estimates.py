"""
What the pipeline returns: the consistent kinematics of a frame (`Estimate`, made by
`build_estimate`), of a trial (`Trajectory`), and the status of each point.
"""

from dataclasses import dataclass

import numpy as np

from kc_ros.core.errors import FrameError

# Per-point status in `Estimate.point_status`.
MEASURED = 0        # a marker seen in this frame
RECONSTRUCTED = 1   # a marker missing in this frame, filled by the constraints
SOLVED = 2          # an unmeasured point (joint centre), solved from the constraints
UNRECOVERABLE = 3   # missing and not determined by the constraints: outputs are NaN
DOWNWEIGHTED = 4    # a marker whose weight was reduced as an outlier in this frame
STATUS_NAMES = ('measured', 'reconstructed', 'solved', 'unrecoverable', 'downweighted')


@dataclass(frozen=True)
class Estimate:
    """
    Consistent kinematics of one frame.

    Attributes
    ----------
    t : float
        Frame time, seconds.
    q, qd, qdd : ndarray, shape (n_coords,)
        Coordinates, velocities, accelerations in ``model.coordinate_names`` order
        (metres, radians and their time derivatives).
    points, point_velocities, point_accelerations : ndarray, shape (n_points, 3)
        Markers then unmeasured points (z = 0 in 2D); NaN where unrecoverable.
    residual : float
        ||Phi(q)|| after projection.
    velocity_residual, acceleration_residual : float
        ||Phi_q qd|| and ||Phi_q qdd + Phidot_q qd||.
    iterations : int
        Position iterations of the projection.
    converged : bool
    point_status : ndarray of int8, shape (n_points,)
        MEASURED, RECONSTRUCTED, SOLVED, UNRECOVERABLE or DOWNWEIGHTED.
    restarted : bool
        The smoother (re)started at this frame (first frame, or after a long gap).

    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    points: np.ndarray
    point_velocities: np.ndarray
    point_accelerations: np.ndarray
    residual: float
    velocity_residual: float
    acceleration_residual: float
    iterations: int
    converged: bool
    point_status: np.ndarray
    restarted: bool
    tag: object = None


@dataclass(frozen=True)
class Trajectory:
    """
    Stacked estimates of a trial (see `Estimate` for the fields).

    Attributes
    ----------
    dropped : list of (int, str)
        Input frame index and reason of every frame that was dropped.

    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    points: np.ndarray
    point_velocities: np.ndarray
    point_accelerations: np.ndarray
    residual: np.ndarray
    velocity_residual: np.ndarray
    acceleration_residual: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    point_status: np.ndarray
    restarted: np.ndarray
    dropped: list

    @classmethod
    def from_estimates(cls, estimates, dropped=()):
        """Stack a list of `Estimate`."""
        names = [f for f in cls.__dataclass_fields__ if f not in ('dropped', 'tag')]
        if not estimates:
            raise FrameError('no usable frame in the trial')
        return cls(**{f: np.array([getattr(e, f) for e in estimates]) for f in names},
                   dropped=list(dropped))


def build_estimate(model, frame, q, qd, qdd, proj, weights, unknown=None):
    """
    The `Estimate` of a frame from its consistent q, qdot, qddot and their projection.

    Parameters
    ----------
    model : Model
    frame : kc_ros.core.frames.Frame
    q, qd, qdd : ndarray, shape (n_coords,)
    proj : Projection
        Its residuals, iterations, convergence and free coordinates are reported.
    weights : ndarray of shape (n_markers,), or None
        The markers' final weight factors (below 1: DOWNWEIGHTED).
    unknown : ndarray of bool, shape (n_points,), optional
        Points the estimator does not determine either (UNRECOVERABLE, NaN).

    """
    dim = model.dimension
    n_pts = model.n_points
    n_pc = n_pts * dim
    status = np.full(n_pts, SOLVED, np.int8)
    status[:model.n_markers] = np.where(frame.seen, MEASURED, RECONSTRUCTED)
    if weights is not None:
        down = (weights < 1.0) & frame.seen
        status[:model.n_markers][down] = DOWNWEIGHTED
    free_pts = proj.free[:n_pc].reshape(n_pts, dim).any(axis=1)
    if unknown is not None:
        free_pts = free_pts | unknown
    status[free_pts] = UNRECOVERABLE
    free = proj.free
    if unknown is not None:
        free = free.copy()
        free[:n_pc] |= np.repeat(unknown, dim)
    if free.any():
        # What the constraints do not determine is unknown: NaN, not the warm start.
        # (The stream state keeps the finite values for the next frame's start.)
        q, qd, qdd = (np.where(free, np.nan, x) for x in (q, qd, qdd))

    def pts(x):
        P = np.zeros((n_pts, 3))
        P[:, :dim] = x[:n_pc].reshape(n_pts, dim)
        P[free_pts] = np.nan
        return P

    return Estimate(frame.t, q, qd, qdd, pts(q), pts(qd), pts(qdd), proj.residual,
                    proj.velocity_residual, proj.acceleration_residual, proj.iterations,
                    proj.converged, status, frame.restart, frame.tag)
