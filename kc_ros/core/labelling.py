"""
Labelling of marker frames: which point of a frame is which marker of the model.

``input.labelling`` (a `Labeller` runs at the top of `kc_ros.core.pipeline.Pipeline.push`):

* ``repair``: frames come labelled, in model order. Two labels that the prediction and
  the rigid distances of the model say were exchanged (or a label given to the point of
  another, occluded marker) are swapped back, and only by a clear margin: the exchanged
  labels must cost at most ``labelling.repair_ratio`` of the labels as given and at least
  ``labelling.repair_margin`` less. A frame without such an exchange passes as it came, bit
  for bit.
* ``full``: frames are clouds of points in any order and number (ghosts, occluded
  markers). The points are assigned to the markers on their predictions
  (`scipy.optimize.linear_sum_assignment` on the squared distances in units of the
  prediction's spread, gated at ``labelling.gate`` spreads: each marker has a column of its
  own for "no point" at the gate's cost), then checked against the model's distances
  within each body (a marker out of 30 % of its distances loses its point, unless the
  assignment placed it unambiguously: `kc_ros.core.labelling_place`). Markers
  without a point are looked for among the points left by the distances to the markers
  placed (`kc_ros.core.shape_match`); markers without a usable prediction (the stream's
  start, an occlusion longer than ``labelling.reacquire_frames``, a prediction most points
  disagree with) by the distances alone, so that a stream needs no labelled first frame.
  The points left are ghosts; a marker without a point is occluded (NaN).

The prediction of a marker is the stream's last consistent estimate (`Track`) advanced to
the frame's time, p + v h + a h^2 / 2, when that estimate is of the frame before; else the
marker's last labelled position moved on at its last velocity. Its spread is the RMS of the
recent residuals (marker minus prediction, per coordinate), at least
``labelling.min_spread``.
"""

import numpy as np
from scipy.optimize import linear_sum_assignment

from kc_ros.core.errors import FrameError, ParamError
from kc_ros.core.frames import check_frame, time_step
from kc_ros.core.labelling_place import CloudPlacement
from kc_ros.core.shape_match import FRAME_BUDGET, MarkerDistances

MODES = ('off', 'repair', 'full')
# A cloud may hold this many points per model marker (plus a few): beyond, it is no frame
# of this model (and the search for its markers would take too long).
MAX_POINTS_PER_MARKER = 10
MAX_EXTRA_POINTS = 100
# Weight of the newest residual in the running mean square of a marker's prediction error.
SPREAD_MEMORY = 0.1
# Fewer than this share of the predicted markers kept: the prediction is unusable.
USABLE_SHARE = 0.5
_BIG = 1.0e12


