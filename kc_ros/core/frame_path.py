"""
The compiled way of a `kc_ros.core.pipeline.Pipeline`'s ordinary frames (kcp or kc, lag 0).

An ordinary frame is one that `kc_ros.core.frame_kernels.run_frames` can take: the
method kcp or kc with its compiled kernel, the Newmark path (``smoother.lag_frames`` 0,
no 'auto' value left to choose), no per-marker weights; and a frame of a stream already
going (not its first, no restart after a gap), all of whose markers are plausible, whose
warm start is the last output (not replaced; no point left undetermined by the last
frame placed again by this one's markers, with a pattern of seen markers already met),
whose projection converges at once (no `kc_ros.core.held.project_determined` fallback)
and after each reweighting pass of ``outliers.threshold`` (no marker distance at one of
its decisions), with a pattern of unmeasured coordinates already met (its undetermined
coordinates cached) and a healthy state after it. Every other frame goes the
Python way (`Pipeline.push`), on the same state: the state arrays are those of the
pipeline's objects (`NewmarkSmoother`, `Track`, `FrameBuilder`, `NewmarkPath`), which the
kernel updates in place, and the kernel tells a frame that is not ordinary before changing
anything. The results are the same either way (test/core/test_compiled_path.py)."""

import numpy as np

from kc_ros.core import frame_kernels as fk
from kc_ros.core.estimates import Estimate
from kc_ros.core.estimators.newmark_path import NewmarkPath
from kc_ros.core.frames import ABSOLUTE_BOUND
from kc_ros.core.kc_projector import _REGULAR_TOL
from kc_ros.core.projector import _EPS_WEIGHT


def _rows(patterns, width):
    """Boolean patterns (arrays, or their ``tobytes()``) as the rows of a (k, width) array."""
    return np.array([np.frombuffer(p, bool) if isinstance(p, bytes) else p for p in patterns],
                    bool).reshape(len(patterns), width)


class Rows:
    """Preallocated output rows of a batch of frames (the fields of `Trajectory`)."""

    def __init__(self, model, size, shape=None):
        n, n_pts = (model.n_coords, model.n_points) if shape is None else shape
        self.shape = (n, n_pts)
        size = max(int(size), 1)
        self.t = np.empty(size)
        self.q, self.qd, self.qdd = (np.empty((size, n)) for _ in range(3))
        self.p, self.pv, self.pa = (np.empty((size, n_pts, 3)) for _ in range(3))
        self.res = np.empty((size, 4))        # residuals, iterations
        self.status = np.empty((size, n_pts), np.int8)
        self.converged = np.ones(size, bool)
        self.restarted = np.zeros(size, bool)

    def __len__(self):
        return self.t.size

    def grown(self, model, size):
        """A copy with room for ``size`` rows."""
        new = Rows(model, size, self.shape)
        k = len(self)
        for name, value in vars(self).items():
            if name != 'shape':
                getattr(new, name)[:k] = value
        return new

    def put(self, r, est):
        """Row r from an `Estimate` (a frame that went the Python way)."""
        self.t[r] = est.t
        self.q[r], self.qd[r], self.qdd[r] = est.q, est.qd, est.qdd
        self.p[r], self.pv[r], self.pa[r] = (est.points, est.point_velocities,
                                             est.point_accelerations)
        self.res[r] = (est.residual, est.velocity_residual, est.acceleration_residual,
                       est.iterations)
        self.status[r] = est.point_status
        self.converged[r] = est.converged
        self.restarted[r] = est.restarted

    def fields(self, k):
        """The `Trajectory` fields of the first k rows (dropped excluded)."""
        return dict(t=self.t[:k], q=self.q[:k], qd=self.qd[:k], qdd=self.qdd[:k],
                    points=self.p[:k], point_velocities=self.pv[:k],
                    point_accelerations=self.pa[:k], residual=self.res[:k, 0],
                    velocity_residual=self.res[:k, 1],
                    acceleration_residual=self.res[:k, 2],
                    iterations=self.res[:k, 3].astype(np.int64),
                    converged=self.converged[:k], point_status=self.status[:k],
                    restarted=self.restarted[:k])


