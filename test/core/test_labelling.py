"""
Tests of kc_ros.core.labelling (``input.labelling``): labels repaired and clouds labelled.

Oracles: the synthetic chain of rigid bodies (`kc_ros.studies.synthetic`, 40 markers on 8
bodies with distinct shapes, joint centres shared) and the measured gait trial with their
true labels; the labelled run of the same markers (``input.labelling off``), which a frame
labelled right must reproduce.
"""

from pathlib import Path

import numpy as np
import pytest

from kc_ros import config_path, load_model, load_params, Pipeline
from kc_ros.core.errors import FrameError, ParamError
from kc_ros.core.params import validate
from kc_ros.studies.synthetic import chain_model, chain_trial

ROOT = Path(__file__).resolve().parents[2]
GAIT = ROOT.parent / 'shared' / 'data' / 'opensim_gait2392_subject01_walk1.trc'
needs_gait = pytest.mark.skipif(not GAIT.is_file(), reason=f'the measured trial {GAIT} is '
                                'absent')
C3D = ROOT.parent / 'shared' / 'data' / 'c3dorg_Sample01_Eb015pr.c3d'
# 1 mm noise: distances hold to 5 mm (the chain's bodies have rings of markers alike).
CHAIN_PARAMS = {'smoother.cutoff_hz': 6.0, 'outliers.threshold': 0.015,
                'labelling.distance_tolerance': 0.005}


@pytest.fixture(scope='module')
def chain():
    """(model, params, t, markers (60, 35, 3)): 5 bodies of 7 markers, 1 mm noise."""
    t, markers = chain_trial(duration=0.59, rate=100.0, noise=0.001, n_bodies=5, per_body=7)
    return chain_model(5, 7), load_params(None, CHAIN_PARAMS), t, markers


def push_all(model, params, t, frames, mode):
    """Every frame pushed: (points by frame, labels by frame, the pipeline)."""
    pipe = Pipeline(model, params.replace({'input.labelling': mode}))
    points, labels = {}, {}
    for k in range(len(t)):
        try:
            out = pipe.push(t[k], frames[k], tag=k)
        except FrameError:
            out = []
        if pipe.labeller is not None:
            labels[k] = pipe.labeller.labels.copy()
        points.update({e.tag: e.points for e in out})
    return points, labels, pipe


@pytest.fixture(scope='module')
def reference(chain):
    return push_all(*chain, 'off')[0]


def clouds(markers, rng, ghosts=3):
    """Shuffled clouds with ghosts in the markers' box: (clouds, marker of each point)."""
    low, high = np.nanmin(markers, axis=(0, 1)), np.nanmax(markers, axis=(0, 1))
    out, truth = [], []
    for m in markers:
        seen = np.flatnonzero(np.isfinite(m).all(axis=1))
        pts = np.concatenate([m[seen], rng.uniform(low, high, (ghosts, 3))])
        who = np.concatenate([seen, np.full(ghosts, -1)])
        order = rng.permutation(len(pts))
        out.append(pts[order])
        truth.append(who[order])
    return out, truth


def right_share(labels, truth):
    """Share of the points (markers and ghosts) labelled right, and per frame all right."""
    ok, n, frames = 0, 0, []
    for k, who in enumerate(truth):
        got = np.full(len(who), -1)
        lab = labels[k]
        got[lab[lab >= 0]] = np.flatnonzero(lab >= 0)
        ok += int((got == who).sum())
        n += len(who)
        frames.append(bool((got == who).all()))
    return ok / n, np.array(frames)


def body_markers(model, body):
    return [model.marker_names.index(n) for n in model.bodies[body] if n in model.marker_names]


