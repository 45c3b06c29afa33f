"""
``kc_bag score``: eta (%) of a processed four-bar bag against its ground truth.
"""

from dataclasses import dataclass

import numpy as np

from kc_ros.bag.common import json_text
from kc_ros.core.errors import BagError, FrameError
from kc_ros.core.metrics import eta, format_eta_table
from kc_ros.core.smoother import WARMUP
from kc_ros.io.bagio import BagReader
from kc_ros.ros.conversions import estimate_arrays_from_trajectory, stamp_to_ns


@dataclass
class ScoreResult:
    """
    eta (%) of the consistent coordinates against the truth.

    Attributes
    ----------
    names : tuple of str
        Coordinate names.
    eta : ndarray, shape (3, n_coords)
        Rows q, qdot, qddot; NaN where the true signal is identically zero.
    frames_scored : int
        Frames matched by stamp, from index ``warmup`` of the estimates on.
    warmup : int
        Leading estimates not scored (the smoother start).
    unmatched : int
        Estimates (after the warm-up) with no truth at their stamp.
    missing : int
        Truth frames (after the first scored stamp) with no estimate.

    """

    path: str
    names: tuple
    eta: np.ndarray
    frames_scored: int
    warmup: int
    unmatched: int
    missing: int

    def as_dict(self):
        """JSON-ready: NaN as None."""
        def num(x):
            return None if not np.isfinite(x) else float(x)
        return {'file': self.path, 'warmup': self.warmup, 'frames_scored': self.frames_scored,
                'unmatched_estimates': self.unmatched, 'truth_without_estimate': self.missing,
                'coordinates': list(self.names),
                'eta_percent': {name: {'q': num(self.eta[0, i]), 'qdot': num(self.eta[1, i]),
                                       'qddot': num(self.eta[2, i])}
                                for i, name in enumerate(self.names)}}

    def format(self):
        """Text table."""
        head = (f'{self.path}: eta (%) of /consistent/coordinates against /truth/coordinates, '
                f'{self.frames_scored} frames matched by stamp, from frame index {self.warmup} '
                f'on (the first {self.warmup} are the smoother start)')
        notes = []
        if self.unmatched:
            notes.append(f'{self.unmatched} estimates without truth')
        if self.missing:
            notes.append(f'{self.missing} truth frames without estimate (dropped frames)')
        rows = [(name, self.eta[:, i]) for i, name in enumerate(self.names)]
        table = format_eta_table(rows, ['q', 'qdot', 'qddot'], 'coordinate')
        return '\n'.join([head] + ([', '.join(notes)] if notes else []) + [table])


def trajectories(reader, topic):
    """Dict stamp ns -> (q, qd, qdd) and the joint names of a JointTrajectory topic."""
    out, names = {}, None
    for _, msg, _, _ in reader.messages(topic):
        ns = stamp_to_ns(msg.header.stamp)
        try:
            got = estimate_arrays_from_trajectory(msg)
        except FrameError as exc:
            raise BagError(f'{reader.path}: {topic} at stamp {ns / 1e9:.9f} s: {exc}') from exc
        if names is None:
            names = got[0]
        elif got[0] != names:
            raise BagError(f'{reader.path}: {topic} at stamp {ns / 1e9:.9f} s: joint names '
                           f'{list(got[0])} differ from the first message {list(names)}')
        out[ns] = got[1:]
    return out, names


def score(path, warmup=WARMUP):
    """
    Score a processed four-bar bag: eta per coordinate of q, qdot, qddot (eq. 13).

    The estimates of ``/consistent/coordinates`` are sorted by stamp; from index
    ``warmup`` on (the smoother start is left out, as in ``kc_ros.studies.study``) each
    is matched to the ``/truth/coordinates`` message of the same stamp.

    Returns
    -------
    ScoreResult

    """
    reader = BagReader(path)
    topics = reader.topics()
    for topic, hint in (('/consistent/coordinates', 'run kc_bag process first'),
                        ('/truth/coordinates', 'only kc_bag fourbar bags carry ground truth')):
        if topic not in topics:
            raise BagError(f'{path}: no topic {topic} ({hint})')
    est, names = trajectories(reader, '/consistent/coordinates')
    truth, truth_names = trajectories(reader, '/truth/coordinates')
    if not est or not truth:
        raise BagError(f'{path}: no messages on /consistent/coordinates or /truth/coordinates')
    if set(truth_names) != set(names):
        raise BagError(f'{path}: coordinates {list(names)} differ from the truth\'s '
                       f'{list(truth_names)}')
    order = [truth_names.index(n) for n in names]
    stamps = sorted(est)[warmup:]
    matched = [ns for ns in stamps if ns in truth]
    if not matched:
        raise BagError(f'{path}: no estimate after the first {warmup} has a truth message '
                       'at its stamp')
    true = [np.array([truth[ns][i][order] for ns in matched]) for i in range(3)]
    got = [np.array([est[ns][i] for ns in matched]) for i in range(3)]
    values = np.array([eta(true[i], got[i]) for i in range(3)])
    missing = sum(1 for ns in truth if ns >= stamps[0] and ns not in est) if stamps else 0
    return ScoreResult(str(path), tuple(names), values, len(matched), warmup,
                       len(stamps) - len(matched), missing)


def run(args):
    """``kc_bag score``."""
    result = score(args.input)
    print(json_text(result.as_dict()) if args.json else result.format())
    return 0