class FramePath:
    """
    The compiled ordinary frames of one pipeline's model and projector.

    Attributes
    ----------
    compiled_frames : int
        Frames that went the compiled way.
    declined : dict
        Reason (`frame_kernels.NOT_ORDINARY`) -> frames handed to the Python way.

    """

    def __init__(self, pipe):
        model, proj, frames = pipe.model, pipe.projector, pipe._frames
        dim = model.dimension
        self.model, self.projector, self.estimator = model, proj, pipe._estimator
        self.n = model.n_coords
        self.shape = (self.n, model.n_points)
        self.n_angles = model.n_angles
        fc = np.zeros(14)
        fc[fk.F_MAX_DISTANCE] = frames.max_distance
        fc[fk.F_MAX_GAP] = frames.max_gap
        fc[fk.F_LENGTH] = model.length_scale
        fc[fk.F_ALPHA], fc[fk.F_DQ_TOL], fc[fk.F_PHI_TOL] = proj.alpha, proj.dq_tol, \
            proj.phi_tol
        fc[fk.F_EPS], fc[fk.F_BOUND] = _EPS_WEIGHT, ABSOLUTE_BOUND
        fc[fk.F_OUTLIER] = pipe._projection.threshold   # 0: off
        fc[fk.F_REGULAR] = _REGULAR_TOL
        self.fc = fc
        self.kc = proj.method == 'kc'
        self.ic = np.array([dim, model.n_points, model.n_markers, proj.max_iterations,
                            proj.refinements, pipe._projection.iterations, self.kc], np.int64)
        _, _, pairs, L2, angp, const = proj.kernel_args
        *pattern, work = proj.sparse_work()
        self.consts = (np.ascontiguousarray(model.weights, float),
                       np.ascontiguousarray(frames._reach, float),
                       np.ascontiguousarray(model.fixed[:, :dim], float), pairs, L2, angp,
                       const, *pattern, work,
                       np.asarray(proj._drivers, np.int64), np.asarray(proj._kc_free, np.int64))
        self._kc_free = np.zeros(self.n, bool)
        self._no_patterns = np.zeros((0, self.n), bool)    # kc: no weight-0 patterns
        self._cached = self._n_placed = self._unconverged_version = -1
        self._doubt = np.zeros(self.n, bool)
        self._free = np.zeros(self.n, bool)
        self._zero = np.zeros(self.n, bool)     # the weight-0 pattern of a full_failed frame
        self._no_angles = np.zeros(0)
        self.compiled_frames = 0
        self.declined = dict.fromkeys(fk.NOT_ORDINARY[1:] + ('state',), 0)

    @classmethod
    def of(cls, pipe):
        """The pipeline's `FramePath`, or None where its configuration has none."""
        if not pipe.compiled:
            return None
        path = pipe.__dict__.get('_frame_path')
        if path is not None and path.projector is pipe.projector \
                and path.estimator is pipe._estimator:
            return path
        path = None
        proj = pipe.projector
        if proj is not None and (proj.method == 'kcp' and proj.compiled or proj.method == 'kc'
                                 and getattr(proj, '_kc_kernel', None) is not None) \
                and isinstance(pipe._estimator, NewmarkPath):
            path = cls(pipe)
        pipe.__dict__['_frame_path'] = path
        return path

    def _tables(self):
        """The projector's cache of undetermined coordinates as arrays (when it grew)."""
        cache = self.projector._free_cache
        if len(cache) != self._cached:
            self._patterns = _rows(list(cache), self.n)
            self._frees = _rows(list(cache.values()), self.n)
            self._cached = len(cache)
        return self._patterns, self._frees, self._cached

    def _placed(self, cache):
        """The track's placed coordinates by seen pattern as arrays (when it grew)."""
        if len(cache) != self._n_placed:
            self._seens = _rows(list(cache), self.model.n_markers)
            self._places = _rows(list(cache.values()), self.n)
            self._n_placed = len(cache)
        return self._seens, self._places, self._n_placed

    def _kc_tables(self):
        """KC's free coordinates (`KcProjector._kc`: once its first frame has found them)."""
        u = self.projector._kc_free
        hit = self.projector._free_cache.get(np.ones(len(u), bool).tobytes())
        if hit is None:
            return False
        self._kc_free[:] = False
        self._kc_free[u] = hit
        return True

    def _unconverged(self):
        """
        The projector's weight-0 patterns whose last full projection did not converge (and
        whose determined part did), as an array: a frame of one goes the Python way at once
        (which projects its determined part first); a pattern leaves them when its full
        projection converges again.
        """
        proj = self.projector
        if proj.unconverged_version != self._unconverged_version:
            self._unconverged_rows = _rows(list(proj.unconverged), self.n)
            self._unconverged_version = proj.unconverged_version
        return self._unconverged_rows, len(self._unconverged_rows)

    def run(self, pipe, T, M, k0, rows, r0):
        """
        Frames k0... of (T, M) the compiled way while ordinary, into rows r0...

        Returns the number of frames done (0 where the state is not one the kernel takes:
        the next frame goes the Python way).
        """
        est, sm, track, fb = pipe._estimator, pipe.smoother, pipe._track, pipe._frames
        if not (pipe._tuned_now and not pipe._held and est is self.estimator
                and track.q is not None and track.converged
                and track.t is not None and fb.last_t is not None
                and (fb._angle_ref is not None or not self.n_angles)):
            self.declined['state'] += 1
            return 0
        fc = self.fc
        fc[fk.F_GAMMA], fc[fk.F_BETA] = sm.gamma, sm.beta
        fc[fk.F_CUTOFF], fc[fk.F_DAMPING] = sm.cutoff_hz, sm.damping
        doubt = est._doubtful
        if doubt is None:
            doubt = self._doubt
        newest = pipe._t_newest
        times = np.array([fb.last_t, track.t, -np.inf if newest is None else newest])
        flags = np.array([est._doubtful is not None, track.free is not None], np.int64)
        if track.free is not None:
            self._free[:] = track.free
        ang = fb._angle_ref if self.n_angles else self._no_angles
        if self.kc:
            if not self._kc_tables():
                self.declined['state'] += 1
                return 0
            patterns, frees, n_cached = self._no_patterns, self._no_patterns, 0
        else:
            patterns, frees, n_cached = self._tables()
        seens, places, n_seens = self._placed(track.placed)
        unconverged, n_unconverged = self._unconverged()
        done, why = fk.run_frames(
            T, M, k0, r0, sm.q, sm.v, sm.a, sm._count, track.q, track.qd, track.qdd, ang,
            doubt, times, flags, fc, self.ic, *self.consts, self._kc_free, patterns, frees,
            n_cached, seens, places, n_seens, unconverged, n_unconverged, self._free,
            self._zero, rows.t, rows.q, rows.qd, rows.qdd, rows.p, rows.pv, rows.pa, rows.res,
            rows.status)
        if why:
            self.declined[fk.NOT_ORDINARY[why]] += 1
            if fk.NOT_ORDINARY[why] == 'full_failed':
                self.projector.full_failed(self._zero)
        if done:
            fb.last_t = track.t = pipe._t_newest = float(times[fk.T_LAST])
            fb._count += done
            sm.samples += done
            track.free = self._free.copy() if flags[fk.G_TRACK_FREE] else None
            est._doubtful = (doubt if doubt is not self._doubt else doubt.copy()) \
                if flags[fk.G_DOUBTFUL] else None
            rows.converged[r0:r0 + done] = True
            rows.restarted[r0:r0 + done] = False
            self.compiled_frames += done
        return done

    def step(self, pipe, t, m, tag):
        """One checked frame the compiled way: its `Estimate`, or None (not ordinary)."""
        rows = Rows(self.model, 1, self.shape)
        if not self.run(pipe, np.array([t]), np.ascontiguousarray(m[None], float), 0,
                        rows, 0):
            return None
        res = rows.res[0]
        return Estimate(t, rows.q[0], rows.qd[0], rows.qdd[0], rows.p[0], rows.pv[0],
                        rows.pa[0], float(res[0]), float(res[1]), float(res[2]),
                        int(res[3]), True, rows.status[0], False, tag)
