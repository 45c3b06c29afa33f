"""
The view messages of an estimate: what RViz, Foxglove and inverse-dynamics consumers read.

Built from an `Estimate` and its model, stamped with the input frame's header (DESIGN.md,
Topics; README, The live node):

* ``consistent/skeleton`` (``visualization_msgs/MarkerArray``): per body one namespace
  (``ns`` = the body name) with a SPHERE_LIST of its points (id 0) and a LINE_LIST of its
  constant distances (id 1), in a colour of its own; the model's ``links`` and the points
  and fixed points that belong to no body are the namespace ``links``. Every marker is
  ``frame_locked`` in the input's frame, with no lifetime; points that are NaN
  (unrecoverable) are left out, and so is every line with such an end. The first array
  of a builder (a stream's start, or a restart with new parameters) begins with a
  DELETEALL marker, so a display drops the namespaces of an earlier model.
* ``consistent/poses`` (``geometry_msgs/PoseArray``): in 3D, one pose per body that has a
  calibrated shape (``model.shapes``), in the order of ``model.bodies``: the rigid motion
  (Kabsch, least squares) that takes the shape onto the body's consistent points, i.e. the
  body frame is the frame the shape is written in. A PoseArray has no per-pose validity,
  so the rule is: the array always has one pose per such body, and a body with fewer
  than three usable (finite, not collinear) points gets exactly the identity pose
  (position 0, orientation w = 1). 2D models and models without shapes publish an empty
  array.
* ``consistent/joint_states`` (``sensor_msgs/JointState``): ``name`` = all the generalized
  coordinate names (``model.coordinate_names``), ``position`` = q, ``velocity`` = qdot,
  ``effort`` empty.
* ``consistent/joint_accelerations`` (``std_msgs/Float64MultiArray``): ``data`` = qddot in
  the same order; ``layout.dim`` is one dimension with ``size`` = ``stride`` = the number
  of coordinates and ``label`` = the coordinate names joined by ``,``; ``data_offset`` 0.
  The message has no header: it is published right after ``consistent/joint_states`` of the
  same frame.
"""

import numpy as np
from geometry_msgs.msg import Point, Pose, PoseArray
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension, MultiArrayLayout
from visualization_msgs.msg import Marker, MarkerArray

from kc_ros.core.pose_kernels import IDENTITY, quaternion, rigid_poses  # noqa: F401 (IDENTITY)


SKELETON, POSES = 'consistent/skeleton', 'consistent/poses'
JOINT_STATES, JOINT_ACCELERATIONS = 'consistent/joint_states', 'consistent/joint_accelerations'
LINKS_NS = 'links'   # the namespace of the model's links and of points in no body
# (topic, message type) of the views, in publishing order
TOPICS = ((SKELETON, MarkerArray), (POSES, PoseArray), (JOINT_STATES, JointState),
          (JOINT_ACCELERATIONS, Float64MultiArray))
# one colour per namespace, in turn (RGB); the links namespace is grey
PALETTE = ((0.90, 0.30, 0.25), (0.20, 0.60, 0.90), (0.30, 0.75, 0.35), (0.95, 0.65, 0.15),
           (0.60, 0.40, 0.85), (0.15, 0.75, 0.75), (0.90, 0.45, 0.70), (0.55, 0.55, 0.20))
GREY = (0.7, 0.7, 0.7)
SPHERE_SCALE, LINE_SCALE = 0.04, 0.012   # sphere diameter, line width / model.length_scale