# -- full ----------------------------------------------------------------------------------
def test_shuffled_clouds_with_ghosts_are_labelled_without_a_labelled_start(chain, reference):
    """
    No labelled first frame: the bodies are found by their shapes in the first frames
    (a search of bounded time per frame), then every point is right, and the outputs are
    those of the labelled run to 1 mm.
    """
    model, params, t, markers = chain
    cl, truth = clouds(markers, np.random.default_rng(1))
    points, labels, pipe = push_all(model, params, t, cl, 'full')
    share, frames = right_share(labels, truth)
    assert share >= 0.97 and frames[5:].all(), (share, np.flatnonzero(~frames))
    right = [k for k in np.flatnonzero(frames) if k in points]
    worst = max(np.abs(points[k] - reference[k]).max() for k in right)
    assert worst < 1e-3, worst
    counts = pipe.labeller.counts()
    # every ghost, and the markers not yet found in the first frames
    assert 3 * len(t) <= counts['ghosts'] <= 3 * len(t) + 5 * model.n_markers, counts
    assert counts['reacquisitions'] >= model.n_markers    # the first frame: by shapes


def test_a_ghost_where_an_occluded_marker_is_expected_is_not_taken(chain):
    """A ghost 35 mm off an occluded marker (in its gate, out of its distances) stays a ghost."""
    model, params, t, markers = chain
    i = body_markers(model, 'body2')[-1]
    others = [j for j in body_markers(model, 'body2') if j != i]
    occluded = markers.copy()
    occluded[20:40, i] = np.nan
    rng = np.random.default_rng(2)
    cl, truth = clouds(occluded, rng, ghosts=2)
    for k in range(20, 40):
        away = markers[k, i] - markers[k, others].mean(axis=0)
        ghost = markers[k, i] + 0.035 * away / np.linalg.norm(away)
        cl[k] = np.vstack([cl[k], ghost])
        truth[k] = np.append(truth[k], -1)
    _, labels, pipe = push_all(model, params, t, cl, 'full')
    taken = sum(labels[k][i] >= 0 for k in range(20, 40))
    assert taken <= 1, taken
    share, frames = right_share(labels, truth)
    assert frames[10:].all(), np.flatnonzero(~frames)


def test_a_body_is_found_again_after_a_long_occlusion(chain):
    """A whole body occluded for 25 frames (> reacquire_frames) is labelled again at once."""
    model, params, t, markers = chain
    body = body_markers(model, 'body3')
    occluded = markers.copy()
    occluded[15:40, body] = np.nan
    cl, truth = clouds(occluded, np.random.default_rng(3))
    _, labels, pipe = push_all(model, params, t, cl, 'full')
    for k in range(42, len(t)):    # from the second frame it is seen again
        rows = [int(np.flatnonzero(truth[k] == i)[0]) for i in body]
        assert list(labels[k][body]) == rows, k
    assert pipe.labeller.reacquisitions >= len(body) + 20


@pytest.mark.skipif(not C3D.is_file(), reason=f'the measured trial {C3D} is absent')
def test_a_marker_back_beside_one_labelled_marker_of_its_body_is_labelled():
    """
    The c3d.org sample's left foot (three markers, no joint) with LFT3 occluded and LFT2
    occluded for longer than ``reacquire_frames``: LFT2 back (no prediction) beside LFT1
    has one distance to a marker placed; the only free point at that distance is it, and
    the cloud's three ghosts are too few to put one there by chance: labelled from the
    frame it is back. Not with 300 ghosts more in the cloud's box (the chance is high).
    """
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(config_path('c3d_sample01_clusters_calibrated.yaml'))
    params = load_params(config_path('c3d_sample01_node.yaml'))
    trial = read_mocap(C3D).select(model.marker_names)
    markers = np.asarray(trial.markers, float)[100:200].copy()
    t = np.arange(len(markers)) / trial.rate_hz
    lft1, lft2, lft3 = (model.marker_names.index(n) for n in ('LFT1', 'LFT2', 'LFT3'))
    markers[30:, lft3] = np.nan
    markers[30:60, lft2] = np.nan
    assert np.isfinite(markers[:, [lft1, lft2]]).all(axis=2)[60:].all()
    cl, truth = clouds(markers, np.random.default_rng(6))
    _, labels, _ = push_all(model, params, t, cl, 'full')
    back = [labels[k][lft2] == np.flatnonzero(truth[k] == lft2)[0] for k in range(60, 100)]
    assert all(back), np.flatnonzero(~np.array(back))


