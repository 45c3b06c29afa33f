"""
Constant-acceleration Kalman filtering and Rauch-Tung-Striebel smoothing.

The process model of every filter here: each coordinate z moves with
constant acceleration between frames, disturbed by white jerk of spectral
density q,

    x = (z, zdot, zddot),   x[n+1] = F(h) x[n] + w,   w ~ N(0, q Q(h)),

    F = [[1, h, h^2/2], [0, 1, h], [0, 0, 1]],
    Q = [[h^5/20, h^4/8, h^3/6], [h^4/8, h^3/3, h^2/2], [h^3/6, h^2/2, h]].

With a position measurement of variance r per frame, the steady-state
filter is a third-order low-pass whose poles lie on a circle of radius
omega = (q / (r h))^(1/6) (the Butterworth limit of the continuous filter;
its position response peaks near omega and falls to -3 dB at about 2.7
omega): `process_noise_from_cutoff` maps a frequency and a noise level to q,
and that frequency is what "cut-off" means for the Kalman parameters here.

Two users: `kc_ros.core.ekf.ModelEKF` (the model's independent coordinates,
markers as measurements), and `CoordinateKalman` below (every coordinate on
its own: the smoother of ``kcp`` and ``kc`` when a lag is allowed).
`FixedLag` is the backward (RTS) pass over the last frames, used by both: the
estimate of frame n - N given the frames up to n, or of every frame given the
whole trial.

Reference: Rauch, Tung and Striebel (1965), AIAA J. 3(8), 1445-1450; Bar-Shalom,
Li and Kirubarajan (2001), Estimation with Applications to Tracking and
Navigation, sec. 6.3 (the white-jerk model).
"""

import math

import numpy as np


def transition(h):
    """The constant-acceleration transition F(h), shape (3, 3)."""
    return np.array([[1.0, h, 0.5 * h * h], [0.0, 1.0, h], [0.0, 0.0, 1.0]])


def jerk_covariance(h):
    """Q(h) of white jerk of unit spectral density, shape (3, 3)."""
    h2 = h * h
    h3 = h2 * h
    return np.array([[h3 * h2 / 20.0, h2 * h2 / 8.0, h3 / 6.0],
                     [h2 * h2 / 8.0, h3 / 3.0, h2 / 2.0],
                     [h3 / 6.0, h2 / 2.0, h]])


def process_noise_from_cutoff(cutoff_hz, measurement_sd, h):
    """
    Jerk spectral density q whose steady-state filter has about this cut-off.

    Parameters
    ----------
    cutoff_hz : float
        Hz, > 0.
    measurement_sd : float
        Standard deviation of one position measurement (its units u).
    h : float
        Frame interval, s.

    Returns
    -------
    float
        q, u^2 / s^5: ``(2 pi fc)^6 r h`` with ``r = measurement_sd^2``.

    """
    return (2.0 * math.pi * cutoff_hz) ** 6 * measurement_sd ** 2 * h


def cutoff_from_process_noise(q, measurement_sd, h):
    """The inverse of `process_noise_from_cutoff`, Hz."""
    return (q / (measurement_sd ** 2 * h)) ** (1.0 / 6.0) / (2.0 * math.pi)


