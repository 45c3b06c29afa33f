"""
The markers of a cloud checked and placed by the model's distances (`Labeller`, ``full``).

After the gated assignment on the predictions (`kc_ros.core.labelling`):

* the rigid check: a marker out of `RIGID_SHARE` of its distances loses its point, worst
  first. A marker placed unambiguously keeps it: assigned a point on its own path (its
  position of the frame before moved on at its velocity, to within `PATH_TOLERANCES`
  distance tolerances), the only point there, near no other marker's path. Such a marker
  drifting off its body (skin, a marker mistracked by the capture) is still that marker;
  the estimator's outlier reweighting deals with it. It is left out of its body's
  checks, so that its neighbours keep theirs, if its body has more markers than a rigid
  body's worth and two of its others at least (in 3D) then hold their distances (labels
  exchanged within a body fail each other; in a body of three markers, two exchanged
  with the third occluded hold the distances the labels as given would: they lose
  their points).
* the reclaim: a body of more markers than a rigid body's worth whose distances fit
  beyond a rigid body's worth (with its markers labelled) on points the prediction gave
  to bodies of fewer than a rigid body's worth of labels takes them (those lose theirs);
* the joint check: where bodies' shared points disagree (`CONFLICT_SLACK` times the
  placement's tolerance), the bodies are kept grown from the one with most labels,
  joined ones first, each where its shape holds with the shared points of those kept;
* the search: markers without a point are looked for among the points left, by
  component (`kc_ros.core.shape_match`). A component placed from nothing may have taken
  a body alike (a thigh's cluster for the shank's), and a component is then left without
  any marker placed: the search is run again with the first component placed from
  nothing kept off the points it took (and then off those it takes next, a body alike
  after the other; `START_RETRIES` times a frame at most, within the frame's search
  budget), and the placement that labels most markers is kept.
"""

import numpy as np

from kc_ros.core.shape_kernels import candidates
from kc_ros.core.shape_match import JOINT_TOLERANCES

# A marker whose rigid distances fail (this share or more; worst first, so that a ghost
# goes before the markers it puts out of their distances) loses its point.
RIGID_SHARE = 0.3
# Markers found by distances may lie this many gates from their prediction.
LOOSE_GATES = 3.0
# Times a frame's search is run again, its first component kept off the points it took.
START_RETRIES = 4
# A marker labelled the frame before lies this many distance tolerances from its own
# path at most (its change of velocity from one frame to the next, a few millimetres; a
# marker the capture mistracks jumps by up to 20 mm); a ghost lands there only by chance.
PATH_TOLERANCES = 2.0
# Bodies kept are those whose shapes hold with the shared points of the others within this
# many times the tolerances of their placement (a margin: a body placed stays placed).
CONFLICT_SLACK = 2.0
_BIG = 1.0e12