@pytest.mark.skipif(not C3D.is_file(), reason=f'the measured trial {C3D} is absent')
def test_one_distance_places_a_marker_only_where_chance_would_not():
    """
    `MarkerDistances.search` with LFT1 placed: LFT2's point, the only one at their
    distance, is taken among 3 other points in a 1 m box, not among 300 (none of them at
    the distance, but 0.3 expected there by chance: the point could be a ghost).
    """
    from kc_ros.core.shape_match import MarkerDistances
    model = load_model(config_path('c3d_sample01_clusters_calibrated.yaml'))
    g = MarkerDistances(model, 0.015)
    lft1, lft2 = model.marker_names.index('LFT1'), model.marker_names.index('LFT2')
    comp = g.component_of[lft1]
    length = dict(zip(*g.neighbours[lft1]))[lft2]
    rng = np.random.default_rng(0)
    for n_other, found in ((3, {lft2: 1}), (300, {})):
        other = rng.uniform(-0.5, 0.5, (4 * n_other, 3))
        far = np.abs(np.linalg.norm(other, axis=1) - length) > 0.1
        cloud = np.vstack([[0.0, 0.0, 0.0], [length, 0.0, 0.0], other[far][:n_other]])
        where = np.full((model.n_markers, 3), np.nan)
        where[lft1] = cloud[0]
        free = np.ones(len(cloud), bool)
        free[0] = False
        assert g.search(comp, cloud, free, where) == found, n_other


def measured_frame(model_file, params_file, trial_file, names):
    """(labeller, points of the first frame where ``names`` are all seen, row of each)."""
    from kc_ros.core.labelling import Labeller
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(config_path(model_file))
    params = load_params(config_path(params_file), {'input.labelling': 'full'})
    trial = read_mocap(ROOT.parent / 'shared' / 'data' / trial_file).select(model.marker_names)
    markers = np.asarray(trial.markers, float)
    idx = [model.marker_names.index(n) for n in names]
    k = int(np.flatnonzero(np.isfinite(markers[:, idx]).all(axis=(1, 2)))[0])
    seen = np.flatnonzero(np.isfinite(markers[k]).all(axis=1))
    row = np.full(model.n_markers, -1)
    row[seen] = np.arange(len(seen))
    return Labeller(model, params), markers[k, seen], row


@pytest.mark.skipif(not C3D.is_file(), reason=f'the measured trial {C3D} is absent')
def test_a_body_carried_onto_a_body_alike_by_the_prediction_loses_its_labels():
    """
    The c3d.org right thigh's labels on the right shank's points (the same plate: its
    distances hold), the pelvis labelled right: the thigh's hip centre is far from the
    pelvis's, and the thigh loses its labels; the pelvis keeps its own. Labels right
    are left as they are.
    """
    names = ['PV1', 'PV2', 'PV3', 'pv4', 'RSK1', 'RSK2', 'RSK3', 'RSK4']
    lab, pts, row = measured_frame('c3d_sample01_clusters_calibrated.yaml',
                                   'c3d_sample01_node.yaml', C3D.name, names)
    index = {n: i for i, n in enumerate(lab.model.marker_names)}
    right = np.full(lab.model.n_markers, -1)
    for n in names:
        right[index[n]] = row[index[n]]
    labels = right.copy()
    lab._joint_conflicts(labels, pts)
    assert np.array_equal(labels, right)
    for k in range(1, 5):
        labels[index[f'RTH{k}']], labels[index[f'RSK{k}']] = row[index[f'RSK{k}']], -1
    lab._joint_conflicts(labels, pts)
    assert (labels[[index[f'RTH{k}'] for k in range(1, 5)]] < 0).all()
    assert all(labels[index[n]] == row[index[n]] for n in names[:4])


