"""
Causal Newmark smoothing-differentiation (seed paper, eqs. 1-6).

Each coordinate runs through the Newmark recursion with the raw position as
input (eqs. 5-6):

    a[n+1] = (q[n+1] - q[n]) / (beta h^2) - v[n] / (beta h) - (1/(2 beta) - 1) a[n]
    v[n+1] = v[n] + h (1 - gamma) a[n] + h gamma a[n+1]

From q to a this is the IIR filter (METHOD.md, section 3)

    A(z)/Q(z) = (z - 1)^2 / (h^2 [beta z^2 + (gamma + 1/2 - 2 beta) z + (beta + 1/2 - gamma)])

so (gamma, beta) is a pole pair: `newmark_from_cutoff` maps a cut-off
frequency and damping ratio to it in closed form, and `cutoff_from_newmark`
maps back.

Initial state (not given in the paper), from a finite difference of the
samples seen so far, so that the start stays causal: at the first sample
v = a = 0 (nothing is known yet); at the second, v = (q1 - q0) / h1 and
a = 0; the recursion runs from the third sample on. The first `WARMUP` (2)
samples are thus not filter outputs; the benchmark scores the frames after
them. (A second difference at the third sample would be exact on clean data
but turns 0.1 m of Gaussian noise into a 2400 m/s^2 start that the
underdamped (3.5, 40) filter takes a second to forget.) Positions pass
through unsmoothed.
"""

import math

import numpy as np

from kc_ros.core.errors import ParamError

WARMUP = 2   # samples before the first output of the recursion


