"""
Consistency figures on the measured gait trials of ../shared/data.

For each trial: calibrate the shipped model (the gait2392 model on its static
trial, the cluster model on the walking trial itself), process the walk with
KCP and outlier down-weighting, and print

* the SD of every within-body distance over the trial, raw and after projection;
* the RMS displacement of clean markers (measured, not down-weighted) from raw;
* the known spike frames: how far each spiking marker was moved, raw vs after;
* reconstructed, unrecoverable and down-weighted samples;
* the time of one Pipeline.step (median, p99) against the frame period.

    python bench/real_data.py [--data ../shared/data] [--threshold 0.015]
"""

import argparse
from pathlib import Path
import sys
import time

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kc_ros import calibrate, config_path, load_model, load_params, Pipeline  # noqa: E402
from kc_ros.io.mocap_files import read_mocap  # noqa: E402
from kc_ros.core.pipeline import DOWNWEIGHTED, MEASURED, RECONSTRUCTED, UNRECOVERABLE  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'
TRIALS = (
    ('gait2392 walk (TRC, 60 Hz)', 'gait2392_lower.yaml', 'opensim_gait2392_subject01_static.trc',
     'opensim_gait2392_subject01_walk1.trc',
     {'L.Midfoot.Sup': [(36, 41), (50, 55), (101, 105)]}),
    ('c3d.org sample 01 (C3D, 50 Hz)', 'c3d_sample01_clusters.yaml', None,
     'c3dorg_Sample01_Eb015pr.c3d',
     {'RSK1': [(138, 166)], 'LFT3': [(25, 42)], 'PV3': [(157, 175)]}),
)


def calibrated_model(model_name, static, walk, data):
    """The model calibrated on the static trial (or on the walk when there is none)."""
    model = load_model(config_path(model_name))
    trial = read_mocap(data / (static or walk))
    extra = {c: trial.select([c]).markers[:, 0] for c in model.calibration_markers}
    return calibrate(model, trial.select(model.marker_names).markers, extra)


def body_distance_sd(model, points):
    """SD over frames (mm) of each within-body distance between two markers, by body."""
    out = {}
    for k, (a, b) in enumerate(model.pairs):
        body = model.pair_sources[k]
        if body == 'link' or a >= model.n_markers or b >= model.n_markers:
            continue
        d = np.linalg.norm(points[:, a] - points[:, b], axis=1)
        out.setdefault(body, []).append(np.nanstd(d) * 1e3)
    return {b: np.array(v) for b, v in out.items()}


def report(label, model_name, static, walk, spikes, data, threshold):
    model, spread = calibrated_model(model_name, static, walk, data)
    trial = read_mocap(data / walk).select(model.marker_names)
    params = load_params(None, {'outliers.threshold': threshold})
    pipe = Pipeline(model, params)
    pipe.run(trial.t[:20], trial.markers[:20])           # compile and warm the caches
    pipe.reset()
    times, estimates = [], []
    for k in range(len(trial.t)):
        t0 = time.perf_counter()
        estimates.append(pipe.step(trial.t[k], trial.markers[k]))
        times.append(time.perf_counter() - t0)
    times = np.array(times)
    P = np.array([e.points[:model.n_markers] for e in estimates])
    status = np.array([e.point_status[:model.n_markers] for e in estimates])
    raw = trial.markers
    print(f'== {label}: {len(trial.t)} frames, {model.n_markers} markers, '
          f'{len(model.bodies)} bodies, model {model_name}')
    print(f'   calibration spread (distance SD in the calibration trial): median '
          f'{np.nanmedian(spread) * 1e3:.2f} mm, max {np.nanmax(spread) * 1e3:.2f} mm')
    sd_raw, sd_out = body_distance_sd(model, raw), body_distance_sd(model, P)
    print(f'   {"body":<10}{"raw distance SD (mm)":>26}{"after (mm)":>14}')
    for body in sd_raw:
        r, o = sd_raw[body], sd_out[body]
        print(f'   {body:<10}{np.nanmedian(r):12.2f} (max {np.nanmax(r):6.2f})'
              f'{np.nanmax(o):14.2e}')
    clean = status == MEASURED
    disp = np.linalg.norm(P - raw, axis=2) * 1e3
    rms = np.sqrt(np.mean(disp[clean] ** 2))
    print(f'   RMS displacement of clean markers from raw: {rms:.2f} mm '
          f'(median {np.median(disp[clean]):.2f} mm)')
    for name, ranges in spikes.items():
        i = model.marker_names.index(name)
        for a, b in ranges:
            frames = np.arange(a, b + 1)
            seen = np.isfinite(raw[frames, i]).all(axis=1)
            moved = disp[frames, i][seen]
            dw = (status[frames, i] == DOWNWEIGHTED).sum()
            rejected = ((status[frames, i] == UNRECOVERABLE) & seen).sum()
            text = (f'moved by up to {np.nanmax(moved):.1f} mm (median {np.nanmedian(moved):.1f})'
                    if np.isfinite(moved).any() else 'no estimate')
            print(f'   spike {name} frames {a}-{b}: {text}; down-weighted in {dw} of '
                  f'{len(frames)}, rejected and left undetermined in {rejected}')
    print(f'   samples: reconstructed {(status == RECONSTRUCTED).sum()}, unrecoverable '
          f'{(status == UNRECOVERABLE).sum()}, down-weighted {(status == DOWNWEIGHTED).sum()}, '
          f'missing in the file {np.isnan(raw).any(axis=2).sum()}')
    conv = np.mean([e.converged for e in estimates])
    its = np.mean([e.iterations for e in estimates])
    res = max(e.residual for e in estimates)
    period = 1.0 / trial.rate_hz
    print(f'   converged {100 * conv:.1f} % of frames, {its:.1f} iterations, worst |Phi| '
          f'{res:.1e} m^2')
    print(f'   step time: median {np.median(times) * 1e3:.2f} ms, p99 '
          f'{np.percentile(times, 99) * 1e3:.2f} ms; frame period {period * 1e3:.1f} ms '
          f'({"keeps up" if np.percentile(times, 99) < period else "does NOT keep up"})')
    return estimates


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--data', type=Path, default=DATA)
    ap.add_argument('--threshold', type=float, default=0.015,
                    help='outliers.threshold, metres (default 0.015)')
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f'no data folder at {args.data}: nothing to measure')
        return 1
    for trial in TRIALS:
        report(*trial, args.data, args.threshold)
        print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
