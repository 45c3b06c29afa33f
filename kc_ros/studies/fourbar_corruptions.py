"""
The corruption patterns of the four-bar benchmark, applied to the exact markers.

Marker arrays have shape (n_frames, 2, 2): frame, marker (P1, P2), coordinate (x, y), metres.
Only the marker coordinates (x1, y1, x2, y2) are corrupted; the angles are not measured.
The patterns (`PATTERNS`, METHOD.md section 6): none, gaussian noise, stationary sinusoids,
and a nonstationary lumped-mass (soft-tissue-like) artefact with noise.
"""

import numpy as np
from scipy.integrate import solve_ivp

from kc_ros.studies.fourbar_kinematics import FOURBAR, fourbar_kinematics

PATTERNS = ('none', 'gaussian', 'sinusoidal', 'nonstationary')

# Corruption sizes of METHOD.md section 6.
GAUSSIAN_SIGMA = 0.05 * FOURBAR.crank_length    # 5 % of L1 = 0.1 m
SINE_AMPLITUDE = 0.1                            # metres
SINE_FREQUENCIES = (2.5, 3.5, 4.5, 5.5)         # Hz, for x1, y1, x2, y2
LUMPED_NATURAL_FREQUENCY = 8.0                  # Hz
LUMPED_DAMPING_RATIO = 0.1
LUMPED_NOISE_SIGMA = 0.002                      # metres


def corrupt_none(truth, rng):
    """
    Return the true markers unchanged (a writable copy).

    Parameters
    ----------
    truth : Truth
        The exact kinematics.
    rng : numpy.random.Generator
        Unused; present so every corruption has the same signature.

    Returns
    -------
    markers : ndarray, shape (n_frames, 2, 2)
        Metres.

    """
    return np.array(truth.markers)


def corrupt_gaussian(truth, rng, sigma=GAUSSIAN_SIGMA):
    """
    Add i.i.d. gaussian noise to every marker coordinate.

    Parameters
    ----------
    truth : Truth
        The exact kinematics.
    rng : numpy.random.Generator
        Source of the noise.
    sigma : float
        Standard deviation, metres; 0.1 m (5 % of L1) by default.

    Returns
    -------
    markers : ndarray, shape (n_frames, 2, 2)
        Metres.

    """
    return truth.markers + rng.normal(0.0, sigma, size=truth.markers.shape)


def corrupt_sinusoidal(truth, rng, amplitude=SINE_AMPLITUDE, frequencies=SINE_FREQUENCIES):
    """
    Add a stationary sinusoid to each marker coordinate.

    Coordinate k (x1, y1, x2, y2) gets ``amplitude * sin(2 pi f_k t + phi_k)``, with the phases
    phi_k drawn uniform in [0, 2 pi) from ``rng``.

    Parameters
    ----------
    truth : Truth
        The exact kinematics.
    rng : numpy.random.Generator
        Source of the phases.
    amplitude : float
        Metres; 0.1 m by default.
    frequencies : sequence of 4 float
        Hz, for x1, y1, x2, y2; (2.5, 3.5, 4.5, 5.5) by default.

    Returns
    -------
    markers : ndarray, shape (n_frames, 2, 2)
        Metres.

    """
    freq = np.asarray(frequencies, dtype=float).reshape(truth.markers.shape[1:])
    phase = rng.uniform(0.0, 2.0 * np.pi, size=truth.markers.shape[1:])
    arg = 2.0 * np.pi * freq * truth.t[:, None, None] + phase
    return truth.markers + amplitude * np.sin(arg)


