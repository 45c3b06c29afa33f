"""
Tests of kc_ros.core.smoother: the Newmark recursion, its stability region and cut-off map.

Oracles: exact reproduction of a quadratic (the recursion is exact on it from a
consistent state), the closed-form IIR transfer function of METHOD.md section 3,
the continuous pole pair exp(s h), and the numbers METHOD.md quotes for (3.5, 40).
"""

import math
import re

import numpy as np
import pytest

from kc_ros import ParamError
from kc_ros.core.smoother import (check_newmark, cutoff_from_newmark, newmark_from_cutoff,
                                  newmark_poles, NewmarkSmoother, WARMUP)

H = 0.01
PAIRS = [(3.5, 40.0), (1.0, 0.5625), (0.75, 0.5), (2.0, 3.0)]


def quadratic(t, c):
    """q = c0 + c1 t + c2 t^2 per column, and its exact derivatives."""
    c0, c1, c2 = c
    t = np.asarray(t)[:, None]
    return c0 + c1 * t + c2 * t ** 2, c1 + 2.0 * c2 * t, 2.0 * c2 + 0.0 * t


def reference_recursion(t, q, gamma, beta):
    """A plain scalar loop of eqs. (5)-(6) with the documented start (v = a = 0, then a
    backward difference); one coordinate."""
    v = np.zeros(len(t))
    a = np.zeros(len(t))
    for k in range(1, len(t)):
        h = t[k] - t[k - 1]
        if k == 1:
            v[1] = (q[1] - q[0]) / h
            continue
        a[k] = (q[k] - q[k - 1]) / (beta * h * h) - v[k - 1] / (beta * h) \
            - (1.0 / (2.0 * beta) - 1.0) * a[k - 1]
        v[k] = v[k - 1] + h * (1.0 - gamma) * a[k - 1] + h * gamma * a[k]
    return v, a


@pytest.fixture
def coefficients():
    rng = np.random.default_rng(42)
    return rng.normal(0.0, 2.0, (3, 4))


# -- the recursion ----------------------------------------------------------------------
@pytest.mark.parametrize('gamma, beta', PAIRS)
def test_quadratic_is_reproduced_exactly_from_a_consistent_state(gamma, beta, coefficients):
    t = H * np.arange(300)
    Q, V, A = quadratic(t, coefficients)
    s = NewmarkSmoother(4, gamma, beta)
    s.step(0.0, Q[0])
    s.step(H, Q[1])
    s.set_state(np.ones(4, bool), Q[1], V[1], A[1])
    for k in range(2, len(t)):
        v, a = s.step(H, Q[k])
        np.testing.assert_allclose(v, V[k], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a, A[k], rtol=1e-9, atol=1e-9)


