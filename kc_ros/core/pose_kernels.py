"""
Rigid poses of a model's bodies in one compiled call (the live node's per-frame poses).

`rigid_poses` places each body's calibrated shape onto its consistent points by Kabsch
(least squares, no reflection; `kc_ros.core.placement.kabsch`) and writes the pose as a
position and a unit quaternion (x, y, z, w with w >= 0, Shepperd's method). The bodies
come padded to the largest body's point count (rows into the points, a padding row that
is NaN), so that one kernel serves every model.
"""

import numpy as np
from numba import njit

IDENTITY = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)   # x, y, z, qx, qy, qz, qw


@njit(cache=True)
def quaternion(R, q):
    """Unit quaternion (x, y, z, w), w >= 0, of the rotation matrix R, into q (4,)."""
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > max(R[0, 0], R[1, 1], R[2, 2]):
        w = 0.5 * np.sqrt(1.0 + trace)
        q[0] = (R[2, 1] - R[1, 2]) / (4 * w)
        q[1] = (R[0, 2] - R[2, 0]) / (4 * w)
        q[2] = (R[1, 0] - R[0, 1]) / (4 * w)
        q[3] = w
    else:
        i = 0
        if R[1, 1] > R[i, i]:
            i = 1
        if R[2, 2] > R[i, i]:
            i = 2
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    norm = np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    sign = -1.0 if q[3] < 0 else 1.0
    for c in range(4):
        q[c] *= sign / norm


@njit(cache=True)
def rigid_poses(xyz, rows, shapes, poses, valid):
    """
    The pose of each body: its shape onto its finite points.

    Parameters
    ----------
    xyz : ndarray, shape (n_rows, 3)
        Points (NaN: unrecoverable), the padding row NaN.
    rows : ndarray of int, shape (n_bodies, most)
        Each body's rows into xyz, padded with the padding row.
    shapes : ndarray, shape (n_bodies, most, 3)
        Each body's calibrated shape, in the order of its rows (padding: any).
    poses : ndarray, shape (n_bodies, 7)
        Out: x, y, z, qx, qy, qz, qw; the identity where a body cannot be placed.
    valid : ndarray of bool, shape (n_bodies,)
        Out: whether the body had at least three finite, not collinear points.

    """
    ca, cb = np.empty(3), np.empty(3)
    H, G = np.empty((3, 3)), np.empty((3, 3))
    for k in range(rows.shape[0]):
        for c in range(7):
            poses[k, c] = IDENTITY[c]
        valid[k] = False
        n = 0
        ca[:] = 0.0
        cb[:] = 0.0
        for j in range(rows.shape[1]):
            r = rows[k, j]
            if np.isfinite(xyz[r, 0]) and np.isfinite(xyz[r, 1]) and np.isfinite(xyz[r, 2]):
                n += 1
                for c in range(3):
                    ca[c] += shapes[k, j, c]
                    cb[c] += xyz[r, c]
        if n < 3:
            continue
        ca /= n
        cb /= n
        H[:] = 0.0
        G[:] = 0.0
        for j in range(rows.shape[1]):
            r = rows[k, j]
            if np.isfinite(xyz[r, 0]) and np.isfinite(xyz[r, 1]) and np.isfinite(xyz[r, 2]):
                for a in range(3):
                    for b in range(3):
                        H[a, b] += (xyz[r, a] - cb[a]) * (shapes[k, j, b] - ca[b])
                        G[a, b] += (shapes[k, j, a] - ca[a]) * (shapes[k, j, b] - ca[b])
        spread = np.linalg.eigvalsh(G)   # ascending: the shape's principal moments
        if spread[1] <= 1e-12 * max(spread[2], 1e-300):   # collinear: a free spin
            continue
        u, _, vt = np.linalg.svd(H)
        R = u @ vt
        if np.linalg.det(R) < 0:
            u[:, 2] *= -1.0
            R = u @ vt
        for c in range(3):
            poses[k, c] = cb[c] - (R[c, 0] * ca[0] + R[c, 1] * ca[1] + R[c, 2] * ca[2])
        quaternion(R, poses[k, 3:])
        valid[k] = True
