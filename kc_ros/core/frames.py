"""
The input side of the pipeline: one frame's raw generalized coordinates, weights and
first guess (`FrameBuilder`), carried with what its delayed output needs (`Frame`).

The raw generalized coordinates are the marker coordinates and the angles computed from
the raw markers, unwrapped against the previous frame's. Coordinates without a
measurement in a frame (an occluded marker, an unmeasured point, an angle whose points are
not all seen) get weight 0.
"""

from dataclasses import replace
import math

import numpy as np
from scipy.sparse.csgraph import shortest_path

from kc_ros.core.errors import FrameError
from kc_ros.core.model import fill_from_shapes, point_table
from kc_ros.core.projector import angle_function
from kc_ros.core.raw_points import assemble_unseen

# Beyond this (m) a coordinate is no position of anything measured: not a measurement.
ABSOLUTE_BOUND = 1.0e6
# input.max_distance 0: this many model lengths from the last estimate.
DISTANCE_LENGTHS = 1.0e4
# A marker farther from most other seen points than the model's lengths allow, by more
# than this many model lengths, is not where any marker of the model can be.
REACH_SLACK_LENGTHS = 10.0


def _wrap(x):
    return (x + math.pi) % (2.0 * math.pi) - math.pi


def time_step(t, t_prev):
    """
    Seconds from ``t_prev`` to ``t``, rounded to the nanosecond (the stamps' resolution).

    A stamp in float seconds is off its integer nanoseconds by rounding (``ns * 1e-9`` and
    ``sec + nanosec / 1e9`` can differ by an ulp); rounding the difference gives every
    conversion the same h, so that no result depends on the last bit of a stamp (exactly
    for stamps below 2^20 s, as stamps counted from a trial's start are; larger ones keep
    h to a few ulps of t). A step under half a nanosecond is kept unrounded.
    """
    d = float(t) - float(t_prev)
    ns = round(d * 1e9)
    return ns / 1e9 if ns >= 1 else d


def check_frame(model, t, markers, after=None):
    """
    Validate one frame; return (t, markers as (n_markers, 3) float) or raise FrameError.

    ``after``: the time of the previous frame accepted (the stamps must increase).
    """
    try:
        t = float(t)
    except (TypeError, ValueError, OverflowError):
        raise FrameError(f'time {t!r:.40} is not a number', 'time') from None
    if not math.isfinite(t):
        raise FrameError(f'time {t!r} is not finite', 'time')
    if after is not None and t <= after:
        raise FrameError(f'stamp {t:.9f} s is not after the previous frame '
                         f'({after:.9f} s)', 'stamp_order')
    try:
        m = np.asarray(markers, float)
    except (TypeError, ValueError, OverflowError):   # text, ragged lists, objects
        raise FrameError(f'markers are not an array of numbers: {type(markers).__name__}',
                         'shape') from None
    if m.ndim != 2 or m.shape[0] != model.n_markers or m.shape[1] not in (model.dimension, 3):
        raise FrameError(f'markers must have shape ({model.n_markers}, 3), got {m.shape}',
                         'shape')
    return t, m


def check_markers(model, m, weights):
    """Raise FrameError if no marker of the frame is seen (finite, weight > 0)."""
    dim = model.dimension
    seen = np.isfinite(m[:, :dim]).all(axis=1)
    if weights is not None:
        seen &= np.asarray(weights, float).reshape(model.n_markers) > 0
    if not seen.any():
        raise FrameError('all markers missing', 'all_missing')


class Frame:
    """
    One input frame on its way through the pipeline (what its delayed output needs).

    Attributes
    ----------
    index : int
        Input order of the frames processed since the stream (re)started.
    t, h : float
        Time, and seconds since the previous frame processed (0 for the first).
    restart : bool
        The first frame, or one after a gap longer than ``smoother.max_gap``.
    X : ndarray, shape (n_markers, dim)
        Raw markers; ``seen`` which are finite with a positive weight.
    weights : ndarray or None
        Per-marker weight factors as given (an estimator may add outlier factors).
    q_star, measured, w : ndarray, shape (n_coords,)
        Raw coordinates (NaN where not measured), which are measured, their weights.
    guess : ndarray or None
        The first guess of the stream's first frame (None later).
    tag : object
        Returned as ``Estimate.tag``.
    q_out : tuple or None
        What an estimator keeps of its filtered output for the frame's smoothed one.

    """

    __slots__ = ('index', 't', 'h', 'restart', 'X', 'seen', 'weights', 'q_star', 'measured',
                 'w', 'guess', 'tag', 'q_out')

    def __init__(self, **kw):
        for k in self.__slots__:
            setattr(self, k, kw.get(k))


