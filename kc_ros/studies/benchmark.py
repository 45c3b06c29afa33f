"""
The four-bar crank-rocker benchmark, with exact ground truth and its corruptions.

The mechanism (the paper's four-bar, METHOD.md section 6) and its exact truth are
`kc_ros.studies.fourbar_kinematics`.

Marker arrays have shape (n_frames, 2, 2): frame, marker (P1, P2), coordinate (x, y), metres.
Only the marker coordinates (x1, y1, x2, y2) are corrupted; the angles are not measured.

`make_fourbar_trial` builds one trial. The corruptions are
`kc_ros.studies.fourbar_corruptions`, the central differences `kc_ros.studies.differences`;
their names are importable from here.
"""

from kc_ros.studies.differences import central_differences
from kc_ros.studies.fourbar_corruptions import (corrupt, corrupt_gaussian, corrupt_none,
                                                corrupt_nonstationary, corrupt_sinusoidal,
                                                GAUSSIAN_SIGMA, LUMPED_DAMPING_RATIO,
                                                LUMPED_NATURAL_FREQUENCY, LUMPED_NOISE_SIGMA,
                                                lumped_mass_markers, PATTERNS, SINE_AMPLITUDE,
                                                SINE_FREQUENCIES)
from kc_ros.studies.fourbar_kinematics import (COORDINATE_NAMES, DEFAULT_DURATION, DEFAULT_STEP,
                                               FOURBAR, FourBarGeometry, fourbar_truth,
                                               frame_times, MARKER_NAMES, Truth)

__all__ = ['COORDINATE_NAMES', 'DEFAULT_DURATION', 'DEFAULT_STEP', 'FOURBAR', 'FourBarGeometry',
           'GAUSSIAN_SIGMA', 'LUMPED_DAMPING_RATIO', 'LUMPED_NATURAL_FREQUENCY',
           'LUMPED_NOISE_SIGMA', 'MARKER_NAMES', 'PATTERNS', 'SINE_AMPLITUDE',
           'SINE_FREQUENCIES', 'Truth', 'central_differences', 'corrupt', 'corrupt_gaussian',
           'corrupt_none', 'corrupt_nonstationary', 'corrupt_sinusoidal', 'fourbar_truth',
           'frame_times', 'lumped_mass_markers', 'make_fourbar_trial']


def make_fourbar_trial(pattern, seed=0, duration=DEFAULT_DURATION, h=DEFAULT_STEP,
                       geometry=FOURBAR):
    """
    Build one benchmark trial: exact truth and corrupted markers.

    Parameters
    ----------
    pattern : str
        Corruption pattern, one of ``PATTERNS``.
    seed : int
        Seed of the corruption.
    duration : float
        Seconds; frames at 0, h, ..., duration (201 frames for 2 s at 0.01 s).
    h : float
        Sampling step, seconds.
    geometry : FourBarGeometry
        The mechanism; the paper's by default.

    Returns
    -------
    truth : Truth
        Exact kinematics at the frame times.
    markers : ndarray, shape (n_frames, 2, 2)
        Corrupted marker positions, metres.

    """
    truth = fourbar_truth(frame_times(duration, h), geometry)
    return truth, corrupt(truth, pattern, seed)
