"""
``kc_bag fourbar``: the four-bar benchmark of METHOD.md as a bag, with its ground truth.
"""

import math

import numpy as np

from kc_ros.bag.common import CLOUD, INPUT_TOPIC, TRUTH_TOPICS
from kc_ros.core.errors import ParamError
from kc_ros.core.model import load_model
from kc_ros.core.params import config_path
from kc_ros.io.bagio import BagWriter
from kc_ros.io.cdr import FrameEncoder
from kc_ros.io.layout import NS_PER_S
from kc_ros.studies.benchmark import make_fourbar_trial, PATTERNS


def fourbar(out_path, noise, seed=0, duration=2.0, force=False, frame_id='world'):
    """
    Write the four-bar benchmark (METHOD.md section 6) as a bag.

    ``/markers``: the corrupted markers P1, P2 (PointCloud2, float64, z = 0);
    ``/truth/markers``, ``/truth/velocities``, ``/truth/accelerations`` (PointCloud2
    in the layout of the consistent outputs) and ``/truth/coordinates``
    (JointTrajectory of all coordinates). Frame k is stamped (and logged) at
    ``round(t_k * 1e9)`` ns, ``t_k = 0.01 k`` s.

    Parameters
    ----------
    out_path : str or Path
    noise : str
        One of ``kc_ros.studies.benchmark.PATTERNS``.
    seed : int
        Seed of the corruption (the core study's ``seed``).
    duration : float
        Seconds; 2 s (201 frames) is the paper's trial.
    force : bool
        Overwrite an existing ``out_path``.

    Returns
    -------
    int
        Number of frames written.

    """
    if noise not in PATTERNS:
        raise ParamError(f'noise: must be one of {", ".join(PATTERNS)}, got {noise!r}')
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ParamError(f'duration: must be a positive number of seconds, got {duration!r}')
    writer = BagWriter(out_path, force=force)   # refuse an existing file before the work
    with writer:
        truth, markers = make_fourbar_trial(noise, seed=seed, duration=duration)
        model = load_model(config_path('fourbar.yaml'))
        encoder = FrameEncoder(model)
        writer.add_topic(INPUT_TOPIC, CLOUD)
        for topic, msg_type in TRUTH_TOPICS.items():
            writer.add_topic(topic, msg_type)
        n = truth.n_frames

        def planar(a):   # (n, 2, 2) -> (n, 2, 3), z = 0
            return np.concatenate([a, np.zeros(a.shape[:2] + (1,))], axis=2)

        clouds = {INPUT_TOPIC: planar(markers), '/truth/markers': planar(truth.markers),
                  '/truth/velocities': planar(truth.marker_velocities),
                  '/truth/accelerations': planar(truth.marker_accelerations)}
        for k in range(n):
            ns = round(float(truth.t[k]) * NS_PER_S)
            head = encoder.header(ns, frame_id)
            for topic, values in clouds.items():
                writer.write_serialized(topic, encoder.cloud(head, values[k]), ns, ns)
            writer.write_serialized('/truth/coordinates', encoder.trajectory(
                head, truth.q[k], truth.qd[k], truth.qdd[k]), ns, ns)
    return n


def run(args):
    """``kc_bag fourbar``."""
    n = fourbar(args.output, args.noise, seed=args.seed, duration=args.duration,
                force=args.force, frame_id=args.frame_id)
    print(f'{args.output}: four-bar, {args.noise} corruption, seed {args.seed}, {n} frames')
    return 0
