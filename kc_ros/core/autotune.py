"""
The 'auto' parameter values, chosen from the first frames of a stream.

* ``smoother.cutoff_hz: auto`` (the paper's stated future work: choosing gamma
  and beta from the data): the cut-off and damping ratio of a grid whose
  consistent output (Newmark + the projection, run on the held frames) best
  predicts the raw markers PREDICTION_HORIZON_S ahead, a cross-validation
  (`_best_prediction`); they map to (gamma, beta) for each step size.
  Winter's residual analysis (`kc_ros.core.tuning.residual_analysis`) is reported
  beside it: it finds the best zero-lag cut-off, which is too high for a
  causal filter under heavy noise (its lag costs more than the noise it
  passes).
* ``kalman.*: auto`` with ``method: ekf``: maximum likelihood of the filter's
  innovations over a small grid of noise levels and cut-offs (the classical
  choice for an unknown noise model: the innovations of the right model are
  white with the predicted covariance, and their likelihood is largest;
  Mehra 1970), the grid centred on the residual analysis's noise level.
* ``kalman.*: auto`` for the per-coordinate smoother (a lag with kcp, kc, raw):
  the residual analysis's noise level and cut-off, mapped to a jerk noise by
  `kc_ros.core.kalman.process_noise_from_cutoff`.

A second noise level is measured on the model, not on the motion: the raw markers'
violation of the known distances (`constraint_noise`: the RMS of
|x_i - x_j| - L per measured end, the SD of a marker coordinate along the links), which a
fast motion does not inflate and a coloured corruption (sinusoids, soft-tissue wobble) does
not hide. The residual analysis sees only white noise: its intercept is far below the
constraint level when the corruption is coloured (`COLOURED_RATIO`). Both searches then
assume what does not hold (white noise, so that the markers ahead and the innovations are
independent of the estimate: a filter that follows a sinusoid predicts it well), and fall
back to a conservative choice instead, reported as ``fallback`` with the reason: the paper's
Newmark pair (`FALLBACK_NEWMARK`, as a cut-off and damping at its 100 Hz) for the smoother
when its output predicts the markers closer than the corruption's size or when the prior
predicts them nearly as well as the corruption allows (`PRIOR_PREDICTS`). For the EKF no safe
prior was found on the family (a fixed cut-off lags a fast motion so much that the EKF
leaves it; the smoothest cut-off near the best likelihood did the same): the likelihood
choice is kept and ``fallback`` says it is not safe.
"""

import math

import numpy as np

from kc_ros.core.errors import FrameError
from kc_ros.core.frames import time_step
from kc_ros.core.kalman import cutoff_from_process_noise, process_noise_from_cutoff
from kc_ros.core.smoother import cutoff_from_newmark, newmark_from_cutoff
from kc_ros.core.tuning import residual_analysis

# The parameters an 'auto' choice sets (smoother.damping with smoother.cutoff_hz).
CHOSEN = ('smoother.cutoff_hz', 'smoother.damping', 'kalman.measurement_noise',
          'kalman.process_noise')
# Provisional (measurement SD m, jerk density m s^-2.5) while 'auto' values are pending.
DEFAULT_NOISE = (0.01, 30.0)
# The noise level never goes below this fraction of the model's length scale.
NOISE_FLOOR = 1e-3
# Grid of the likelihood search: noise multiples and filter cut-offs (Hz).
NOISE_FACTORS = (1.0, 3.0, 10.0)
CUTOFFS_HZ = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
# Highest cut-off used, as a fraction of the sampling rate (below Nyquist with margin).
MAX_CUTOFF_RATIO = 0.4
# Grid of the Newmark search (the cut-off and damping ratio of smoother.cutoff_hz: auto),
# and how far ahead its output predicts the markers, seconds; the first frames of a
# trial are not scored (the filter starts from rest).
SMOOTHER_CUTOFFS_HZ = (0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0, 13.0, 16.0,
                       20.0, 30.0)
SMOOTHER_DAMPINGS = (0.5, 0.707, 1.0)
PREDICTION_HORIZON_S = 0.03
_PREDICTION_BURN_IN = 10
# The corruption is taken as coloured when the residual analysis's (white) noise level is
# below this fraction of the constraint noise level (white noise: both agree within ~10 %).
COLOURED_RATIO = 0.5
# The fewest distance residuals `constraint_noise` estimates a level from.
MIN_CONSTRAINT_SAMPLES = 20
# The smoother's prior when no data-driven choice is safe: the paper's (gamma, beta) at its
# step size (2.57 Hz, damping 0.24).
FALLBACK_NEWMARK = (3.5, 40.0, 0.01)
# Under a coloured corruption the smoother keeps that prior where it predicts the markers
# within this multiple of the corruption's variance (dimension x constraint level^2). On
# the family (bench/auto_family.py, seeds 0-2) the members whose 'auto' choice missed 1.1x
# the paper's error had the prior at 1.2-7.0 of it, those where the choice gained most at
# 9.8 and above.
PRIOR_PREDICTS = 8.0


