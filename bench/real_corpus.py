"""
Every measured trial of ../shared/data through the bag tool, with its model.

Per trial: ``kc_bag import`` (the model's markers, in model order), calibration on the
static trial when there is one, else on the trial itself (``kc_bag calibrate``; when it
refuses, `kc_ros.core.model.calibrate` on the frames that see every model marker), then
``kc_bag process`` with the trial's parameter file for ``kcp`` and ``ekf``
(``-p method:=ekf``), all through `kc_ros.bag.cli.main`. The output bags are read back
with `kc_ros.io.bagio.BagReader` and one Markdown row is printed per trial and method:

* frames in (``/markers``) and out (``/consistent/markers``);
* converged: % of output frames whose projection converged (the ``not_converged``
  counter of /diagnostics), over all frames and over the frames that see every marker;
* finite: % of output frames with every output point finite, and % of point samples;
* within-body distance SD (mm) between markers of one body, raw (median over the
  distances, max) and after (max);
* clean-marker displacement: median distance (mm) consistent vs raw over the samples
  measured and not down-weighted; down-weighted samples;
* resets: smoother restarts (/diagnostics ``smoother_restarts``) and EKF restarts
  (``ekf.restarts``);
* step time (ms), median and p99, from /diagnostics ``compute_ms.last``: the stream's own
  timing of `Pipeline.push` per frame (``-p diagnostics_period:=1e-6`` makes every frame
  after the first publish /diagnostics), against the frame period.

A trial whose file is absent is skipped with a line saying so.

    python bench/real_corpus.py [--data ../shared/data] [--keep DIR]
"""

import argparse
import contextlib
import io
from pathlib import Path
import sys
import tempfile

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kc_ros.bag.cli import main as kc_bag  # noqa: E402
from kc_ros.core.estimates import DOWNWEIGHTED, MEASURED  # noqa: E402
from kc_ros.core.model import calibrate, load_model, save_model  # noqa: E402
from kc_ros.io.bagio import BagReader  # noqa: E402
from kc_ros.io.mocap_files import read_mocap  # noqa: E402

DATA = ROOT.parent / 'shared' / 'data'
CONFIG = ROOT / 'config'
# label, trial file, model (open), shipped calibrated model, parameters, static trial
TRIALS = (
    ('gait2392 walk', 'opensim_gait2392_subject01_walk1.trc', 'gait2392_lower.yaml',
     'gait2392_lower_calibrated.yaml', 'gait2392_node.yaml',
     'opensim_gait2392_subject01_static.trc'),
    ('c3d.org sample 01', 'c3dorg_Sample01_Eb015pr.c3d', 'c3d_sample01_clusters.yaml',
     'c3d_sample01_clusters_calibrated.yaml', 'c3d_sample01_node.yaml', None),
    ('walking5', 'opensim_walking5.c3d', 'walking5_clusters.yaml',
     'walking5_clusters_calibrated.yaml', 'walking5_node.yaml', None),
)
METHODS = ('kcp', 'ekf')
# PointCloud2 datatype codes -> NumPy
_TYPES = {2: 'u1', 7: '<f4', 8: '<f8'}
HEAD = ('| trial | method | frames in / out | converged % (all seen) | finite % frames '
        '(samples) | body SD raw, mm: median (max) | body SD after, mm: max | clean '
        'displacement, mm: median | down-weighted | resets: smoother, ekf | step ms: '
        'median, p99 (period) |')


def quiet(argv):
    """``kc_bag argv`` with its output captured: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = kc_bag([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def check(rc, out, err, what):
    """Stop with the tool's own message when a verb failed."""
    if rc != 0:
        raise SystemExit(f'{what} failed (exit {rc}):\n{out}{err}')
    return out


