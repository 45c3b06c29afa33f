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

The estimators (`kc_ros.core.estimators`: Newmark, the Kalman smoother of a
lag, the EKF) own their filter state; the pipeline keeps what they share: the
frame checks, calibration from the stream's first frames, the 'auto' values
(frames held, the search, the release), the input frames (`kc_ros.core.frames`),
the stream's last output (warm starts) and the projection with its outlier
reweighting. The records returned are in `kc_ros.core.estimates`.
"""

import collections

import numpy as np

from kc_ros.core.autotune import DEFAULT_NOISE
from kc_ros.core.errors import FrameError, KcError, ModelError
from kc_ros.core.estimates import (  # noqa: F401
    DOWNWEIGHTED, Estimate, MEASURED, RECONSTRUCTED, SOLVED, Trajectory, UNRECOVERABLE)
from kc_ros.core.estimators import (  # noqa: F401
    EkfPath, FrameProjection, KalmanPath, NewmarkPath, outlier_factors, Track)
from kc_ros.core.frames import check_frame, check_markers, FrameBuilder
from kc_ros.core.labelling import Labeller
from kc_ros.core.model import calibrate
from kc_ros.core.params import AUTO, load_params
from kc_ros.core.pipeline_tuning import TuningMixin
from kc_ros.core import shape_kernels
from kc_ros.core.kc_projector import make_projector
from kc_ros.core.smoother import NewmarkSmoother
from kc_ros.core.trial import compiled_step, push_batch, run_trial


class Pipeline(TuningMixin):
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
    background_tuning : bool or 'process'
        Live: choose the 'auto' values in a thread (in a worker process with 'process',
        `kc_ros.core.tuning_worker`) once ``tuning.frames`` frames are held,
        go on holding frames meanwhile, and release them all with the first `push` after
        the search ended (the node: no pause of the stream). Off, `push` searches in
        place. The values chosen are the same.

    Frames go in with `push` (or `step`, for a configuration that answers every frame at
    once: lag 0, no 'auto' value) and come out as `Estimate`, in input order, each with
    the ``tag`` it was pushed with; `flush` returns what is still held at the end.

    """

    # Ordinary frames the compiled way (`kc_ros.core.frame_path`); False: all the Python
    # way (the reference the compiled path is tested against).
    compiled = True

    def __init__(self, model, params=None, zero_lag=False, background_tuning=False):
        self.background_tuning = 'process' if background_tuning == 'process' else \
            bool(background_tuning)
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
        # input.labelling repair / full: the frame's labels before anything else (full takes
        # a cloud of any number of points in any order)
        self.labeller = None if p['input.labelling'] == 'off' else Labeller(model, p)
        self.reset()

    def _use_model(self, model):
        """Set up the model-dependent parts (again after calibrating from the stream)."""
        p = self.params
        self.model = model
        self.calibration_spread = None
        self._estimator = None
        if model.needs_calibration:
            self.projector = None
            return
        self.projector = make_projector(model, 'kcp' if self.method == 'ekf' else self.method,
                                        p['projection.penalty'], p['projection.tolerance'],
                                        p['projection.max_iterations'])
        self._frames = FrameBuilder(model, self.max_gap, p['input.max_distance'])
        self._track = Track(self._frames.first_guess, model, self._frames.angles)
        self._projection = FrameProjection(model, self.projector, self.outlier_threshold,
                                           self.outlier_iterations)
        self._make_estimator()

    def _make_estimator(self):
        """The estimator of the method and lag, with the current noise values."""
        sd, jerk = self._noise['kalman.measurement_noise'], self._noise['kalman.process_noise']
        if sd is None or jerk is None:
            sd, jerk = DEFAULT_NOISE        # provisional: replaced when the tuning is done
        if self.method == 'ekf':
            self._estimator = EkfPath(self.model, self.projector, self.lag, (sd, jerk),
                                      self._track, self._projection)
        elif self.kalman_smoother:
            self._estimator = KalmanPath(self.model, self.lag, (sd, jerk), self._track,
                                         self._projection, self.max_gap)
        else:
            self._estimator = NewmarkPath(self.model, self.smoother, self._track,
                                          self._projection)

    def reset(self):
        """Forget the stream (the model and parameters stay; 'auto' values are chosen again)."""
        self.smoother.reset()
        self._t_newest = None   # last input frame accepted (held ones included)
        self._calibration = []
        self._held = collections.deque()   # frames held for tuning
        self._tuner = None      # the background search, while it runs (background_tuning)
        self._releasing = False  # values chosen, held frames still being processed
        self._late_drops = []
        self._tuned_now = not self.auto
        if getattr(self, 'labeller', None) is not None:
            self.labeller.reset()
        if self._estimator is not None:
            self._frames.reset()
            self._track.reset()
            self._estimator.reset()
        if self.projector is not None:
            self.projector.forget()

    @property
    def estimator(self):
        """The `kc_ros.core.estimators.Estimator` of the stream (None until calibrated)."""
        return self._estimator

    @property
    def ekf(self):
        """The `kc_ros.core.ekf.ModelEKF` of ``method: ekf`` (else None)."""
        return None if self._estimator is None else self._estimator.ekf

    @property
    def ekf_restarts(self):
        """EKF frames that found no consistent update and restarted."""
        return self._report('restarts')

    @property
    def smoothing_fallbacks(self):
        """Smoothed EKF frames that kept the filtered estimate."""
        return self._report('smoothing_fallbacks')

    @property
    def resets(self):
        """Frames whose estimator state was unusable (not finite, absurd) and restarted."""
        return self._report('resets')

    @property
    def implausible_markers(self):
        """Marker samples treated as missing as implausible (`FrameBuilder.screen`)."""
        return 0 if self.projector is None else self._frames.implausible

    @property
    def warm_starts_replaced(self):
        """Warm starts replaced by the markers' first guess (`Track`)."""
        return 0 if self.projector is None else self._track.replaced

    def _report(self, name):
        return 0 if self._estimator is None else self._estimator.report().get(name, 0)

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
        self._t_newest = t   # stamps must increase while collecting too
        n = len(self._calibration)
        if n < self.calibration_frames:
            raise FrameError(f'calibrating the model from the stream: frame {n} of '
                             f'{self.calibration_frames}', 'calibrating')
        frames = np.array(self._calibration)
        self._calibration = []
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
        if self.labeller is not None:
            shape_kernels.warm_up()
        if self.projector is None:
            return
        q = np.random.default_rng(0).standard_normal(self.model.n_coords)
        self._frames.angles(q)
        try:
            self.projector.project(q, np.zeros_like(q), np.zeros_like(q),
                                   np.ones_like(q), q_start=q)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            pass    # a dummy frame may well not project; compiling was the point

    # -- one frame ----------------------------------------------------------------------
    def check_frame(self, t, markers):
        """Validate one frame; return (t, markers as (n_markers, 3) float) or raise FrameError."""
        return check_frame(self.model, t, markers, self._t_newest)

    # -- frames in ----------------------------------------------------------------------
    def push(self, t, markers, weights=None, tag=None):
        """
        Take one frame; return the estimates that are ready (in input order).

        Parameters
        ----------
        t : float
            Capture time, seconds; must increase from frame to frame.
        markers : ndarray, shape (n_markers, 3)
            Metres, in model marker order; NaN (any component) = missing. With
            ``input.labelling: full``, shape (n_points, 3): a cloud in any order.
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
        if self.labeller is not None:
            markers = self.labeller.label(t, markers, self._track, self._t_newest)
        if weights is None and self._tuned_now and self.lag == 0:
            est = compiled_step(self, t, markers, tag)    # an ordinary frame: compiled
            if est is not None:
                return [est]
        t, m = self.check_frame(t, markers)
        if self.projector is None:
            self._collect_calibration(t, m)
        m = self._frames.screen(m, self._track.reference())
        check_markers(self.model, m, weights)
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
        return self._advance(t, m, weights, tag)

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

    def push_batch(self, t, markers, tags=None):
        """
        Push many frames (the stream goes on: no reset, no flush), as `push` of each would.

        Runs of ordinary frames go the compiled way (`kc_ros.core.frame_path`), the others
        through `push`; the results are the same.

        Parameters
        ----------
        t : ndarray, shape (n,)
        markers : ndarray, shape (n, n_markers, 3)
        tags : sequence of n tags, optional
            ``Estimate.tag`` of each frame (None for all if omitted).

        Returns
        -------
        BatchOut
            ``outputs`` (a `Trajectory` of the estimates out, or None), their ``tags``,
            and the frames ``dropped`` as (tag, FrameError), in input order.

        """
        return push_batch(self, t, markers, tags)

    def flush(self):
        """Estimates of the frames still held (the last ``lag_frames``, or all offline)."""
        out = self._release_held() if self._held else []
        if self.lag == 0 or self._estimator is None:
            return out
        return out + self._estimator.flush()

    def take_late_drops(self):
        """(tag, FrameError) of held frames that failed when they were processed."""
        drops, self._late_drops = self._late_drops, []
        return drops

    def _advance(self, t, m, weights, tag):
        """One checked frame through the estimator (refused: no state changed)."""
        out = self._frames.through(self._estimator, t, m, weights, tag)
        self._t_newest = t
        return out

    # -- a whole trial ------------------------------------------------------------------
    def run(self, t, markers, weights=None):
        """
        Process a whole trial as `push` would (the state is reset first).

        Without weights, through the loop of `push_batch` (runs of ordinary frames
        compiled, `kc_ros.core.frame_path`); with them, frame by frame.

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
        if weights is None:
            return run_trial(self, t, markers)   # runs of ordinary frames compiled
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