def _marker_columns(model, held):
    dim = model.dimension
    X = np.array([np.asarray(f[1], float)[:, :dim] for f in held])
    for k, f in enumerate(held):
        if f[2] is not None:
            X[k][np.asarray(f[2], float) <= 0] = np.nan
    return X.reshape(len(held), -1)


def constraint_noise(model, held):
    """
    The SD of a marker coordinate from the raw markers' violation of the known distances.

    For a distance between two markers (or a marker and a fixed point) of length L, the
    residual |x_i - x_j| - L is, to first order, the difference of the two ends' noise
    along the link: variance 2 sigma^2 (sigma^2 with a fixed end). The level is
    sqrt(mean(r^2 / k)) over the frames and distances (k measured ends), the largest 1 %
    left out (glitches); distances to unmeasured points or of open length do not count.

    Returns
    -------
    float or None
        Metres; None with fewer than `MIN_CONSTRAINT_SAMPLES` residuals.

    """
    dim = model.dimension
    X = np.array([np.asarray(f[1], float)[:, :dim] for f in held])
    for k, f in enumerate(held):
        if f[2] is not None:
            X[k][np.asarray(f[2], float) <= 0] = np.nan
    n_markers, n_points = model.n_markers, model.n_points
    fixed = np.asarray(model.fixed, float).reshape(-1, 3)[:, :dim]
    samples = []
    for (i, j), length in zip(model.constraints.pairs, model.constraints.lengths):
        if not np.isfinite(length) or n_markers <= i < n_points or n_markers <= j < n_points:
            continue
        ends = [X[:, p] if p < n_markers else fixed[p - n_points] for p in (i, j)]
        r = np.linalg.norm(ends[0] - ends[1], axis=-1) - length
        samples.append(r[np.isfinite(r)] ** 2 / (int(i < n_markers) + int(j < n_markers)))
    samples = np.sort(np.concatenate(samples)) if samples else np.array([])
    if samples.size < MIN_CONSTRAINT_SAMPLES:
        return None
    return float(np.sqrt(np.mean(samples[:int(math.ceil(0.99 * samples.size))])))


def choose(model, params, auto, held, make_pipeline):
    """
    Choose the values of the parameters named in ``auto`` from the held frames.

    Parameters
    ----------
    model : Model
    params : Params
    auto : tuple of str
        Names among `kc_ros.core.params.AUTO` whose value is 'auto' and used.
    held : list of (t, markers, weights, tag)
        The stream's first frames.
    make_pipeline : callable
        ``make_pipeline(overrides) -> Pipeline`` with lag 0 and no 'auto' value (for the
        likelihood search).

    Returns
    -------
    dict
        The chosen values under their parameter names, plus what was measured:
        ``residual_cutoff_hz``, ``residual_noise`` (m), ``constraint_noise`` (m, when the
        model has known distances between measured points), ``frames``, and for the
        smoother ``smoother.gamma``/``smoother.beta`` at the median step, for the
        Kalman filters ``kalman.cutoff_hz`` (the equivalent cut-off); ``fallback`` (the
        reason) when prior values replaced the searches.

    """
    t = np.array([f[0] for f in held], float)
    # steps rounded as the estimators round them: no choice depends on a stamp's last bit
    h = float(np.median([time_step(b, a) for a, b in zip(t[:-1], t[1:])])) \
        if len(t) > 1 else 0.01
    out = {'frames': len(held)}
    try:
        ra = residual_analysis(_marker_columns(model, held), h)
        cutoff, noise = float(ra.cutoff_hz), float(ra.noise_sd)
    except ValueError as exc:      # too few usable samples: keep to the defaults
        out['residual_error'] = str(exc)
        cutoff, noise = 6.0, 0.0
    cutoff = min(cutoff, MAX_CUTOFF_RATIO / h)
    out['residual_cutoff_hz'], out['residual_noise'] = cutoff, noise
    level = constraint_noise(model, held)
    coloured = level is not None and noise < COLOURED_RATIO * level
    if level is not None:
        # Reported, not used as the EKF's centre: centring the grid on it measured worse on
        # the family (29 % of members meeting the targets against 38 %, bench/auto_family.py).
        out['constraint_noise'] = level
    if coloured:
        out['fallback'] = (f'coloured corruption: white-noise level {out["residual_noise"]:.3g}'
                           f' m, constraint level {level:.3g} m; '
                           + ('the likelihood assumes white noise, its choice is not safe'
                              if params['method'] == 'ekf' else "the paper's Newmark pair"))
    noise = max(noise, NOISE_FLOOR * model.length_scale)
    if 'smoother.cutoff_hz' in auto:
        fc, damping, out['prediction_error'], score = _best_prediction(held, h, make_pipeline)
        if coloured:
            # The cross-validation's choice is not safe: a filter that follows a sinusoid
            # predicts it well. The prior is kept where the output predicts the markers
            # closer than the corruption's own size (it follows the corruption), and where
            # the prior itself predicts them within PRIOR_PREDICTS of the corruption's
            # variance (its lag costs little against what the corruption costs).
            prior = tuple(float(x) for x in cutoff_from_newmark(*FALLBACK_NEWMARK))
            out['prior_prediction_error'] = score(*prior)
            variance = model.dimension * level ** 2
            if (out['prediction_error'] < COLOURED_RATIO ** 2 * variance
                    or out['prior_prediction_error'] < PRIOR_PREDICTS * variance):
                fc, damping = prior
            elif params['method'] != 'ekf' and 'kalman.process_noise' not in auto:
                del out['fallback']
        gamma, beta = newmark_from_cutoff(fc, damping, h)
        out.update({'smoother.cutoff_hz': fc, 'smoother.damping': damping,
                    'smoother.gamma': gamma, 'smoother.beta': beta})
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


