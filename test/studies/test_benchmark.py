"""Tests of kc_ros.studies.benchmark: exact four-bar truth, corruptions, central differences."""

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from kc_ros.core.metrics import effective_lag
from kc_ros.studies import benchmark
from kc_ros.studies.benchmark import (central_differences, COORDINATE_NAMES, corrupt,
                                      corrupt_nonstationary, FOURBAR, FourBarGeometry,
                                      fourbar_truth, frame_times, lumped_mass_markers,
                                      make_fourbar_trial, PATTERNS)

# 8th-order central-difference weights for offsets 1..4 (antisymmetric / symmetric).
D1_WEIGHTS = np.array([4.0 / 5.0, -1.0 / 5.0, 4.0 / 105.0, -1.0 / 280.0])
D2_CENTRE = -205.0 / 72.0
D2_WEIGHTS = np.array([8.0 / 5.0, -1.0 / 5.0, 8.0 / 315.0, -1.0 / 560.0])


@pytest.fixture(scope='module')
def truth():
    return fourbar_truth(frame_times())


def unit(angle):
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def perp(angle):
    return np.stack([-np.sin(angle), np.cos(angle)], axis=-1)


def test_geometry_constants():
    assert FOURBAR.pivot_a == (0.0, 0.0)
    assert FOURBAR.pivot_b == (10.0, 0.0)
    assert (FOURBAR.crank_length, FOURBAR.coupler_length, FOURBAR.rocker_length) == (2, 8, 5)
    assert FOURBAR.crank_speed == pytest.approx(2.0 * np.pi)
    assert FOURBAR.crank_phase == 0.0
    assert FOURBAR.ground_length == 10.0
    assert COORDINATE_NAMES == ('P1.x', 'P1.y', 'P2.x', 'P2.y', 'crank', 'rocker')
    with pytest.raises(dataclasses.FrozenInstanceError):
        FOURBAR.crank_length = 3.0


def test_geometry_validation():
    with pytest.raises(ValueError, match='crank_length must be positive'):
        FourBarGeometry(crank_length=-1.0)
    with pytest.raises(ValueError, match='pivot_b must be two finite numbers'):
        FourBarGeometry(pivot_b=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match='crank_speed must be finite'):
        FourBarGeometry(crank_speed=np.inf)
    with pytest.raises(ValueError, match='not a crank-rocker'):
        FourBarGeometry(crank_length=4.0)      # |B - P1| reaches 14 > L2 + L3


def test_frame_times():
    t = frame_times()
    assert t.shape == (201,)
    assert t[0] == 0.0 and t[-1] == pytest.approx(2.0, abs=1e-15)
    np.testing.assert_allclose(np.diff(t), 0.01, rtol=1e-12)
    assert frame_times(1.0, 0.005).shape == (201,)
    assert frame_times(0.0, 0.01).shape == (1,)
    assert frame_times(0.0149, 0.01).shape == (2,)
    with pytest.raises(ValueError, match='h must be positive'):
        frame_times(2.0, 0.0)
    with pytest.raises(ValueError, match='duration must be non-negative'):
        frame_times(-1.0, 0.01)


def test_truth_shapes_and_layout(truth):
    n = 201
    assert truth.n_frames == n
    for name in ('q', 'qd', 'qdd'):
        assert getattr(truth, name).shape == (n, 6)
    for name in ('markers', 'marker_velocities', 'marker_accelerations'):
        assert getattr(truth, name).shape == (n, 2, 2)
    np.testing.assert_array_equal(truth.markers.reshape(n, 4), truth.q[:, :4])
    np.testing.assert_array_equal(truth.marker_velocities.reshape(n, 4), truth.qd[:, :4])
    np.testing.assert_array_equal(truth.marker_accelerations.reshape(n, 4), truth.qdd[:, :4])
    assert not truth.q.flags.writeable
    with pytest.raises(ValueError):
        truth.q[0, 0] = 1.0
    # The first frame by hand: P1 = (2, 0); P2 at x = 2 + 103/16 on the rocker circle.
    np.testing.assert_allclose(truth.q[0, :3], [2.0, 0.0, 8.4375], atol=1e-14)
    assert truth.q[0, 3] == pytest.approx(np.sqrt(25.0 - 1.5625 ** 2), abs=1e-14)


