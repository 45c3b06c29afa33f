"""
A generated family of trials with exact truth, to validate the 'auto' values beyond the
shipped examples.

Members are of two kinds:

* ``fourbar``: a planar crank-rocker of random link lengths (each in 0.2-10 m, Grashof with
  the crank shortest, transmission angle kept within 25-155 degrees so that no member is near
  a toggle), a random orientation of the ground line, and a crank turning at a constant or a
  varying speed. Its truth is `kc_ros.studies.fourbar_kinematics` taken along the crank
  angle (speed 1, so q' and q'' are d/dtheta) and composed with the crank law by the chain
  rule: qd = q' thetad, qdd = q'' thetad^2 + q' thetadd, exact.
* ``openchain``: the leg of `kc_ros.studies.openchain_leg` scaled in space (thigh 0.2-10 m)
  and in time (its motion 0.5-2 times as fast), exact as well.

Corruptions (`NOISES`), of a level drawn in 0.1-10 % of a reference length (the crank for the
four-bar, as the paper's 5 % of L1; the thigh for the chain): white Gaussian noise of that
SD; a sinusoid per coordinate (2-8 Hz, random phase) of that RMS; a soft-tissue wobble, each
marker a point mass on a spring-damper (4-12 Hz, damping 0.05-0.3) driven by the exact
motion, scaled to that RMS, plus white noise of a tenth of it. Trials last 2-30 s at 100 Hz.

`family(n, seed)` lists the members, each `Member` builds its trial (`Member.trial`).
"""

from dataclasses import dataclass, field, replace
import time

import numpy as np
from scipy import signal

from kc_ros.core.metrics import eta
from kc_ros.core.model import model_from_dict
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import Pipeline
from kc_ros.core.smoother import WARMUP
from kc_ros.studies.fourbar_kinematics import FourBarGeometry, fourbar_kinematics
from kc_ros.studies.openchain_leg import KNEE_IN_THIGH, openchain_truth
from kc_ros.studies.openchain_models import openchain_model_dict, truth_coordinates

KINDS = ('fourbar', 'openchain')
NOISES = ('gaussian', 'sinusoidal', 'wobble')
LINK_RANGE = (0.2, 10.0)          # metres, every link of a four-bar and the chain's thigh
LEVEL_RANGE = (0.001, 0.1)        # corruption level, fraction of the reference length
DURATION_RANGE = (2.0, 30.0)      # seconds
CRANK_TURNS_RANGE = (0.3, 2.0)    # crank speed, turns per second
TIME_SCALE_RANGE = (0.5, 2.0)     # open chain: how much faster than `openchain_leg` it moves
TRANSMISSION_RANGE_DEG = (25.0, 155.0)
SINE_RANGE_HZ = (2.0, 8.0)
WOBBLE_RANGE_HZ = (4.0, 12.0)
WOBBLE_DAMPING_RANGE = (0.05, 0.3)
STEP = 0.01
THIGH = -KNEE_IN_THIGH[1]         # the chain's reference length before scaling, metres


@dataclass(frozen=True, eq=False)
class Trial:
    """
    One generated trial.

    Attributes
    ----------
    model : Model
        The kc_ros model of the member's mechanism (no calibration needed).
    t : ndarray, shape (n_frames,)
    markers : ndarray, shape (n_frames, n_markers, 3)
        Corrupted markers in the model's marker order, metres (z = 0).
    q, qd, qdd : ndarray, shape (n_frames, n_coords)
        Exact coordinates in the model's order and their derivatives.
    reference_length : float
        Metres, the length the corruption level is a fraction of.

    """

    model: object
    t: np.ndarray
    markers: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    reference_length: float