@pytest.mark.skipif(not (ROOT.parent / 'shared' / 'data' / 'opensim_walking5.c3d').is_file(),
                    reason='the measured trial opensim_walking5.c3d is absent')
def test_one_label_its_joint_centres_disagree_with_is_dropped():
    """
    walking5: the left thigh and foot labelled right place the left shank's knee and ankle
    centres; the shank's one label, LTB1, on the right shank's RTB2 (the same cluster): a
    point and the two centres are a triangle the shank's shape does not make, and the
    label is dropped; LTB1 on its own point is kept.
    """
    names = ['LTH1', 'LTH2', 'LTH3', 'LCAL', 'LMT1', 'LMT2', 'LTB1', 'RTB2']
    lab, pts, row = measured_frame('walking5_clusters_calibrated.yaml', 'walking5_node.yaml',
                                   'opensim_walking5.c3d', names)
    index = {n: i for i, n in enumerate(lab.model.marker_names)}
    labels = np.full(lab.model.n_markers, -1)
    for n in names[:6]:
        labels[index[n]] = row[index[n]]
    labels[index['LTB1']] = row[index['LTB1']]
    right = labels.copy()
    lab._joint_conflicts(labels, pts)
    assert np.array_equal(labels, right)
    labels[index['LTB1']] = row[index['RTB2']]
    lab._joint_conflicts(labels, pts)
    assert labels[index['LTB1']] < 0
    assert all(labels[index[n]] == row[index[n]] for n in names[:6])


@pytest.mark.skipif(not (ROOT.parent / 'shared' / 'data' / 'opensim_walking5.c3d').is_file(),
                    reason='the measured trial opensim_walking5.c3d is absent')
def test_a_rigid_body_fitted_in_full_takes_its_points_from_a_body_of_two_labels():
    """
    walking5: the left foot's LMT1 and LMT2 (their one distance, 98 mm, near the PSIS
    markers' 100 mm) carried onto RPSI and LPSI, the pelvis unlabelled (or its two ASIS
    markers labelled): the pelvis's four markers fit its shape and take the points; the
    foot loses its labels.
    """
    names = ['RASI', 'LASI', 'RPSI', 'LPSI']
    lab, pts, row = measured_frame('walking5_clusters_calibrated.yaml', 'walking5_node.yaml',
                                   'opensim_walking5.c3d', names)
    index = {n: i for i, n in enumerate(lab.model.marker_names)}
    labels = np.full(lab.model.n_markers, -1)
    labels[index['LMT1']], labels[index['LMT2']] = row[index['LPSI']], row[index['RPSI']]
    lab._reclaim(labels, pts)
    assert [labels[index[n]] for n in names] == [row[index[n]] for n in names]
    assert labels[index['LMT1']] < 0 and labels[index['LMT2']] < 0
    assert lab.relabelled == 2
    # the pelvis's ASIS markers labelled already: it takes the two others the same way
    labels[:] = -1
    labels[index['RASI']], labels[index['LASI']] = row[index['RASI']], row[index['LASI']]
    labels[index['LMT1']], labels[index['LMT2']] = row[index['LPSI']], row[index['RPSI']]
    lab._reclaim(labels, pts)
    assert [labels[index[n]] for n in names] == [row[index[n]] for n in names]
    assert labels[index['LMT1']] < 0 and labels[index['LMT2']] < 0


