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
IDENTITY = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)   # x, y, z, qx, qy, qz, qw


def quaternion_from_matrix(R):
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, float)
    trace = np.trace(R)
    if trace > max(R[0, 0], R[1, 1], R[2, 2]):
        w = 0.5 * np.sqrt(1.0 + trace)
        q = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 4 * w * w])
        q /= 4 * w
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.empty(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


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

    The fit is `kc_ros.core.placement.kabsch` (least squares, no reflection), done for all
    the bodies at once.

    """
    names, rows, shapes = _body_rows(model)
    xyz = np.vstack([np.asarray(points, float).reshape(-1, 3), model.fixed])
    poses = np.tile(np.array(IDENTITY), (len(names), 1))
    valid = np.zeros(len(names), bool)
    H, G, C, used = [], [], [], []   # Kabsch (kc_ros.core.placement.kabsch), all bodies at once
    for k, (idx, shape) in enumerate(zip(rows, shapes)):
        at = xyz[idx]
        ok = np.isfinite(at).all(axis=1)
        if ok.sum() < 3:
            continue
        a, b = shape[ok], at[ok]
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        H.append((b - cb).T @ (a - ca))
        G.append((a - ca).T @ (a - ca))
        C.append((ca, cb))
        used.append(k)
    if not used:
        return names, poses, valid
    spread = np.linalg.eigvalsh(np.array(G))   # ascending: the shape's principal moments
    u, _, vt = np.linalg.svd(np.array(H))
    d = np.sign(np.linalg.det(u @ vt))
    d[d == 0] = 1.0
    u[:, :, 2] *= d[:, None]
    R = u @ vt
    for j, k in enumerate(used):
        if spread[j, 1] <= 1e-12 * max(spread[j, 2], 1e-300):   # collinear: a free spin
            continue
        ca, cb = C[j]
        poses[k, :3], poses[k, 3:] = cb - R[j] @ ca, quaternion_from_matrix(R[j])
        valid[k] = True
    return names, poses, valid


def _body_rows(model):
    """Bodies with a shape (3D), their rows into [points; fixed] and shapes (cached)."""
    cached = _BODY_ROWS.get(id(model))
    if cached is not None and cached[0] is model:
        return cached[1]
    index = {n: i for i, n in enumerate(model.point_names + model.fixed_names)}
    names = tuple(b for b in model.bodies if model.dimension == 3 and b in model.shapes)
    rows = [np.array([index[p] for p in model.bodies[b]], int) for b in names]
    shapes = [np.asarray(model.shapes[b], float).reshape(-1, 3) for b in names]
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