class CloudPlacement:
    """The rigid check and the search of `kc_ros.core.labelling.Labeller` (a mixin)."""

    def _unambiguous(self, labels, pts, t):
        """
        Markers whose assigned point is theirs beyond doubt (see the module): bool per
        marker.
        """
        out = np.zeros(self.model.n_markers, bool)
        last = self._since == 0
        if self._last_t is None or not (last & (labels >= 0)).any():
            return out
        own = self._x[last] + self._v[last] * (t - self._last_t)
        near = np.linalg.norm(pts[None, :, :] - own[:, None, :], axis=2) \
            <= PATH_TOLERANCES * self.tol        # markers seen last x points
        row = np.full(len(out), -1)
        row[last] = np.arange(int(last.sum()))
        alone = near.sum(axis=1) == 1      # a marker with one point on its path
        only = near.sum(axis=0) == 1       # a point on one marker's path
        i = np.flatnonzero(last & (labels >= 0))
        u = labels[i]
        out[i] = near[row[i], u] & alone[row[i]] & only[u]
        return out

    def _rigid(self, labels, pts, P, sigma, keep=None):
        """
        Take the point from markers out of their distances (`RIGID_SHARE`, worst first);
        those of ``keep`` (bool per marker) keep theirs, out of the checks.
        """
        where = self._where(labels, pts)
        with np.errstate(invalid='ignore'):
            d2 = np.where(np.isfinite(P).all(axis=1),
                          ((where - P) ** 2).sum(axis=1) / sigma ** 2, _BIG)
        while True:
            bad, checked = self.graph.violation_counts(where)
            share = np.where(bad > 0, bad / np.maximum(checked, 1), 0.0)
            if not (share >= RIGID_SHARE).any():
                return
            # the worst share, then the farthest from its prediction
            worst = np.lexsort((d2, share))[-1]
            where[worst] = np.nan
            if keep is not None and keep[worst] and self._holds_without(worst, where):
                continue
            labels[worst] = -1

    def _reclaim(self, labels, pts):
        """
        A body of more markers than a rigid body's worth, not all labelled, that its
        distances fit beyond a rigid body's worth (with its markers labelled) on points the
        prediction gave to other bodies of fewer than a rigid body's worth of markers: it
        takes them, and those bodies lose their labels (a body the prediction carries on
        the wrong points holds its few distances; a rigid fit of more markers of another
        body is the stronger evidence).
        """
        g = self.graph
        on = labels >= 0
        strength = self._label_counts(labels)
        holder = np.full(len(pts), -1)
        holder[labels[on]] = g.component_of[on]
        weak = (holder >= 0) & (strength[np.maximum(holder, 0)] < self.dim)
        if not weak.any():
            return
        for c, markers in enumerate(g.components):
            if len(markers) <= self.dim or strength[c] == len(markers) or g.budget <= 0:
                continue
            others = weak & (holder != c)
            free = (holder < 0) | others
            if not others.any() or free.sum() + strength[c] <= self.dim:
                continue
            mine = np.full_like(labels, -1)
            mine[markers] = labels[markers]
            found = g.search(c, pts, free, self._where(mine, pts))
            if strength[c] + len(found) <= self.dim or not others[list(found.values())].any():
                continue
            for k in {int(holder[u]) for u in found.values() if holder[u] >= 0}:
                lost = g.components[k]
                self.relabelled += int((labels[lost] >= 0).sum())
                holder[holder == k] = -1
                labels[lost] = -1
                weak[holder < 0] = False
            for i, u in found.items():
                labels[i], holder[u] = u, c
            strength[c] += len(found)

    def _where(self, labels, pts):
        """The markers' positions by their labels (NaN: no point), (n_markers, dim)."""
        where = np.full((self.model.n_markers, self.dim), np.nan)
        on = labels >= 0
        where[on] = pts[labels[on]]
        return where

    def _label_counts(self, labels):
        """Markers labelled per component (markers of no component left out)."""
        comp = self.graph.component_of[(labels >= 0) & (self.graph.component_of >= 0)]
        return np.bincount(comp, minlength=len(self.graph.components))

    def _joint_conflicts(self, labels, pts):
        """
        Bodies whose shared points (joint centres) disagree: grown from the body with most
        markers labelled, joined bodies first, a body is kept where its shape holds with the
        shared points of those kept (`MarkerDistances.shape_error`), else loses its labels.
        """
        g = self.graph
        where = self._where(labels, pts)
        count = self._label_counts(labels)
        placed = [int(c) for c in np.flatnonzero(count)]
        if len(placed) < 2:
            return
        every = g.joints(where)

        def holds(c, joints):     # a rigid body's worth of points fits too: as a triangle
            return g.shape_error(c, where, joints, CONFLICT_SLACK, self.dim - 1)[0] is not None

        far = (CONFLICT_SLACK * JOINT_TOLERANCES * g.tol) ** 2
        if not any(
                ((p - q) ** 2).sum() > far for v in every.values()
                for a, (_, p) in enumerate(v) for _, q in v[a + 1:]) and all(
                holds(c, every) for c in placed if count[c] < self.dim):
            return      # bodies of a rigid body's worth agree; the others hold with them
        joins = {c: set(g.joined(c)) for c in placed}
        kept, todo = [], sorted(placed, key=lambda c: (-count[c], c))
        trusted = np.full_like(where, np.nan)
        while todo:
            c = next((k for k in todo if joins[k] & set(kept)), todo[0])
            todo.remove(c)
            if not holds(c, g.joints(trusted)):
                self.relabelled += int(count[c])
                labels[g.components[c]] = -1
                where[g.components[c]] = np.nan
                continue
            kept.append(c)
            trusted[g.components[c]] = where[g.components[c]]

    def _holds_without(self, i, where):
        """
        Marker i's body holds without it (``where``: i not placed): a body of more
        markers than a rigid body's worth, two others at least placed, none of them out
        of a distance.
        """
        g = self.graph
        body = g.components[g.component_of[i]]
        bad, checked = g.violation_counts(where)
        placed = np.isfinite(where[body]).all(axis=1)
        return len(body) > self.dim and placed.sum() >= self.dim - 1 \
            and not (bad[body] > 0).any()

    def _extend(self, labels, pts, P, sigma, usable):
        """Markers without a point: found among the points left by the model's distances."""
        g = self.graph
        free = np.ones(len(pts), bool)
        free[labels[labels >= 0]] = False
        if not free.any():
            return
        where = self._where(labels, pts)
        todo = [c for c in range(len(g.components)) if (labels[g.components[c]] < 0).any()
                and not nothing_to_find(g, c, pts, free, where)]
        if not todo:
            return
        d = np.linalg.norm(pts[None, :, :] - np.nan_to_num(P)[:, None, :], axis=2)
        loose = LOOSE_GATES * self.gate * sigma * np.sqrt(self.dim)
        allowed = ~usable[:, None] | (d <= loose[:, None])
        order_by = np.where(usable[:, None], d / sigma[:, None], 0.0)
        start = labels.copy(), free.copy(), where.copy(), self.relabelled
        self._rebuilt, self._fresh = False, []
        self._place(list(todo), labels, pts, free, where, allowed, order_by, rebuild=True)
        if self._fresh:
            self._retry(todo, start, labels, pts, free, where, allowed, order_by)

    def _retry(self, todo, start, labels, pts, free, where, allowed, order_by):
        """
        The search of `_extend` again (from ``start``), the first component placed from
        nothing kept off the points it took (in every attempt so far: a body alike after
        the other); the attempt that labels most is kept in ``labels``, ``free``, ``where``.
        """
        g = self.graph

        def placed(lab):
            return {k for k in todo if (lab[g.components[k]] >= 0).any()}

        c, taken = self._fresh[0]
        off = allowed.copy()
        ever = placed(labels)
        for _ in range(START_RETRIES):
            # a body alike taken leaves a body without any marker (one whose points it took,
            # or one joined to it that the wrong joints then keep out)
            if not free.any() or g.budget <= 0 or placed(labels) == set(todo):
                return
            off[np.ix_(g.components[c], taken)] = False
            lab, fr, wh = (a.copy() for a in start[:3])
            relabelled, self.relabelled = self.relabelled, start[3]
            self._rebuilt, self._fresh = False, []
            self._place(list(todo), lab, pts, fr, wh, off, order_by, rebuild=True)
            better = (lab >= 0).sum() > (labels >= 0).sum()
            if better:
                labels[:], free[:], where[:] = lab, fr, wh
            else:
                self.relabelled = relabelled
            ever |= placed(lab)
            mine = [f for f in self._fresh if f[0] == c]
            # done: no more bodies alike, or those left unplaced no attempt placed
            if not mine or better and not (set(todo) - placed(labels)) & ever:
                return
            taken = mine[0][1]

    def _place(self, todo, labels, pts, free, where, allowed, order_by, rebuild):
        """
        Search the components ``todo`` (placed markers, then points shared with bodies
        placed, then size first; again after each that places markers).

        With ``rebuild``: a component that no placement fits only because bodies placed
        put their shared points elsewhere (and that its distances alone place, as a rigid
        body) is placed, and the bodies joined to it by shared points are searched again
        around it; kept if that labels more markers (a start from a body alike, or a
        mirror image, is undone when a body that tells them apart is seen).
        """
        g = self.graph
        joints = g.joints(where)
        retry = []

        def key(c):
            shared = sum(bool(joints.get(int(j))) for body in g.shapes[c] for j in body[2])
            return ((labels[g.components[c]] >= 0).sum(), shared, len(g.components[c]))

        while todo and free.any():
            c = max(todo, key=key)
            todo.remove(c)
            found = g.search(c, pts, free, where, allowed, order_by, joints)
            if not found and rebuild and (labels[g.components[c]] < 0).all():
                if self._rebuild(c, labels, pts, free, where, allowed, order_by):
                    joints = g.joints(where)
                    todo += retry
                    retry = []
                    continue
            if found and self._fresh is not None and (labels[g.components[c]] < 0).all():
                self._fresh.append((c, list(found.values())))
            for i, u in found.items():
                labels[i] = u
                free[u] = False
                where[i] = pts[u]
            if found:
                joints = g.joints(where)
                todo += retry      # they may share points with this one
                retry = []
            else:
                retry.append(c)

    def _rebuild(self, c, labels, pts, free, where, allowed, order_by):
        """Place c by its distances alone, its joined bodies around it (see `_place`)."""
        g = self.graph
        if self._rebuilt:
            return {}
        self._rebuilt = True     # once a frame
        alone = g.search(c, pts, free, where, allowed, order_by, None)
        group = g.joined(c)
        if len(alone) <= self.dim or not group:
            return {}
        markers = np.concatenate([g.components[k] for k in group])
        before = int((labels[markers] >= 0).sum())
        if not before:
            return {}
        saved = labels.copy(), free.copy(), where.copy()
        free[labels[markers][labels[markers] >= 0]] = True
        labels[markers] = -1
        where[markers] = np.nan
        for i, u in alone.items():
            labels[i] = u
            free[u] = False
            where[i] = pts[u]
        allowed, order_by = allowed.copy(), order_by.copy()
        allowed[markers], order_by[markers] = True, 0.0   # their predictions are in doubt
        fresh, self._fresh = self._fresh, None
        self._place(list(group), labels, pts, free, where, allowed, order_by, rebuild=False)
        self._fresh = fresh
        if int((labels[markers] >= 0).sum()) + len(alone) <= before:
            labels[:], free[:], where[:] = saved
            return {}
        self.relabelled += int((labels[markers] != saved[0][markers]).sum())
        return alone


def nothing_to_find(graph, comp, cloud, free, where):
    """
    No free point can be any unplaced marker of ``comp`` (`MarkerDistances` ``graph``):
    each has a distance to a marker (or fixed point) placed, and no free point lies at it
    (`MarkerDistances.search` finds nothing there, however it goes).
    """
    ends = None
    for i in graph.components[comp]:
        if np.isfinite(where[i]).all():
            continue
        if ends is None:
            ends = graph.ends(where)
        others, lengths = graph.neighbours[i]
        tols = graph.tols[i]
        found, _, n_ok = candidates(cloud, free, free, False, ends, others, lengths, tols,
                                    lengths, False)
        if not n_ok or found.size:
            return False
    return True