def test_nothing_to_find_only_where_the_search_finds_nothing(chain):
    """
    `labelling_place.nothing_to_find` (the labeller skips those searches) against the
    search itself: over clouds of a body's remaining markers, some occluded, and ghosts,
    it holds only where the search places nothing, and never while a marker is there.
    """
    from kc_ros.core.labelling_place import nothing_to_find
    from kc_ros.core.shape_match import MarkerDistances
    model, params, t, markers = chain
    g = MarkerDistances(model, params['labelling.distance_tolerance'])
    rng = np.random.default_rng(9)
    low, high = np.nanmin(markers, axis=(0, 1)), np.nanmax(markers, axis=(0, 1))
    said = 0
    for trial in range(60):
        k = int(rng.integers(len(t)))
        c = int(rng.integers(len(g.components)))
        body = g.components[c]
        placed = rng.random(len(body)) < 0.6
        placed[0] = True
        where = np.full((model.n_markers, 3), np.nan)
        where[body[placed]] = markers[k, body[placed]]
        shown = body[~placed][rng.random(int((~placed).sum())) < 0.3]
        cloud = np.vstack([markers[k, shown], rng.uniform(low, high, (5, 3))])
        free = np.ones(len(cloud), bool)
        nothing = nothing_to_find(g, c, cloud, free, where)
        if len(shown):
            assert not nothing, trial
        if nothing:
            said += 1
            g.budget = 6000
            assert g.search(c, cloud, free, where) == {}, trial
    assert said >= 10, said


def test_cloud_checks_and_a_refused_cloud_changes_nothing(chain):
    model, params, t, markers = chain
    cl, _ = clouds(markers[:12], np.random.default_rng(6))
    pipe = Pipeline(model, params.replace({'input.labelling': 'full'}))
    with pytest.raises(FrameError) as info:
        pipe.push(t[0], np.ones((20 * model.n_markers, 3)))
    assert info.value.reason == 'point_count'
    with pytest.raises(FrameError) as info:
        pipe.push(t[0], np.ones((5, 4)))
    assert info.value.reason == 'shape'
    for empty in (np.empty((0, 3)), np.full((4, 3), np.nan), np.zeros((3, 3))):
        with pytest.raises(FrameError) as info:    # no point: all markers missing
            pipe.push(t[0], empty)
        assert info.value.reason == 'all_missing'
    out = {}
    for k in range(12):
        out.update({e.tag: e.points for e in pipe.push(t[k], cl[k], tag=k)})
        with pytest.raises(FrameError):
            pipe.push(t[k], cl[k][::-1])     # stamp not after the previous one
    want, _, _ = push_all(model, params, t[:12], cl, 'full')
    assert out.keys() == want.keys()
    for k in want:
        assert np.array_equal(out[k], want[k], equal_nan=True), k


# -- repair ----------------------------------------------------------------------------------
def test_repair_swaps_back_exchanged_labels(chain):
    """Labels of two markers of a body exchanged for 1-6 frames: right again at once."""
    model, params, t, markers = chain
    rng = np.random.default_rng(4)
    swapped, events = markers.copy(), []
    for k in range(5, len(t) - 8, 9):
        i, j = rng.choice(body_markers(model, f'body{rng.integers(5)}'), 2, replace=False)
        length = int(rng.integers(1, 7))
        swapped[k:k + length, [i, j]] = markers[k:k + length, [j, i]]
        events.append((k, length, i, j))
    _, labels, pipe = push_all(model, params, t, swapped, 'repair')
    undone = 0
    for k, length, i, j in events:
        # the input's row j holds marker i's point: right, marker i takes row j
        right = [labels[f][i] == j and labels[f][j] == i for f in range(k, k + length)]
        undone += all(right[1:]) and (right[0] or length == 1)
    assert undone == len(events), (undone, len(events))
    assert pipe.labeller.relabelled >= 2 * sum(e[1] for e in events)


