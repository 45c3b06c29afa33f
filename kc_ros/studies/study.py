"""
The paper's four-bar study: eta tables like its Table 1, from one command.

For each corruption pattern, eta (eq. 13, percent) per coordinate for q, qdot
and qddot, KC against KCP, with the derivatives taken

* by central differences (the paper's Fig. 2a: no smoothing),
* by the causal Newmark scheme with (gamma, beta) = (3.5, 40) (Fig. 2b, Table 1),
* by the Newmark scheme defined by a cut-off frequency and damping ratio.

Run it as ``kc_benchmark`` (``--help`` for options).
"""

import argparse
import sys

import numpy as np

from kc_ros.core.metrics import eta
from kc_ros.core.model import load_model, raw_coordinates
from kc_ros.core.params import config_path, load_params
from kc_ros.core.pipeline import Pipeline
from kc_ros.core.kc_projector import make_projector
from kc_ros.core.smoother import WARMUP
from kc_ros.studies.benchmark import central_differences, COORDINATE_NAMES, make_fourbar_trial

STUDY_PATTERNS = ('gaussian', 'sinusoidal', 'nonstationary')


def project_trial(model, method, Q, QD, QDD, params):
    """Project every frame of given raw coordinates and derivatives, each from its raw values."""
    proj = make_projector(model, method, params['projection.penalty'],
                          params['projection.tolerance'], params['projection.max_iterations'])
    out = np.empty((3,) + Q.shape)
    w = model.weights
    for k in range(len(Q)):
        r = proj.project(Q[k], QD[k], QDD[k], w)
        out[0, k], out[1, k], out[2, k] = r.q, r.qd, r.qdd
    return out


def study(pattern, seed=0, cutoff_hz=3.0, damping=0.707, model=None):
    """
    Run the study on one corruption pattern.

    Returns
    -------
    dict
        Derivative scheme label -> method -> ndarray (3, n_coords) of eta in percent
        (rows q, qdot, qddot); plus 'raw' -> the corrupted input's eta.

    """
    model = model or load_model(config_path('fourbar.yaml'))
    truth, markers = make_fourbar_trial(pattern, seed=seed)
    t = truth.t
    true = (truth.q, truth.qd, truth.qdd)

    def score(est):
        # The smoother's first WARMUP frames are finite-difference starts, not filter output.
        return np.array([eta(true[i][WARMUP:], est[i][WARMUP:]) for i in range(3)])

    results = {}
    Q = raw_coordinates(model, markers)
    QD, QDD = central_differences(t, Q)
    base = load_params()
    results['central differences'] = {
        m: score(project_trial(model, m, Q, QD, QDD, base)) for m in ('kc', 'kcp')}
    results['raw (central differences)'] = {'raw': score((Q, QD, QDD))}
    schemes = (('Newmark (3.5, 40)', {'smoother.gamma': 3.5, 'smoother.beta': 40.0}),
               (f'Newmark {cutoff_hz:g} Hz, damping {damping:g}',
                {'smoother.cutoff_hz': cutoff_hz, 'smoother.damping': damping}))
    for label, over in schemes:
        results[label] = {}
        for m in ('kc', 'kcp'):
            pipe = Pipeline(model, load_params(None, dict(over, method=m)))
            tr = pipe.run(t, markers)
            results[label][m] = score((tr.q, tr.qd, tr.qdd))
    return results


def _cell(kc, kcp):
    def f(x):
        return '  n/a' if not np.isfinite(x) else f'{x:5.2f}'
    return f'{f(kc)} ({f(kcp)})'


def format_study(pattern, results, names=COORDINATE_NAMES):
    """Text tables of one pattern, Table 1 style: KC (KCP) per cell."""
    lines = [f'== {pattern} corruption: eta (%) per coordinate, KC (KCP)']
    for label, res in results.items():
        if 'kc' not in res:
            continue
        lines.append(f'-- derivatives by {label}')
        lines.append(f'{"coordinate":<11}{"q":>18}{"qdot":>18}{"qddot":>18}')
        for i, name in enumerate(names):
            cells = [_cell(res['kc'][r, i], res['kcp'][r, i]) for r in range(3)]
            lines.append(f'{name:<11}' + ''.join(f'{c:>18}' for c in cells))
    return '\n'.join(lines)


def main(argv=None):
    """Command line: print the study tables."""
    ap = argparse.ArgumentParser(prog='kc_benchmark', description=__doc__.split('\n\n')[0])
    ap.add_argument('--pattern', choices=STUDY_PATTERNS + ('none', 'all'), default='all')
    ap.add_argument('--seed', type=int, default=0, help='seed of the corruption (default 0)')
    ap.add_argument('--cutoff', type=float, default=3.0,
                    help='cut-off (Hz) of the extra Newmark line (default 3)')
    ap.add_argument('--damping', type=float, default=0.707,
                    help='damping ratio of the extra Newmark line (default 0.707)')
    args = ap.parse_args(argv)
    patterns = STUDY_PATTERNS if args.pattern == 'all' else (args.pattern,)
    print(f'kc_ros four-bar study (METHOD.md section 6): h = 0.01 s, 2 s, seed {args.seed}; '
          f'eta over frames {WARMUP}-200 (the first {WARMUP} are the smoother start)')
    for p in patterns:
        res = study(p, args.seed, args.cutoff, args.damping)
        print(format_study(p, res))
        print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