def test_quadratic_is_reproduced_exactly_with_uneven_steps(coefficients):
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.004, 0.02, 200))
    Q, V, A = quadratic(t, coefficients)
    s = NewmarkSmoother(4, 3.5, 40.0)
    s.step(0.0, Q[0])
    s.step(t[1] - t[0], Q[1])
    s.set_state(np.ones(4, bool), Q[1], V[1], A[1])
    for k in range(2, len(t)):
        v, a = s.step(t[k] - t[k - 1], Q[k])
        np.testing.assert_allclose(v, V[k], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a, A[k], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize('gamma, beta', [(3.5, 40.0), (1.0, 0.5625)])
def test_quadratic_converges_after_the_transient(gamma, beta, coefficients):
    t = H * np.arange(1500)
    Q, V, A = quadratic(t, coefficients)
    Vs, As = NewmarkSmoother(4, gamma, beta).batch(t, Q)
    assert np.abs(As[2] - A[2]).max() > 1e-2          # the start is not consistent
    np.testing.assert_allclose(Vs[-100:], V[-100:], rtol=0, atol=1e-6)
    np.testing.assert_allclose(As[-100:], A[-100:], rtol=0, atol=1e-6)


def test_documented_initial_state():
    q = np.array([[1.0, -2.0], [1.5, -2.5], [2.25, -2.0], [3.0, -1.0]])
    t = np.array([0.0, 0.1, 0.3, 0.35])
    s = NewmarkSmoother(2, 3.5, 40.0)
    v, a = s.step(123.0, q[0])                          # h of the first sample is ignored
    np.testing.assert_array_equal(v, 0.0)
    np.testing.assert_array_equal(a, 0.0)
    v, a = s.step(0.1, q[1])
    np.testing.assert_allclose(v, (q[1] - q[0]) / 0.1, rtol=1e-15)
    np.testing.assert_array_equal(a, 0.0)
    # the third sample: eq. (5) then eq. (6) from v1 and a1 = 0
    v1 = (q[1] - q[0]) / 0.1
    h, beta, gamma = 0.2, 40.0, 3.5
    a2 = (q[2] - q[1]) / (beta * h * h) - v1 / (beta * h)
    v2 = v1 + h * gamma * a2
    v, a = s.step(h, q[2])
    np.testing.assert_allclose(a, a2, rtol=1e-14)
    np.testing.assert_allclose(v, v2, rtol=1e-14)
    assert s.samples == 3
    assert WARMUP == 2                # the first two outputs are the start, not the filter
    ref_v, ref_a = reference_recursion(t, q[:, 1], gamma, beta)
    V, A = NewmarkSmoother(2, gamma, beta).batch(t, q)
    np.testing.assert_allclose(V[:, 1], ref_v, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(A[:, 1], ref_a, rtol=1e-14, atol=1e-14)


def test_streaming_equals_batch():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.005, 0.015, 400))
    Q = np.cumsum(rng.normal(size=(400, 5)), axis=0)
    s = NewmarkSmoother(5, 2.0, 3.0)
    streamed = []
    for k in range(len(t)):
        v, a = s.step(t[k] - t[k - 1] if k else 0.0, Q[k])
        streamed.append((v.copy(), a.copy()))
    V, A = NewmarkSmoother(5, 2.0, 3.0).batch(t, Q)
    np.testing.assert_array_equal(V, np.array([x[0] for x in streamed]))
    np.testing.assert_array_equal(A, np.array([x[1] for x in streamed]))
    # batch resets first: a second batch on a used smoother is the same
    V2, A2 = s.batch(t, Q)
    np.testing.assert_array_equal(V2, V)
    np.testing.assert_array_equal(A2, A)


def test_reset_restarts_the_filter():
    rng = np.random.default_rng(4)
    Q = rng.normal(size=(20, 3))
    s = NewmarkSmoother(3)
    first = [np.copy(s.step(H, q)[1]) for q in Q]
    s.reset()
    assert s.samples == 0
    again = [np.copy(s.step(H, q)[1]) for q in Q]
    np.testing.assert_array_equal(first, again)


def test_set_state_only_touches_the_mask():
    s = NewmarkSmoother(3)
    s.step(0.0, np.zeros(3))
    s.step(H, np.ones(3))
    mask = np.array([False, True, False])
    s.set_state(mask, np.full(3, 5.0), np.full(3, 6.0), np.full(3, 7.0))
    np.testing.assert_array_equal(s.q, [1.0, 5.0, 1.0])
    np.testing.assert_array_equal(s.v, [100.0, 6.0, 100.0])
    np.testing.assert_array_equal(s.a, [0.0, 7.0, 0.0])


# -- stability region ---------------------------------------------------------------------
def test_stability_region_refusals():
    with pytest.raises(ParamError, match=re.escape(
            'smoother.gamma: 0.4 is outside the stability region: eq. (3) needs gamma >= 1/2')):
        check_newmark(0.4, 40.0)
    with pytest.raises(ParamError, match=re.escape(
            'smoother.beta: 3.9 is outside the stability region: eq. (4) needs beta >= '
            '(1/4)(1/2 + gamma)^2 = 4 for gamma = 3.5')):
        check_newmark(3.5, 3.9)
    with pytest.raises(ParamError, match=r'^node\.gamma: 0\.1 is outside'):
        check_newmark(0.1, 1.0, where='node')
    with pytest.raises(ParamError, match=r'smoother\.gamma: must be a finite number, got nan'):
        check_newmark(math.nan, 1.0)
    with pytest.raises(ParamError, match=r"smoother\.beta: must be a finite number, got '40'"):
        check_newmark(3.5, '40')
    with pytest.raises(ParamError, match=r'smoother\.beta: must be a finite number, got True'):
        check_newmark(0.5, True)
    with pytest.raises(ParamError, match=r'smoother\.gamma: 0\.4 is outside'):
        NewmarkSmoother(2, gamma=0.4, beta=40.0)
    with pytest.raises(ParamError, match=r'smoother\.beta: 3\.9 is outside'):
        NewmarkSmoother(2, gamma=3.5, beta=3.9)


