"""
The per-stream pipeline: raw markers in, consistent kinematics out.

For each frame: the raw generalized coordinates (marker coordinates and the
angles computed from the raw markers, unwrapped) go through the causal
Newmark smoother (`kc_ros.core.smoother`), then positions, velocities and
accelerations are projected onto the constraint manifolds
(`kc_ros.core.projector`). The step size is taken from the timestamps, so frames
at uneven intervals and dropped frames are handled; a gap longer than
``smoother.max_gap`` restarts the smoother (the projection keeps its warm
start).

The projection is warm-started with the previous frame's consistent values
for the coordinates that are not measured; its multipliers start from zero
in every frame (carrying them over made 3D models with unmeasured joint
centres drift away from convergence when a frame ended unconverged).

Coordinates without a measurement in a frame (an occluded marker, an
unmeasured point, an angle whose points are not all seen) get weight 0: the
constraints fill them, the smoother is fed with their warm-start prediction
and its state is then overwritten with the consistent values, so a marker that
reappears continues smoothly.

The EKF (``method: ekf``), the Kalman smoother of a lag, their fixed-lag and
whole-trial outputs and the 'auto' values are in `kc_ros.core.filtering`; the
records returned in `kc_ros.core.estimates`.
"""

import collections
from dataclasses import replace
import math
import threading
import time

import numpy as np

from kc_ros.core.errors import FrameError, KcError, ModelError, ParamError
from kc_ros.core.estimates import (DOWNWEIGHTED, Estimate, MEASURED, RECONSTRUCTED, SOLVED,
                                   Trajectory, UNRECOVERABLE)  # noqa: F401
from kc_ros.core.filtering import FilterPaths, outlier_factors  # noqa: F401
from kc_ros.core.model import calibrate, fill_from_shapes, point_table
from kc_ros.core.params import AUTO, load_params
from kc_ros.core.projector import angle_function, Projector
from kc_ros.core.smoother import NewmarkSmoother


# Wall time one push (or collect) may spend on held frames after a background search (s).
_RELEASE_BUDGET_S = 0.02


def _wrap(x):
    return (x + math.pi) % (2.0 * math.pi) - math.pi


class _Frame:
    """One input frame on its way through the pipeline (what its delayed output needs)."""

    __slots__ = ('index', 't', 'h', 'restart', 'X', 'seen', 'weights', 'q_star', 'measured',
                 'w', 'guess', 'tag', 'q_out')

    def __init__(self, **kw):
        for k in self.__slots__:
            setattr(self, k, kw.get(k))


