"""
Calibrate a model from a static (or functional) trial: `kc_bag calibrate`.

The trial is a bag of PointCloud2 markers (as `kc_bag import` writes it, with
the marker names in the channel metadata ``kc_ros.marker_names``) or a TRC or
C3D file. The model's markers, and its ``calibration_markers`` where the trial
has them, are selected by name; a bag without names must hold exactly the
model's markers in model order. Missing samples (NaN) are ignored: body shapes
are medians over the frames that see the whole body, open links medians over
the frames that see both ends (`kc_ros.core.model.calibrate`).
"""

from pathlib import Path

import numpy as np

from kc_ros.core.errors import BagError, FrameError, KcError, ModelError
from kc_ros.core.model import calibrate
from kc_ros.io.bagio import BagReader
from kc_ros.io.mocap_files import MocapTrial, read_mocap
from kc_ros.ros.conversions import markers_from_cloud

MOCAP_SUFFIXES = ('.trc', '.c3d')


def read_trial(path, input_topic='/markers'):
    """Read a calibration trial (bag, TRC or C3D) as a `MocapTrial`."""
    path = Path(path)
    if path.suffix.lower() in MOCAP_SUFFIXES:
        return read_mocap(path)
    reader = BagReader(path)
    topics = reader.topics()
    if input_topic not in topics:
        raise BagError(f'{path}: no topic {input_topic} (topics: {", ".join(topics)})')
    names = reader.channel_info(input_topic).metadata.get('kc_ros.marker_names')
    names = tuple(names.split(',')) if names else None
    t, frames, n = [], [], None
    for _, msg, _, _ in reader.messages([input_topic]):
        n = n or msg.width * msg.height
        try:
            frames.append(markers_from_cloud(msg, n))
        except FrameError:
            continue
        t.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)
    if not frames:
        raise BagError(f'{path}: no usable frame on {input_topic}')
    if names is None or len(names) != n:
        names = tuple(f'#{i}' for i in range(n))
    t = np.array(t)
    rate = 1.0 / np.median(np.diff(t)) if len(t) > 1 else 1.0
    return MocapTrial(str(path), names, float(rate), t - t[0], np.array(frames), 'm', 0)


def calibrate_trial(model, trial, first_frames=None):
    """
    Calibrate `model` on a `MocapTrial`.

    Returns
    -------
    calibrated : Model
    spread : ndarray
        SD over the trial of each distance, metres.
    n_frames : int
        Frames used.

    """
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
    calibrated, spread = calibrate(model, markers, extra)
    return calibrated, spread, len(markers)


def _has(trial, name):
    try:
        trial.select([name])
    except BagError:
        return False
    return True


def rigidity_report(model, spread):
    """Lines saying how rigid each body was in the calibration trial (distance SD, mm)."""
    lines = [f'{"body":<14}{"distances":>10}{"median SD (mm)":>16}{"max SD (mm)":>13}']
    for body in model.bodies:
        sd = np.array([s for s, src in zip(spread, model.pair_sources) if src == body]) * 1e3
        if sd.size:
            lines.append(f'{body:<14}{sd.size:>10}{np.nanmedian(sd):16.2f}{np.nanmax(sd):13.2f}')
    links = [s for s, src in zip(spread, model.pair_sources) if src == 'link']
    if links:
        lines.append(f'{"links":<14}{len(links):>10}{np.nanmedian(links) * 1e3:16.2f}'
                     f'{np.nanmax(links) * 1e3:13.2f}')
    return lines


def run(args):
    """``kc_bag calibrate``: the calibrated model file and a rigidity report."""
    from kc_ros.core.model import load_model, save_model
    from kc_ros.core.params import resolve_config_path
    out = Path(args.output)
    if out.exists() and not args.force:
        raise KcError(f'{out}: exists; use --force to overwrite it')
    model = load_model(resolve_config_path(args.model, None, 'model'))
    trial = read_trial(args.input, args.input_topic)
    calibrated, spread, n = calibrate_trial(model, trial, args.frames)
    save_model(calibrated, out, spread, comment=(
        f'{model.name} ({Path(model.source).name}) calibrated by kc_bag calibrate on {n} '
        f'frames of {Path(args.input).name}.\nBody distances and shapes are in the '
        f'calibration section; spread is the SD of each distance over that trial (metres).'))
    print(f'{out}: {model.name} calibrated on {n} frames of {args.input}')
    print('how rigid each body was in that trial (SD of its distances):')
    print('\n'.join(rigidity_report(calibrated, spread)))
    return 0