def test_stability_boundary_is_accepted():
    for gamma in (0.5, 1.0, 3.5):
        bound = 0.25 * (0.5 + gamma) ** 2
        check_newmark(gamma, bound)
        check_newmark(gamma, bound * (1.0 - 1e-12))        # round-off of the cut-off map
        with pytest.raises(ParamError, match='smoother.beta'):
            check_newmark(gamma, bound * (1.0 - 1e-6))
    NewmarkSmoother(1, 1.0, 0.5625)


@pytest.mark.parametrize('gamma, beta', PAIRS)
def test_stable_pairs_have_poles_in_the_unit_disc(gamma, beta):
    z = newmark_poles(gamma, beta, H)
    assert np.all(np.abs(z) <= 1.0 + 1e-12)
    # the denominator of METHOD.md section 3, evaluated at its roots
    np.testing.assert_allclose(beta * z ** 2 + (gamma + 0.5 - 2 * beta) * z
                               + (beta + 0.5 - gamma), 0.0, atol=1e-12 * beta)


# -- cut-off map -----------------------------------------------------------------------------
@pytest.mark.parametrize('cutoff, damping, h', [
    (2.0, 0.707, 0.01), (6.0, 0.3, 0.01), (10.0, 0.9, 0.005), (1.0, 0.05, 0.02),
    (20.0, 0.707, 0.004)])
def test_cutoff_map_places_the_continuous_poles(cutoff, damping, h):
    gamma, beta = newmark_from_cutoff(cutoff, damping, h)
    check_newmark(gamma, beta)
    w = 2.0 * np.pi * cutoff
    s = w * (-damping + 1j * np.array([-1.0, 1.0]) * np.sqrt(1.0 - damping ** 2))
    expected = np.sort_complex(np.exp(s * h))
    np.testing.assert_allclose(np.sort_complex(newmark_poles(gamma, beta, h)), expected,
                               rtol=0, atol=1e-12)
    f, z = cutoff_from_newmark(gamma, beta, h)
    assert f == pytest.approx(cutoff, rel=1e-9)
    assert z == pytest.approx(damping, rel=1e-9)


@pytest.mark.parametrize('gamma, beta', [(3.5, 40.0), (2.0, 3.0), (1.0, 0.6)])
def test_newmark_to_cutoff_round_trip(gamma, beta):
    f, z = cutoff_from_newmark(gamma, beta, H)
    g2, b2 = newmark_from_cutoff(f, z, H)
    assert g2 == pytest.approx(gamma, rel=1e-9)
    assert b2 == pytest.approx(beta, rel=1e-9)


def test_paper_pair_is_an_underdamped_low_pass():
    f, z = cutoff_from_newmark(3.5, 40.0, 0.01)
    assert f == pytest.approx(2.57, abs=0.01)
    assert z == pytest.approx(0.24, abs=0.01)


def test_damping_one_lands_on_the_boundary():
    for cutoff, h in ((2.0, 0.01), (8.0, 0.005)):
        gamma, beta = newmark_from_cutoff(cutoff, 1.0, h)
        assert beta == pytest.approx(0.25 * (0.5 + gamma) ** 2, rel=1e-9)
        check_newmark(gamma, beta)
        z = newmark_poles(gamma, beta, h)
        np.testing.assert_allclose(z, math.exp(-2.0 * math.pi * cutoff * h), atol=1e-6)
    s = NewmarkSmoother(2, cutoff_hz=2.0, damping=1.0)
    assert s.parameters(0.01) == newmark_from_cutoff(2.0, 1.0, 0.01)


def test_cutoff_map_refusals():
    with pytest.raises(ParamError, match=re.escape(
            'smoother.damping: must be in (0, 1] (above 1 the poles are real')):
        newmark_from_cutoff(2.0, 1.2, 0.01)
    with pytest.raises(ParamError, match=r'smoother\.damping: must be in \(0, 1\].*got 0\.0'):
        newmark_from_cutoff(2.0, 0.0, 0.01)
    with pytest.raises(ParamError, match=r'smoother\.cutoff_hz: must be > 0, got -1\.0'):
        newmark_from_cutoff(-1.0, 0.7, 0.01)
    with pytest.raises(ParamError, match=r'smoother\.cutoff_hz: must be > 0, got inf'):
        newmark_from_cutoff(math.inf, 0.7, 0.01)
    with pytest.raises(ParamError, match=r'smoother: step size must be > 0, got 0\.0'):
        newmark_from_cutoff(2.0, 0.7, 0.0)
    with pytest.raises(ParamError, match=r'smoother\.damping: must be in \(0, 1\]'):
        NewmarkSmoother(2, cutoff_hz=2.0, damping=1.5)