class FixedLag:
    """
    The backward pass of a Rauch-Tung-Striebel smoother over a window of frames.

    After each filter step, `push` stores what the backward pass needs of
    that frame: the filtered state, and the gain C = P_f[k] F^T P_p[k+1]^-1
    of the frame before it (computed once, when the frame after it arrives).
    `smooth(N)` then returns the estimate of the frame N steps back given all
    the frames pushed since.

    A frame may carry a matrix ``to_previous`` that maps its state into the
    coordinates of the frame before it (the EKF changes its independent
    coordinates now and then).

    Parameters
    ----------
    keep : int or None
        Frames kept (the lag plus one); None keeps every frame (the whole trial).

    """

    def __init__(self, keep=None):
        self.keep = keep
        self.reset()

    def reset(self):
        self._x = []       # filtered state of each kept frame
        self._xp = []      # the state predicted for that frame from the one before
        self._gain = []    # C of each kept frame (None for the newest)
        self._back = []    # to_previous of each kept frame (None = identity)
        self._tags = []
        self._pending = None

    def __len__(self):
        return len(self._x)

    def newest_tag(self):
        """The tag of the newest kept frame."""
        return self._tags[-1]

    def pop(self):
        """Forget the newest frame (an update that is replaced); the one before ends the window."""
        for lst in (self._x, self._xp, self._gain, self._back, self._tags):
            del lst[-1]
        if self._gain:
            self._gain[-1] = None

    def push(self, x_filtered, x_predicted, gain_previous, tag=None, to_previous=None):
        """
        Store one filtered frame.

        Parameters
        ----------
        x_filtered : ndarray, shape (n,)
            The filtered state of this frame.
        x_predicted : ndarray, shape (n,) or None
            This frame's prediction from the previous one (None at a start).
        gain_previous : ndarray, shape (n_prev, n_prev') or None
            The RTS gain of the previous frame, P_f[k-1] F^T P_p[k]^-1 (None at a start:
            the backward pass stops here).
        tag : object
            Returned with the smoothed estimate.
        to_previous : ndarray, optional
            Maps this frame's state to the previous frame's coordinates.

        """
        if gain_previous is not None and self._x:
            self._gain[-1] = gain_previous
        elif self._x:
            # A (re)start: nothing before this frame is smoothed by what follows.
            self._gain[-1] = None
        self._x.append(np.array(x_filtered, float))
        self._xp.append(None if x_predicted is None else np.array(x_predicted, float))
        self._gain.append(None)
        self._back.append(to_previous)
        self._tags.append(tag)
        if self.keep is not None and len(self._x) > self.keep:
            for lst in (self._x, self._xp, self._gain, self._back, self._tags):
                del lst[0]

    def smooth(self, lag):
        """
        The smoothed state and tag of the frame ``lag`` frames before the newest.

        Returns
        -------
        (ndarray, object) or None
            None while fewer than ``lag + 1`` frames are kept.

        """
        n = len(self._x)
        if lag >= n:
            return None
        xs = self._x[-1]
        for k in range(n - 2, n - 2 - lag, -1):
            xs = self._back_step(k, xs)
        return xs, self._tags[n - 1 - lag]

    def smooth_all(self):
        """Smoothed states and tags of every kept frame, oldest first."""
        n = len(self._x)
        out = [None] * n
        xs = self._x[-1] if n else None
        for k in range(n - 1, -1, -1):
            if k < n - 1:
                xs = self._back_step(k, xs)
            out[k] = (xs, self._tags[k])
        return out

    def _back_step(self, k, xs_next):
        """The smoothed state of kept frame k from that of frame k + 1."""
        C = self._gain[k]
        if C is None:
            # A restart lies between k and k + 1: frame k stays filtered.
            return self._x[k]
        d = xs_next - self._xp[k + 1]
        back = self._back[k + 1]
        if back is not None:
            d = back @ d
        return self._x[k] + C @ d                    # RTS: x_s = x_f + C (x_s' - x_p')


