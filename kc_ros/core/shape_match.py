"""
Markers found in an unlabelled cloud from the model's distances alone.

The known distances between markers, and between markers and fixed points (links with a
length, the calibrated pairs of each rigid body), split the markers into components (the
markers of one body, of bodies joined by links). Within a component, the points of a
cloud that are its markers satisfy every distance to within a tolerance: an
interpretation tree (Grimson and Lozano-Perez, 1987) assigns the markers one after the
other, each to a point whose distances to the markers already placed (and to the fixed
points) match the model, or to none, and keeps the assignment that places the most
markers with the smallest distance error. Distances cannot tell a body from its mirror
image: where the component is one calibrated body, a proper rigid motion of its shape
must fit the points too (Kabsch, 1976).
"""

import numpy as np

from kc_ros.core.shape_kernels import candidates, rigid_fit

# Nodes of one tree search at most, and of all the searches of one frame (`budget`): a
# bound on the time of a frame with many ghosts or bodies alike.
SEARCH_BUDGET = 1500
FRAME_BUDGET = 6000
# A point shared by two bodies (a joint centre) placed by both within this many distance
# tolerances: they are the bodies, not a mirror image or a cluster alike.
JOINT_TOLERANCES = 3.0
# A distance's tolerance grows with the errors of the stream's labels to this many times the
# tolerance given (skin on a foot that rolls moves its markers by centimetres).
WIDEST = 2.5
# A marker at the distance of only one marker placed is placed where its point is the only
# free one there, and this few free points would lie there by chance.
SOLE_CHANCE = 0.05


