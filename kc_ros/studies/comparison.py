"""
Every method side by side on the same data: ``kc_compare``.

Four-bar (METHOD.md section 6, all three corruptions, several seeds, truth
known): eta (eq. 13, percent, mean over the coordinates, then over the
seeds) of q, qdot and qddot, the effective lag of qdot (the delay that best
aligns it with the truth) and the time per frame, for

* the baselines: KC and the paper's KCP with Newmark (3.5, 40);
* KCP with the auto-tuned Newmark, and the oracle: the best cut-off and damping
  of a grid searched with the truth (on qdot and on qddot separately);
* the EKF (auto noise, and the fixed values of config/fourbar_ekf.yaml);
* fixed-lag smoothing at 2, 5 and 10 frames (EKF, and KCP with the Kalman
  smoother per coordinate);
* zero-lag offline: the EKF's RTS smoother, KCP after the per-coordinate RTS,
  and the field's standard, a zero-lag Butterworth (cut-off by residual
  analysis) + KCP.

The synthetic 3D chain of kc_ros.studies.synthetic (40 markers on 8 bodies, truth
known): the same eta, for the baselines, the auto-tuned Newmark, the EKF
causal, with lag 5 and zero-lag, and Butterworth + KCP.

The gait trials of ../shared/data (no truth): eta against a zero-lag offline
reference (Butterworth at the residual-analysis cut-off + KCP, the field's
standard processing, so that the reference favours none of our methods).

``--plot FILE`` draws eta of qdot and qddot against the lag.
"""

import argparse
from pathlib import Path
import sys
import time

import numpy as np

from kc_ros.core.atomic import save_figure
from kc_ros.core.autotune import chosen_parameters
from kc_ros.core.metrics import effective_lag, eta, format_eta_table
from kc_ros.core.model import load_model, raw_coordinates
from kc_ros.core.params import config_path, load_params
from kc_ros.core.pipeline import Pipeline
from kc_ros.core.smoother import WARMUP
from kc_ros.core.tuning import residual_analysis, zero_lag_derivatives
from kc_ros.studies.benchmark import make_fourbar_trial
from kc_ros.studies.study import project_trial, STUDY_PATTERNS
from kc_ros.studies.synthetic import chain_model, chain_states, chain_trial

PAPER = {'method': 'kcp', 'smoother.gamma': 3.5, 'smoother.beta': 40.0}
EKF_FOURBAR = {'method': 'ekf', 'kalman.measurement_noise': 0.05,
               'kalman.process_noise': 1.2}
LAGS = (0, 2, 5, 10)
LAG_FROM = 50    # frames: the effective lag is measured after 0.5 s
GRID_HZ = (0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0, 13.0, 16.0, 20.0, 30.0)
GRID_DAMPING = (0.5, 0.707, 1.0)
COLUMNS = ('eta q', 'eta qd', 'eta qdd', 'qd/paper', 'qdd/paper', 'lag qd ms', 'ms/frame')


def fourbar_runs():
    """(label, parameter overrides, zero_lag) of the four-bar table, baselines first."""
    runs = [('KC Newmark (3.5, 40) [baseline]', dict(PAPER, method='kc'), False),
            ('KCP Newmark (3.5, 40) [paper]', PAPER, False),
            ('KCP Newmark auto (prediction)', {'smoother.cutoff_hz': 'auto'}, False),
            ('EKF auto', {'method': 'ekf'}, False),
            ('EKF fourbar_ekf.yaml', EKF_FOURBAR, False)]
    for lag in LAGS[1:]:
        runs.append((f'EKF auto, lag {lag}', {'method': 'ekf', 'smoother.lag_frames': lag},
                     False))
    for lag in LAGS[1:]:
        runs.append((f'KCP Kalman auto, lag {lag}', {'smoother.lag_frames': lag}, False))
    runs += [('EKF auto, zero-lag (RTS)', {'method': 'ekf'}, True),
             ('KCP Kalman auto, zero-lag (RTS)', {}, True)]
    return runs