def test_repair_gives_back_a_point_taken_by_a_marker_seen_for_the_first_time(chain):
    """
    A marker of a body never seen before (no prediction) appears with the label of a
    marker of another body (their points exchanged for 6 frames): its point is where the
    other is predicted, and the other's point is far from it: swapped back at once. And a
    marker's point given to the label of an occluded marker of its body, with one other
    marker of the body seen, at distances alike from both (the distances cannot tell):
    the prediction gives it back (the two gates of the marker missing, one either way, are
    no evidence).
    """
    model, params, t, markers = chain
    i, j = body_markers(model, 'body1')[2], body_markers(model, 'body3')[4]
    first = markers.copy()
    first[:, body_markers(model, 'body3')] = np.nan
    first[30:, j] = markers[30:, j]
    swapped = first.copy()
    swapped[30:36, [i, j]] = first[30:36, [j, i]]
    _, labels, _ = push_all(model, params, t, swapped, 'repair')
    assert all(labels[f][i] == j and labels[f][j] == i for f in range(30, 36))
    body = body_markers(model, 'body2')
    x = markers[30]

    def alike(a, b, d):
        return abs(np.linalg.norm(x[d] - x[a]) - np.linalg.norm(x[d] - x[b]))
    a, b, d = min(((a, b, d) for a in body for b in body for d in body
                   if len({a, b, d}) == 3), key=lambda m: alike(*m))
    assert alike(a, b, d) < 1e-3
    occluded = markers.copy()
    occluded[25:40, [m for m in body if m not in (b, d)]] = np.nan
    occluded[30:36, b], occluded[30:36, a] = np.nan, markers[30:36, b]
    _, labels, _ = push_all(model, params, t, occluded, 'repair')
    assert all(labels[f][b] == a for f in range(30, 36))


def test_repair_acts_in_run_and_step_as_in_push(chain):
    """The compiled routes of `Pipeline.run` and `step` must not skip the labelling."""
    model, params, t, markers = chain
    params = params.replace({'outliers.threshold': 0.0})   # a configuration the kernel takes
    swapped = markers.copy()
    swapped[20:24, [0, 1]] = markers[20:24, [1, 0]]
    pushed, _, by_push = push_all(model, params, t, swapped, 'repair')
    params = params.replace({'input.labelling': 'repair'})
    run = Pipeline(model, params)
    traj = run.run(t, swapped)
    step = Pipeline(model, params)
    stepped = [step.step(t[k], swapped[k]).points for k in range(len(t))]
    assert run.labeller.relabelled == step.labeller.relabelled == by_push.labeller.relabelled > 0
    for k in range(len(t)):
        np.testing.assert_array_equal(traj.points[k], pushed[k])
        np.testing.assert_array_equal(stepped[k], pushed[k])


def test_repair_leaves_a_clean_trial_bit_for_bit(chain):
    model, params, t, markers = chain
    off = Pipeline(model, params).run(t, markers)
    on = Pipeline(model, params.replace({'input.labelling': 'repair'}))
    rep = on.run(t, markers)
    for name in ('q', 'qd', 'qdd', 'points', 'residual', 'iterations'):
        assert np.array_equal(getattr(off, name), getattr(rep, name), equal_nan=True), name
    assert on.labeller.relabelled == 0


def drifting(markers, model, body, start, rate):
    """A marker of ``body`` carried off it from frame ``start`` at ``rate`` m per frame."""
    i = body_markers(model, body)[0]
    others = [j for j in body_markers(model, body) if j != i]
    out = markers.copy()
    for k in range(start, len(out)):
        away = markers[k, i] - markers[k, others].mean(axis=0)
        out[k, i] += rate * (k - start) * away / np.linalg.norm(away)
    return out, i


def test_a_marker_drifting_off_its_body_keeps_its_label(chain):
    """
    A marker carried off its body by 1 mm a frame (30 mm at the end, 6 distance
    tolerances: as a marker the capture mistracks) stays that marker: it is the only point
    on its own path, the body's other markers hold without it, and they keep theirs.
    """
    model, params, t, markers = chain
    moved, i = drifting(markers, model, 'body2', 30, 0.001)
    cl, truth = clouds(moved, np.random.default_rng(6))
    _, labels, _ = push_all(model, params, t, cl, 'full')
    share, frames = right_share(labels, truth)
    assert frames[10:].all(), np.flatnonzero(~frames)
    rows = [int(np.flatnonzero(truth[k] == i)[0]) for k in range(len(t))]
    assert all(labels[k][i] == rows[k] for k in range(40, len(t)))   # beyond 10 mm