class MarkerDistances:
    """
    The known distances of a model's markers, by component.

    Attributes
    ----------
    components : list of ndarray of int
        Marker indices of each component (several markers joined by known distances, or
        one marker with a known distance to a fixed point), largest first.
    component_of : ndarray of int, shape (n_markers,)
        Component of each marker (-1: no known distance).
    neighbours : list of (ndarray of int, ndarray)
        Per marker: the other ends of its distances (marker index, or ``n_markers + f``
        for fixed point f) and the lengths, metres.
    tols : list of ndarray
        Per marker and distance: metres it may differ from the model's (``tol`` at first;
        the stream widens those that its bodies' motion bends, `widen`).

    """

    def __init__(self, model, tol):
        n_m, n_p, dim = model.n_markers, model.n_points, model.dimension
        self.n_markers, self.dim = n_m, dim
        self.fixed = np.asarray(model.fixed, float)[:, :dim]
        near = [dict() for _ in range(n_m)]
        parent = list(range(n_m))

        def root(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        def end(i):   # marker index, n_m + fixed index, or None (an unmeasured point)
            return i if i < n_m else (n_m + i - n_p if i >= n_p else None)

        for (a, b), length in zip(np.asarray(model.pairs), np.asarray(model.lengths, float)):
            ka, kb = end(int(a)), end(int(b))
            if ka is None or kb is None or not np.isfinite(length) or length <= 0 \
                    or (ka >= n_m and kb >= n_m):
                continue
            for k, other in ((ka, kb), (kb, ka)):
                if k < n_m:
                    near[k][other] = float(length)
            if ka < n_m and kb < n_m:
                parent[root(ka)] = root(kb)
        # Every distance of every marker in one row of flat arrays; per marker, views.
        self._owner = np.array([i for i, d in enumerate(near) for _ in d], int)
        self._other = np.array([o for d in near for o in d], int)
        self._length = np.array([v for d in near for v in d.values()], float)
        self.tol = float(tol)
        self.budget = FRAME_BUDGET   # search nodes left for the frame (the labeller resets it)
        self._tol = np.full(len(self._owner), self.tol)
        self._ms = np.zeros(len(self._owner))
        ends = np.cumsum([0] + [len(d) for d in near])
        cut = [slice(ends[i], ends[i + 1]) for i in range(n_m)]
        self.neighbours = [(self._other[c], self._length[c]) for c in cut]
        self.tols = [self._tol[c] for c in cut]
        groups = {}
        for i in range(n_m):
            if near[i]:
                groups.setdefault(root(i), []).append(i)
        self.components = sorted((np.array(g) for g in groups.values()), key=lambda g: -len(g))
        self.component_of = np.full(n_m, -1)
        for c, g in enumerate(self.components):
            self.component_of[g] = c
        self.shapes = self._body_shapes(model)
        self._fits = {}      # (component, body) -> (its markers' positions, joints moved)
        # Per marker (`search`'s order): its distances' other ends; minus how many of its
        # component's distances match one of its own.
        self._near = [{int(o) for o in others} for others, _ in self.neighbours]
        self._alike = np.zeros(n_m, int)
        for comp in self.components:
            lengths = self._length[np.isin(self._owner, comp)]
            for i in comp:
                self._alike[i] = -int((np.abs(lengths[None, :] - self.neighbours[i][1][:, None])
                                       <= self.tol).sum())

    def _body_shapes(self, model):
        """
        Per component, its calibrated bodies: (marker indices, their shape rows, indices of
        the body's unmeasured points, their shape rows).
        """
        index = {name: i for i, name in enumerate(model.point_names)}
        out = [[] for _ in self.components]
        for body, names in model.bodies.items():
            shape = model.shapes.get(body)
            rows = [(index[n], k) for k, n in enumerate(names) if n in index]
            mk = [r for r in rows if r[0] < self.n_markers]
            if shape is None or len(mk) < self.dim:
                continue
            markers = np.array([r[0] for r in mk])
            comp = self.component_of[markers[0]]
            if comp >= 0 and (self.component_of[markers] == comp).all():
                shape = np.asarray(shape, float)[:, :self.dim]
                joints = [r for r in rows if r[0] >= self.n_markers]
                out[comp].append((markers, shape[[r[1] for r in mk]],
                                  np.array([r[0] for r in joints], int),
                                  shape[[r[1] for r in joints]]))
        return out

    def joined(self, comp):
        """The other components joined to ``comp`` by points their bodies share, at any remove."""
        points = [{int(j) for body in bodies for j in body[2]} for bodies in self.shapes]
        out, edge = set(), [comp]
        while edge:
            k = edge.pop()
            for other, pts in enumerate(points):
                if other != comp and other not in out and pts & points[k]:
                    out.add(other)
                    edge.append(other)
        return sorted(out)

    def reset(self):
        """Back to the tolerance given for every distance."""
        self._tol[:] = self.tol
        self._ms[:] = 0.0

    def errors(self, where):
        """Every distance's error (m) in ``where`` (NaN where an end is not placed)."""
        own = where[self._owner]
        other = self._positions(self._other, where)
        return np.abs(np.linalg.norm(own - other, axis=1) - self._length)

    def widen(self, where, memory):
        """
        Learn the distance errors of a frame labelled (``where``, NaN: not seen): each
        distance's tolerance is 3 times the RMS of its recent errors within it, from the
        tolerance given to `WIDEST` times that.
        """
        e = self.errors(where)
        ok = e <= self._tol       # the distances that hold: a wrong label teaches nothing
        self._ms[ok] += memory * (e[ok] ** 2 - self._ms[ok])
        np.clip(3.0 * np.sqrt(self._ms), self.tol, WIDEST * self.tol, out=self._tol)

    def violation_counts(self, where):
        """Per marker: (distances out of tolerance, distances checked) in ``where``."""
        e = self.errors(where)
        ok = np.isfinite(e)
        n = self.n_markers
        return (np.bincount(self._owner, ok & (e > self._tol), n),
                np.bincount(self._owner, ok, n))

    def violations(self, i, where):
        """(distances of marker i out of tolerance, distances checked) to the placed ones."""
        others, lengths = self.neighbours[i]
        pos = self._positions(others, where)
        ok = np.isfinite(pos).all(axis=1)
        if not ok.any():
            return 0, 0
        err = np.abs(np.linalg.norm(pos[ok] - where[i], axis=1) - lengths[ok])
        return int((err > self.tols[i][ok]).sum()), int(ok.sum())

    def joints(self, where, skip=None):
        """
        Unmeasured points placed by the bodies with enough markers placed: point index ->
        list of (component, position). ``skip``: a component left out.
        """
        out = {}
        for comp, bodies in enumerate(self.shapes):
            if comp == skip:
                continue
            for b, (markers, rows, jidx, jrows) in enumerate(bodies):
                ok = np.isfinite(where[markers]).all(axis=1)
                if ok.sum() < self.dim or not len(jidx):
                    continue
                # the body's last fit where its markers have not moved (searches ask again)
                key = where[markers].tobytes()
                last = self._fits.get((comp, b))
                if last is None or last[0] != key:
                    last = self._fits[(comp, b)] = (
                        key, rigid_fit(rows[ok], where[markers[ok]], jrows)[1])
                moved = last[1]
                for j, p in zip(jidx, moved):
                    out.setdefault(int(j), []).append((comp, p))
        return out

    def ends(self, where):
        """The distances' other ends: the markers' positions, then the fixed points."""
        return np.vstack([where, self.fixed])

    def _positions(self, others, where):
        """Positions of marker indices / fixed codes; ``where`` (n_markers, dim), NaN unplaced."""
        pos = np.empty((len(others), self.dim))
        m = others < self.n_markers
        pos[m] = where[others[m]]
        pos[~m] = self.fixed[others[~m] - self.n_markers]
        return pos

    def shape_error(self, comp, where, joints, slack=1.0, least=None):
        """
        Squared error (m^2) of the component's calibrated bodies at their points, and the
        markers that the bodies' shapes hold with the points other bodies placed.

        A body's unmeasured points are checked against the same points placed by other
        bodies (``joints``). Returns (None, ...) where a body's shape fits its markers only
        mirrored, or a shared point lies farther than `JOINT_TOLERANCES` tolerances from
        the other's. A body with too few markers for a fit of its own is fitted with the
        shared points (more than ``least`` points, default ``dim``): its markers are then
        held if that fit is as close. ``slack``: the tolerances times this.
        """
        total, held = 0.0, set()
        for markers, rows, jidx, jrows in self.shapes[comp]:
            ok = np.isfinite(where[markers]).all(axis=1)
            if not ok.any():
                continue
            tol = slack * max(self.tol, float(np.mean([self.tols[i].mean() for i in markers])))
            known = [(k, np.mean([p for _, p in joints[int(j)]], axis=0))
                     for k, j in enumerate(jidx) if joints.get(int(j))]
            if ok.sum() >= self.dim:
                rms, moved = rigid_fit(rows[ok], where[markers[ok]], jrows)
                if ok.sum() > self.dim and rms > tol:
                    return None, held
                for k, p in known:
                    e2 = float(((moved[k] - p) ** 2).sum())
                    if e2 > (JOINT_TOLERANCES * tol) ** 2:
                        return None, held
                    total += e2
                if known:
                    held.update(int(i) for i in markers[ok])
            elif ok.sum() + len(known) > (self.dim if least is None else least):
                shape = np.vstack([rows[ok], jrows[[k for k, _ in known]]])
                pts = np.vstack([where[markers[ok]], [p for _, p in known]])
                rms = rigid_fit(shape, pts)[0]
                if rms > JOINT_TOLERANCES * tol:
                    return None, held
                total += rms ** 2 * len(pts)
                held.update(int(i) for i in markers[ok])
        return total, held

    def search(self, comp, cloud, free, where, allowed=None, order_by=None, joints=None):
        """
        Assign the unplaced markers of a component to free points of the cloud.

        Parameters
        ----------
        comp : int
            The component.
        cloud : ndarray, shape (k, dim)
        free : ndarray of bool, shape (k,)
            Points not yet taken.
        where : ndarray, shape (n_markers, dim)
            Positions of the markers placed already (NaN: to find); they are kept.
        allowed : ndarray of bool, shape (n_markers, k), optional
            Points each marker may take (e.g. near its prediction).
        order_by : ndarray, shape (n_markers, k), optional
            Preference of each marker for each point (lower first; the prediction's
            distance), else the distance error.
        joints : dict, optional
            Unmeasured points placed by other bodies (`joints`): the component's bodies
            must place theirs there too.

        Returns
        -------
        dict
            Marker -> point index of the markers it places (every one at least at the
            distances of two placed ones, or of all it has if fewer; a search from nothing
            places at least ``dim`` markers and one distance per marker).

        """
        markers = self.components[comp]
        todo = [int(i) for i in markers if not np.isfinite(where[i]).all()]
        if not todo or not free.any():
            return {}
        placed = {int(i) for i in markers if np.isfinite(where[i]).all()}
        placed |= {self.n_markers + f for f in range(len(self.fixed))}
        order = []
        rest = set(todo)
        # Next: the marker with most distances to those placed or before it, then the one
        # whose distances are least alike the component's others (a ring of markers at
        # equal distances matches itself turned: it goes last).
        known = {i: len(self._near[i] & placed) for i in todo}
        while rest:
            best = max(sorted(rest),
                       key=lambda i: (known[i], len(self._near[i]), self._alike[i]))
            order.append(best)
            rest.discard(best)
            for i in rest:
                known[i] += best in self._near[i]
        anchored = len(placed) > len(self.fixed) or any(
            (self.neighbours[i][0] >= self.n_markers).any() for i in todo)
        others = {j: [e for e in v if e[0] != comp] for j, v in (joints or {}).items()}
        shared = any(others.get(int(j)) for body in self.shapes[comp] for j in body[2])
        state = _Search(self, order, cloud, free, where, allowed, order_by, others)
        # From nothing, a chance match of a few distances among many points is likely: a
        # rigid body's worth of markers and one more (every marker of a smaller body); with
        # points it shares with bodies placed, that fit (`shape_error`) holds fewer.
        state.need = 1 if anchored else min(len(markers), self.dim - 1 if shared
                                            else self.dim + 1)
        state.comp = comp
        state.run(0, 0, 0.0)
        self.budget -= state.nodes
        return state.best_assignment


class _Search:
    """The depth-first interpretation tree of one component (`MarkerDistances.search`)."""

    def __init__(self, graph, order, cloud, free, where, allowed, order_by, joints):
        self.g, self.order, self.cloud = graph, order, cloud
        self.ends = graph.ends(where)
        self.free, self.where, self.joints = free.copy(), self.ends[:len(where)], joints
        self.allowed, self.order_by = allowed, order_by
        self.assigned = {}
        self.sole = set()     # markers whose one placed neighbour leaves them one point
        # free points per unit of the cloud's bounding box (`_by_chance`)
        extent = np.maximum(np.ptp(cloud, axis=0), graph.tol) if len(cloud) \
            else np.ones(graph.dim)
        self.density = int(free.sum()) / float(np.prod(extent))
        self.best_key, self.best_assignment = (0, 0.0), {}
        self.nodes = 0
        self.limit = min(SEARCH_BUDGET, graph.budget)

    def run(self, depth, n, err):
        self.nodes += 1
        if depth == len(self.order):
            self._leaf(n, err)
            return
        if n + len(self.order) - depth < max(self.best_key[0], self.need) \
                or self.nodes > self.limit:
            return
        i = self.order[depth]
        others, lengths = self.g.neighbours[i]
        tols = self.g.tols[i]
        allowed, order = self.allowed, self.order_by
        idx, e, n_ok = candidates(
            self.cloud, self.free, allowed[i] if allowed is not None else self.free,
            allowed is not None, self.ends, others, lengths, tols,
            order[i] if order is not None else lengths, order is not None)
        if idx.size:
            sole = False
            if idx.size == 1 and n_ok == 1:
                j = int(np.flatnonzero(np.isfinite(self.ends[others]).all(axis=1))[0])
                sole = self._by_chance(lengths[j], tols[j]) <= SOLE_CHANCE
            for k in range(idx.size):
                u = int(idx[k])
                self.free[u] = False
                self.where[i] = self.cloud[u]
                self.assigned[i] = u
                if sole:
                    self.sole.add(i)
                self.run(depth + 1, n + 1, err + float(e[k]))
                self.sole.discard(i)
                del self.assigned[i]
                self.where[i] = np.nan
                self.free[u] = True
                if self.nodes > self.limit:
                    return
        self.run(depth + 1, n, err)

    def _by_chance(self, length, tol):
        """Free points expected within ``tol`` of a distance ``length`` from a point by chance
        (the cloud's free points spread over the cloud's bounding box)."""
        shell = (4.0 * np.pi * length ** 2 if self.g.dim == 3 else 2.0 * np.pi * length) \
            * 2.0 * tol
        return self.density * shell

    def _leaf(self, n, err):
        key = (n, -err)
        if n < self.need or key <= self.best_key and self.best_assignment:
            return
        if n == 0:
            return
        # Every marker placed must be held by distances (a lone point could be anything).
        joint, held = self.g.shape_error(self.comp, self.where, self.joints)
        if joint is None:
            return
        for i in self.assigned:
            bad, checked = self.g.violations(i, self.where)
            deg = len(self.g.neighbours[i][0])
            if bad or checked < min(2, deg) and not (checked and (i in held or i in self.sole)):
                return
        key = (n, -err - joint)
        if key <= self.best_key and self.best_assignment:
            return
        self.best_key, self.best_assignment = key, dict(self.assigned)