def test_truth_angles_are_continuous(truth):
    crank, rocker = truth.q[:, 4], truth.q[:, 5]
    np.testing.assert_allclose(crank, 2.0 * np.pi * truth.t, atol=1e-14)
    assert crank[-1] == pytest.approx(4.0 * np.pi)
    np.testing.assert_allclose(truth.qd[:, 4], 2.0 * np.pi)
    np.testing.assert_array_equal(truth.qdd[:, 4], 0.0)
    assert np.max(np.abs(np.diff(rocker))) < 0.1
    assert np.all(truth.q[:, 3] > 0.0)          # assembled above the ground line


def test_truth_satisfies_position_constraints(truth):
    a, b = np.array(FOURBAR.pivot_a), np.array(FOURBAR.pivot_b)
    p1, p2 = truth.markers[:, 0], truth.markers[:, 1]
    np.testing.assert_allclose(np.linalg.norm(p1 - a, axis=1), 2.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(p2 - p1, axis=1), 8.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(p2 - b, axis=1), 5.0, rtol=0, atol=1e-12)
    # angle coordinates tied to their points
    np.testing.assert_allclose(p1, a + 2.0 * unit(truth.q[:, 4]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(p2, b + 5.0 * unit(truth.q[:, 5]), rtol=0, atol=1e-12)


def test_truth_satisfies_velocity_and_acceleration_constraints(truth):
    a, b = np.array(FOURBAR.pivot_a), np.array(FOURBAR.pivot_b)
    p, v, acc = truth.markers, truth.marker_velocities, truth.marker_accelerations
    pairs = [(p[:, 0] - a, v[:, 0], acc[:, 0]),
             (p[:, 1] - p[:, 0], v[:, 1] - v[:, 0], acc[:, 1] - acc[:, 0]),
             (p[:, 1] - b, v[:, 1], acc[:, 1])]
    for r, rd, rdd in pairs:
        # d/dt |r|^2 / 2 = r.r' ;  d2/dt2 |r|^2 / 2 = |r'|^2 + r.r''
        np.testing.assert_allclose(np.sum(r * rd, axis=1), 0.0, atol=1e-11)
        np.testing.assert_allclose(np.sum(rd * rd, axis=1) + np.sum(r * rdd, axis=1), 0.0,
                                   atol=1e-9)
    crank, rocker = truth.q[:, 4], truth.q[:, 5]
    for k, (pivot_len, angle, col) in enumerate(((2.0, crank, 4), (5.0, rocker, 5))):
        w, wd = truth.qd[:, col, None], truth.qdd[:, col, None]
        np.testing.assert_allclose(v[:, k], pivot_len * w * perp(angle), atol=1e-11)
        np.testing.assert_allclose(
            acc[:, k], pivot_len * (wd * perp(angle) - w ** 2 * unit(angle)), atol=1e-9)


def test_truth_derivatives_match_high_order_finite_differences():
    rng = np.random.default_rng(7)
    t = np.sort(rng.uniform(0.0, 2.0, size=60))
    dh = 2e-3
    samples = {k: fourbar_truth(t + k * dh).q for k in range(-4, 5)}
    truth = fourbar_truth(t)
    qd_fd = sum(w * (samples[k] - samples[-k]) for k, w in zip(range(1, 5), D1_WEIGHTS)) / dh
    qdd_fd = (D2_CENTRE * samples[0]
              + sum(w * (samples[k] + samples[-k]) for k, w in zip(range(1, 5), D2_WEIGHTS)))
    qdd_fd /= dh ** 2
    vel_scale = np.max(np.abs(truth.qd))
    acc_scale = np.max(np.abs(truth.qdd))
    np.testing.assert_allclose(truth.qd, qd_fd, rtol=0, atol=1e-9 * vel_scale)
    np.testing.assert_allclose(truth.qdd, qdd_fd, rtol=0, atol=1e-7 * acc_scale)


def test_truth_input_validation():
    with pytest.raises(ValueError, match='strictly increasing'):
        fourbar_truth([0.0, 0.2, 0.1])
    with pytest.raises(ValueError, match='one-dimensional'):
        fourbar_truth(np.zeros((2, 2)))
    with pytest.raises(ValueError, match='finite'):
        fourbar_truth([0.0, np.nan])
    assert fourbar_truth(0.5).q.shape == (1, 6)


def test_unknown_pattern_lists_valid_ones(truth):
    with pytest.raises(ValueError, match=r"unknown corruption pattern 'pink'.*'none', "
                                         r"'gaussian', 'sinusoidal', 'nonstationary'"):
        corrupt(truth, 'pink', 0)
    with pytest.raises(ValueError, match='unknown corruption pattern'):
        corrupt(truth, ['gaussian'], 0)
    assert PATTERNS == ('none', 'gaussian', 'sinusoidal', 'nonstationary')


def test_none_is_the_truth(truth):
    markers = corrupt(truth, 'none', 0)
    np.testing.assert_array_equal(markers, truth.markers)
    markers[0, 0, 0] = 99.0      # a writable copy, the truth untouched
    assert truth.markers[0, 0, 0] == 2.0


@pytest.mark.parametrize('pattern', ['gaussian', 'sinusoidal', 'nonstationary'])
def test_seeds_reproduce_and_differ(truth, pattern):
    first = corrupt(truth, pattern, 3)
    np.testing.assert_array_equal(first, corrupt(truth, pattern, 3))
    assert not np.allclose(first, corrupt(truth, pattern, 4))
    assert first.shape == truth.markers.shape
    assert not np.array_equal(first, truth.markers)


def test_gaussian_statistics(truth):
    noise = corrupt(truth, 'gaussian', 0) - truth.markers
    assert np.std(noise, ddof=1) == pytest.approx(0.1, rel=0.05)
    assert abs(np.mean(noise)) < 3.0 * 0.1 / np.sqrt(noise.size)
    assert benchmark.GAUSSIAN_SIGMA == pytest.approx(0.05 * FOURBAR.crank_length)


def test_sinusoidal_amplitude_frequency_and_phase(truth):
    seed = 5
    deviation = (corrupt(truth, 'sinusoidal', seed) - truth.markers).reshape(-1, 4)
    phases = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, size=4)
    for k, freq in enumerate((2.5, 3.5, 4.5, 5.5)):
        arg = 2.0 * np.pi * freq * truth.t
        basis = np.column_stack([np.sin(arg), np.cos(arg)])
        coef, *_ = np.linalg.lstsq(basis, deviation[:, k], rcond=None)
        residual = deviation[:, k] - basis @ coef
        assert np.max(np.abs(residual)) < 1e-13
        assert np.hypot(*coef) == pytest.approx(0.1, abs=1e-13)
        phase = np.arctan2(coef[1], coef[0]) % (2.0 * np.pi)
        assert phase == pytest.approx(phases[k], abs=1e-12)
        # a neighbouring frequency does not explain it
        arg = 2.0 * np.pi * (freq + 0.25) * truth.t
        basis = np.column_stack([np.sin(arg), np.cos(arg)])
        coef, *_ = np.linalg.lstsq(basis, deviation[:, k], rcond=None)
        assert np.sqrt(np.mean((deviation[:, k] - basis @ coef) ** 2)) > 0.02


def reference_lumped_mass(truth, natural_frequency=8.0, damping_ratio=0.1):
    """Integrate x'' = -wn^2 (x - p) - 2 zeta wn (x' - p') directly, with another solver."""
    wn = 2.0 * np.pi * natural_frequency

    def rhs(time, state):
        point = fourbar_truth([time])
        p, pd = point.q[0, :4], point.qd[0, :4]
        x, xd = state[:4], state[4:]
        return np.concatenate([xd, -wn ** 2 * (x - p) - 2.0 * damping_ratio * wn * (xd - pd)])

    start = np.concatenate([truth.q[0, :4], truth.qd[0, :4]])
    sol = solve_ivp(rhs, (truth.t[0], truth.t[-1]), start, method='LSODA', t_eval=truth.t,
                    rtol=1e-11, atol=1e-11)
    assert sol.success
    return sol.y[:4].T.reshape(truth.markers.shape)


def test_lumped_mass_matches_direct_integration(truth):
    masses = lumped_mass_markers(truth)
    np.testing.assert_allclose(masses, reference_lumped_mass(truth), rtol=0, atol=1e-8)
    np.testing.assert_array_equal(masses[0], truth.markers[0])   # starts on its point


def test_lumped_mass_follows_with_small_deviation_and_lag(truth):
    masses = corrupt_nonstationary(truth, np.random.default_rng(0), noise_sigma=0.0)
    deviation = (masses - truth.markers).reshape(-1, 4)
    peak = np.max(np.abs(deviation), axis=0)
    rms = np.sqrt(np.mean(deviation ** 2, axis=0))
    print('lumped-mass deviation, peak (m):', np.round(peak, 4), 'RMS (m):', np.round(rms, 4))
    # a few centimetres: the quasi-static deflection |p''| / wn^2 is 3.1 cm for P1
    assert np.all(peak > 0.01) and np.all(peak < 0.1)
    lag = effective_lag(truth.t, truth.q[:, :4], masses.reshape(-1, 4), max_lag=0.05)
    print('lumped-mass lag (s):', lag)
    assert np.all(lag < 0.01)


def test_nonstationary_noise_level(truth):
    masses = lumped_mass_markers(truth)
    noise = corrupt(truth, 'nonstationary', 1) - masses
    assert np.std(noise, ddof=1) == pytest.approx(0.002, rel=0.1)


def test_lumped_mass_validation(truth):
    with pytest.raises(ValueError, match='natural_frequency must be positive'):
        lumped_mass_markers(truth, natural_frequency=0.0)
    with pytest.raises(ValueError, match='damping_ratio must be non-negative'):
        lumped_mass_markers(truth, damping_ratio=-0.1)


def test_make_fourbar_trial():
    truth, markers = make_fourbar_trial('gaussian', seed=2)
    assert truth.q.shape == (201, 6) and markers.shape == (201, 2, 2)
    np.testing.assert_array_equal(markers, corrupt(truth, 'gaussian', 2))
    truth, markers = make_fourbar_trial('sinusoidal', seed=1, duration=1.0, h=0.02)
    assert truth.n_frames == 51 and truth.t[-1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match='valid patterns'):
        make_fourbar_trial('white')


def test_central_differences_exact_on_quadratics():
    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0.005, 0.02, size=40))
    coef = np.array([[1.5, -0.3], [2.0, 4.0], [-7.0, 0.25]])     # c0 + c1 t + c2 t^2
    y = coef[0] + coef[1] * t[:, None] + coef[2] * t[:, None] ** 2
    yd, ydd = central_differences(t, y)
    np.testing.assert_allclose(yd, coef[1] + 2.0 * coef[2] * t[:, None], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ydd, np.broadcast_to(2.0 * coef[2], y.shape), rtol=0,
                               atol=1e-6)
    # one-dimensional input and the ends of the four-point second derivative on a cubic
    cubic = t ** 3
    _, ydd = central_differences(t, cubic)
    np.testing.assert_allclose(ydd[[0, -1]], 6.0 * t[[0, -1]], rtol=0, atol=1e-6)


def test_central_differences_second_order():
    # a phase so that no error term vanishes at the ends (sin(w t) has y'''' = 0 at t = 0)
    w, phase = 2.0 * np.pi, 0.3
    errors = []
    for h in (0.01, 0.005):
        t = np.arange(0.0, 1.0 + h / 2, h)
        yd, ydd = central_differences(t, np.sin(w * t + phase))
        e1 = np.abs(yd - w * np.cos(w * t + phase))
        e2 = np.abs(ydd + w ** 2 * np.sin(w * t + phase))
        errors.append([e1[1:-1].max(), e1[[0, -1]].max(), e2[1:-1].max(), e2[[0, -1]].max()])
    ratios = np.array(errors[0]) / np.array(errors[1])
    np.testing.assert_allclose(ratios, 4.0, rtol=0.1)   # interior and ends: second order


def test_central_differences_validation():
    with pytest.raises(ValueError, match='at least 4 samples'):
        central_differences([0.0, 1.0, 2.0], [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match='strictly increasing'):
        central_differences([0.0, 1.0, 1.0, 2.0], np.zeros(4))
    with pytest.raises(ValueError, match='4 samples along axis 0'):
        central_differences([0.0, 1.0, 2.0, 3.0], np.zeros(5))
