"""
The 'auto' parameter values, chosen from the first frames of a stream.

* ``smoother.cutoff_hz: auto``: Winter's residual analysis of the raw marker
  coordinates (`kc_ros.tuning.residual_analysis`) gives the cut-off; with
  ``smoother.damping`` it maps to (gamma, beta) for each step size (the
  paper's stated future work: choosing gamma and beta from the data).
* ``kalman.*: auto`` with ``method: ekf``: maximum likelihood of the filter's
  innovations over a small grid of noise levels and cut-offs (the classical
  choice for an unknown noise model: the innovations of the right model are
  white with the predicted covariance, and their likelihood is largest;
  Mehra 1970), the grid centred on the residual analysis's noise level.
* ``kalman.*: auto`` for the per-coordinate smoother (a lag with kcp, kc, raw):
  the residual analysis's noise level and cut-off, mapped to a jerk noise by
  `kc_ros.kalman.process_noise_from_cutoff`.
"""

import math

import numpy as np

from kc_ros.errors import FrameError
from kc_ros.kalman import cutoff_from_process_noise, process_noise_from_cutoff
from kc_ros.smoother import newmark_from_cutoff
from kc_ros.tuning import residual_analysis

# Provisional (measurement SD m, jerk density m s^-2.5) while 'auto' values are pending.
DEFAULT_NOISE = (0.01, 30.0)
# The noise level never goes below this fraction of the model's length scale.
NOISE_FLOOR = 1e-3
# Grid of the likelihood search: noise multiples and filter cut-offs (Hz).
NOISE_FACTORS = (1.0, 3.0, 10.0)
CUTOFFS_HZ = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
# Highest cut-off used, as a fraction of the sampling rate (below Nyquist with margin).
MAX_CUTOFF_RATIO = 0.4


def _marker_columns(model, held):
    dim = model.dimension
    X = np.array([np.asarray(f[1], float)[:, :dim] for f in held])
    for k, f in enumerate(held):
        if f[2] is not None:
            X[k][np.asarray(f[2], float) <= 0] = np.nan
    return X.reshape(len(held), -1)


def choose(model, params, auto, held, make_pipeline):
    """
    Choose the values of the parameters named in ``auto`` from the held frames.

    Parameters
    ----------
    model : Model
    params : Params
    auto : tuple of str
        Names among `kc_ros.params.AUTO` whose value is 'auto' and used.
    held : list of (t, markers, weights, tag)
        The stream's first frames.
    make_pipeline : callable
        ``make_pipeline(overrides) -> Pipeline`` with lag 0 and no 'auto' value (for the
        likelihood search).

    Returns
    -------
    dict
        The chosen values under their parameter names, plus what was measured:
        ``residual_cutoff_hz``, ``residual_noise`` (m), ``frames``, and for the
        smoother ``smoother.gamma``/``smoother.beta`` at the median step, for the
        Kalman filters ``kalman.cutoff_hz`` (the equivalent cut-off).

    """
    t = np.array([f[0] for f in held], float)
    h = float(np.median(np.diff(t))) if len(t) > 1 else 0.01
    out = {'frames': len(held)}
    try:
        ra = residual_analysis(_marker_columns(model, held), h)
        cutoff, noise = float(ra.cutoff_hz), float(ra.noise_sd)
    except ValueError as exc:      # too few usable samples: keep to the defaults
        out['residual_error'] = str(exc)
        cutoff, noise = 6.0, 0.0
    cutoff = min(cutoff, MAX_CUTOFF_RATIO / h)
    out['residual_cutoff_hz'], out['residual_noise'] = cutoff, noise
    noise = max(noise, NOISE_FLOOR * model.length_scale)
    if 'smoother.cutoff_hz' in auto:
        gamma, beta = newmark_from_cutoff(cutoff, params['smoother.damping'], h)
        out.update({'smoother.cutoff_hz': cutoff, 'smoother.gamma': gamma,
                    'smoother.beta': beta})
    if not any(n.startswith('kalman.') for n in auto):
        return out
    given_sd = None if 'kalman.measurement_noise' in auto else \
        float(params['kalman.measurement_noise'])
    given_jerk = None if 'kalman.process_noise' in auto else \
        float(params['kalman.process_noise'])
    if params['method'] != 'ekf':
        sd = given_sd if given_sd is not None else noise
        jerk = given_jerk if given_jerk is not None else \
            math.sqrt(process_noise_from_cutoff(cutoff, sd, h))
    else:
        sd, jerk, out['likelihood'] = _max_likelihood(held, h, noise, given_sd, given_jerk,
                                                      make_pipeline)
    out['kalman.measurement_noise'], out['kalman.process_noise'] = sd, jerk
    out['kalman.cutoff_hz'] = cutoff_from_process_noise(jerk ** 2, sd, h)
    return out


def _max_likelihood(held, h, noise, given_sd, given_jerk, make_pipeline):
    """The (sd, jerk) of the grid whose EKF innovations are the most likely."""
    sds = [given_sd] if given_sd is not None else [noise * f for f in NOISE_FACTORS]
    best = None
    for sd in sds:
        if given_jerk is not None:
            jerks = [given_jerk]
        else:
            jerks = [math.sqrt(process_noise_from_cutoff(fc, sd, h)) for fc in CUTOFFS_HZ
                     if fc <= MAX_CUTOFF_RATIO / h]
        for jerk in jerks:
            pipe = make_pipeline({'kalman.measurement_noise': sd,
                                  'kalman.process_noise': jerk})
            for t, m, w, _ in held:
                try:
                    pipe.push(t, m, w)
                except FrameError:    # a frame this trial configuration cannot use
                    continue
            score = pipe.ekf.loglik if pipe.ekf.loglik_terms else -np.inf
            if best is None or score > best[2]:
                best = (sd, jerk, float(score))
    return best