@dataclass(frozen=True)
class Member:
    """
    One member of the family: everything its trial is made from.

    Attributes
    ----------
    index : int
    kind : str
        One of `KINDS`.
    noise : str
        One of `NOISES`.
    level : float
        Corruption level, fraction of the reference length.
    duration : float
        Seconds.
    seed : int
        Seed of the corruption (and of the chain's motion).
    geometry : FourBarGeometry or None
        The four-bar (crank speed 1, the law is `crank`), None for the chain.
    crank : tuple of float
        Four-bar crank law (omega rad/s, relative speed variation a, its frequency Hz, its
        phase rad): thetad = omega (1 + a sin(2 pi f t + phi)); a = 0 is a constant speed.
    scale : float
        Open chain: spatial scale (thigh = 0.42 m times it).
    time_scale : float
        Open chain: the motion runs this many times faster than `openchain_truth`'s.

    """

    index: int
    kind: str
    noise: str
    level: float
    duration: float
    seed: int
    geometry: FourBarGeometry = None
    crank: tuple = (2.0 * np.pi, 0.0, 0.0, 0.0)
    scale: float = 1.0
    time_scale: float = 1.0
    corruption: dict = field(default_factory=dict)

    @property
    def label(self):
        """A short description for a table row."""
        if self.kind == 'fourbar':
            g = self.geometry
            speed = 'const' if self.crank[1] == 0 else f'var{self.crank[1]:.2f}'
            shape = (f'L0 {g.ground_length:.2f} L1 {g.crank_length:.2f} '
                     f'L2 {g.coupler_length:.2f} L3 {g.rocker_length:.2f} '
                     f'w {self.crank[0]:+.1f} {speed}')
        else:
            shape = f'thigh {THIGH * self.scale:.2f} x{self.time_scale:.2f} speed'
        return (f'#{self.index:<3d} {self.kind:<9} {self.noise:<10} {100 * self.level:5.2f}% '
                f'{self.duration:4.1f}s {shape}')

    def trial(self):
        """Build the member's `Trial` (model, truth, corrupted markers)."""
        if self.kind == 'fourbar':
            model, t, q, qd, qdd = _fourbar(self)
            reference = self.geometry.crank_length
        else:
            model, t, q, qd, qdd = _openchain(self)
            reference = THIGH * self.scale
        dim = model.dimension
        clean = q[:, :model.n_markers * dim].reshape(len(t), model.n_markers, dim)
        accel = qdd[:, :model.n_markers * dim].reshape(clean.shape)
        rng = np.random.default_rng(self.seed)
        markers = clean + _corruption(self, t, accel, self.level * reference, rng)
        padded = np.zeros(markers.shape[:2] + (3,))
        padded[..., :dim] = markers
        return Trial(model, t, padded, q, qd, qdd, reference)


def fourbar_model_dict(geometry):
    """The kc_ros model dictionary of a four-bar, laid out as ``config/fourbar.yaml``."""
    g = geometry
    return {'name': 'fourbar_family', 'dimension': 2, 'markers': ['P1', 'P2'],
            'fixed': {'A': list(g.pivot_a), 'B': list(g.pivot_b)}, 'points': {},
            'links': [['A', 'P1', g.crank_length], ['P1', 'P2', g.coupler_length],
                      ['B', 'P2', g.rocker_length]],
            'bodies': {}, 'angles': {'crank': {'vector': ['A', 'P1']},
                                     'rocker': {'vector': ['B', 'P2']}},
            'drivers': ['crank'], 'weights': {}}


def crank_law(t, omega, variation, frequency, phase):
    """Crank angle, speed and acceleration: thetad = omega (1 + a sin(2 pi f t + phi))."""
    w = 2.0 * np.pi * frequency
    if variation == 0.0 or w == 0.0:
        return omega * t, np.full_like(t, omega), np.zeros_like(t)
    arg = w * t + phase
    theta = omega * t - omega * variation / w * (np.cos(arg) - np.cos(phase))
    return theta, omega * (1.0 + variation * np.sin(arg)), omega * variation * w * np.cos(arg)


def _fourbar(member):
    t = STEP * np.arange(int(round(member.duration / STEP)) + 1)
    theta, thetad, thetadd = crank_law(t, *member.crank)
    # Along the crank angle at unit speed, q' = dq/dtheta and q'' = d2q/dtheta2 (thetadd 0).
    q, dq, ddq = fourbar_kinematics(theta, member.geometry)
    qd = dq * thetad[:, None]
    qdd = ddq * thetad[:, None] ** 2 + dq * thetadd[:, None]
    model = model_from_dict(fourbar_model_dict(member.geometry), f'<family #{member.index}>')
    return model, t, q, qd, qdd


def _scaled_dict(scale):
    d = openchain_model_dict()
    cal = d['calibration']
    cal['distances'] = [[a, b, scale * x] for a, b, x in cal['distances']]
    cal['shapes'] = {k: (scale * np.asarray(v)).tolist() for k, v in cal['shapes'].items()}
    return d