def _scores(true, est, t):
    """eta (mean over coordinates) of q, qd, qdd and the lag of qd, from frame WARMUP on."""
    s = slice(WARMUP, None)
    etas = [float(np.nanmean(eta(a[s], b[s]))) for a, b in zip(true, est)]
    s = slice(LAG_FROM, None)     # past the filters' start transients
    # A constant true velocity (the crank's) aligns at any lag: left out.
    ok = np.isfinite(est[1]).all(axis=0) & (np.std(true[1][s], axis=0)
                                            > 1e-6 * np.abs(true[1]).max())
    lag = effective_lag(t[s], true[1][s][:, ok], est[1][s][:, ok], 0.2)
    return etas + [1e3 * float(np.mean(lag))]


def _timed_run(model, overrides, t, markers, zero_lag=False):
    """Run once; the time per frame is that of a second run with the chosen values fixed."""
    pipe = Pipeline(model, load_params(None, overrides), zero_lag=zero_lag)
    tr = pipe.run(t, markers)
    fixed = dict(overrides)
    fixed.update(chosen_parameters(pipe.tuned))
    again = Pipeline(model, load_params(None, fixed), zero_lag=zero_lag)
    start = time.perf_counter()
    again.run(t, markers)
    return tr, pipe.tuned, 1e3 * (time.perf_counter() - start) / len(t)


def butterworth_kcp(model, t, markers):
    """Zero-lag Butterworth at the residual-analysis cut-off, then KCP (the field's way)."""
    Q = _fill_gaps(raw_coordinates(model, markers))
    h = float(np.median(np.diff(t)))
    ok = np.isfinite(Q).all(axis=0)
    cutoff = residual_analysis(Q[:, :model.n_markers * model.dimension], h).cutoff_hz
    Qf, V, A = (np.full_like(Q, np.nan) for _ in range(3))
    Qf[:, ok], V[:, ok], A[:, ok] = zero_lag_derivatives(Q[:, ok], h, cutoff)
    start = time.perf_counter()
    out = project_trial(model, 'kcp', np.where(ok, Qf, Q), np.nan_to_num(V),
                        np.nan_to_num(A), load_params())
    return out, cutoff, 1e3 * (time.perf_counter() - start) / len(t)


def _fill_gaps(Q):
    """Interior and end gaps of each column filled linearly (as before any offline filter)."""
    Q = np.array(Q, float)
    k = np.arange(len(Q))
    for j in range(Q.shape[1]):
        good = np.isfinite(Q[:, j])
        if 2 <= good.sum() < len(Q):
            Q[:, j] = np.interp(k, k[good], Q[good, j])
    return Q


def grid_oracle(model, truth, markers):
    """Best (eta, cut-off, damping) of Newmark + KCP on qd and on qdd, searched with truth."""
    best = {}
    for fc in GRID_HZ:
        for z in GRID_DAMPING:
            tr = Pipeline(model, load_params(None, {'smoother.cutoff_hz': fc,
                                                    'smoother.damping': z})).run(truth.t,
                                                                                 markers)
            sc = _scores((truth.q, truth.qd, truth.qdd), (tr.q, tr.qd, tr.qdd), truth.t)
            for i in (1, 2):
                if i not in best or sc[i] < best[i][0]:
                    best[i] = (sc[i], fc, z, sc)
    return best


def fourbar_table(pattern, seeds, model=None, log=None):
    """Rows (label, values per COLUMNS) of one corruption, means over the seeds."""
    model = model or load_model(config_path('fourbar.yaml'))
    rows, per = {}, {}
    oracle_settings = []
    for seed in seeds:
        truth, markers = make_fourbar_trial(pattern, seed=seed)
        true = (truth.q, truth.qd, truth.qdd)
        for label, over, zero in fourbar_runs():
            tr, tuned, ms = _timed_run(model, over, truth.t, markers, zero)
            per.setdefault(label, []).append(_scores(true, (tr.q, tr.qd, tr.qdd), truth.t)
                                             + [ms])
            if log and tuned and seed == seeds[0]:
                log(f'  {pattern} {label}: auto ' + ', '.join(
                    f'{k} {v:.3g}' for k, v in tuned.items() if isinstance(v, float)))
        (bw, cutoff, ms) = butterworth_kcp(model, truth.t, markers)
        per.setdefault('Butterworth zero-lag + KCP [field]', []).append(
            _scores(true, tuple(bw), truth.t) + [ms])
        best = grid_oracle(model, truth, markers)
        for i, name in ((1, 'qd'), (2, 'qdd')):
            sc, fc, z, allsc = best[i]
            per.setdefault(f'KCP Newmark oracle on {name} (grid, truth)', []).append(
                allsc + [np.nan])
            oracle_settings.append(f'{name} seed {seed}: {fc:g} Hz / {z:g}')
    rows.update(_mean_rows(per))
    return rows, oracle_settings