def chosen_parameters(tuned):
    """The parameter values an 'auto' choice fixed (to give them as numbers)."""
    return {k: v for k, v in tuned.items() if k in CHOSEN}


def prediction_horizon(h):
    """Frames ahead of the prediction score: about PREDICTION_HORIZON_S seconds, >= 1."""
    return max(1, int(round(PREDICTION_HORIZON_S / h)))


def prediction_error(estimates, held, ahead):
    """
    Mean squared error of predicting the raw markers ``ahead`` frames on (m^2).

    Each consistent frame n predicts its markers at frame n + ahead as
    p + s v + s^2 a / 2, s = t[n + ahead] - t[n]; the pairs where the marker is seen
    (finite, weight > 0) are scored, the largest 1 % left out (glitches).
    """
    errors = []
    for k in range(_PREDICTION_BURN_IN, len(estimates) - ahead):
        e, (t1, m1, w1, _) = estimates[k], held[k + ahead]
        s = time_step(t1, e.t)
        n = m1.shape[0]
        dim = m1.shape[1] if m1.shape[1] < 3 else 3
        pred = (e.points[:n, :dim] + s * e.point_velocities[:n, :dim]
                + 0.5 * s * s * e.point_accelerations[:n, :dim])
        d = np.sum((np.asarray(m1, float)[:, :dim] - pred) ** 2, axis=1)
        ok = np.isfinite(d)
        if w1 is not None:
            ok &= np.asarray(w1, float) > 0
        errors.append(d[ok])
    errors = np.concatenate(errors) if errors else np.array([])
    if errors.size < 10:
        return np.inf
    errors = np.sort(errors)[:int(math.ceil(0.99 * errors.size))]
    return float(np.mean(errors))


def _best_prediction(held, h, make_pipeline):
    """
    The (cut-off, damping) of the grid whose consistent output best predicts the markers.

    A cross-validation: the raw marker ``ahead`` frames on carries noise independent of
    the estimate at frame n, so its expected squared error is the noise variance plus the
    error of predicting the true marker from the estimate's position, velocity and
    acceleration, which is what the choice should make small.
    """
    ahead = prediction_horizon(h)
    cutoffs = [fc for fc in SMOOTHER_CUTOFFS_HZ if fc <= MAX_CUTOFF_RATIO / h]
    scores = {}

    def score(fc, damping):
        if (fc, damping) not in scores:
            pipe = make_pipeline({'smoother.cutoff_hz': fc, 'smoother.damping': damping})
            estimates = []
            for t, m, w, _ in held:
                try:
                    estimates += pipe.push(t, m, w)
                except FrameError:
                    continue
            # a frame dropped makes the run not comparable
            scores[fc, damping] = prediction_error(estimates, held, ahead) \
                if len(estimates) == len(held) else np.inf
        return scores[fc, damping]

    # Coarse to fine: every cut-off at the highest damping, then every damping at the best
    # cut-off and its two neighbours (22 runs where the full grid has 42).
    if not cutoffs:
        return 6.0, 0.707, np.inf, score
    first = min(range(len(cutoffs)), key=lambda i: score(cutoffs[i], SMOOTHER_DAMPINGS[-1]))
    for i in range(max(first - 1, 0), min(first + 2, len(cutoffs))):
        for damping in SMOOTHER_DAMPINGS:
            score(cutoffs[i], damping)
    (fc, damping), best = min(scores.items(), key=lambda kv: kv[1])
    return fc, damping, best, score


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