def calibrate_walk(bag, walk, model_file, static, out):
    """
    The calibrated model file: on the static trial, else on the bag of the trial itself.

    Returns a line saying how it was made.
    """
    source = static or bag
    rc, text, err = quiet(['calibrate', source, '--model', model_file, '-o', out, '--force'])
    if rc == 0:
        frames = text.splitlines()[0].split(' calibrated on ')[-1].split(' of ')[0]
        shaped = load_model(out).shapes
        missing = [b for b in load_model(model_file).bodies if b not in shaped]
        if not missing:
            return f'kc_bag calibrate on {frames} of {Path(source).name}'
        # calibrate leaves a body seen whole in fewer than half the frames without a shape
        # and gives it per-distance medians, which no rigid shape satisfies
        err = (f'error: kc_bag calibrate gave no rigid shape to {len(missing)} bodies '
               f'({", ".join(missing)}): seen whole in fewer than half the frames')
    if static:
        check(rc, text, err, f'kc_bag calibrate {static}')
    # kc_bag calibrate refuses a distance seen in fewer than half the frames (a subject
    # that walks into and out of the volume): use the frames that see every model marker.
    model = load_model(model_file)
    markers = read_mocap(walk).select(model.marker_names).markers
    full = np.isfinite(markers).all(axis=(1, 2))
    calibrated, spread = calibrate(model, markers[full])
    save_model(calibrated, out, spread, comment='calibrated by bench/real_corpus.py')
    why = err.strip().split('error: ')[-1]
    return (f'{why}; so kc_ros.core.model.calibrate on the {full.sum()} frames that see '
            'every model marker')


def same_calibration(a, b):
    """Largest difference (m) between the body distances of two calibrated models."""
    ma, mb = load_model(a), load_model(b)
    if not np.array_equal(ma.pairs, mb.pairs):
        return np.inf
    return float(np.nanmax(np.abs(np.asarray(ma.lengths) - np.asarray(mb.lengths))))


def cloud_points(msg, n_points):
    """(points (n, 3), status (n,) or None) of a PointCloud2 written by kc_bag."""
    fields = {f.name: (int(f.offset), _TYPES[int(f.datatype)]) for f in msg.fields}
    dtype = np.dtype({'names': list(fields), 'formats': [t for _, t in fields.values()],
                      'offsets': [o for o, _ in fields.values()],
                      'itemsize': int(msg.point_step)})
    rows = np.frombuffer(bytes(msg.data), dtype=dtype, count=n_points)
    points = np.stack([rows[c].astype(float) for c in 'xyz'], axis=1)
    status = rows['status'].copy() if 'status' in fields else None
    return points, status


def stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def read_output(path, model):
    """Raw markers, consistent points, statuses (by stamp) and per-frame diagnostics."""
    reader = BagReader(path)
    raw, cons, status, diags = {}, {}, {}, {}
    topics = ['/markers', '/consistent/markers', '/diagnostics']
    for topic, msg, _, _ in reader.messages(topics):
        if topic == '/markers':
            p, _ = cloud_points(msg, model.n_markers)
            p[~(np.isfinite(p).all(axis=1) & p.any(axis=1))] = np.nan
            raw[stamp(msg)] = p
        elif topic == '/consistent/markers':
            cons[stamp(msg)], status[stamp(msg)] = cloud_points(msg, model.n_points)
        else:
            (st,) = msg.status
            diags[stamp(msg)] = {kv.key: kv.value for kv in st.values}
    return raw, cons, status, diags


def body_sd(model, points):
    """SD over frames (mm) of every within-body marker-marker distance."""
    sd = []
    for k, (a, b) in enumerate(model.pairs):
        if model.pair_sources[k] == 'link' or max(a, b) >= model.n_markers:
            continue
        d = np.linalg.norm(points[:, a] - points[:, b], axis=1)
        sd.append(np.nanstd(d) * 1e3 if np.isfinite(d).sum() > 1 else np.nan)
    return np.array(sd)