def _openchain(member):
    k, s = member.time_scale, member.scale
    # The leg's motion sampled at k h over k T, then replayed k times faster.
    n = int(round(member.duration / STEP))
    base = openchain_truth(n * STEP * k, STEP * k, member.seed)
    lin = np.array([1.0, 1.0, 0.0, 0.0, 0.0])      # pelvis translations scale in space
    joint = lambda x, p: x * (s * lin + (1.0 - lin)) * k ** p   # noqa: E731
    truth = replace(base, t=base.t / k, q=joint(base.q, 0), qd=joint(base.qd, 1),
                    qdd=joint(base.qdd, 2), markers=s * base.markers,
                    marker_velocities=s * k * base.marker_velocities,
                    marker_accelerations=s * k * k * base.marker_accelerations,
                    points=s * base.points, point_velocities=s * k * base.point_velocities,
                    point_accelerations=s * k * k * base.point_accelerations)
    model = model_from_dict(_scaled_dict(s), f'<family #{member.index}>')
    return (model, truth.t, truth_coordinates(truth, model, 0),
            truth_coordinates(truth, model, 1), truth_coordinates(truth, model, 2))


def _corruption(member, t, accel, size, rng):
    """The deviation of the markers from the truth, shape of ``accel``; RMS about ``size``."""
    c = member.corruption
    if member.noise == 'gaussian':
        return rng.normal(0.0, size, accel.shape)
    if member.noise == 'sinusoidal':
        f = np.asarray(c['frequencies']).reshape(accel.shape[1:])
        phase = rng.uniform(0.0, 2.0 * np.pi, accel.shape[1:])
        return np.sqrt(2.0) * size * np.sin(2.0 * np.pi * f * t[:, None, None] + phase)
    # Soft tissue: d'' + 2 zeta wn d' + wn^2 d = -p''(t), from rest, p'' linear between frames.
    wn = 2.0 * np.pi * c['frequency']
    system = signal.lti([[0.0, 1.0], [-wn ** 2, -2.0 * c['damping'] * wn]], [[0.0], [-1.0]],
                        [[1.0, 0.0]], [[0.0]])
    cols = accel.reshape(len(t), -1)
    dev = np.column_stack([signal.lsim(system, cols[:, j], t)[1] for j in range(cols.shape[1])])
    rms = np.sqrt(np.mean(dev ** 2))
    dev *= size / rms if rms > 0 else 0.0
    return dev.reshape(accel.shape) + rng.normal(0.0, 0.1 * size, accel.shape)


def _loguniform(rng, lo, hi):
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def transmission_range(ground, crank, coupler, rocker):
    """The extreme transmission angles (radians) of a crank-rocker over a crank turn."""
    d = np.array([ground - crank, ground + crank])
    cos_mu = (coupler ** 2 + rocker ** 2 - d ** 2) / (2.0 * coupler * rocker)
    return np.arccos(np.clip(cos_mu, -1.0, 1.0))


def random_fourbar(rng):
    """A Grashof crank-rocker with every link in `LINK_RANGE`, away from toggle."""
    lo_mu, hi_mu = np.radians(TRANSMISSION_RANGE_DEG)
    while True:
        lengths = sorted(_loguniform(rng, *LINK_RANGE) for _ in range(4))
        crank, others = lengths[0], lengths[1:]
        rng.shuffle(others)
        ground, coupler, rocker = others
        if lengths[0] + lengths[3] >= lengths[1] + lengths[2]:
            continue    # not Grashof: the crank cannot turn fully
        mu = transmission_range(ground, crank, coupler, rocker)
        if not (np.all(np.isfinite(mu)) and mu.min() > lo_mu and mu.max() < hi_mu):
            continue
        angle = rng.uniform(0.0, 2.0 * np.pi)
        try:
            return FourBarGeometry(pivot_a=(0.0, 0.0),
                                   pivot_b=(ground * np.cos(angle), ground * np.sin(angle)),
                                   crank_length=crank, coupler_length=coupler,
                                   rocker_length=rocker, crank_speed=1.0,
                                   crank_phase=rng.uniform(0.0, 2.0 * np.pi))
        except ValueError:     # assembles with a toggle: draw again
            continue


