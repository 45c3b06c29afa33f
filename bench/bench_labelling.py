"""
Labelling of unlabelled and mislabelled marker frames (``input.labelling``).

Trials: the measured gait trials of ../shared/data with their calibrated models and
parameter files (as bench/real_corpus.py loads them), and the four-bar of the paper
(`kc_ros.studies.benchmark.make_fourbar_trial`, Gaussian noise; planar). Corruptions,
seeded:

* repair: labels of two nearby markers (one of the 3 nearest of a marker) exchanged for
  1-20 frames, about one such swap every 10 frames; and the clean trial;
* full: each frame's points shuffled, 0-5 ghost points (or a fixed number, ``--ghosts``)
  drawn uniformly in the capture volume (the bounding box of the trial's markers), and
  occlusions of 1-30 frames of random markers, about 10 % of the marker samples.

Printed per trial: repair: swaps undone within 2 frames (labels right from the swap's
second frame at the latest to its end, frames where both markers are occluded counting as
right) and at once, markers relabelled, whether the clean
trial's outputs are bit for bit those of ``input.labelling off``; full: markers labelled
right (of the markers in the clouds; beside it the share a causal labeller could place,
`placeable`), ghosts rejected, points right (both), frames with
every point right, consistent-output position error (mm, median / p99 / max) against the
labelled run of the same occluded markers on the frames labelled right, the counters, and
the step time ratio to the labelled step (mean wall time of `Pipeline.push`), and to the
same run's pushes without the time spent labelling (robust to the load of the machine).

    python bench/bench_labelling.py [--data ../shared/data] [--ghosts N] [--seed S]
"""

import argparse
from pathlib import Path
import sys
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kc_ros import config_path, load_model, load_params, Pipeline  # noqa: E402
from kc_ros.core.errors import FrameError  # noqa: E402
from kc_ros.io.mocap_files import read_mocap  # noqa: E402
from kc_ros.studies.benchmark import make_fourbar_trial  # noqa: E402

DATA = ROOT.parent / 'shared' / 'data'
# label, trial file, calibrated model, parameters
TRIALS = (
    ('gait2392 walk', 'opensim_gait2392_subject01_walk1.trc', 'gait2392_lower_calibrated.yaml',
     'gait2392_node.yaml'),
    ('c3d.org sample 01', 'c3dorg_Sample01_Eb015pr.c3d', 'c3d_sample01_clusters_calibrated.yaml',
     'c3d_sample01_node.yaml'),
    ('walking5', 'opensim_walking5.c3d', 'walking5_clusters_calibrated.yaml',
     'walking5_node.yaml'),
)
# The four-bar is 10 m across with noise of 0.1 m: gates in its units.
FOURBAR_GATES = {'labelling.min_spread': 0.1, 'labelling.distance_tolerance': 0.5,
                 'labelling.repair_margin': 0.2}


def load_trial(label, data):
    """(model, params, t, markers (n_frames, n_markers, 3)) of a trial, or None if absent."""
    if label == 'four-bar':
        model = load_model(config_path('fourbar.yaml'))
        params = load_params(config_path('kc_node.yaml'), FOURBAR_GATES)
        _, m = make_fourbar_trial('gaussian')
        t = np.arange(len(m)) * 0.01
        return model, params, t, np.concatenate([m, np.zeros(m.shape[:2] + (1,))], axis=2)
    _, name, model_file, params_file = next(r for r in TRIALS if r[0] == label)
    path = Path(data) / name
    if not path.is_file():
        return None
    model = load_model(config_path(model_file))
    params = load_params(config_path(params_file))
    trial = read_mocap(path).select(model.marker_names)
    t = np.arange(len(trial.markers)) / trial.rate_hz
    return model, params, t, np.asarray(trial.markers, float)


def run(model, params, t, frames, mode='off'):
    """Push every frame: (consistent points by frame index, mean push s, pipeline, labels)."""
    pipe = Pipeline(model, params.replace({'input.labelling': mode}))
    points, labels, spent = {}, {}, 0.0
    if pipe.labeller is not None:     # time of the labelling itself, within the same pushes
        label, pipe.labelling_s = pipe.labeller.label, 0.0

        def timed(*args):
            start = time.perf_counter()
            try:
                return label(*args)
            finally:
                pipe.labelling_s += time.perf_counter() - start
        pipe.labeller.label = timed
    for k in range(len(t)):
        start = time.perf_counter()
        try:
            out = pipe.push(t[k], frames[k], tag=k)
        except FrameError:
            out = []
        spent += time.perf_counter() - start
        if pipe.labeller is not None:
            labels[k] = pipe.labeller.labels.copy()
        for est in out:
            points[est.tag] = est.points
    for est in pipe.flush():
        points[est.tag] = est.points
    return points, spent / len(t), pipe, labels