@pytest.mark.parametrize('cutoff', [60.0, 100.0])
def test_cutoff_above_nyquist_is_refused(cutoff):
    with pytest.raises(ParamError, match=r'smoother\.cutoff_hz: .* too high'):
        newmark_from_cutoff(cutoff, 0.707, 0.01)          # Nyquist: 50 Hz


def test_cutoff_is_remapped_per_step_size():
    s = NewmarkSmoother(1, cutoff_hz=3.0, damping=0.707)
    for h in (0.01, 0.02, 0.005, 0.01):
        assert s.parameters(h) == newmark_from_cutoff(3.0, 0.707, h)
    # each step uses the pair of its own h
    t = np.array([0.0, 0.01, 0.03, 0.035, 0.045, 0.065])
    q = np.sin(3.0 * t)[:, None]
    V, A = s.batch(t, q)
    v, a = 0.0, 0.0
    for k in range(1, len(t)):
        h = t[k] - t[k - 1]
        if k == 1:
            v = (q[1, 0] - q[0, 0]) / h
            continue
        gamma, beta = newmark_from_cutoff(3.0, 0.707, h)
        a_new = (q[k, 0] - q[k - 1, 0]) / (beta * h * h) - v / (beta * h) \
            - (0.5 / beta - 1.0) * a
        v = v + h * ((1.0 - gamma) * a + gamma * a_new)
        a = a_new
        assert A[k, 0] == pytest.approx(a, rel=1e-13)
        assert V[k, 0] == pytest.approx(v, rel=1e-13)


def test_gamma_beta_ignored_with_a_cutoff():
    s = NewmarkSmoother(1, gamma=0.5, beta=0.25, cutoff_hz=4.0, damping=0.5)
    assert s.parameters(0.01) == newmark_from_cutoff(4.0, 0.5, 0.01)
    plain = NewmarkSmoother(1, gamma=2.0, beta=3.0)
    assert plain.parameters(0.01) == (2.0, 3.0) == plain.parameters(0.5)


# -- frequency response -------------------------------------------------------------------
def steady_state(gamma, beta, f, n=4000):
    """Amplitude ratio and lag (s) of the acceleration for q = sin(2 pi f t)."""
    t = H * np.arange(n)
    w = 2.0 * np.pi * f
    _, A = NewmarkSmoother(1, gamma, beta).batch(t, np.sin(w * t)[:, None])
    tail = slice(n - 1000, n)
    X = np.column_stack([np.sin(w * t[tail]), np.cos(w * t[tail])])
    (cs, cc), *_ = np.linalg.lstsq(X, A[tail, 0], rcond=None)
    # the true acceleration is w^2 sin(w t + pi)
    return math.hypot(cs, cc) / w ** 2, (math.pi - math.atan2(cc, cs)) / w


def transfer(gamma, beta, f):
    """|A/Q| / w^2 from the transfer function of METHOD.md section 3."""
    w = 2.0 * np.pi * f
    z = np.exp(1j * w * H)
    value = (z - 1.0) ** 2 / (H * H * (beta * z * z + (gamma + 0.5 - 2.0 * beta) * z
                                       + (beta + 0.5 - gamma)))
    return abs(value) / w ** 2


@pytest.mark.parametrize('f', [0.05, 0.1, 0.2])
def test_low_frequency_gain_is_one(f):
    gain, _ = steady_state(3.5, 40.0, f)
    assert gain == pytest.approx(1.0, abs=0.01)
    assert gain == pytest.approx(transfer(3.5, 40.0, f), rel=1e-6)


def test_paper_pair_resonance_and_lag():
    gain1, lag1 = steady_state(3.5, 40.0, 1.0)
    gain2, _ = steady_state(3.5, 40.0, 2.0)
    assert gain1 == pytest.approx(1.15, abs=0.01)
    assert gain2 == pytest.approx(1.84, abs=0.01)
    assert lag1 == pytest.approx(0.035, abs=0.002)
    assert gain1 == pytest.approx(transfer(3.5, 40.0, 1.0), rel=1e-6)
    assert gain2 == pytest.approx(transfer(3.5, 40.0, 2.0), rel=1e-6)


def test_critically_damped_filter_has_no_resonance():
    gamma, beta = newmark_from_cutoff(5.0, 1.0, H)
    gains = [steady_state(gamma, beta, f)[0] for f in (0.5, 2.0, 5.0, 10.0)]
    assert all(g <= 1.0 + 1e-3 for g in gains)
    assert np.all(np.diff(gains) < 0)