class CoordinateKalman:
    """
    Independent constant-acceleration Kalman filters, one per coordinate (vectorised).

    Each coordinate is measured directly (NaN = not measured in this frame);
    `step` returns the filtered position, velocity and acceleration. The RTS
    gains for a fixed-lag or whole-trial smoother are kept in a `FixedLag`
    (the state of all coordinates stacked as (3, n) -> 3 n).

    Parameters
    ----------
    n : int
        Number of coordinates.
    process_noise : ndarray, shape (n,)
        Jerk spectral density of each coordinate, units^2 / s^5.
    measurement_sd : ndarray, shape (n,)
        Standard deviation of each coordinate's measurement.
    keep : int or None
        Frames kept for smoothing (0: filter only).

    """

    def __init__(self, n, process_noise, measurement_sd, keep=0):
        self.n = int(n)
        self.q = np.broadcast_to(np.asarray(process_noise, float), (self.n,)).copy()
        self.r = np.broadcast_to(np.asarray(measurement_sd, float) ** 2, (self.n,)).copy()
        self.lag = FixedLag(keep) if keep != 0 else None
        self.reset()

    def healthy(self, bound):
        """Whether the state is finite, with positions within +-bound."""
        return bool(np.isfinite(self.x).all() and np.isfinite(self.P).all()
                    and (np.abs(self.x[:, 0]) <= bound).all())

    def reset(self):
        """Forget the stream."""
        self.x = None        # (n, 3)
        self.P = None        # (n, 3, 3)
        if self.lag is not None:
            self.lag.reset()

    def start(self, z, zd=None, zdd=None, sd=(10.0, 100.0), tag=None):
        """
        (Re)start every coordinate at z with broad velocity and acceleration priors.

        ``sd`` are the prior standard deviations of velocity and acceleration (units of z
        per second and per second squared); the position's is the measurement noise.
        """
        n = self.n
        self.x = np.zeros((n, 3))
        self.x[:, 0] = z
        if zd is not None:
            self.x[:, 1] = zd
        if zdd is not None:
            self.x[:, 2] = zdd
        self.P = np.zeros((n, 3, 3))
        self.P[:, 0, 0] = self.r
        self.P[:, 1, 1] = sd[0] ** 2
        self.P[:, 2, 2] = sd[1] ** 2
        if self.lag is not None:
            self.lag.push(self.x.T.ravel(), None, None, tag)
        return self.x[:, 0].copy(), self.x[:, 1].copy(), self.x[:, 2].copy()

    def step(self, h, z, tag=None, fresh=None, sd=(10.0, 100.0)):
        """
        Predict over h seconds and update with the measurements z (NaN = none).

        ``fresh`` (bool, shape (n,)): coordinates that start again at their measurement
        here, with the priors of `start` (``sd``), as in a stream starting at this frame
        (the backward pass does not cross this frame for them).

        Returns
        -------
        (ndarray, ndarray, ndarray)
            Filtered position, velocity and acceleration, shape (n,) each.

        """
        F = transition(h)
        xp = self.x @ F.T
        Pp = F @ self.P @ F.T + self.q[:, None, None] * jerk_covariance(h)
        ok = np.isfinite(z)
        innovation = np.where(ok, z - xp[:, 0], 0.0)
        s = Pp[:, 0, 0] + self.r
        gain = np.where(ok[:, None], Pp[:, :, 0] / s[:, None], 0.0)       # K = P H^T / S
        x = xp + gain * innovation[:, None]
        P = Pp - gain[:, :, None] * Pp[:, 0, None, :]                      # P - K H P
        if fresh is not None:
            fresh = np.asarray(fresh, bool) & ok
            x[fresh] = 0.0
            x[fresh, 0] = z[fresh]
            P[fresh] = 0.0
            P[fresh, 0, 0] = self.r[fresh]
            P[fresh, 1, 1] = sd[0] ** 2
            P[fresh, 2, 2] = sd[1] ** 2
        if self.lag is not None:
            # C = P_f F^T Pp^-1 per coordinate, block-diagonal over the stacked state.
            C = np.linalg.solve(Pp, (self.P @ F.T).transpose(0, 2, 1)).transpose(0, 2, 1)
            if fresh is not None:
                C[fresh] = 0.0     # x_s = x_f there: nothing after it smooths what was before
            self.lag.push(x.T.ravel(), xp.T.ravel(), _block_diagonal(C), tag)
        self.x, self.P = x, P
        return x[:, 0].copy(), x[:, 1].copy(), x[:, 2].copy()


class _block_diagonal:
    """A (3 n) x (3 n) gain acting as n independent 3 x 3 blocks on the stacked state."""

    __slots__ = ('C',)

    def __init__(self, C):
        self.C = C

    def __matmul__(self, d):
        n = self.C.shape[0]
        return np.einsum('nij,jn->in', self.C, d.reshape(3, n)).ravel()