def measure(path, model, period_ms):
    """The figures of one output bag (a dict)."""
    raw, cons, status, diags = read_output(path, model)
    keys = sorted(cons)
    n = model.n_markers
    R = np.array([raw[k] for k in keys])
    P = np.array([cons[k] for k in keys])
    S = np.array([status[k] for k in keys])
    seen_all = np.isfinite(R).all(axis=(1, 2))
    finite = np.isfinite(P).all(axis=2)
    # per-frame convergence from the cumulative counter (frames without a message: unknown)
    d_keys = [k for k in keys if k in diags]
    nc = np.array([int(diags[k]['not_converged']) for k in d_keys])
    bad = dict(zip(d_keys, np.diff(nc, prepend=0) > 0))
    known = np.array([k in bad for k in keys])
    failed = np.array([bad.get(k, False) for k in keys])
    last = diags[max(diags)] if diags else {}
    clean = (S[:, :n] == MEASURED) & np.isfinite(R).all(axis=2) & finite[:, :n]
    disp = np.linalg.norm(P[:, :n] - R, axis=2)[clean] * 1e3
    # Frames held (the 'auto' tuning of ekf, a lag) come out together, and the stream
    # gives each the batch's compute time divided by its size: runs of one repeated value.
    # The step time is taken over the frames that came out one at a time.
    runs = []
    for k in d_keys:
        if runs and diags[runs[-1][-1]]['compute_ms.last'] == diags[k]['compute_ms.last']:
            runs[-1].append(k)
        else:
            runs.append([k])
    held = [g for g in runs if len(g) >= 5]         # two equal times in a row can happen
    single = [k for g in runs if len(g) < 5 for k in g]
    ms = np.array([float(diags[k]['compute_ms.last']) for k in single])
    held_ms = sum(float(diags[g[0]]['compute_ms.last']) * len(g) for g in held)
    sd_raw, sd_out = body_sd(model, R), body_sd(model, P[:, :n])
    n_not = int(last.get('not_converged', 0))
    conv_all = 100 * (1 - n_not / max(len(keys), 1))
    conv_seen = (f'{100 * (1 - failed[seen_all & known].mean()):.1f}'
                 if (seen_all & known).any() else '-')
    return {
        'frames': f'{len(raw)} / {len(keys)}',
        'converged': f'{conv_all:.1f} ({conv_seen})',
        'finite': f'{100 * finite.all(axis=1).mean():.1f} ({100 * finite.mean():.1f})',
        'sd_raw': f'{np.nanmedian(sd_raw):.2f} ({np.nanmax(sd_raw):.2f})',
        'sd_out': f'{np.nanmax(sd_out):.1e}',
        'disp': f'{np.median(disp):.2f}' if disp.size else '-',
        'downweighted': str((S[:, :n] == DOWNWEIGHTED).sum()),
        'resets': f'{last.get("smoother_restarts", "-")}, {last.get("ekf.restarts", "-")}',
        'step': f'{np.median(ms):.2f}, {np.percentile(ms, 99):.2f} ({period_ms:.1f})',
        'held': '' if not held else (
            f'{sum(len(g) for g in held)} frames held and released in {len(held)} '
            f'batch(es) after {held_ms / 1e3:.1f} s of compute'),
    }


def run_trial(label, walk, model_name, shipped, params, static, data, work):
    """Import, calibrate, process with each method; the table rows of one trial."""
    if not (data / walk).is_file():
        print(f'skipped {label}: {data / walk} is absent')
        return []
    if static and not (data / static).is_file():
        print(f'skipped {label}: its static trial {data / static} is absent')
        return []
    stem = Path(walk).stem
    bag, cal = work / f'{stem}.mcap', work / f'{stem}_calibrated.yaml'
    check(*quiet(['import', data / walk, bag, '--model', CONFIG / model_name, '--force']),
          f'kc_bag import {walk}')
    how = calibrate_walk(bag, data / walk, CONFIG / model_name, static and data / static, cal)
    diff = same_calibration(cal, CONFIG / shipped)
    print(f'{label}: {how}; largest body-distance difference from the shipped '
          f'{shipped}: {diff * 1e3:.2g} mm')
    model = load_model(cal)
    period_ms = 1e3 / read_mocap(data / walk).rate_hz
    rows = []
    for method in METHODS:
        out = work / f'{stem}_{method}.mcap'
        text = check(*quiet(['process', bag, out, '--params', CONFIG / params, '--model', cal,
                             '-p', f'method:={method}', '-p', 'diagnostics_period:=1e-6',
                             '--force', '--no-progress']), f'kc_bag process {method} {walk}')
        for line in text.splitlines()[1:]:
            if 'not converged' in line or 'ekf:' in line or 'dropped ' in line:
                print(f'  {method}: {line.strip()}')
        m = measure(out, model, period_ms)
        wall = [w for w in text.splitlines() if 'wall time' in w][0].strip()
        print(f'  {method}: {wall}' + (f'; {m["held"]}' if m['held'] else ''))
        rows.append(f'| {label} | {method} | {m["frames"]} | {m["converged"]} | {m["finite"]} '
                    f'| {m["sd_raw"]} | {m["sd_out"]} | {m["disp"]} | {m["downweighted"]} '
                    f'| {m["resets"]} | {m["step"]} |')
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--data', type=Path, default=DATA, help='the trials (../shared/data)')
    ap.add_argument('--keep', type=Path, metavar='DIR',
                    help='write the bags and calibrated models here (default: a temporary '
                         'folder, removed)')
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f'no data folder at {args.data}: nothing to measure')
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows = []
        for trial in TRIALS:
            rows += run_trial(*trial, args.data, work)
    print()
    print(HEAD)
    print('|' + '---|' * HEAD.count(' | ') + '---|')
    print('\n'.join(rows))
    return 0


if __name__ == '__main__':
    sys.exit(main())