def nearby_swaps(markers, rng, every=10):
    """Frames with labels of nearby markers exchanged: (labelled frames, [(k, L, i, j)])."""
    out = markers.copy()
    n_frames, n = markers.shape[:2]
    events, k = [], 2 + int(rng.integers(every))
    while k < n_frames - 1:
        seen = np.flatnonzero(np.isfinite(markers[k]).all(axis=1))
        if len(seen) >= 2:
            i = int(rng.choice(seen))
            d = np.linalg.norm(markers[k, seen] - markers[k, i], axis=1)
            near = seen[np.argsort(d)[1:4]]
            j = int(rng.choice(near))
            length = int(min(rng.integers(1, 21), n_frames - k))
            out[k:k + length, [i, j]] = markers[k:k + length, [j, i]]
            events.append((k, length, i, j))
            k += length
        k += 1 + int(rng.integers(every))
    return out, events


def occluded(markers, rng, longest=30):
    """Markers with extra occlusions of 1-``longest`` frames, about 10 % of the samples."""
    out = markers.copy()
    n_frames, n = markers.shape[:2]
    every = max(1, round(10 * (longest + 1) / 2 / n))
    for k in range(0, n_frames, every):
        i = int(rng.integers(n))
        out[k:k + int(rng.integers(1, longest + 1)), i] = np.nan
    return out


def clouds(markers, rng, ghosts, dim):
    """Shuffled clouds with ghosts: (list of (k, 3) clouds, list of truth per point)."""
    box = np.nanmin(markers, axis=(0, 1)), np.nanmax(markers, axis=(0, 1))
    out, truth = [], []
    for m in markers:
        seen = np.flatnonzero(np.isfinite(m).all(axis=1))
        g = int(rng.integers(0, 6)) if ghosts is None else ghosts
        extra = rng.uniform(box[0], box[1], (g, 3))
        if dim == 2:
            extra[:, 2] = 0.0
        pts = np.concatenate([m[seen], extra])
        who = np.concatenate([seen, np.full(g, -1)])
        order = rng.permutation(len(pts))
        out.append(pts[order])
        truth.append(who[order])
    return out, truth


def bench_repair(label, model, params, t, markers, rng):
    clean, base_time, _, _ = run(model, params, t, markers)
    repaired, rep_time, clean_pipe, _ = run(model, params, t, markers, 'repair')
    same = clean.keys() == repaired.keys() and all(
        np.array_equal(clean[k], repaired[k], equal_nan=True) for k in clean)
    swapped, events = nearby_swaps(markers, rng)
    _, _, pipe, labels = run(model, params, t, swapped, 'repair')
    undone = at_once = 0
    for k, length, i, j in events:
        # the input's row j holds marker i's point: labelled right, marker i takes row j
        # (frames where both are occluded have nothing to undo)
        right = [labels[f][i] == j and labels[f][j] == i
                 or not np.isfinite(markers[f, [i, j]]).any() for f in range(k, k + length)]
        at_once += all(right)
        undone += all(right[1:]) and (right[0] or length == 1 or right[1])
    n = max(len(events), 1)
    print(f'| {label} | repair | {len(events)} swaps: undone within 2 frames '
          f'{100 * undone / n:.1f} %, at once {100 * at_once / n:.1f} % | relabelled '
          f'{pipe.labeller.relabelled} | clean trial bit for bit: {"yes" if same else "NO"} | '
          f'step x{rep_time / base_time:.2f} ({share(clean_pipe, rep_time, t)}) |')


