"""
Tests of kc_ros.core.kalman: the white-jerk model, the per-coordinate filter and the RTS pass.

Oracles: the semigroup property of F and a quadrature of the covariance integral;
a quadratic trajectory (exactly in the model); a plain textbook Kalman filter with
dense matrices, one coordinate at a time; the smoothed mean of the linear-Gaussian
model as the solution of the whitened least-squares problem over all states; the
whole-trial smoother re-run on the data up to each step (for the fixed lag); the
continuous-limit Wiener smoother response 1 / (1 + (f / fc)^6) for the cut-off map.
"""

import math

import numpy as np
import pytest
from scipy.integrate import quad_vec

from kc_ros.core.kalman import (CoordinateKalman, cutoff_from_process_noise, FixedLag,
                                jerk_covariance, process_noise_from_cutoff, transition)

# The prior of `CoordinateKalman.start`: position variance r, then these SDs.
START_SD = (10.0, 100.0)
H_POS = np.array([1.0, 0.0, 0.0])


def textbook_filter(t, z, q, r):
    """
    A plain Kalman filter of one coordinate with dense 3 x 3 matrices (NaN = no update).

    Returns the filtered means (n, 3), covariances (n, 3, 3) and predictions (n, 3).
    """
    n = len(t)
    x = np.array([z[0], 0.0, 0.0])
    P = np.diag([r, START_SD[0] ** 2, START_SD[1] ** 2])
    xs, Ps, xps = [x], [P], [np.full(3, np.nan)]
    for k in range(1, n):
        h = t[k] - t[k - 1]
        F = np.array([[1.0, h, h * h / 2.0], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
        Q = q * np.array([[h ** 5 / 20.0, h ** 4 / 8.0, h ** 3 / 6.0],
                          [h ** 4 / 8.0, h ** 3 / 3.0, h ** 2 / 2.0],
                          [h ** 3 / 6.0, h ** 2 / 2.0, h]])
        xp = F @ x
        Pp = F @ P @ F.T + Q
        if np.isfinite(z[k]):
            S = H_POS @ Pp @ H_POS + r
            K = Pp @ H_POS / S
            x = xp + K * (z[k] - H_POS @ xp)
            P = (np.eye(3) - np.outer(K, H_POS)) @ Pp
        else:
            x, P = xp, Pp
        xs.append(x)
        Ps.append(P)
        xps.append(xp)
    return np.array(xs), np.array(Ps), np.array(xps)


def batch_smoother(t, z, q, r):
    """
    The smoothed means of one coordinate: the least-squares solution over all states.

    Minimises |L0^-1 (x_0 - m_0)|^2 + sum |L_k^-1 (x_k - F x_(k-1))|^2
    + sum (z_k - x_k[0])^2 / r (the negative log posterior), with L L^T the covariances;
    the start term is the prior of `CoordinateKalman.start`.
    """
    n = len(t)
    rows, rhs = [], []

    def block(k, M):
        row = np.zeros((M.shape[0], 3 * n))
        row[:, 3 * k:3 * k + 3] = M
        return row

    W0 = np.diag(1.0 / np.sqrt([r, START_SD[0] ** 2, START_SD[1] ** 2]))
    rows.append(block(0, W0))
    rhs.append(W0 @ np.array([z[0], 0.0, 0.0]))
    for k in range(1, n):
        h = t[k] - t[k - 1]
        Wk = np.linalg.inv(np.linalg.cholesky(q * jerk_covariance(h)))
        rows.append(block(k, Wk) - block(k - 1, Wk @ transition(h)))
        rhs.append(np.zeros(3))
        if np.isfinite(z[k]):
            rows.append(block(k, H_POS[None, :] / math.sqrt(r)))
            rhs.append(np.array([z[k] / math.sqrt(r)]))
    X = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    return X.reshape(n, 3)


def run_kalman(t, Z, q, sd, keep):
    """CoordinateKalman over the frames of Z (n, n_coords); filtered states (n, n_coords, 3)."""
    kal = CoordinateKalman(Z.shape[1], q, sd, keep=keep)
    out = [np.stack(kal.start(Z[0], tag=0), axis=1)]
    for k in range(1, len(t)):
        out.append(np.stack(kal.step(t[k] - t[k - 1], Z[k], tag=k), axis=1))
    return kal, np.array(out)


def states(stacked, n):
    """A stacked state (3 n,) of `FixedLag` as (n, 3): position, velocity, acceleration."""
    return np.asarray(stacked).reshape(3, n).T


@pytest.fixture
def uneven_data():
    """Uneven frame times, three coordinates of noisy smooth motion, some NaN."""
    rng = np.random.default_rng(7)
    t = np.cumsum(np.concatenate(([0.0], rng.uniform(0.02, 0.05, 59))))
    truth = np.stack([np.sin(2 * np.pi * 0.7 * t), 0.3 * t ** 2 - t,
                      2.0 + np.cos(2 * np.pi * 1.3 * t)], axis=1)
    Z = truth + 0.05 * rng.standard_normal(truth.shape)
    Z[rng.random(Z.shape) < 0.15] = np.nan
    Z[0] = truth[0] + 0.05 * rng.standard_normal(3)      # the start frame is seen
    q = np.array([20.0, 3.0, 80.0])
    sd = np.array([0.05, 0.02, 0.1])
    return t, Z, q, sd


# -- the process model -------------------------------------------------------------------
@pytest.mark.parametrize('h1, h2', [(0.01, 0.02), (0.3, 1.7), (1e-4, 2.5)])
def test_transition_is_a_semigroup(h1, h2):
    np.testing.assert_allclose(transition(h1) @ transition(h2), transition(h1 + h2),
                               rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(transition(0.0), np.eye(3))


@pytest.mark.parametrize('h', [0.01, 0.25, 2.0])
def test_jerk_covariance_is_the_integral_of_the_propagated_noise(h):
    b = np.array([0.0, 0.0, 1.0])

    def integrand(s):
        g = transition(s) @ b
        return np.outer(g, g)

    oracle, err = quad_vec(integrand, 0.0, h, epsabs=0.0, epsrel=1e-13)
    np.testing.assert_allclose(jerk_covariance(h), oracle, rtol=1e-12, atol=0.0)
    assert np.all(np.linalg.eigvalsh(jerk_covariance(h)) > 0.0)


@pytest.mark.parametrize('fc, sd, h', [(0.5, 0.1, 0.01), (6.0, 0.002, 0.01),
                                       (2.0, 1.0, 0.002), (20.0, 3e-4, 0.004)])
def test_cutoff_and_process_noise_maps_are_inverses(fc, sd, h):
    q = process_noise_from_cutoff(fc, sd, h)
    assert q > 0.0
    assert cutoff_from_process_noise(q, sd, h) == pytest.approx(fc, rel=1e-12)
    assert process_noise_from_cutoff(cutoff_from_process_noise(q, sd, h), sd, h) \
        == pytest.approx(q, rel=1e-12)


def _steady_gains(fc, h, frequencies, smoothed):
    """Amplitude gain of the filter (or the whole-trial smoother) on pure sinusoids."""
    n = 3000
    t = h * np.arange(n)
    Z = np.sin(2.0 * np.pi * frequencies * t[:, None])
    sd = 0.1
    kal, filtered = run_kalman(t, Z, process_noise_from_cutoff(fc, sd, h), sd, keep=None)
    if smoothed:
        y = np.array([states(x, len(frequencies))[:, 0] for x, _ in kal.lag.smooth_all()])
    else:
        y = filtered[:, :, 0]
    mid = slice(n // 3, 2 * n // 3)        # far from both ends: the steady state
    gains = []
    for j, f in enumerate(frequencies):
        A = np.stack([np.sin(2 * np.pi * f * t[mid]), np.cos(2 * np.pi * f * t[mid])], axis=1)
        gains.append(np.hypot(*np.linalg.lstsq(A, y[mid, j], rcond=None)[0]))
    return np.array(gains)


@pytest.mark.parametrize('fc, h', [(2.0, 0.01), (6.0, 0.005)])
def test_whole_trial_smoother_response_is_the_wiener_low_pass_of_the_cutoff(fc, h):
    # The two-sided (Wiener) smoother of the white-jerk model has the amplitude response
    # q / (q + r h w^6) = 1 / (1 + (f / fc)^6): half amplitude at fc.
    f = fc * np.array([0.25, 0.5, 1.0, 1.5, 2.0, 3.0])
    gains = _steady_gains(fc, h, f, smoothed=True)
    np.testing.assert_allclose(gains, 1.0 / (1.0 + (f / fc) ** 6), rtol=2e-3, atol=1e-6)


def test_causal_filter_response_peaks_at_the_cutoff():
    # The steady-state filter: poles on the circle of radius 2 pi fc, position response
    # (2 w s^2 + 2 w^2 s + w^3) / (s^3 + 2 w s^2 + 2 w^2 s + w^3) in the continuous limit,
    # sqrt(5 / 2) = 1.58 at fc and -3 dB near 2.7 fc (measured at h = 0.01: 1.51 and
    # 2.67 fc).
    fc, h = 2.0, 0.01
    f = fc * np.array([0.25, 1.0, 2.4, 3.0])
    gains = _steady_gains(fc, h, f, smoothed=False)
    assert gains[0] == pytest.approx(1.0, abs=0.02)
    assert gains[1] == pytest.approx(math.sqrt(2.5), rel=0.06)
    assert gains[2] > 1.0 / math.sqrt(2.0) > gains[3]


# -- the filter --------------------------------------------------------------------------
def test_filter_converges_to_the_exact_quadratic():
    rng = np.random.default_rng(3)
    c = rng.normal(0.0, 2.0, (3, 4))            # z = c0 + c1 t + c2 t^2 / 2 per coordinate
    h = 0.01
    t = h * np.arange(400)
    Z = c[0] + c[1] * t[:, None] + 0.5 * c[2] * t[:, None] ** 2
    _, x = run_kalman(t, Z, 1.0, 1e-6, keep=0)
    last = x[-1]
    # measured errors at the end: 0, 1.4e-12, 1.6e-10
    np.testing.assert_allclose(last[:, 0], Z[-1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(last[:, 1], c[1] + c[2] * t[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(last[:, 2], c[2], rtol=0, atol=1e-8)
    # and it got there early: everything after the first 50 frames is exact too
    np.testing.assert_allclose(x[50:, :, 2], np.broadcast_to(c[2], (350, 4)), rtol=0,
                               atol=1e-8)


def test_filter_equals_a_textbook_filter_per_coordinate(uneven_data):
    t, Z, q, sd = uneven_data
    _, x = run_kalman(t, Z, q, sd, keep=0)
    assert np.isnan(Z[1:]).any(axis=0).all()           # every coordinate has gaps
    for j in range(Z.shape[1]):
        oracle, _, _ = textbook_filter(t, Z[:, j], q[j], sd[j] ** 2)
        scale = np.abs(oracle).max(axis=0)
        # measured: 7e-15 of each component's largest value
        np.testing.assert_allclose(x[:, j] / scale, oracle / scale, rtol=0, atol=1e-10)


def test_filter_with_smoothing_kept_gives_the_same_filtered_states(uneven_data):
    t, Z, q, sd = uneven_data
    _, plain = run_kalman(t, Z, q, sd, keep=0)
    kal, kept = run_kalman(t, Z, q, sd, keep=None)
    np.testing.assert_array_equal(plain, kept)
    assert len(kal.lag) == len(t)


# -- the RTS pass --------------------------------------------------------------------------
def test_whole_trial_smoother_equals_the_batch_least_squares(uneven_data):
    t, Z, q, sd = uneven_data
    n = Z.shape[1]
    kal, _ = run_kalman(t, Z, q, sd, keep=None)
    got = kal.lag.smooth_all()
    assert [tag for _, tag in got] == list(range(len(t)))
    X = np.array([states(x, n) for x, _ in got])             # (frames, coords, 3)
    for j in range(n):
        oracle = batch_smoother(t, Z[:, j], q[j], sd[j] ** 2)
        scale = np.abs(oracle).max(axis=0)
        # measured: 3e-11 of each component's largest value (the oracle's round-off)
        np.testing.assert_allclose(X[:, j] / scale, oracle / scale, rtol=0, atol=1e-8)
    # the last frame is not changed by smoothing; the others are
    _, filtered = run_kalman(t, Z, q, sd, keep=0)
    np.testing.assert_array_equal(X[-1], filtered[-1])
    assert np.abs(X[:-1] - filtered[:-1]).max() > 1e-3


@pytest.mark.parametrize('lag', [1, 4, 9])
def test_fixed_lag_equals_the_whole_trial_smoother_on_the_data_so_far(uneven_data, lag):
    t, Z, q, sd = uneven_data
    n = Z.shape[1]
    kal = CoordinateKalman(n, q, sd, keep=lag + 1)
    kal.start(Z[0], tag=0)
    assert kal.lag.smooth(lag) is None
    for k in range(1, len(t)):
        kal.step(t[k] - t[k - 1], Z[k], tag=k)
        assert len(kal.lag) == min(k + 1, lag + 1)
        got = kal.lag.smooth(lag)
        if k < lag:
            assert got is None
            continue
        x, tag = got
        assert tag == k - lag
        oracle, _ = run_kalman(t[:k + 1], Z[:k + 1], q, sd, keep=None)
        want, want_tag = oracle.lag.smooth_all()[k - lag]
        assert want_tag == tag
        np.testing.assert_allclose(x, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


def test_fixed_lag_zero_is_the_filter(uneven_data):
    t, Z, q, sd = uneven_data
    kal = CoordinateKalman(Z.shape[1], q, sd, keep=1)
    kal.start(Z[0], tag=0)
    for k in range(1, len(t)):
        x = np.stack(kal.step(t[k] - t[k - 1], Z[k], tag=k), axis=1)
        got, tag = kal.lag.smooth(0)
        assert tag == k
        np.testing.assert_array_equal(states(got, Z.shape[1]), x)


def test_restart_cuts_the_backward_pass(uneven_data):
    t, Z, q, sd = uneven_data
    n, cut = Z.shape[1], 30
    Z = Z.copy()
    Z[cut] = np.where(np.isfinite(Z[cut]), Z[cut], 0.5)
    kal = CoordinateKalman(n, q, sd, keep=None)
    kal.start(Z[0], tag=0)
    for k in range(1, len(t)):
        if k == cut:
            kal.start(Z[k], tag=k)
        else:
            kal.step(t[k] - t[k - 1], Z[k], tag=k)
    got = kal.lag.smooth_all()
    assert [tag for _, tag in got] == list(range(len(t)))
    before, _ = run_kalman(t[:cut], Z[:cut], q, sd, keep=None)
    after, _ = run_kalman(t[cut:], Z[cut:], q, sd, keep=None)
    want = [x for x, _ in before.lag.smooth_all()] + [x for x, _ in after.lag.smooth_all()]
    for k, ((x, _), w) in enumerate(zip(got, want)):
        np.testing.assert_allclose(x, w, rtol=1e-12, atol=1e-12 * np.abs(w).max(),
                                   err_msg=f'frame {k}')
    # the fixed lag across the restart: the frames before it keep their own smoothing
    kal = CoordinateKalman(n, q, sd, keep=6)
    kal.start(Z[0], tag=0)
    seen = {}
    for k in range(1, len(t)):
        if k == cut:
            kal.start(Z[k], tag=k)
        else:
            kal.step(t[k] - t[k - 1], Z[k], tag=k)
        if k >= 5:
            x, tag = kal.lag.smooth(5)
            seen[tag] = x
    for k in range(cut - 5, cut + 5):
        if k < cut:     # smoothed by the data before the restart only
            w = want[k]
        else:           # by the data from the restart to k + 5 only
            oracle, _ = run_kalman(t[cut:k + 6], Z[cut:k + 6], q, sd, keep=None)
            w = oracle.lag.smooth_all()[k - cut][0]
        np.testing.assert_allclose(seen[k], w, rtol=1e-12, atol=1e-12 * np.abs(w).max(),
                                   err_msg=f'frame {k}')


def test_fixed_lag_maps_states_back_through_to_previous():
    # A frame stored in other coordinates (x' = G x) with to_previous = G^-1 smooths as if
    # it had been stored in the old ones: the EKF's change of independent coordinates.
    rng = np.random.default_rng(11)
    xf = rng.standard_normal((3, 3))
    xp = rng.standard_normal((3, 3))
    C = rng.standard_normal((3, 3, 3))
    G = rng.standard_normal((3, 3)) + 3.0 * np.eye(3)
    plain, mapped = FixedLag(), FixedLag()
    for lag in (plain, mapped):
        lag.push(xf[0], None, None, tag=0)
        lag.push(xf[1], xp[1], C[0], tag=1)
    plain.push(xf[2], xp[2], C[1], tag=2)
    mapped.push(G @ xf[2], G @ xp[2], C[1], tag=2, to_previous=np.linalg.inv(G))
    a, b = plain.smooth_all(), mapped.smooth_all()
    for (xa, ta), (xb, tb) in zip(a[:2], b[:2]):
        assert ta == tb
        np.testing.assert_allclose(xa, xb, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(mapped.smooth(2)[0], plain.smooth(2)[0], rtol=1e-12)
    # and by hand: x_s[1] = x_f[1] + C_1 (x_f[2] - x_p[2]); x_s[0] = x_f[0] + C_0 (...)
    xs1 = xf[1] + C[1] @ (xf[2] - xp[2])
    np.testing.assert_allclose(a[1][0], xs1, rtol=1e-14)
    np.testing.assert_allclose(a[0][0], xf[0] + C[0] @ (xs1 - xp[1]), rtol=1e-14)


def test_smoothing_reduces_the_error_of_a_noisy_sinusoid():
    rng = np.random.default_rng(2024)
    h, f, sd = 0.01, 1.0, 0.05
    t = h * np.arange(500)
    w = 2.0 * np.pi * f
    phases = rng.uniform(0.0, 2.0 * np.pi, 8)
    truth = np.stack([np.sin(w * t[:, None] + phases), w * np.cos(w * t[:, None] + phases),
                      -w * w * np.sin(w * t[:, None] + phases)], axis=-1)   # (n, 8, 3)
    Z = truth[:, :, 0] + sd * rng.standard_normal((len(t), 8))
    q = process_noise_from_cutoff(3.0, sd, h)
    kal, filtered = run_kalman(t, Z, q, sd, keep=None)
    smoothed = np.array([states(x, 8) for x, _ in kal.lag.smooth_all()])
    lag = CoordinateKalman(8, q, sd, keep=11)
    lag.start(Z[0])
    fixed = {}
    for k in range(1, len(t)):
        lag.step(h, Z[k], tag=k)
        got = lag.lag.smooth(10)
        if got is not None:
            fixed[got[1]] = states(got[0], 8)
    frames = np.arange(50, len(t) - 50)                    # past the start transient

    def rms(x):
        return np.sqrt(np.mean((x[frames] - truth[frames]) ** 2, axis=(0, 1)))

    e_filter, e_smooth = rms(filtered), rms(smoothed)
    e_fixed = rms(np.array([fixed.get(k, filtered[k]) for k in range(len(t))]))
    # measured (seed 2024), RMS of position, velocity, acceleration: filter 0.0355 1.04
    # 18.4; lag 10 0.0142 0.166 4.56; whole trial 0.0116 0.117 1.80
    assert np.all(e_smooth < 0.5 * e_filter), (e_smooth, e_filter)
    assert np.all(e_fixed < 0.6 * e_filter), (e_fixed, e_filter)
    assert np.all(e_smooth < e_fixed), (e_smooth, e_fixed)