def _mean_rows(per):
    """Per label: means over the seeds of eta q, qd, qdd, the ratios to the paper, lag, ms."""
    paper = np.mean(per['KCP Newmark (3.5, 40) [paper]'], axis=0)
    rows = {}
    for label, vals in per.items():
        v = np.mean(vals, axis=0)
        rows[label] = [v[0], v[1], v[2], v[1] / paper[1], v[2] / paper[2], v[3], v[4]]
    return rows


def chain_runs():
    """(label, parameter overrides, zero_lag) of the 3D chain table, baselines first."""
    # KC holds the 7 driver angles, which do not determine the chain's 27 degrees of
    # freedom: its least-norm Newton drifts (the row shows what KC gives, as the baseline).
    return [('KC Newmark (3.5, 40) [baseline, 7 of 27 dof]', dict(PAPER, method='kc'), False),
            ('KCP Newmark (3.5, 40) [paper]', PAPER, False),
            ('KCP Newmark auto (prediction)', {'smoother.cutoff_hz': 'auto'}, False),
            ('EKF auto', {'method': 'ekf'}, False),
            ('EKF auto, lag 5', {'method': 'ekf', 'smoother.lag_frames': 5}, False),
            ('EKF auto, zero-lag (RTS)', {'method': 'ekf'}, True)]


def chain_table(seeds, duration=2.0, noise=0.002):
    """
    Rows of the synthetic 3D chain (40 markers, 8 bodies, 7 joint centres, 7 driver
    angles; truth known), means over the noise seeds (the chain itself is seed 0's).
    """
    model = chain_model()
    per = {}
    for seed in seeds:
        t, markers = chain_trial(duration=duration, noise=noise, noise_seed=seed + 1)
        true = chain_states(model, t)
        for label, over, zero in chain_runs():
            tr, _, ms = _timed_run(model, over, t, markers, zero)
            per.setdefault(label, []).append(_scores(true, (tr.q, tr.qd, tr.qdd), t) + [ms])
        bw, _, ms = butterworth_kcp(model, t, markers)
        per.setdefault('Butterworth zero-lag + KCP [field]', []).append(
            _scores(true, tuple(bw), t) + [ms])
    return _mean_rows(per)


def gait_tables(data, log=print):
    """eta of every causal method against the zero-lag reference on the gait trials."""
    from kc_ros.io.mocap_files import read_mocap
    trials = (('gait2392 walk (60 Hz)', 'gait2392_lower_calibrated.yaml',
               'opensim_gait2392_subject01_walk1.trc'),
              ('c3d sample 01 walk (50 Hz)', 'c3d_sample01_clusters_calibrated.yaml',
               'c3dorg_Sample01_Eb015pr.c3d'))
    out = []
    for label, model_file, walk in trials:
        path = Path(data) / walk
        if not path.is_file():
            log(f'{label}: skipped ({path} not found)')
            continue
        model = load_model(config_path(model_file))
        trial = read_mocap(path).select(model.marker_names)
        t, markers = trial.t, trial.markers
        ref, cutoff, _ = butterworth_kcp(model, t, markers)
        ok = np.isfinite(ref[0]).all(axis=0) & np.isfinite(ref[1]).all(axis=0)
        rows = []
        runs = [('KCP Newmark (3.5, 40) [paper]', PAPER, False),
                ('KCP Newmark 6 Hz / 0.707 (shipped gait files)',
                 {'smoother.cutoff_hz': 6.0}, False),
                ('KCP Newmark auto', {'smoother.cutoff_hz': 'auto'}, False),
                ('EKF auto', {'method': 'ekf'}, False),
                ('EKF auto, lag 5', {'method': 'ekf', 'smoother.lag_frames': 5}, False),
                ('EKF auto, zero-lag (RTS)', {'method': 'ekf'}, True)]
        for name, over, zero in runs:
            tr, tuned, ms = _timed_run(model, over, t, markers, zero)
            est = (tr.q, tr.qd, tr.qdd)
            good = ok & np.isfinite(tr.q).all(axis=0)
            s = slice(WARMUP, None)
            etas = [float(np.mean(eta(r[s][:, good], e[s][:, good]))) for r, e in zip(ref, est)]
            rows.append((name, etas + [ms]))
        out.append((f'{label}: eta (%) against Butterworth {cutoff:.2f} Hz zero-lag + KCP, '
                    f'mean over {int(ok.sum())} coordinates', rows))
    return out