def bench_full(label, model, params, t, markers, rng, ghosts):
    occ = occluded(markers, rng)
    cl, truth = clouds(occ, rng, ghosts, model.dimension)
    ref, base_time, _, _ = run(model, params, t, occ)
    out, full_time, pipe, labels = run(model, params, t, cl, 'full')
    marker_ok = marker_n = ghost_ok = ghost_n = 0
    right_frames, errors = [], []
    for k in range(len(t)):
        who = truth[k]
        lab = labels.get(k)
        if lab is None:
            continue
        got = np.full(len(who), -1)
        got[lab[lab >= 0]] = np.flatnonzero(lab >= 0)
        ok = got == who
        marker_ok += int(ok[who >= 0].sum())
        marker_n += int((who >= 0).sum())
        ghost_ok += int(ok[who < 0].sum())
        ghost_n += int((who < 0).sum())
        if ok.all():
            right_frames.append(k)
            if k in out and k in ref:     # the points both runs give (a frame of
                d = np.linalg.norm(out[k] - ref[k], axis=1)     # none has no error)
                if np.isfinite(d).any():
                    errors.append(np.nanmax(d))
    e = 1e3 * np.array(errors) if errors else np.array([np.nan])
    c = pipe.labeller.counts()
    bound = placeable(model, occ, params['labelling.distance_tolerance'])
    print(f'| {label} | full, {"0-5" if ghosts is None else ghosts} ghosts | markers right '
          f'{100 * marker_ok / max(marker_n, 1):.2f} % (placeable {100 * bound:.2f} %), '
          f'ghosts rejected '
          f'{100 * ghost_ok / max(ghost_n, 1):.2f} %, points right '
          f'{100 * (marker_ok + ghost_ok) / max(marker_n + ghost_n, 1):.2f} % | frames right '
          f'{100 * len(right_frames) / len(t):.1f} % | error mm: {np.median(e):.3g} / '
          f'{np.percentile(e, 99):.3g} / {e.max():.3g} | ghosts {c["ghosts"]}, relabelled '
          f'{c["relabelled"]}, reacquisitions {c["reacquisitions"]} | step '
          f'x{full_time / base_time:.2f} ({1e3 * full_time:.2f} ms; labelling '
          f'{1e3 * pipe.labelling_s / len(t):.2f} ms, {share(pipe, full_time, t)}) |')


def placeable(model, occ, tol):
    """
    Share of the marker samples a causal labeller could place: a body (component) with a
    rigid body's worth of markers seen, or one fewer beside such a body (their shared
    joint centre), or a marker seen without a gap since it was so placed. The rest (a
    marker seen alone or in twos on its body, as a subject walks in) no frame so far
    tells apart.
    """
    from kc_ros.core.shape_match import MarkerDistances
    g = MarkerDistances(model, tol)
    seen = np.isfinite(occ[:, :, :model.dimension]).all(axis=2)
    dim, n_c = model.dimension, len(g.components)
    shared = [{int(j) for body in bodies for j in body[2]} for bodies in g.shapes]
    near = [[o for o in range(n_c) if o != c and shared[c] & shared[o]] for c in range(n_c)]
    det = np.zeros_like(seen)
    for k in range(len(seen)):
        count = [int(seen[k, g.components[c]].sum()) for c in range(n_c)]
        for c in range(n_c):
            ok = count[c] >= dim or count[c] == dim - 1 and any(count[o] >= dim
                                                                for o in near[c])
            for i in g.components[c]:
                det[k, i] = seen[k, i] and (ok or k > 0 and det[k - 1, i])
    return det.sum() / max(seen.sum(), 1)


def warm(model, params, t, markers, frames=10):
    """Each mode run on a few frames first: kernels loaded (or compiled) are not timed."""
    for mode in ('off', 'repair', 'full'):
        run(model, params, t[:frames], markers[:frames], mode)


def share(pipe, step, t):
    """The step over the same step without its labelling (one run: no load between)."""
    own = pipe.labelling_s / len(t)
    return f'x{step / max(step - own, 1e-12):.2f} of its own unlabelled part'


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--data', default=str(DATA))
    ap.add_argument('--ghosts', type=int, default=3, help='ghosts per frame (-1: 0-5)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--trials', nargs='*', default=None, help='labels of the trials to run')
    args = ap.parse_args(argv)
    ghosts = None if args.ghosts < 0 else args.ghosts
    print('| trial | mode | labels | counters | output / time |')
    print('|---|---|---|---|---|')
    for label in [r[0] for r in TRIALS] + ['four-bar']:
        if args.trials and label not in args.trials:
            continue
        loaded = load_trial(label, args.data)
        if loaded is None:
            print(f'| {label} | skipped: trial file absent in {args.data} | | | |')
            continue
        warm(*loaded)
        rng = np.random.default_rng(args.seed)
        bench_repair(label, *loaded, rng)
        bench_full(label, *loaded, rng, ghosts)
        sys.stdout.flush()


if __name__ == '__main__':
    main()
