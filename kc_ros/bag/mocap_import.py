"""
``kc_bag import``: a TRC or C3D file to a bag of PointCloud2 markers.
"""

from types import SimpleNamespace

import numpy as np

from kc_ros.bag.common import CLOUD, INPUT_TOPIC, absolute_topic, as_model
from kc_ros.core.errors import BagError
from kc_ros.io.bagio import BagWriter
from kc_ros.io.cdr import FrameEncoder
from kc_ros.io.layout import NS_PER_S
from kc_ros.io.mocap_files import read_mocap
from kc_ros.io.mocap_trial import FrameWindow


def import_mocap(src, out_path, model=None, frame_id='world', force=False, topic=INPUT_TOPIC,
                 start=None, end=None):
    """
    Convert a TRC or C3D file to a bag of PointCloud2 markers.

    Frame k is stamped at the file's time of that frame (``k / rate`` from its
    first frame time), in metres, axes as in the file; a missing sample is a
    point of NaN. With a model, only its markers, selected by name, in model
    order; else every marker of the file in file order. With `start` / `end`, only the
    frames of that window (`kc_ros.io.mocap_trial.FrameWindow`), stamped at their times
    in the file.

    Parameters
    ----------
    src : str or Path
        ``.trc`` or ``.c3d`` file.
    out_path : str or Path
    model : Model, str or Path, optional
    frame_id : str
    force : bool
    topic : str
    start, end : str or float, optional
        Seconds from the file's first frame, or ``'frame:N'`` (0-based); half-open.

    Returns
    -------
    MocapTrial
        The trial as written (after selection).

    """
    topic = absolute_topic(topic)
    window = FrameWindow(start, end)
    trial = read_mocap(src).window(window)
    if model is not None:
        model = as_model(model)
        trial = trial.select(model.marker_names, source_label=f'model {model.source}')
    stamps = np.round(trial.t * NS_PER_S).astype(np.int64)
    if trial.n_frames and stamps[0] < 0:
        raise BagError(f'{src}: the first frame is at {trial.t[0]} s; stamps must not be '
                       'negative')
    names = ','.join(trial.marker_names)
    with BagWriter(out_path, force=force) as writer:
        writer.add_topic(topic, CLOUD, metadata={'kc_ros.marker_names': names,
                                                 'kc_ros.source': str(src)})
        model_like = SimpleNamespace(n_points=trial.n_markers, coordinate_names=(),
                                     angle_names=(), angle_index=())
        encoder = FrameEncoder(model_like)
        for k in range(trial.n_frames):
            ns = int(stamps[k])
            writer.write_serialized(topic, encoder.cloud(encoder.header(ns, frame_id),
                                                         trial.markers[k]), ns, ns)
    return trial


def run(args):
    """``kc_bag import``."""
    trial = import_mocap(args.source, args.output, model=args.model, frame_id=args.frame_id,
                         force=args.force, topic=args.topic, start=args.start, end=args.end)
    window = FrameWindow(args.start, args.end)
    where = (f' ({window.describe()}: {trial.t[0]:.6g} to {trial.t[-1]:.6g} s)'
             if not window.whole else '')
    print(f'{args.output}: {trial.n_frames} frames{where} of {trial.n_markers} markers at '
          f'{trial.rate_hz:g} Hz from {args.source} ({100 * trial.missing_fraction:.1f} % '
          f'missing): {", ".join(trial.marker_names)}')
    return 0
