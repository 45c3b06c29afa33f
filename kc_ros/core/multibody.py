"""
The `Model`: a validated multibody model, immutable.

A model (DESIGN.md, Model file) lists measured markers, fixed ground points,
unmeasured points (joint centres), links of constant length, rigid bodies
(clusters whose pairwise distances are constant), angle coordinates and the
drivers of the KC baseline. It is built from a model file by
`kc_ros.core.model_file.load_model`; a stream's state lives in a `Pipeline`.
"""

from dataclasses import dataclass, field, replace

import numpy as np

from kc_ros.core.constraints import Constraints
from kc_ros.core.errors import ModelError


@dataclass(frozen=True)
class Model:
    """
    A validated multibody model (immutable).

    Attributes
    ----------
    name : str
    dimension : int
        2 (planar, x-y) or 3.
    marker_names, unmeasured_names, angle_names : tuple of str
    point_names : tuple of str
        Markers, then unmeasured points: the rows of every point output.
    fixed_names : tuple of str
    fixed : ndarray, shape (n_fixed, 3)
        Ground points, metres (z = 0 in 2D).
    coordinate_names : tuple of str
        ``P.x, P.y[, P.z]`` for each point, then the angles.
    pairs : ndarray of int, shape (n_dist, 2)
        Distance constraints (links, then body pairs); indices past n_points
        are fixed points.
    lengths : ndarray, shape (n_dist,)
        Their lengths, metres; NaN where still to be calibrated.
    pair_sources : tuple of str
        For each distance, the link or body it comes from ('link' or the body name).
    angle_points : tuple of tuple of int
        For each angle, six point indices (as in `pairs`): vector, reference and axis,
        each (start, end); -1, -2, -3 are the origin, e_x and e_z (a reference or an
        axis the model file leaves out), as in `kc_ros.core.constraints.Constraints`.
    driver_names : tuple of str
    weights : ndarray, shape (n_coords,)
        Diagonal of W for the measured coordinates (default 1.0).
    point_rules : dict
        Placement rules of unmeasured points for calibration (`kc_ros.core.placement`).
    bodies : dict
        Body name -> its point names.
    calibration_markers : tuple of str
        Markers seen only in calibration trials (e.g. epicondyles), usable in rules.
    point_specs : dict
        Unmeasured point -> its entry in the model file's ``points`` (rule or None),
        written back by `kc_ros.core.model_file.save_model`.
    shapes : dict
        After calibration: body -> its rigid shape (n_points_of_body, 3), in the order of
        ``bodies[name]``: places missing markers and joint centres at a stream's start.
    constraints : Constraints
    source : str
        The file the model came from ('<dict>' otherwise).

    """

    name: str
    dimension: int
    marker_names: tuple
    unmeasured_names: tuple
    fixed_names: tuple
    fixed: np.ndarray
    angle_names: tuple
    pairs: np.ndarray
    lengths: np.ndarray
    pair_sources: tuple
    angle_points: tuple
    driver_names: tuple
    weights: np.ndarray
    point_rules: dict
    bodies: dict
    calibration_markers: tuple
    point_specs: dict
    source: str
    constraints: Constraints = field(repr=False, compare=False)
    shapes: dict = field(default_factory=dict, compare=False)

    @property
    def point_names(self):
        """Markers, then unmeasured points."""
        return self.marker_names + self.unmeasured_names

    @property
    def n_markers(self):
        """Number of markers."""
        return len(self.marker_names)

    @property
    def n_points(self):
        """Number of points with coordinates (markers and unmeasured points)."""
        return len(self.point_names)

    @property
    def n_angles(self):
        """Number of angle coordinates."""
        return len(self.angle_names)

    @property
    def n_coords(self):
        """Number of generalized coordinates (point coordinates, then angles)."""
        return self.n_points * self.dimension + self.n_angles

    @property
    def coordinate_names(self):
        """``P.x, P.y[, P.z]`` for each point, then the angles."""
        axes = 'xyz'[:self.dimension]
        return tuple(f'{p}.{c}' for p in self.point_names for c in axes) + self.angle_names

    @property
    def angle_index(self):
        """Indices of the angle coordinates in q."""
        return np.arange(self.n_points * self.dimension, self.n_coords)

    @property
    def driver_index(self):
        """Indices of the driver angles in q."""
        base = self.n_points * self.dimension
        return np.array([base + self.angle_names.index(d) for d in self.driver_names], int)

    @property
    def needs_calibration(self):
        """True while some distance is still open (NaN)."""
        return bool(np.isnan(self.lengths).any())

    @property
    def length_scale(self):
        """A characteristic length of the model, metres (for relative tolerances)."""
        known = self.lengths[np.isfinite(self.lengths)]
        return float(known.max()) if known.size else 1.0

    def with_lengths(self, lengths):
        """Return the model with the distance lengths replaced (e.g. after calibration)."""
        try:
            lengths = np.array(lengths, float).reshape(self.lengths.shape)
        except (TypeError, ValueError):
            raise ModelError(f'{self.source}: calibrated lengths must be {len(self.lengths)} '
                             f'numbers, one per distance') from None
        if np.any(lengths[np.isfinite(lengths)] <= 0):
            raise ModelError(f'{self.source}: calibrated lengths must be positive')
        if np.isinf(lengths).any():
            raise ModelError(f'{self.source}: calibrated lengths must be finite')
        lengths.flags.writeable = False
        return replace(self, lengths=lengths, constraints=self.constraints.with_lengths(lengths))