def check_newmark(gamma, beta, where='smoother'):
    """Refuse (gamma, beta) outside the stability region of eqs. (3)-(4)."""
    for name, value in (('gamma', gamma), ('beta', beta)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            raise ParamError(f'{where}.{name}: must be a finite number, got {value!r}')
    if gamma < 0.5:
        raise ParamError(f'{where}.gamma: {gamma} is outside the stability region: '
                         f'eq. (3) needs gamma >= 1/2')
    bound = 0.25 * (0.5 + gamma) ** 2
    # The boundary is critical damping; allow round-off from the cut-off map.
    if beta < bound * (1.0 - 1e-9):
        raise ParamError(f'{where}.beta: {beta} is outside the stability region: eq. (4) needs '
                         f'beta >= (1/4)(1/2 + gamma)^2 = {bound:.6g} for gamma = {gamma}')


def newmark_from_cutoff(cutoff_hz, damping, h):
    """
    Map a cut-off (natural) frequency and damping ratio to Newmark (gamma, beta).

    The continuous pole pair s = w (-zeta +/- j sqrt(1 - zeta^2)) is mapped to
    z = exp(s h); with the monic denominator z^2 + a1 z + a2,
    beta = 1 / (1 + a1 + a2) and gamma = beta (a1 + 2) - 1/2.

    Parameters
    ----------
    cutoff_hz : float
        Natural frequency of the pole pair, Hz (> 0, below the Nyquist frequency).
    damping : float
        Damping ratio zeta, 0 < zeta <= 1 (1 lands on the stability boundary).
    h : float
        Step size, seconds.

    Returns
    -------
    gamma, beta : float

    """
    if not (cutoff_hz > 0 and math.isfinite(cutoff_hz)):
        raise ParamError(f'smoother.cutoff_hz: must be > 0, got {cutoff_hz!r}')
    if not (0 < damping <= 1):
        raise ParamError(f'smoother.damping: must be in (0, 1] (above 1 the poles are real and '
                         f'outside the stability region of eq. (4)), got {damping!r}')
    if not h > 0:
        raise ParamError(f'smoother: step size must be > 0, got {h!r}')
    if cutoff_hz * h >= 0.5:
        raise ParamError(f'smoother.cutoff_hz: {cutoff_hz} Hz is too high for a step of {h} s '
                         f'(Nyquist: {0.5 / h:g} Hz); lower the cut-off')
    w = 2.0 * math.pi * cutoff_hz
    r = math.exp(-damping * w * h)
    wd = w * math.sqrt(max(0.0, 1.0 - damping ** 2))
    a1 = -2.0 * r * math.cos(wd * h)
    a2 = r * r
    beta = 1.0 / (1.0 + a1 + a2)
    gamma = beta * (a1 + 2.0) - 0.5
    if gamma < 0.5:
        raise ParamError(f'smoother.cutoff_hz: {cutoff_hz} Hz with damping {damping} is too high '
                         f'for a step of {h} s (gamma = {gamma:.4g} < 1/2); lower the cut-off')
    return gamma, beta


def newmark_poles(gamma, beta, h):
    """Poles of the Newmark filter in the z plane (the roots of its denominator)."""
    return np.roots([beta, gamma + 0.5 - 2.0 * beta, beta + 0.5 - gamma])


def cutoff_from_newmark(gamma, beta, h):
    """
    Natural frequency (Hz) and damping ratio of the Newmark pole pair.

    Inverse of `newmark_from_cutoff`: s = log(z) / h for the pole in the upper half plane.
    """
    z = newmark_poles(gamma, beta, h)
    s = np.log(z.astype(complex)) / h
    s = s[np.argmax(s.imag)]
    w = abs(s)
    return w / (2.0 * math.pi), -s.real / w


class NewmarkSmoother:
    """
    Streaming Newmark smoother-differentiator for a vector of coordinates.

    Parameters
    ----------
    n : int
        Number of coordinates.
    gamma, beta : float
        Newmark parameters, inside the stability region (checked).
    cutoff_hz : float, optional
        If > 0, (gamma, beta) are derived per step size from this cut-off and
        `damping` instead (`newmark_from_cutoff`).
    damping : float
        Damping ratio used with `cutoff_hz`.

    """

    def __init__(self, n, gamma=3.5, beta=40.0, cutoff_hz=0.0, damping=0.707):
        self.n = int(n)
        self.cutoff_hz = float(cutoff_hz)
        self.damping = float(damping)
        if self.cutoff_hz > 0:
            newmark_from_cutoff(self.cutoff_hz, self.damping, 0.1 / self.cutoff_hz)  # validate
        else:
            check_newmark(gamma, beta)
        self.gamma, self.beta = float(gamma), float(beta)
        self._h_map = None
        self.reset()

    def reset(self):
        """Forget the stream: the next sample starts the filter again."""
        self.q = np.zeros(self.n)
        self.v = np.zeros(self.n)
        self.a = np.zeros(self.n)
        self.samples = 0
        self._count = np.zeros(self.n, int)   # samples per coordinate since its (re)start

    def restart(self, mask):
        """
        Start the coordinates in `mask` again at their next sample (the others go on).

        For a coordinate whose state is no longer its own (a marker that reappears after
        the model could not place it): it starts as the first sample of a stream.
        """
        self._count[np.asarray(mask, bool)] = 0

    def healthy(self, bound):
        """Whether the whole state is finite, with positions within +-bound."""
        state = np.concatenate((self.q, self.v, self.a))
        return bool(np.isfinite(state).all() and (np.abs(self.q) <= bound).all())

    def set_cutoff(self, cutoff_hz, damping):
        """Derive (gamma, beta) from this cut-off and damping ratio from the next step on."""
        self.cutoff_hz = cutoff_hz
        self.damping = damping
        self._h_map = None

    def parameters(self, h):
        """(gamma, beta) used for a step of size h."""
        if self.cutoff_hz > 0:
            if self._h_map != h:
                self._gb = newmark_from_cutoff(self.cutoff_hz, self.damping, h)
                self._h_map = h
            return self._gb
        return self.gamma, self.beta

    def step(self, h, q):
        """
        Take one sample.

        Parameters
        ----------
        h : float
            Time since the previous sample, seconds (ignored for the first one).
        q : ndarray, shape (n,)
            Raw positions.

        Returns
        -------
        v, a : ndarray, shape (n,)
            Smoothed velocity and acceleration (views of the state: copy to keep).

        """
        q = np.asarray(q, float)
        count = self._count
        lowest = count.min(initial=2)
        if lowest >= 2 or count.max(initial=0) >= 2:
            gamma, beta = self.parameters(h)
            a_new = ((q - self.q) / (beta * h * h) - self.v / (beta * h)
                     - (0.5 / beta - 1.0) * self.a)                          # eq. (5)
            v_new = self.v + h * ((1.0 - gamma) * self.a + gamma * a_new)   # eq. (6)
        if lowest >= 2:
            self.v, self.a = v_new, a_new
        else:
            # Coordinates (re)started: v = a = 0 at their first sample, a difference at
            # the second, the recursion from the third.
            first, second = count == 0, count == 1
            diff = (q - self.q) / h if second.any() else 0.0
            if count.max(initial=0) < 2:
                v_new, a_new = self.v, self.a
            self.v = np.where(first, 0.0, np.where(second, diff, v_new))
            self.a = np.where(first | second, 0.0, a_new)
        self.q = q.copy()
        self.samples += 1
        np.minimum(count + 1, 2, out=count)
        return self.v, self.a

    def set_state(self, mask, q, v, a):
        """Overwrite the state of the coordinates in `mask` (e.g. with consistent values)."""
        self.q[mask] = q[mask]
        self.v[mask] = v[mask]
        self.a[mask] = a[mask]

    def batch(self, t, Q):
        """
        Run the same loop as `step` over a whole trial.

        Parameters
        ----------
        t : ndarray, shape (n_frames,)
            Strictly increasing sample times, seconds.
        Q : ndarray, shape (n_frames, n)

        Returns
        -------
        V, A : ndarray, shape (n_frames, n)

        """
        t = np.asarray(t, float)
        Q = np.asarray(Q, float)
        V = np.empty_like(Q)
        A = np.empty_like(Q)
        self.reset()
        for k in range(len(t)):
            h = t[k] - t[k - 1] if k else 0.0
            v, a = self.step(h, Q[k])
            V[k], A[k] = v, a
        return V, A