class Labeller(CloudPlacement):
    """
    The labels of one stream's frames (``input.labelling`` repair or full).

    Parameters
    ----------
    model : Model
        Calibrated (the distances are what labels the points).
    params : Params
        ``input.labelling`` and the ``labelling.*`` gates.

    Attributes
    ----------
    ghosts, relabelled, reacquisitions : int
        Points of the frames left unassigned; labels changed (repair: swapped back; full:
        assignments the distances rejected and replaced); markers found by the distances
        alone, without a usable prediction.
    labels : ndarray of int, shape (n_markers,) or None
        For the last frame labelled, the index of each marker's point in the input (its
        row; -1: none).

    """

    def __init__(self, model, params):
        self.mode = params['input.labelling']
        if self.mode not in ('repair', 'full'):
            raise ParamError(f"input.labelling: 'repair' or 'full', got {self.mode!r}")
        if model.needs_calibration:
            raise ParamError(f'input.labelling {self.mode}: {model.source}: the model has open '
                             'lengths; labelling needs its distances (calibrate it first)')
        self.model = model
        self.dim = model.dimension
        self.gate = params['labelling.gate']
        self.min_spread = params['labelling.min_spread']
        self.tol = params['labelling.distance_tolerance']
        self.ratio = params['labelling.repair_ratio']
        self.margin = params['labelling.repair_margin']
        self.max_frames = params['labelling.reacquire_frames']
        self.graph = MarkerDistances(model, self.tol)
        self.max_points = MAX_POINTS_PER_MARKER * model.n_markers + MAX_EXTRA_POINTS
        self.ghosts = self.relabelled = self.reacquisitions = 0
        self.reset()

    def reset(self):
        """Forget the stream (the next frame is labelled from the distances alone)."""
        n, dim = self.model.n_markers, self.dim
        self._x = np.full((n, dim), np.nan)   # last labelled position
        self._v = np.zeros((n, dim))          # velocity from the last two
        self._t = np.full(n, np.nan)          # time of the last labelled position
        self._var = np.full(n, self.min_spread ** 2)   # residual mean square per coordinate
        self._since = np.full(n, 1 << 30)     # frames since last labelled
        self._last_t = None
        self._pending = None
        self.labels = None
        self.graph.reset()

    def counts(self):
        """The counters by name (for /diagnostics and the summaries)."""
        return {'ghosts': self.ghosts, 'relabelled': self.relabelled,
                'reacquisitions': self.reacquisitions}

    # -- the prediction ------------------------------------------------------------------
    def _settle(self, t_accepted):
        """Keep the last frame labelled if the pipeline took it (its time is the newest)."""
        pend, self._pending = self._pending, None
        if pend is None or t_accepted is None or pend[0] != t_accepted:
            return
        t, X, P = pend
        seen = np.isfinite(X).all(axis=1)
        ok = seen & np.isfinite(P).all(axis=1)
        r2 = ((X[ok] - P[ok]) ** 2).mean(axis=1)
        self._var[ok] += SPREAD_MEMORY * (r2 - self._var[ok])
        step = seen & (self._since == 0)
        if step.any():
            h = time_step(t, self._last_t)
            if h > 0:
                self._v[step] = (X[step] - self._x[step]) / h
        self._v[seen & ~step] = 0.0
        self._x[seen], self._t[seen] = X[seen], t
        self._since[seen] = 0
        self._since[~seen] += 1
        self._last_t = t
        self.graph.widen(X, SPREAD_MEMORY)

    def predict(self, t, track):
        """
        Predicted marker positions at time t, their spreads and which are usable.

        Returns
        -------
        P : ndarray, shape (n_markers, dim)
            NaN where there is no prediction.
        sigma : ndarray, shape (n_markers,)
            Metres per coordinate.
        usable : ndarray of bool, shape (n_markers,)

        """
        n, dim = self.model.n_markers, self.dim
        P = np.full((n, dim), np.nan)
        if self._last_t is None:
            return P, np.full(n, self.min_spread), np.zeros(n, bool)
        if track is not None and track.q is not None and track.t == self._last_t:
            ref = track.reference()
            h = time_step(t, track.t)
            nc = n * dim
            with np.errstate(all='ignore'):
                P = (track.q[:nc] + h * track.qd[:nc] + (0.5 * h * h) * track.qdd[:nc]
                     ).reshape(n, dim)
            P[~(np.isfinite(ref).all(axis=1) & np.isfinite(P).all(axis=1))] = np.nan
        recent = self._since <= self.max_frames
        own = recent & ~np.isfinite(P).all(axis=1)
        if own.any():
            h = np.array([time_step(t, s) for s in self._t[own]])
            P[own] = self._x[own] + self._v[own] * h[:, None]
        # A marker not seen for long is still predicted by its body if that was just seen.
        comp = self.graph.component_of
        seen_comp = np.zeros(len(self.graph.components) + 1, bool)
        seen_comp[comp[self._since == 0]] = True    # index -1: markers of no component
        seen_comp[-1] = False
        body_seen = seen_comp[comp]
        usable = np.isfinite(P).all(axis=1) & (recent | body_seen)
        P[~usable] = np.nan
        sigma = np.maximum(np.sqrt(self._var), self.min_spread)
        return P, sigma, usable

    # -- frames ----------------------------------------------------------------------------
    def label(self, t, markers, track, t_accepted):
        """
        The frame's markers in model order, labels repaired or assigned.

        Parameters
        ----------
        t : float
        markers : array_like
            ``repair``: (n_markers, 3) in model order; ``full``: (k, 3) points in any order
            (NaN or all-zero rows are no points).
        track : Track or None
            The stream's last output.
        t_accepted : float or None
            Time of the newest frame the pipeline accepted (the last one labelled was
            accepted if it is that one).

        Raises
        ------
        FrameError
            ``full``: a cloud that is not (k, 3) numbers or holds too many points, or a
            time the pipeline would refuse.

        """
        self._settle(t_accepted)
        if self.mode == 'repair':
            return self._repair(t, markers, track)
        return self._full(t, markers, track, t_accepted)

    def _repair(self, t, markers, track):
        m = markers
        arr = np.asarray(m, float) if isinstance(m, np.ndarray) else None
        n, dim = self.model.n_markers, self.dim
        if arr is None or arr.shape != (n, 3) and arr.shape != (n, dim):
            return m       # not a frame of this model: the frame checks refuse it
        try:
            t = float(t)
        except (TypeError, ValueError):
            return m
        X = arr[:, :dim]
        self.labels = np.arange(n)
        if not np.isfinite(t) or self._last_t is not None and t <= self._last_t:
            return m
        P, sigma, usable = self.predict(t, track)
        seen = np.isfinite(X).all(axis=1)
        self._pending = (t, np.where(seen[:, None], X, np.nan), P)
        err = np.linalg.norm(X - P, axis=1)
        cap = self.gate * sigma * np.sqrt(dim)
        # suspects: farther than half a gate from their prediction
        suspects = np.flatnonzero(seen & usable & ~(err <= 0.5 * cap))
        if not suspects.size:
            return m
        out = X.copy()
        changed = False
        for i in suspects:
            if not np.isfinite(out[i]).all():
                continue       # already moved
            best = None
            own = np.linalg.norm(out[i] - P[i])
            # j predicted: i's point is nearer j's prediction; j new (seen, no prediction):
            # j's point is nearer i's
            for j in np.flatnonzero(usable | seen):
                if j == i or not (np.linalg.norm(out[i] - P[j]) < own if usable[j]
                                  else np.linalg.norm(out[j] - P[i]) < own):
                    continue
                old, old_missing = self._cost((i, j), out, P, cap)
                new_x = out.copy()
                new_x[[i, j]] = out[[j, i]]
                new, new_missing = self._cost((i, j), new_x, P, cap)
                # the ratio of what the points measure (a marker missing either way,
                # one for the other, is no evidence), the margin of all
                if new - new_missing <= self.ratio * (old - old_missing) and \
                        old - new >= self.margin and (best is None or new < best[1]):
                    best = (j, new, new_x)
            if best is not None:
                j, _, out = best
                self.relabelled += 1 + int(np.isfinite(out[i]).all())
                self.labels[[i, j]] = self.labels[[j, i]]
                changed = True
        if not changed:
            return m
        self._pending = (t, out.copy(), P)
        result = np.array(arr, float)
        result[:, :dim] = out
        return result

    def _cost(self, which, X, P, cap):
        """
        Metres: prediction distance (gated) + distances; and the part of it that is the
        gates of the markers missing (a missing marker costs its gate).
        """
        total = missing = 0.0
        for k in which:
            if not np.isfinite(X[k]).all():
                total += cap[k]
                missing += cap[k]
                continue
            if np.isfinite(P[k]).all():     # no prediction: the same either way, nothing
                total += min(float(np.linalg.norm(X[k] - P[k])), cap[k])
            others, lengths = self.graph.neighbours[k]
            pos = self.graph._positions(others, X)
            ok = np.isfinite(pos).all(axis=1)
            if ok.any():
                e = np.abs(np.linalg.norm(pos[ok] - X[k], axis=1) - lengths[ok])
                total += float(np.minimum(e, 5.0 * self.tol).mean())
        return total, missing

    def _full(self, t, markers, track, t_accepted):
        model, dim, n = self.model, self.dim, self.model.n_markers
        t, _ = check_frame(model, t, np.full((n, dim), np.nan), t_accepted)
        try:
            cloud = np.asarray(markers, float)
        except (TypeError, ValueError, OverflowError):
            raise FrameError(f'points are not an array of numbers: {type(markers).__name__}',
                             'shape') from None
        if not cloud.size:
            cloud = np.empty((0, 3))
        if cloud.ndim != 2 or cloud.shape[1] not in (dim, 3):
            raise FrameError(f'a cloud must have shape (n_points, 3), got {cloud.shape}',
                             'shape')
        if len(cloud) > self.max_points:
            raise FrameError(f'the cloud has {len(cloud)} points, more than {self.max_points} '
                             f'for a model of {n} markers', 'point_count')
        rows = np.flatnonzero(np.isfinite(cloud[:, :3]).all(axis=1) & cloud[:, :3].any(axis=1)
                              & (np.abs(cloud[:, :dim]) < 1e6).all(axis=1))
        pts = cloud[rows, :dim]
        self.graph.budget = FRAME_BUDGET
        P, sigma, usable = self.predict(t, track)
        labels = self._assign(pts, P, sigma, usable)
        first = labels.copy()
        self._rigid(labels, pts, P, sigma, self._unambiguous(labels, pts, t))
        self._reclaim(labels, pts)
        self._joint_conflicts(labels, pts)
        kept = (labels >= 0).sum()
        if usable.sum() >= 3 and kept < USABLE_SHARE * min(usable.sum(), len(pts)):
            labels[:] = -1          # the prediction is unusable: start from the distances
            usable[:] = False
        self._extend(labels, pts, P, sigma, usable)
        self.relabelled += int(((first >= 0) & (labels != first) & (labels >= 0)).sum())
        self.reacquisitions += int(((labels >= 0) & ~usable).sum())
        self.ghosts += len(pts) - int((labels >= 0).sum())
        out = np.full((n, 3), np.nan)
        if dim == 2:
            out[:, 2] = 0.0
        found = labels >= 0
        out[found, :dim] = pts[labels[found]]
        out[~found] = np.nan
        self.labels = np.full(n, -1)
        self.labels[found] = rows[labels[found]]
        self._pending = (t, out[:, :dim].copy(), P)
        return out

    def _assign(self, pts, P, sigma, usable):
        """Gated assignment of points to the markers with a usable prediction (-1: none)."""
        labels = np.full(self.model.n_markers, -1)
        idx = np.flatnonzero(usable)
        if not idx.size or not len(pts):
            return labels
        d2 = ((pts[None, :, :] - P[idx, None, :]) ** 2).sum(axis=2) / sigma[idx, None] ** 2
        g2 = self.gate ** 2 * self.dim
        cols = np.flatnonzero((d2 <= g2).any(axis=0))
        if not cols.size:
            return labels
        nv, k = len(idx), len(cols)
        cost = np.full((nv, k + nv), _BIG)
        sub = d2[:, cols]
        cost[:, :k] = np.where(sub <= g2, sub, _BIG)
        cost[np.arange(nv), k + np.arange(nv)] = g2
        r, c = linear_sum_assignment(cost)
        hit = c < k
        labels[idx[r[hit]]] = cols[c[hit]]
        return labels
