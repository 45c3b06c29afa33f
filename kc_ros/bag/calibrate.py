"""
Calibrate a model from a static (or functional) trial: `kc_bag calibrate`.

The trial is a bag of PointCloud2 markers (as `kc_bag import` writes it, with
the marker names in the channel metadata ``kc_ros.marker_names``) or a TRC or
C3D file. The model's markers, and its ``calibration_markers`` where the trial
has them, are selected by name; a bag without names must hold exactly the
model's markers in model order. Missing samples (NaN) are ignored: body shapes
are medians over the frames that see the whole body, open links medians over
the frames that see both ends (`kc_ros.core.model.calibrate`); a part is refused
only when fewer than ``--min-frames`` frames see it. ``--start`` / ``--end`` choose
the frames (`kc_ros.io.mocap_trial.FrameWindow`), ``--frames N`` the first N of them.
"""

import os
from pathlib import Path

import numpy as np

from kc_ros.core.errors import BagError, FrameError, KcError, ModelError
from kc_ros.core.model import calibrate
from kc_ros.io.bagio import BagReader
from kc_ros.io.mocap_files import MocapTrial, read_mocap
from kc_ros.io.mocap_trial import FrameWindow
from kc_ros.ros.conversions import markers_from_cloud

MOCAP_SUFFIXES = ('.trc', '.c3d')


def read_trial(path, input_topic='/markers', window=None):
    """
    Read a calibration trial (bag, TRC or C3D) as a `MocapTrial`.

    With a `FrameWindow`, only its frames: a bag's frames are the messages of
    `input_topic` (their log times from the first one's, their index among them), a
    file's its rows. The trial's times stay as read (a bag's from its first frame).
    """
    path = Path(path)
    window = window or FrameWindow()
    if path.suffix.lower() in MOCAP_SUFFIXES:
        return read_mocap(path).window(window)
    reader = BagReader(path)
    topics = reader.topics()
    if input_topic not in topics:
        raise BagError(f'{path}: no topic {input_topic} (topics: {", ".join(topics)})')
    names = reader.channel_info(input_topic).metadata.get('kc_ros.marker_names')
    names = tuple(names.split(',')) if names else None
    t, frames, n = [], [], None
    for _, msg, _, _ in window.messages(reader.messages([input_topic]), input_topic):
        n = n or msg.width * msg.height
        try:
            frames.append(markers_from_cloud(msg, n))
        except FrameError:
            continue
        t.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)
    if not frames:
        raise BagError(f'{path}: no usable frame on {input_topic}'
                       + (f' in {window.describe()}' if not window.whole else ''))
    if names is None or len(names) != n:
        names = tuple(f'#{i}' for i in range(n))
    t = np.array(t)
    rate = 1.0 / np.median(np.diff(t)) if len(t) > 1 else 1.0
    return MocapTrial(str(path), names, float(rate), t - t[0], np.array(frames), 'm', 0)


def calibrate_trial(model, trial, first_frames=None, min_frames=None):
    """
    Calibrate `model` on a `MocapTrial`.

    Parameters
    ----------
    model : Model
    trial : MocapTrial
    first_frames : int, optional
        Use only the first N frames of the trial.
    min_frames : int, optional
        Frames that must see a body whole (its shape) or both ends of an open distance
        (`kc_ros.core.calibration.required_frames`).

    Returns
    -------
    calibrated : Model
    spread : ndarray
        SD over the trial of each distance, metres.
    usage : CalibrationUsage
        Frames used, and per body and open distance.

    """
    if first_frames is not None and first_frames < 1:
        raise KcError(f'--frames {first_frames}: must be a number of frames >= 1')
    frames = slice(None, first_frames)
    if trial.marker_names[0].startswith('#'):
        if len(trial.marker_names) != model.n_markers:
            raise ModelError(f'{trial.source}: the bag has {len(trial.marker_names)} markers '
                             f'and no names; the model {model.source} has {model.n_markers}')
        markers, extra = trial.markers[frames], {}
    else:
        markers = trial.select(model.marker_names,
                               source_label=f'model {model.source}').markers[frames]
        have = [c for c in model.calibration_markers if _has(trial, c)]
        extra = {c: trial.select([c]).markers[frames, 0] for c in have}
    if min_frames is not None and min_frames > len(markers):
        raise ModelError(f'--min-frames {min_frames} is more than the {len(markers)} frames '
                         f'used from {trial.source}: no body or link could be calibrated')
    try:
        return calibrate(model, markers, extra, min_frames=min_frames, return_usage=True)
    except ModelError as exc:
        raise ModelError(f'{exc}; in {trial.source}, {len(markers)} frames used') from None


