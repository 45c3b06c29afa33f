"""
The open chain described twice: as a kc_ros model and as a biorbd ``.bioMod``.

`openchain_model_dict` gives the markers, the pelvis origin and the joint centres as
unmeasured points, one rigid body per segment and the three angles; `openchain_biomod`
writes ``translations xy rotations z`` on the pelvis and ``rotations z`` at hip and knee.
`truth_coordinates` and `kc_columns` map the truth of `kc_ros.studies.openchain_leg` onto
the kc_ros coordinates.
"""

from pathlib import Path

import numpy as np

from kc_ros.core.atomic import write_text
from kc_ros.core.model import model_from_dict
from kc_ros.studies.openchain_leg import (body_shape, DOF_NAMES, HIP_IN_PELVIS, KNEE_IN_THIGH,
                                          MARKER_NAMES, POINT_NAMES, SEGMENT_MARKERS,
                                          segment_bodies)

# kc_ros coordinate of each joint coordinate (the angles keep their names).
KC_COORDINATES = {'pelvis_tx': 'PEL.x', 'pelvis_ty': 'PEL.y', 'pelvis_tilt': 'pelvis_tilt',
                  'hip': 'hip', 'knee': 'knee'}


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
    bodies = segment_bodies()
    distances, shapes = [], {}
    for bname, members in bodies.items():
        shape = body_shape(members)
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
    write_text(path, '\n'.join(lines))   # atomic (kc_ros.core.atomic)
    return path