class FrameBuilder:
    """
    Builds the `Frame` of each input frame of one stream of a calibrated model.

    Parameters
    ----------
    model : Model
    max_gap : float
        Seconds between frames beyond which a frame restarts the estimator.
    max_distance : float
        ``input.max_distance``: a marker farther than this from its last estimate is
        missing (0: `DISTANCE_LENGTHS` model lengths).

    """

    def __init__(self, model, max_gap, max_distance=0.0):
        self.model = model
        self.max_gap = max_gap
        self.max_distance = max_distance or DISTANCE_LENGTHS * model.length_scale
        self.implausible = 0     # marker samples treated as missing by `screen`
        self._reach = self._reach_bounds()
        dim = model.dimension
        self._n_pc = model.n_points * dim
        self._angle_slice = slice(self._n_pc, model.n_coords)
        self._marker_cols = model.n_markers * dim
        self._partners = self._point_partners()
        self.angles = angle_function(model)
        self.reset()

    def reset(self):
        """Forget the stream: frame times, angle references and the frame count."""
        self.last_t = None       # time of the last frame built
        self._angle_ref = None
        self._count = 0

    def forget_time(self):
        """The next frame restarts the estimator (after frames held for tuning)."""
        self.last_t = None

    def _reach_bounds(self):
        """
        Farthest two markers (or a marker and a fixed point) can be apart, plus the slack.

        The shortest path through the model's distances bounds the distance of two points
        (triangle inequality); inf where no path of distances joins them.
        """
        model = self.model
        n_all = model.n_points + len(model.fixed_names)
        graph = np.zeros((n_all, n_all))
        for (i, j), length in zip(model.pairs, model.lengths):
            if np.isfinite(length) and length > 0:
                graph[i, j] = graph[j, i] = length if graph[i, j] == 0 else \
                    min(graph[i, j], length)
        D = shortest_path(graph, directed=False)
        keep = list(range(model.n_markers)) + list(range(model.n_points, n_all))
        return D[np.ix_(keep, keep)] + REACH_SLACK_LENGTHS * model.length_scale

    def screen(self, m, reference=None):
        """
        The frame's markers with the implausible ones made missing (NaN).

        Implausible: a coordinate beyond `ABSOLUTE_BOUND`, a marker farther than
        ``max_distance`` from its last estimate (``reference``, (n_markers, dim), NaN where
        there is none), or one farther from most other seen markers and fixed points than
        the model allows (`_reach_bounds`). Returns ``m`` itself when all are plausible.
        """
        model, dim = self.model, self.model.dimension
        X = m[:, :dim]
        with np.errstate(invalid='ignore', over='ignore'):
            seen = np.isfinite(X).all(axis=1)
            bad = seen & ~(np.abs(X) <= ABSOLUTE_BOUND).all(axis=1)
            if reference is not None:
                bad |= seen & (np.linalg.norm(X - reference, axis=1) > self.max_distance)
            ok = seen & ~bad
            if ok.sum() + len(model.fixed_names) >= 2:
                pts = np.concatenate((np.where(ok[:, None], X, np.nan),
                                      model.fixed[:, :dim]))
                d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
                valid = np.isfinite(d) & np.isfinite(self._reach)
                far = valid & (d > self._reach)
                votes = far.sum(axis=1)[:model.n_markers]
                bad |= ok & (2 * votes > valid.sum(axis=1)[:model.n_markers])
        if not bad.any():
            return m
        self.implausible += int(bad.sum())
        out = np.array(m, float)
        out[bad] = np.nan
        return out

    def _point_partners(self):
        partners = [set() for _ in range(self.model.n_points)]
        for ia, ib in self.model.pairs:
            if ia < self.model.n_points:
                partners[ia].add(int(ib))
            if ib < self.model.n_points:
                partners[ib].add(int(ia))
        return [sorted(p) for p in partners]

    def prepare(self, t, m, weights, tag):
        """The `Frame` of a checked frame: raw coordinates, raw angles, weights."""
        model, dim = self.model, self.model.dimension
        X = m[:, :dim]
        seen = np.isfinite(X).all(axis=1)
        if weights is not None:
            weights = np.asarray(weights, float).reshape(model.n_markers)
            seen &= weights > 0
        h = 0.0 if self.last_t is None else time_step(t, self.last_t)
        restart = self.last_t is None or h > self.max_gap
        n = model.n_coords
        q_star = np.full(n, np.nan)
        measured = np.zeros(n, bool)
        q_star[:self._marker_cols] = np.where(seen[:, None], X, np.nan).ravel()
        measured[:self._marker_cols] = np.repeat(seen, dim)
        guess = None
        if self._angle_ref is None:
            guess, placed = self.first_guess(q_star, seen, placed=True)
        if model.n_angles:
            # Raw angles from the raw markers, unwrapped against the previous value (a
            # first guess the markers do not determine is no reference: the raw value
            # in (-pi, pi] is taken, as a stream starting there would).
            phi = self.angles(q_star)
            if self._angle_ref is None:
                ref = np.where(placed[self._angle_slice], guess[self._angle_slice], np.nan)
            else:
                ref = self._angle_ref
            ok = np.isfinite(phi)
            raw = np.where(np.isfinite(ref), ref + _wrap(phi - ref), phi)
            q_star[self._angle_slice] = np.where(ok, raw, np.nan)
            measured[self._angle_slice] = ok
            self._angle_ref = np.where(ok, raw, ref)
        w = np.where(measured, model.weights, 0.0)
        if weights is not None:
            w[:self._marker_cols] *= np.repeat(np.clip(weights, 0.0, None), dim)
            measured &= w > 0
        self.last_t = t
        frame = Frame(index=self._count, t=t, h=h, restart=restart, X=X, seen=seen,
                      weights=weights, q_star=q_star, measured=measured, w=w, guess=guess,
                      tag=tag)
        self._count += 1
        return frame

    def through(self, estimator, t, m, weights, tag):
        """
        The `Frame` of a checked frame through ``estimator.advance``: the estimates ready.

        A frame the estimator refuses (`FrameError`) leaves this builder as it was (frame
        time, angle references, count): a refused frame changes no state.
        """
        kept = (self.last_t, self._angle_ref, self._count)
        try:
            return estimator.advance(self.prepare(t, m, weights, tag))
        except FrameError:
            self.last_t, self._angle_ref, self._count = kept
            raise

    def first_guess(self, q_star, seen, placed=False):
        """
        Start values from one frame's markers: body shapes, rules, assembly, neighbours.

        Points the markers place (seen, fitted by the body shapes or by a rule) come
        first; the bodies they do not determine are assembled onto them by their shapes
        (`assemble_unseen`), then a point without a shape goes next to its neighbours.
        With ``placed``, also returns which coordinates the markers determine (bool).
        """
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
        from_markers = np.isfinite(P[:model.n_points]).all(axis=1)
        if model.shapes and not from_markers.all():
            assemble_unseen(model, P)
        # Fixed points are neighbours too (partner indices past the points are theirs).
        P = np.vstack([P, model.fixed[:, :3]]) if len(model.fixed_names) else P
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
        P, known = P[:model.n_points], known[:model.n_points]
        P[~known] = 0.0
        guess[:self._n_pc] = P[:model.n_points, :dim].ravel()
        if model.n_angles:
            phi = self.angles(guess)
            guess[self._angle_slice] = np.nan_to_num(phi)
        if not placed:
            return guess
        mask = np.zeros(model.n_coords, bool)
        mask[:self._n_pc] = np.repeat(from_markers, dim)
        if model.n_angles:
            P0 = np.where(np.repeat(from_markers, dim), guess[:self._n_pc], np.nan)
            mask[self._angle_slice] = np.isfinite(self.angles(np.concatenate(
                (P0, guess[self._angle_slice]))))
        return guess, mask