def _has(trial, name):
    try:
        trial.select([name])
    except BagError:
        return False
    return True


def calibration_report(model, spread, usage, first_index=0):
    """
    Lines saying what calibrated each body and open link, and how rigid it was.

    First the frames in view (that see a marker; numbered from `first_index`, the index
    in the trial of the first frame used). Per body: the frames that saw it whole (its
    shape's), whether a shape was found, its least seen point, its distances and their
    SD over those frames (mm); then each open distance calibrated on its own (open links,
    bodies without shape) with its frames, and the markers never seen.
    """
    need = usage.min_frames
    count, first, last = usage.in_view
    lines = [f'frames in view (a marker seen): {count} of {usage.n_frames}' + (
        f', from frame {first + first_index} to {last + first_index}' if count else ''),
        'frames that saw each body whole, and how rigid it was (SD of its distances):',
        f'{"body":<14}{"frames":>7}  {"shape":<7}{"least seen (frames)":<22}'
        f'{"distances":>9}{"median SD (mm)":>16}{"max SD (mm)":>13}']
    for body, members in model.bodies.items():
        sd = np.array([s for s, src in zip(spread, model.pair_sources) if src == body]) * 1e3
        counts = [(usage.points.get(n, usage.n_frames), n) for n in members]
        fewest, name = min(counts)
        least = f'{name} {fewest}' if fewest < usage.n_frames else 'all seen throughout'
        shape = 'yes' if body in usage.shapes else 'no'
        med, top = ((np.nanmedian(sd), np.nanmax(sd)) if sd.size and np.isfinite(sd).any()
                    else (np.nan, np.nan))
        lines.append(f'{body:<14}{usage.bodies[body]:>7}  {shape:<7}'
                     f'{least:<22}{sd.size:>9}{med:16.2f}{top:13.2f}')
    missing = [b for b in model.bodies if b not in usage.shapes]
    if missing:
        lines.append(f'bodies seen whole in fewer than {need} frames, no shape (their '
                     f'distances one by one): {", ".join(missing)}')
    if usage.distances:
        lines.append(f'open distances calibrated one by one (median over the frames that '
                     f'see both ends, at least {need}):')
        names = model.point_names + model.fixed_names
        where = {(names[a], names[b]): k for k, (a, b) in enumerate(model.pairs)}
        for (a, b), (src, n) in usage.distances.items():
            k = where.get((a, b))
            sd = '' if k is None else f', SD {spread[k] * 1e3:.2f} mm'
            lines.append(f'  {a}-{b} ({src}): {n} frames{sd}')
    never = [n for n in model.marker_names if usage.points.get(n) == 0]
    if never:
        lines.append(f'markers never seen in these frames (left out): {", ".join(never)}')
    return lines


def _frames_used(trial, window, n):
    """'frames K0-K1 (T0-T1 s from the first frame)' of the `n` frames used."""
    k0, t0 = (window.used[0], window.used[2] / 1e9) if window.used else (0, 0.0)
    t1 = t0 + float(trial.t[n - 1] - trial.t[0])
    return f'frames {k0}-{k0 + n - 1} ({t0:.3f}-{t1:.3f} s from the first frame)'


def run(args):
    """``kc_bag calibrate``: the calibrated model file and what calibrated each part."""
    from kc_ros.core.model import load_model, save_model
    from kc_ros.core.params import resolve_config_path
    out = Path(args.output)
    if os.path.lexists(out) and not args.force:   # a symlink there too (it is replaced)
        raise KcError(f'{out}: exists; use --force to overwrite it')
    if args.min_frames is not None and args.min_frames < 1:
        raise KcError(f'--min-frames {args.min_frames}: must be a number of frames >= 1')
    window = FrameWindow(args.start, args.end)
    model = load_model(resolve_config_path(args.model, None, 'model'))
    trial = read_trial(args.input, args.input_topic, window)
    calibrated, spread, usage = calibrate_trial(model, trial, args.frames, args.min_frames)
    n = usage.n_frames
    used = _frames_used(trial, window, n)
    save_model(calibrated, out, spread, comment=(
        f'{model.name} ({Path(model.source).name}) calibrated by kc_bag calibrate on {n} '
        f'frames of {Path(args.input).name}, {used}.\nBody distances and shapes are in '
        f'the calibration section; spread is the SD of each distance over those frames '
        f'(metres).'))
    print(f'{out}: {model.name} calibrated on {n} frames of {args.input}: {used}; at least '
          f'{usage.min_frames} frames per body shape or open distance (--min-frames)')
    first = window.used[0] if window.used else 0
    print('\n'.join(calibration_report(calibrated, spread, usage, first)))
    return 0