class Pipeline(FilterPaths):
    """
    The state of one marker stream through smoother and projection.

    Parameters
    ----------
    model : Model
        Calibrated (no open lengths), or with ``calibration.frames`` set.
    params : Params, optional
        Defaults if omitted (`load_params`).
    zero_lag : bool
        Offline: smooth the whole trial both ways (`flush` returns every frame).
    background_tuning : bool
        Live: choose the 'auto' values in a thread once ``tuning.frames`` frames are held,
        go on holding frames meanwhile, and release them all with the first `push` after
        the search ended (the node: no pause of the stream). Off, `push` searches in
        place. The values chosen are the same.

    Frames go in with `push` (or `step`, for a configuration that answers every frame at
    once: lag 0, no 'auto' value) and come out as `Estimate`, in input order, each with
    the ``tag`` it was pushed with; `flush` returns what is still held at the end.

    """

    def __init__(self, model, params=None, zero_lag=False, background_tuning=False):
        self.background_tuning = bool(background_tuning)
        self.params = params if params is not None else load_params()
        p = self.params
        self.method = p['method']
        self.calibration_frames = p['calibration.frames']
        if model.needs_calibration and not self.calibration_frames:
            raise ModelError(f'{model.source}: the model has open lengths (null links or '
                             f'bodies); calibrate it first (kc_bag calibrate, or '
                             f'kc_ros.core.model.calibrate), or set calibration.frames to '
                             f'calibrate it from the first frames of the stream')
        self.zero_lag = bool(zero_lag)
        self.lag = None if self.zero_lag else p['smoother.lag_frames']
        # kcp, kc and raw with a lag: a Kalman smoother per coordinate instead of Newmark.
        self.kalman_smoother = self.method != 'ekf' and self.lag != 0
        uses = {'smoother.cutoff_hz': self.method != 'ekf' and not self.kalman_smoother,
                'kalman.measurement_noise': self.method == 'ekf' or self.kalman_smoother,
                'kalman.process_noise': self.method == 'ekf' or self.kalman_smoother}
        self.auto = tuple(n for n in AUTO if uses[n] and p[n] == 'auto')
        cutoff = p['smoother.cutoff_hz']
        self.smoother = NewmarkSmoother(model.n_coords, p['smoother.gamma'], p['smoother.beta'],
                                        0.0 if cutoff == 'auto' else cutoff,
                                        p['smoother.damping'])
        self.max_gap = p['smoother.max_gap']
        self.outlier_threshold = p['outliers.threshold']
        self.outlier_iterations = p['outliers.iterations']
        self.tuning_frames = p['tuning.frames']
        self.uncalibrated = model
        self.tuned = {}
        self._noise = {n: (None if p[n] == 'auto' else float(p[n]))
                       for n in ('kalman.measurement_noise', 'kalman.process_noise')}
        self._use_model(model)
        self.reset()

    def _use_model(self, model):
        """Set up the model-dependent parts (again after calibrating from the stream)."""
        p = self.params
        self.model = model
        self.calibration_spread = None
        self.ekf = self.kalman = None
        if model.needs_calibration:
            self.projector = None
            return
        self.projector = Projector(model, 'kcp' if self.method == 'ekf' else self.method,
                                   p['projection.penalty'], p['projection.tolerance'],
                                   p['projection.max_iterations'])
        dim, n_pts = model.dimension, model.n_points
        self._n_pc = n_pts * dim
        self._angle_slice = slice(self._n_pc, model.n_coords)
        self._marker_cols = model.n_markers * dim
        self._cons = model.constraints
        self._partners = self._point_partners()
        self._angles = angle_function(model)
        self._make_filters()

    def reset(self):
        """Forget the stream (the model and parameters stay; 'auto' values are chosen again)."""
        self.smoother.reset()
        self._t = None          # last output frame
        self._t_in = None       # last input frame processed
        self._t_newest = None   # last input frame accepted (held ones included)
        self._q = None
        self._qd = None
        self._qdd = None
        self._angle_ref = None
        self._calibration = []
        self._held = collections.deque()   # frames held for tuning
        self._tuner = None      # the background search, while it runs (background_tuning)
        self._releasing = False  # values chosen, held frames still being processed
        self._count = 0
        self._emitted = -1
        self._late_drops = []
        self.ekf_restarts = 0   # EKF frames that found no consistent update and restarted
        self.smoothing_fallbacks = 0   # smoothed EKF frames that kept the filtered estimate
        self._tuned_now = not self.auto
        if self.projector is not None:
            self._make_filters()

    @property
    def held(self):
        """Frames held for tuning, not yet processed."""
        return len(self._held)

    @property
    def searching(self):
        """True while a background search for the 'auto' values runs."""
        return self._tuner is not None and self._tuner.is_alive()

    @property
    def immediate(self):
        """True when every frame's estimate comes out of its own `push`."""
        return self.lag == 0 and not self.auto

    def _collect_calibration(self, t, m):
        """Buffer a frame for calibration from the stream; calibrate when enough are in."""
        self._calibration.append(np.asarray(m, float)[:, :self.model.dimension].copy())
        self._t_in = self._t_newest = t   # stamps must increase while collecting too
        n = len(self._calibration)
        if n < self.calibration_frames:
            raise FrameError(f'calibrating the model from the stream: frame {n} of '
                             f'{self.calibration_frames}', 'calibrating')
        frames = np.array(self._calibration)
        self._calibration = []
        self._t_in = None
        try:
            model, spread = calibrate(self.uncalibrated, frames)
        except ModelError as exc:
            raise FrameError(f'calibration from the stream failed, collecting again: '
                             f'{exc}', 'calibrating') from None
        self._use_model(model)
        self.calibration_spread = spread
        raise FrameError(f'calibrated the model from {n} frames (distance SD median '
                         f'{np.nanmedian(spread) * 1e3:.2f} mm)',
                         'calibrating')

    def warm_up(self):
        """
        Run the compiled kernels once on a dummy frame, then leave the stream as it was.

        The kernels are loaded (or compiled, the first time ever) on first use, which takes
        about half a second: a live node calls this before it subscribes, so that its first
        frames are not lost.
        """
        if self.projector is None:
            return
        q = np.random.default_rng(0).standard_normal(self.model.n_coords)
        self._angles(q)
        try:
            self.projector.project(q, np.zeros_like(q), np.zeros_like(q),
                                   np.ones_like(q), q_start=q)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            pass    # a dummy frame may well not project; compiling was the point

    def _point_partners(self):
        partners = [set() for _ in range(self.model.n_points)]
        for ia, ib in self.model.pairs:
            if ia < self.model.n_points:
                partners[ia].add(int(ib))
            if ib < self.model.n_points:
                partners[ib].add(int(ia))
        return [sorted(p) for p in partners]

    # -- one frame ----------------------------------------------------------------------
    def check_frame(self, t, markers):
        """Validate one frame; return (t, markers as (n_markers, 3) float) or raise FrameError."""
        model = self.model
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise FrameError(f'time {t!r} is not a number', 'time') from None
        if not math.isfinite(t):
            raise FrameError(f'time {t!r} is not finite', 'time')
        if self._t_newest is not None and t <= self._t_newest:
            raise FrameError(f'stamp {t:.9f} s is not after the previous frame '
                             f'({self._t_newest:.9f} s)', 'stamp_order')
        m = np.asarray(markers, float)
        if m.ndim != 2 or m.shape[0] != model.n_markers or m.shape[1] not in (model.dimension, 3):
            raise FrameError(f'markers must have shape ({model.n_markers}, 3), got {m.shape}',
                             'shape')
        return t, m

    # -- frames in ----------------------------------------------------------------------
    def push(self, t, markers, weights=None, tag=None):
        """
        Take one frame; return the estimates that are ready (in input order).

        Parameters
        ----------
        t : float
            Capture time, seconds; must increase from frame to frame.
        markers : ndarray, shape (n_markers, 3)
            Metres, in model marker order; NaN (any component) = missing.
        weights : ndarray, shape (n_markers,), optional
            Per-marker weight factors for this frame (0 = ignore the marker).
        tag : object, optional
            Returned as ``Estimate.tag`` (the node passes the message header).

        Returns
        -------
        list of Estimate
            One per frame that is ready: this frame (causal), the frame ``lag_frames``
            back, none while frames are held for tuning, all held ones when it is done.

        Raises
        ------
        FrameError
            If the frame cannot be used (the stream state is left unchanged).

        """
        t, m = self.check_frame(t, markers)
        if self.projector is None:
            self._collect_calibration(t, m)
        self._check_markers(m, weights)
        if not self._tuned_now:
            self._held.append((t, m, weights, tag))
            self._t_newest = t
            if self._releasing:
                return self._release_some()
            if self._tuner is not None:
                if self._tuner.is_alive() or not self._finish_search():
                    return []
                return self._release_some()
            if len(self._held) < self.tuning_frames:
                return []
            if self.background_tuning:
                self._start_tuner()
                return []
            return self._release_held()
        return self._advance(self._prepare(t, m, weights, tag))

    def collect(self):
        """
        Estimates of held frames once a background search has ended, else [].

        `push` releases them too; this is for a stream that pauses meanwhile (the node
        calls it from a timer). Like `push` in that state, it processes held frames for at
        most _RELEASE_BUDGET_S of wall time a call.
        """
        if self._tuner is not None and not self._tuner.is_alive():
            if not self._finish_search():
                return []
        return self._release_some() if self._releasing else []

    def _start_tuner(self):
        """Choose the 'auto' values in a thread; frames go on being held meanwhile."""
        held = list(self._held)
        result = {}

        def job():
            try:
                result['tuned'] = self._choose(held)
            except Exception as exc:     # given to the stream's thread when it collects
                result['error'] = exc
        self._tuner = threading.Thread(target=job, name='kc_ros auto tuning', daemon=True)
        self._tuner_result = result
        self._tuner.start()

    def _finish_search(self):
        """
        Use the search's values (waiting for a background one); True if there are any.

        A failing search is a bug: the held frames are reported (late drops), not lost,
        and the stream holds frames for a search again.
        """
        try:
            if self._tuner is not None:
                self._tuner.join()
                result, self._tuner = self._tuner_result, None
                if 'error' in result:
                    raise result['error']
                tuned = result['tuned']
            else:
                tuned = self._choose(list(self._held))
        except Exception as exc:
            self._tuner = None
            for frame in self._held:
                self._late_drops.append((frame[3], FrameError(
                    f"choosing the 'auto' values failed: {exc!r}", 'internal_error')))
            self._held = collections.deque()
            return False
        self._apply_tuned(tuned)
        self._t_in = None
        self._releasing = True
        return True

    def _release_some(self, budget=None):
        """
        Process held frames, oldest first, for at most ``budget`` seconds (None: all).

        The live node's release after a background search: frames keep arriving while the
        held ones catch up, a slice at a time, so that its input queue is served meanwhile.
        """
        budget = _RELEASE_BUDGET_S if budget is None else budget
        start = time.perf_counter()
        out = []
        while self._held:
            frame = self._held.popleft()
            try:
                out += self._advance(self._prepare(*frame))
            except FrameError as exc:
                self._late_drops.append((frame[3], exc))
            if time.perf_counter() - start > budget:
                break
        if not self._held:
            self._releasing = False
            self._tuned_now = True
        return out

    def _release_held(self):
        """Tune (if not yet) on the held frames, then process all of them."""
        if not self._releasing and not self._finish_search():
            return []
        return self._release_some(math.inf)

    def step(self, t, markers, weights=None):
        """
        Process one frame and return its `Estimate` (a configuration with `immediate`).

        Raises
        ------
        FrameError
            If the frame cannot be used (the stream state is left unchanged).
        KcError
            With a lag or an 'auto' value (use `push` and `flush`).

        """
        if not self.immediate:
            raise KcError('Pipeline.step needs smoother.lag_frames 0 and no auto value; '
                          'use push() and flush()')
        return self.push(t, markers, weights)[0]

    def flush(self):
        """Estimates of the frames still held (the last ``lag_frames``, or all offline)."""
        out = self._release_held() if self._held else []
        if self.lag == 0:
            return out
        lagged = self.ekf.lag if self.ekf is not None else self.kalman.lag
        for x, tag in lagged.smooth_all():
            frame, ind = tag if isinstance(tag, tuple) else (tag, None)
            if frame.index > self._emitted:
                out.append(self._smoothed_estimate(x, frame, ind))
        return out

    def take_late_drops(self):
        """(tag, FrameError) of held frames that failed when they were processed."""
        drops, self._late_drops = self._late_drops, []
        return drops

    def _check_markers(self, m, weights):
        dim = self.model.dimension
        seen = np.isfinite(m[:, :dim]).all(axis=1)
        if weights is not None:
            seen &= np.asarray(weights, float).reshape(self.model.n_markers) > 0
        if not seen.any():
            raise FrameError('all markers missing', 'all_missing')

    def _prepare(self, t, m, weights, tag):
        """The input side of a frame: raw coordinates, raw angles, weights."""
        model, dim = self.model, self.model.dimension
        X = m[:, :dim]
        seen = np.isfinite(X).all(axis=1)
        if weights is not None:
            weights = np.asarray(weights, float).reshape(model.n_markers)
            seen &= weights > 0
        restart = self._t_in is None or (t - self._t_in) > self.max_gap
        h = 0.0 if self._t_in is None else t - self._t_in
        n = model.n_coords
        q_star = np.full(n, np.nan)
        measured = np.zeros(n, bool)
        q_star[:self._marker_cols] = np.where(seen[:, None], X, np.nan).ravel()
        measured[:self._marker_cols] = np.repeat(seen, dim)
        guess = self._first_guess(q_star, seen) if self._angle_ref is None else None
        if model.n_angles:
            # Raw angles from the raw markers, unwrapped against the previous value.
            phi = self._angles(q_star)
            ref = guess[self._angle_slice] if self._angle_ref is None else self._angle_ref
            ok = np.isfinite(phi)
            raw = ref + _wrap(phi - ref)
            q_star[self._angle_slice] = np.where(ok, raw, np.nan)
            measured[self._angle_slice] = ok
            self._angle_ref = np.where(ok, raw, ref)
        w = np.where(measured, model.weights, 0.0)
        if weights is not None:
            w[:self._marker_cols] *= np.repeat(np.clip(weights, 0.0, None), dim)
            measured &= w > 0
        self._t_in = self._t_newest = t
        frame = _Frame(index=self._count, t=t, h=h, restart=restart, X=X, seen=seen,
                       weights=weights, q_star=q_star, measured=measured, w=w, guess=guess,
                       tag=tag)
        self._count += 1
        return frame

    def _advance(self, frame):
        if self.ekf is not None:
            return self._advance_ekf(frame)
        if self.kalman is not None:
            return self._advance_kalman(frame)
        return [self._newmark(frame)]

    def _warm_start(self, frame):
        """Start values of what is not measured: the last output, advanced to this frame."""
        if self._q is None:
            return frame.guess if frame.guess is not None else self._first_guess(
                frame.q_star, frame.seen)
        if frame.restart or self._t is None:
            return self._q.copy()
        h = frame.t - self._t
        return self._q + h * self._qd + (0.5 * h * h) * self._qdd

    # -- causal Newmark + projection (the paper) ----------------------------------------
    def _newmark(self, frame):
        q_start = self._warm_start(frame)
        measured = frame.measured.copy()
        q_in = np.where(measured, frame.q_star, q_start)
        if frame.restart:
            self.smoother.reset()
        try:
            v, a = self.smoother.step(frame.h, q_in)
        except ParamError as exc:      # e.g. a cut-off above this frame interval's Nyquist
            raise FrameError(str(exc), 'smoother') from None
        q, qd, qdd, proj, weights = self._project(frame, q_in, v.copy(), a.copy(), measured)
        if self.projector.method == 'raw':
            keep_q = np.where(measured, q, q_in)
            self.smoother.set_state(~measured, keep_q, qd, qdd)
            self._store(frame.t, keep_q, np.where(measured, qd, 0.0),
                        np.where(measured, qdd, 0.0))
        else:
            self.smoother.set_state(~measured, q, qd, qdd)
            self._store(frame.t, q, qd, qdd)
        return self._estimate(frame, q, qd, qdd, proj, weights)

    def _project(self, frame, q_in, v, a, measured):
        """Project (and reweight outliers); return q, qd, qdd, the projection, the weights."""
        w, weights = frame.w, frame.weights
        proj = self.projector.project(q_in if self.projector.method != 'raw' else
                                      np.where(measured, q_in, np.nan),
                                      v.copy(), a.copy(), w, q_start=q_in)
        if self.outlier_threshold > 0 and self.projector.method != 'raw' \
                and np.isfinite(proj.q).all():
            proj, down = self._reweight(proj, frame.X, frame.seen, q_in, v, a, w)
            if down is not None:
                measured[:self._marker_cols] &= np.repeat(down >= 1.0, self.model.dimension)
                weights = down if weights is None else weights * down
        q, qd, qdd = proj.q, proj.qd, proj.qdd
        if not (np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(qdd).all()):
            # The projection broke down (e.g. a start far from any assembly): report it
            # and carry the unprojected frame, so that the next frame starts sanely.
            q, qd, qdd = q_in.copy(), v.copy(), a.copy()
            proj = replace(proj, q=q, qd=qd, qdd=qdd, converged=False, free=~measured)
        return q, qd, qdd, proj, weights

    def _reweight(self, proj, X, seen, q_in, v, a, w):
        """
        Down-weight markers far from the consistent model (iteratively reweighted projection).

        A marker whose distance r from its projected position exceeds the threshold c gets
        the weight (c / r)^2, and 0 beyond 3 c (rejected for this frame), and the frame is
        projected again, until the weights settle. The weight redescends (the pull w r =
        c^2 / r of a marker shrinks as it goes farther), so a spike no longer drags its
        body; Huber's c / r would keep a constant pull c, a few millimetres of drag per
        spike (measured on the synthetic chain: 3.6 mm for a 50 mm spike). Returns the
        projection and the per-marker factors (None when no marker was down-weighted).
        """
        dim, c = self.model.dimension, self.outlier_threshold
        factors = np.ones(self.model.n_markers)
        changed = False
        for _ in range(self.outlier_iterations):
            P = proj.q[:self._marker_cols].reshape(-1, dim)
            r = np.linalg.norm(P - X, axis=1)
            new = outlier_factors(r, c, seen)
            if np.allclose(new, factors, rtol=1e-3, atol=1e-6):
                break
            factors = new
            changed = True
            w2 = w.copy()
            w2[:self._marker_cols] *= np.repeat(factors, dim)
            proj = self.projector.project(q_in, v.copy(), a.copy(), w2, q_start=proj.q)
        if not changed or (factors >= 1.0).all():
            return proj, None
        return proj, factors

    def _store(self, t, q, qd, qdd):
        self._t = t
        self._q, self._qd, self._qdd = q.copy(), qd.copy(), qdd.copy()

    def _first_guess(self, q_star, seen):
        """Start values for the first frame: body shapes, then rules, then neighbours."""
        model, dim = self.model, self.model.dimension
        guess = q_star.copy()
        P = np.full((model.n_points, 3), np.nan)
        P[:model.n_markers, :dim] = q_star[:self._marker_cols].reshape(-1, dim)
        if dim == 2:
            P[:model.n_markers, 2] = 0.0
        fill_from_shapes(model, P)
        if not np.isfinite(P).all():
            # Placement rules that this one frame can evaluate (not functional ones).
            simple = {k: r for k, r in model.point_rules.items() if r[0] != 'joint'}
            if simple:
                table = point_table(replace(model, point_rules=simple),
                                    q_star[:self._marker_cols].reshape(1, -1, dim))[0]
                todo = ~np.isfinite(P).all(axis=1)
                P[todo] = table[:model.n_points][todo]
        known = np.isfinite(P).all(axis=1)
        rng = np.random.default_rng(0)
        for _ in range(3):     # neighbours of neighbours for chains of unknown points
            for i in range(model.n_points):
                if known[i]:
                    continue
                near = [j for j in self._partners[i] if known[j]]
                if near:
                    # Off the line of its neighbours, where distance Jacobians are singular.
                    P[i] = P[near].mean(axis=0) + 0.1 * model.length_scale * \
                        rng.standard_normal(3) * (np.arange(3) < dim)
                    known[i] = True
        P[~known] = 0.0
        guess[:self._n_pc] = P[:model.n_points, :dim].ravel()
        if model.n_angles:
            phi = self._angles(guess)
            guess[self._angle_slice] = np.nan_to_num(phi)
        return guess

    def _estimate(self, frame, q, qd, qdd, proj, weights, unknown=None):
        model, dim = self.model, self.model.dimension
        n_pts = model.n_points
        status = np.full(n_pts, SOLVED, np.int8)
        status[:model.n_markers] = np.where(frame.seen, MEASURED, RECONSTRUCTED)
        if weights is not None:
            down = (weights < 1.0) & frame.seen
            status[:model.n_markers][down] = DOWNWEIGHTED
        free_pts = proj.free[:self._n_pc].reshape(n_pts, dim).any(axis=1)
        if unknown is not None:
            free_pts = free_pts | unknown
        status[free_pts] = UNRECOVERABLE
        free = proj.free
        if unknown is not None:
            free = free.copy()
            free[:self._n_pc] |= np.repeat(unknown, dim)
        if free.any():
            # What the constraints do not determine is unknown: NaN, not the warm start.
            # (The stream state keeps the finite values for the next frame's start.)
            q, qd, qdd = (np.where(free, np.nan, x) for x in (q, qd, qdd))

        def pts(x):
            P = np.zeros((n_pts, 3))
            P[:, :dim] = x[:self._n_pc].reshape(n_pts, dim)
            P[free_pts] = np.nan
            return P

        return Estimate(frame.t, q, qd, qdd, pts(q), pts(qd), pts(qdd), proj.residual,
                        proj.velocity_residual, proj.acceleration_residual, proj.iterations,
                        proj.converged, status, frame.restart, frame.tag)

    # -- a whole trial ------------------------------------------------------------------
    def run(self, t, markers, weights=None):
        """
        Process a whole trial with the same loop as `push` (the state is reset first).

        Parameters
        ----------
        t : ndarray, shape (n_frames,)
        markers : ndarray, shape (n_frames, n_markers, 3)
        weights : ndarray, shape (n_frames, n_markers), optional

        Returns
        -------
        Trajectory
            Estimates tagged with their input frame index.

        """
        self.reset()
        estimates, dropped = [], []
        for k in range(len(t)):
            try:
                estimates += self.push(t[k], markers[k],
                                       None if weights is None else weights[k], tag=k)
            except FrameError as exc:
                dropped.append((k, str(exc)))
        estimates += self.flush()
        dropped += [(tag, str(exc)) for tag, exc in self.take_late_drops()]
        return Trajectory.from_estimates(estimates, sorted(dropped))