def _member(index, rng, kind, noise, duration_range):
    level = _loguniform(rng, *LEVEL_RANGE)
    duration = float(rng.uniform(*duration_range))
    seed = int(rng.integers(2 ** 31))
    if noise == 'sinusoidal':
        corruption = {'frequencies': tuple(rng.uniform(*SINE_RANGE_HZ, 18))}
    elif noise == 'wobble':
        corruption = {'frequency': float(rng.uniform(*WOBBLE_RANGE_HZ)),
                      'damping': float(rng.uniform(*WOBBLE_DAMPING_RANGE))}
    else:
        corruption = {}
    common = dict(index=index, kind=kind, noise=noise, level=level, duration=duration,
                  seed=seed)
    if kind == 'fourbar':
        geometry = random_fourbar(rng)
        omega = 2.0 * np.pi * float(rng.uniform(*CRANK_TURNS_RANGE)) * rng.choice([-1.0, 1.0])
        varying = rng.random() < 0.5
        crank = (omega, float(rng.uniform(0.2, 0.6)) if varying else 0.0,
                 float(rng.uniform(0.1, 0.5)), float(rng.uniform(0.0, 2.0 * np.pi)))
        if noise == 'sinusoidal':
            corruption = {'frequencies': corruption['frequencies'][:4]}
        return Member(geometry=geometry, crank=crank, corruption=corruption, **common)
    return Member(scale=_loguniform(rng, LINK_RANGE[0] / THIGH, LINK_RANGE[1] / THIGH),
                  time_scale=_loguniform(rng, *TIME_SCALE_RANGE), corruption=corruption,
                  **common)


def family(n=24, seed=0, duration_range=DURATION_RANGE, kinds=KINDS, noises=NOISES):
    """
    The seeded list of ``n`` members: kinds and noise types in turn, the rest drawn.

    Parameters
    ----------
    n : int
        Number of members.
    seed : int
        Seed of the draw; the same seed gives the same family.
    duration_range : (float, float)
        Trial lengths, seconds (uniform).
    kinds, noises : sequence of str
        Subsets of `KINDS` and `NOISES`, cycled through.

    Returns
    -------
    list of Member

    """
    rng = np.random.default_rng(seed)
    combos = [(k, z) for z in noises for k in kinds]
    return [_member(i, rng, *combos[i % len(combos)], duration_range) for i in range(n)]


# -- scoring against the paper's KCP-Newmark(3.5, 40) -----------------------------------------
# The configurations compared: the paper's, and the two 'auto' choices under test.
METHODS = {
    'paper': {'method': 'kcp', 'smoother.gamma': 3.5, 'smoother.beta': 40.0},
    'kcp-auto': {'method': 'kcp', 'smoother.cutoff_hz': 'auto'},
    'ekf-auto': {'method': 'ekf', 'kalman.measurement_noise': 'auto',
                 'kalman.process_noise': 'auto'},
}
# Targets: the largest ratio to the paper's eta on q, qd, qdd.
TARGETS = {'kcp-auto': (1.1, 1.1, 1.1), 'ekf-auto': (1.0, 0.5, 0.5)}


def level_eta(true, est):
    """The mean over the coordinates of eta (percent), after the smoother's warm-up."""
    e = eta(true[WARMUP:], est[WARMUP:])
    return float(np.nanmean(e))


def evaluate(member, methods=None, trial=None):
    """
    Run a member's trial with each configuration and score it against the truth.

    Parameters
    ----------
    member : Member
    methods : dict, optional
        Name -> parameter overrides; `METHODS` by default.
    trial : Trial, optional
        The member's trial if already built.

    Returns
    -------
    dict
        Name -> {'eta': ndarray (3,) (q, qd, qdd, percent), 'tuned': the 'auto' values
        chosen (`Pipeline.tuned`), 'dropped': frames dropped, 'seconds': run time}.

    """
    trial = trial or member.trial()
    out = {}
    for name, over in (methods or METHODS).items():
        start = time.perf_counter()
        pipe = Pipeline(trial.model, load_params(None, dict(over)))
        tr = pipe.run(trial.t, trial.markers)
        seconds = time.perf_counter() - start
        if len(tr.t) != len(trial.t):    # a dropped frame: score nothing rather than shift
            scores = np.full(3, np.inf)
        else:
            scores = np.array([level_eta(a, b) for a, b in
                               ((trial.q, tr.q), (trial.qd, tr.qd), (trial.qdd, tr.qdd))])
        out[name] = {'eta': scores, 'tuned': dict(pipe.tuned), 'dropped': len(tr.dropped),
                     'seconds': seconds}
    return out


def ratios(scores, reference='paper'):
    """Name -> ndarray (3,) of eta over the reference's eta, for every other name."""
    ref = scores[reference]['eta']
    return {k: v['eta'] / ref for k, v in scores.items() if k != reference}


def meets(name, ratio, margin=1.0):
    """True when ``ratio`` (q, qd, qdd) is within ``margin`` times the target of ``name``."""
    return bool(np.all(np.asarray(ratio) <= margin * np.asarray(TARGETS[name])))