def lumped_mass_markers(truth, natural_frequency=LUMPED_NATURAL_FREQUENCY,
                        damping_ratio=LUMPED_DAMPING_RATIO):
    """
    Simulate point masses tied to the true marker points by spring-dampers.

    This is our reading of the paper's Fig. 1b ("lumped point masses connected to the system by
    viscoelastic unions"): each marker is a point mass whose every coordinate obeys

        x'' = -wn^2 (x - p(t)) - 2 zeta wn (x' - p'(t)),   x(t0) = p(t0), x'(t0) = p'(t0),

    driven by the motion p(t) of its true point. It is integrated as the deviation
    d = x - p, d'' = -wn^2 d - 2 zeta wn d' - p''(t), d(t0) = d'(t0) = 0, with the exact p''
    of the mechanism (DOP853, rtol 1e-10, atol 1e-13), and sampled at the frame times.

    Parameters
    ----------
    truth : Truth
        The exact kinematics; its geometry supplies p''(t) between frames.
    natural_frequency : float
        fn, Hz (wn = 2 pi fn); 8 Hz by default.
    damping_ratio : float
        zeta; 0.1 by default.

    Returns
    -------
    markers : ndarray, shape (n_frames, 2, 2)
        Metres.

    """
    if not np.isfinite(natural_frequency) or natural_frequency <= 0.0:
        raise ValueError(f'natural_frequency must be positive, got {natural_frequency!r}')
    if not np.isfinite(damping_ratio) or damping_ratio < 0.0:
        raise ValueError(f'damping_ratio must be non-negative, got {damping_ratio!r}')
    if truth.n_frames < 2:
        return np.array(truth.markers)
    wn = 2.0 * np.pi * natural_frequency
    n_coords = truth.markers[0].size

    def rhs(time, state):
        dev, devd = state[:n_coords], state[n_coords:]
        pdd = fourbar_kinematics(np.array([time]), truth.geometry)[2][0, :n_coords]   # x1 .. y2
        return np.concatenate([devd, -wn ** 2 * dev - 2.0 * damping_ratio * wn * devd - pdd])

    sol = solve_ivp(rhs, (truth.t[0], truth.t[-1]), np.zeros(2 * n_coords), method='DOP853',
                    t_eval=truth.t, rtol=1e-10, atol=1e-13)
    if not sol.success:    # pragma: no cover - a smooth linear ODE; kept to never fail silently
        raise RuntimeError(f'lumped-mass integration failed: {sol.message}')
    deviation = sol.y[:n_coords].T.reshape(truth.markers.shape)
    return truth.markers + deviation


def corrupt_nonstationary(truth, rng, natural_frequency=LUMPED_NATURAL_FREQUENCY,
                          damping_ratio=LUMPED_DAMPING_RATIO, noise_sigma=LUMPED_NOISE_SIGMA):
    """
    Corrupt with a lumped-mass (soft-tissue-like) artefact plus measurement noise.

    The markers are the point masses of :func:`lumped_mass_markers` (our reading of the
    paper's Fig. 1b), to which i.i.d. gaussian noise of ``noise_sigma`` is added.

    Parameters
    ----------
    truth : Truth
        The exact kinematics.
    rng : numpy.random.Generator
        Source of the noise.
    natural_frequency : float
        Hz; 8 Hz by default.
    damping_ratio : float
        0.1 by default.
    noise_sigma : float
        Metres; 2 mm by default (0 gives the bare lumped-mass motion).

    Returns
    -------
    markers : ndarray, shape (n_frames, 2, 2)
        Metres.

    """
    masses = lumped_mass_markers(truth, natural_frequency, damping_ratio)
    return masses + rng.normal(0.0, noise_sigma, size=masses.shape)


_CORRUPTIONS = {
    'none': corrupt_none,
    'gaussian': corrupt_gaussian,
    'sinusoidal': corrupt_sinusoidal,
    'nonstationary': corrupt_nonstationary,
}


def corrupt(truth, pattern, seed=0):
    """
    Corrupt the true markers with one of the benchmark patterns.

    Parameters
    ----------
    truth : Truth
        The exact kinematics.
    pattern : str
        One of ``PATTERNS``: 'none', 'gaussian', 'sinusoidal', 'nonstationary'.
    seed : int or numpy.random.Generator
        Passed to ``np.random.default_rng``; the same seed gives the same markers.

    Returns
    -------
    markers : ndarray, shape (n_frames, 2, 2)
        Corrupted marker positions, metres.

    Raises
    ------
    ValueError
        If ``pattern`` is not one of ``PATTERNS``.

    """
    try:
        function = _CORRUPTIONS[pattern]
    except (KeyError, TypeError):
        valid = ', '.join(repr(p) for p in PATTERNS)
        raise ValueError(
            f'unknown corruption pattern {pattern!r}; valid patterns: {valid}') from None
    return function(truth, np.random.default_rng(seed))