def test_a_ghost_on_a_drifting_markers_path_is_not_taken(chain):
    """
    A ghost next to a marker that drifts off its body (4 mm farther off, on its path): the
    marker is no longer alone there and its distances decide; the ghost is never taken,
    nor given to another marker.
    """
    model, params, t, markers = chain
    moved, i = drifting(markers, model, 'body2', 30, 0.001)
    cl, truth = clouds(moved, np.random.default_rng(7))
    others = [j for j in body_markers(model, 'body2') if j != i]
    for k in range(35, len(t), 4):
        away = markers[k, i] - markers[k, others].mean(axis=0)
        ghost = moved[k, i] + 0.004 * away / np.linalg.norm(away)
        cl[k] = np.vstack([cl[k], ghost])
        truth[k] = np.append(truth[k], -1)
    _, labels, _ = push_all(model, params, t, cl, 'full')
    for k in range(35, len(t), 4):
        assert len(cl[k]) - 1 not in labels[k], k


@pytest.mark.skipif(not C3D.is_file(), reason=f'the measured trial {C3D} is absent')
def test_a_start_with_ghosts_among_bodies_alike_labels_the_model():
    """
    The c3d.org sample's leg clusters are alike: with a marker of the right thigh
    occluded, its three others fit the shank's points. From no labelled frame, with ghosts,
    the first search of a body may take another's points; it is searched again off them:
    from the first frame every marker the model's distances hold is labelled right, none
    wrong (the left foot's distances are 26 mm off in the recording, and a foot of two
    markers seen is not placed: at most those two left).
    """
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(config_path('c3d_sample01_clusters_calibrated.yaml'))
    params = load_params(config_path('c3d_sample01_node.yaml'))
    trial = read_mocap(C3D).select(model.marker_names)
    markers = np.asarray(trial.markers, float)[:10]
    markers[:, model.marker_names.index('RTH2')] = np.nan
    t = np.arange(len(markers)) / trial.rate_hz
    cl, truth = clouds(markers, np.random.default_rng(8))
    _, labels, _ = push_all(model, params, t, cl, 'full')
    for k in range(len(t)):
        got = np.full(len(truth[k]), -1)
        got[labels[k][labels[k] >= 0]] = np.flatnonzero(labels[k] >= 0)
        who = truth[k]
        assert not ((got >= 0) & (got != who)).any(), k          # nothing labelled wrong
        assert ((who >= 0) & (got != who)).sum() <= 2, k          # at most the foot missed


# -- measured gait -----------------------------------------------------------------------------
@pytest.fixture(scope='module')
def gait():
    from kc_ros.io.mocap_files import read_mocap
    model = load_model(config_path('gait2392_lower_calibrated.yaml'))
    params = load_params(config_path('gait2392_node.yaml'))
    trial = read_mocap(GAIT).select(model.marker_names)
    markers = np.asarray(trial.markers, float)[:30]
    return model, params, np.arange(len(markers)) / trial.rate_hz, markers


@needs_gait
def test_measured_gait_clouds_are_labelled_and_clean_repair_is_unchanged(gait):
    model, params, t, markers = gait
    reference = push_all(model, params, t, markers, 'off')[0]
    repaired = push_all(model, params, t, markers, 'repair')[0]
    assert all(np.array_equal(reference[k], repaired[k]) for k in reference)
    cl, truth = clouds(markers, np.random.default_rng(5))
    points, labels, _ = push_all(model, params, t, cl, 'full')
    share, frames = right_share(labels, truth)
    assert share >= 0.99, share
    worst = max(np.abs(points[k] - reference[k]).max() for k in np.flatnonzero(frames))
    assert worst < 1e-3, worst


# -- parameters ----------------------------------------------------------------------------------
def test_labelling_parameters():
    assert validate({})['input.labelling'] == 'off'
    assert validate({'input.labelling': False})['input.labelling'] == 'off'   # YAML's off
    assert validate({'input.labelling': 'full'})['input.labelling'] == 'full'
    with pytest.raises(ParamError, match='input.labelling: must be one of off, repair, full'):
        validate({'input.labelling': 'on'})
    with pytest.raises(ParamError, match='labelling.gate'):
        validate({'labelling.gate': 0.5})
    open_model = load_model(config_path('walking5_clusters.yaml'))
    with pytest.raises(ParamError, match='labelling needs its distances'):
        Pipeline(open_model, load_params(None, {'input.labelling': 'full',
                                                'calibration.frames': 10}))