def plot_lag(curves, path):
    """eta of qd and qdd against the lag (frames) per method and corruption."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for (label, pattern), (lags, qd, qdd, zero) in curves.items():
        style = '-o' if label == 'EKF' else '--s'
        for ax, y, z in ((axes[0], qd, zero[0]), (axes[1], qdd, zero[1])):
            line, = ax.plot(lags, y, style, label=f'{label}, {pattern}')
            ax.axhline(z, color=line.get_color(), lw=0.6, ls=':')
    for ax, name in zip(axes, ('velocity', 'acceleration')):
        ax.set_xlabel('lag (frames of 10 ms)')
        ax.set_ylabel(f'eta of {name} (%)')
        ax.set_yscale('log')
        ax.grid(True, which='both', lw=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle('four-bar: accuracy against lag (dotted: zero-lag offline)')
    fig.tight_layout()
    save_figure(fig, path, dpi=110)   # atomic: an existing figure stays if this fails
    plt.close(fig)


def main(argv=None):
    """Command line: print the side-by-side tables."""
    ap = argparse.ArgumentParser(prog='kc_compare', description=__doc__.split('\n\n')[0])
    ap.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    ap.add_argument('--pattern', choices=STUDY_PATTERNS + ('all',), default='all')
    ap.add_argument('--data', default=str(Path(__file__).resolve().parents[3] / 'shared'
                                          / 'data'),
                    help='folder of the gait trials (skipped when absent)')
    ap.add_argument('--no-gait', action='store_true', help='four-bar only')
    ap.add_argument('--plot', metavar='FILE', help='accuracy-against-lag figure (PNG)')
    args = ap.parse_args(argv)
    patterns = STUDY_PATTERNS if args.pattern == 'all' else (args.pattern,)
    print(f'kc_ros side by side: four-bar, h = 0.01 s, 2 s, seeds {args.seeds}; eta (%) mean '
          f'over coordinates and seeds, frames {WARMUP}-200; ratios to the paper\'s KCP; lag '
          f'of qd by alignment with the truth (frames {LAG_FROM}-200); ms/frame of a run '
          f'with the auto values fixed')
    curves = {}
    for pattern in patterns:
        rows, oracle = fourbar_table(pattern, args.seeds)
        print(f'\n== {pattern} corruption')
        print(format_eta_table(list(rows.items()), COLUMNS, 'method'))
        print('   oracle settings: ' + '; '.join(oracle))
        for label, key in (('EKF', 'EKF auto'), ('KCP Kalman', 'KCP Kalman auto')):
            lag_rows = [rows[key if lag == 0 else f'{key}, lag {lag}'] for lag in LAGS] \
                if label == 'EKF' else [rows['KCP Newmark auto (prediction)']] + \
                [rows[f'{key}, lag {lag}'] for lag in LAGS[1:]]
            zero = rows[f'{key}, zero-lag (RTS)']
            curves[(label, pattern)] = (LAGS, [r[1] for r in lag_rows],
                                        [r[2] for r in lag_rows], (zero[1], zero[2]))
    rows = chain_table(args.seeds)
    print('\n== synthetic 3D chain (40 markers, 8 bodies, 100 Hz, 2 s, 2 mm noise, truth '
          'known)')
    print(format_eta_table(list(rows.items()), COLUMNS, 'method'))
    if not args.no_gait:
        for title, rows in gait_tables(args.data):
            print(f'\n== {title}')
            print(format_eta_table(rows, ('eta q', 'eta qd', 'eta qdd', 'ms/frame'),
                                   'method'))
    if args.plot:
        plot_lag(curves, args.plot)
        print(f'\n{args.plot}: accuracy against lag')
    return 0


if __name__ == '__main__':
    sys.exit(main())
