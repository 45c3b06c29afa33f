"""
The projector of ``method: kc`` with the KC solve compiled (`kc_ros.core.kc_kernels`).

`KcProjector` is a `Projector` whose KC (Silva and Ambrosio: drivers held, Newton-Raphson
for the rest, least-norm steps) runs in one compiled call instead of a NumPy least-squares
solve per iteration; the results are the same to rounding (`kc_ros.core.kc_kernels`).
`make_projector` gives it for 'kc' and the plain `Projector` otherwise.
"""

import numpy as np

from kc_ros.core.projector import Projection, Projector

# Smallest pivot ratio of the normal matrix (about 1 / cond^2) solved by its Cholesky
# factor; below it, lstsq: the normal equations lose cond^2 eps, and a least-norm choice
# among near-free directions is the SVD's to make.
_REGULAR_TOL = 1e-6


def make_projector(model, method='kcp', penalty=1e6, tolerance=1e-10, max_iterations=20):
    """The projector of ``method``: `KcProjector` for 'kc', else `Projector`."""
    cls = KcProjector if method == 'kc' else Projector
    return cls(model, method, penalty, tolerance, max_iterations)


class KcProjector(Projector):
    """A `Projector` whose KC is compiled (where numba is; else `Projector._kc`)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._kc_kernel = None
        if self.compiled:
            from kc_ros.core.kc_kernels import kc_project
            self._kc_kernel = kc_project

    def _kc(self, q_star, qd_star, qdd_star, weights, q_start):
        if self._kc_kernel is None:
            return super()._kc(q_star, qd_star, qdd_star, weights, q_start)
        cons = self.cons
        n = cons.n_coords
        zero = np.asarray(weights) <= 0.0
        q0 = np.asarray(q_star if q_start is None else q_start, float)
        u = self._kc_free
        q, qd, qdd, phi, J, conv, iterations, converged = self._kc_kernel(
            np.asarray(q_star, float), np.asarray(qd_star, float),
            np.asarray(qdd_star, float), q0, self._drivers, u, self.dq_tol, self.phi_tol,
            self.max_iterations, _REGULAR_TOL, *self._kargs)
        free = np.zeros(n, bool)
        free[u] = self._free(J[:, u], np.ones(len(u), bool))
        free &= zero | np.isin(np.arange(n), u)
        return Projection(q, qd, qdd, np.zeros(cons.n_constraints), float(np.linalg.norm(phi)),
                          float(np.linalg.norm(J @ qd)), float(np.linalg.norm(J @ qdd + conv)),
                          iterations, bool(converged), free)