def test_the_compiled_rigid_fit_is_the_numpy_one():
    from scipy.spatial.transform import Rotation
    from kc_ros.core.shape_kernels import rigid_fit, rigid_fit_reference
    rng = np.random.default_rng(5)
    for dim in (2, 3):
        for k in range(200):
            n = int(rng.integers(dim, 8))
            shape = rng.standard_normal((n, dim))
            rot = Rotation.random(random_state=k).as_matrix()
            if dim == 2:
                c, s = np.cos(k), np.sin(k)
                rot = np.array([[c, -s], [s, c]])
            mirror = np.eye(dim)
            mirror[0, 0] = -1.0 if k % 3 == 0 else 1.0     # a mirror image: no proper fit
            pts = shape @ mirror @ rot + rng.standard_normal(dim) \
                + 0.01 * rng.standard_normal((n, dim))
            others = rng.standard_normal((2, dim))
            rms, moved = rigid_fit(shape, pts, others)
            want_rms, want_moved = rigid_fit_reference(shape, pts, others)
            assert abs(rms - want_rms) <= 1e-12
            np.testing.assert_allclose(moved, want_moved, rtol=0, atol=1e-12)
            assert rigid_fit(shape, pts)[1] is None
            if k % 3:
                assert rms < 0.05     # the noise: the proper motion found


def candidates_numpy(cloud, free, allowed, ends, others, lengths, tols, order):
    """The search's candidates as NumPy expressions (the code `candidates` replaced)."""
    pos = ends[others]
    ok = np.isfinite(pos).all(axis=1)
    cand = free.copy()
    if allowed is not None:
        cand &= allowed
    idx = np.flatnonzero(cand)
    if ok.any():
        e = np.abs(np.linalg.norm(cloud[idx, None, :] - pos[ok][None], axis=2) - lengths[ok])
        good = (e <= tols[ok]).all(axis=1)
        idx, e = idx[good], (e[good] ** 2).sum(axis=1)
    else:
        e = np.zeros(idx.size)
    rank = e if order is None else order[idx] + e
    sort = np.argsort(rank, kind='stable')
    return idx[sort], e[sort], int(ok.sum())


def test_the_search_candidates_are_those_of_the_numpy_expressions():
    from kc_ros.core.shape_kernels import candidates
    rng = np.random.default_rng(11)
    for trial in range(300):
        dim = 2 if trial % 4 == 0 else 3
        k, m = int(rng.integers(0, 40)), int(rng.integers(1, 14))   # up to 13 distances
        ends = rng.uniform(-1, 1, (20, dim))
        ends[rng.random(20) < 0.3] = np.nan
        others = rng.choice(20, m, replace=False)
        centre = rng.uniform(-1, 1, dim)
        lengths = np.linalg.norm(ends[others] - centre, axis=1)
        lengths = np.where(np.isfinite(lengths), lengths, 0.5)
        cloud = centre + 0.02 * rng.standard_normal((k, dim))
        cloud[: k // 3] = rng.uniform(-1, 1, (k // 3, dim))    # points at other distances
        if k > 4:
            cloud[3] = cloud[2]                                  # a tie
        tols = np.full(m, 0.08)
        free = rng.random(k) < 0.8
        allowed = rng.random(k) < 0.8 if trial % 2 else None
        order = np.round(rng.random(k), 1) if trial % 3 else None
        want = candidates_numpy(cloud, free, allowed, ends, others, lengths, tols, order)
        got = candidates(cloud, free, free if allowed is None else allowed, allowed is not None,
                         ends, others, lengths, tols, lengths if order is None else order,
                         order is not None)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])      # the same bits
        assert got[2] == want[2]