def quaternion_from_matrix(R):
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method)."""
    q = np.empty(4)
    quaternion(np.ascontiguousarray(R, float), q)
    return q


def body_poses(model, points):
    """
    The pose of each body with a shape, by Kabsch from its shape to its consistent points.

    Parameters
    ----------
    model : Model
    points : ndarray, shape (n_points, 3)
        Consistent positions (``Estimate.points``), NaN = unrecoverable.

    Returns
    -------
    names : tuple of str
        The bodies with a calibrated shape, in the order of ``model.bodies`` (none in 2D).
    poses : ndarray, shape (n_bodies, 7)
        x, y, z, qx, qy, qz, qw; `IDENTITY` for a body that cannot be placed.
    valid : ndarray of bool, shape (n_bodies,)
        Whether the body had at least three finite, non-collinear points.

    The fit is Kabsch (least squares, no reflection), for all the bodies in one compiled
    call (`kc_ros.core.pose_kernels.rigid_poses`).

    """
    names, rows, shapes = _body_rows(model)
    poses = np.empty((len(names), 7))
    valid = np.zeros(len(names), bool)
    if names:   # [points; fixed; NaN]: the padding rows read the NaN row
        xyz = np.vstack([np.asarray(points, float).reshape(-1, 3), model.fixed,
                         np.full((1, 3), np.nan)])
        rigid_poses(xyz, rows, shapes, poses, valid)
    return names, poses, valid


def _body_rows(model):
    """Bodies with a shape (3D), their rows into [points; fixed; NaN] and shapes, padded."""
    cached = _BODY_ROWS.get(id(model))
    if cached is not None and cached[0] is model:
        return cached[1]
    index = {n: i for i, n in enumerate(model.point_names + model.fixed_names)}
    names = tuple(b for b in model.bodies if model.dimension == 3 and b in model.shapes)
    most = max((len(model.bodies[b]) for b in names), default=0)
    pad = len(index)   # the NaN row after [points; fixed]
    rows = np.array([[index[p] for p in model.bodies[b]] + [pad] * (most - len(model.bodies[b]))
                     for b in names], int).reshape(len(names), most)
    shapes = np.zeros((len(names), most, 3))
    for k, b in enumerate(names):
        shapes[k, :len(model.bodies[b])] = np.asarray(model.shapes[b], float).reshape(-1, 3)
    if len(_BODY_ROWS) > 16:
        _BODY_ROWS.clear()
    _BODY_ROWS[id(model)] = (model, (names, rows, shapes))
    return names, rows, shapes


_BODY_ROWS = {}   # id(model) -> (model, its _body_rows)


class ViewBuilder:
    """
    The view messages of one model's stream; the first skeleton begins with DELETEALL.

    Parameters
    ----------
    model : Model

    """

    def __init__(self, model):
        self.model = model
        self._first = True
        index = {n: i for i, n in enumerate(model.point_names)}
        n = model.n_points
        for i, name in enumerate(model.fixed_names):
            index[name] = n + i
        in_body = {p for pts in model.bodies.values() for p in pts}
        groups = []   # (ns, point rows into [points; fixed], pairs (k, 2) of rows, colour)
        for k, (body, pts) in enumerate(model.bodies.items()):
            pairs = [model.pairs[j] for j, s in enumerate(model.pair_sources) if s == body]
            groups.append((body, [index[p] for p in pts], pairs, PALETTE[k % len(PALETTE)]))
        loose = [index[p] for p in model.point_names + model.fixed_names if p not in in_body]
        links = [model.pairs[j] for j, s in enumerate(model.pair_sources)
                 if s not in model.bodies]
        if loose or links:
            groups.append((LINKS_NS, loose, links, GREY))
        self._groups = [(ns, [int(i) for i in rows], [(int(a), int(b)) for a, b in pairs],
                         ColorRGBA(r=rgb[0], g=rgb[1], b=rgb[2], a=1.0))
                        for ns, rows, pairs, rgb in groups]
        scale = model.length_scale
        self._sphere, self._line = SPHERE_SCALE * scale, LINE_SCALE * scale
        self._names = list(model.coordinate_names)
        self._layout = MultiArrayLayout(dim=[MultiArrayDimension(
            label=','.join(self._names), size=len(self._names), stride=len(self._names))],
            data_offset=0)

    def messages(self, est, header):
        """The (topic, message) of the views of `est`, in `TOPICS` order."""
        return [(SKELETON, self.skeleton(est.points, header)),
                (POSES, self.poses(est.points, header)),
                (JOINT_STATES, self.joint_state(est, header)),
                (JOINT_ACCELERATIONS, self.accelerations(est))]

    def skeleton(self, points, header):
        """The MarkerArray of consistent points (n_points, 3); see the module."""
        rows = np.vstack([np.asarray(points, float).reshape(-1, 3), self.model.fixed])
        finite = np.isfinite(rows).all(axis=1).tolist()
        at = [_point(r) if ok else None for r, ok in zip(rows.tolist(), finite)]
        markers = []
        if self._first:
            markers.append(Marker(header=header, action=Marker.DELETEALL))
            self._first = False
        for ns, idx, pairs, colour in self._groups:
            sphere = _marker(header, ns, 0, Marker.SPHERE_LIST, self._sphere, colour)
            sphere.points = [at[i] for i in idx if finite[i]]   # shared Point objects
            line = _marker(header, ns, 1, Marker.LINE_LIST, self._line, colour)
            line.points = [at[i] for a, b in pairs if finite[a] and finite[b]
                           for i in (a, b)]
            markers += [sphere, line]
        return MarkerArray(markers=markers)

    def poses(self, points, header):
        """The PoseArray of the bodies (`body_poses`; identity = not placed)."""
        _, poses, _ = body_poses(self.model, np.asarray(points, float).reshape(-1, 3))
        msg = PoseArray(header=header)
        for x, y, z, qx, qy, qz, qw in poses.tolist():
            pose = Pose()
            pose.position.x, pose.position.y, pose.position.z = x, y, z
            o = pose.orientation
            o.x, o.y, o.z, o.w = qx, qy, qz, qw
            msg.poses.append(pose)
        return msg

    def joint_state(self, est, header):
        """JointState of all the generalized coordinates: q, qdot, no effort."""
        return JointState(header=header, name=self._names,
                          position=np.asarray(est.q, float).tolist(),
                          velocity=np.asarray(est.qd, float).tolist())

    def accelerations(self, est):
        """Float64MultiArray of qddot, one dimension labelled with the coordinate names."""
        return Float64MultiArray(layout=self._layout,
                                 data=np.asarray(est.qdd, float).tolist())


def _marker(header, ns, ident, kind, size, colour):
    m = Marker(header=header, ns=ns, id=ident, type=kind, action=Marker.ADD,
               frame_locked=True, color=colour)
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = float(size)
    return m


def _point(xyz):
    return Point(x=xyz[0], y=xyz[1], z=xyz[2])
