"""
`kc_bag plot`: raw vs consistent (and truth) kinematics and per-segment constraint errors.
"""

from pathlib import Path

import numpy as np

from kc_ros.bag.common import absolute_topic, as_model, INPUT_TOPIC
from kc_ros.bag.score import trajectories
from kc_ros.core.atomic import save_figure
from kc_ros.core.errors import BagError, FrameError, ParamError
from kc_ros.core.model import raw_coordinates  # noqa: F401 (plots' raw values; part of this API)
from kc_ros.io.bagio import BagReader
from kc_ros.io.layout import NS_PER_S
from kc_ros.ros.conversions import markers_from_cloud, stamp_to_ns
from kc_ros.studies.benchmark import central_differences


# -- plot ---------------------------------------------------------------------------------
def segment_errors(model, points):
    """
    Distance error ``|p_i - p_j| - L`` of every distance of the model, per frame.

    Parameters
    ----------
    model : Model
    points : ndarray, shape (n_frames, n_points, 3)
        Markers then unmeasured points (NaN where unknown).

    Returns
    -------
    ndarray, shape (n_frames, n_dist)

    """
    dim = model.dimension
    n = points.shape[0]
    table = np.concatenate([points[:, :, :dim],
                            np.broadcast_to(model.fixed[:, :dim], (n,) + model.fixed[:, :dim]
                                            .shape)], axis=1)
    a, b = model.pairs[:, 0], model.pairs[:, 1]
    return np.linalg.norm(table[:, a] - table[:, b], axis=2) - model.lengths


def _read_plot_data(reader, model, input_topic):
    raw_t, raw = [], []
    for _, msg, _, _ in reader.messages(input_topic):
        try:
            raw.append(markers_from_cloud(msg, model.n_markers))
        except FrameError:
            continue
        raw_t.append(stamp_to_ns(msg.header.stamp))
    est, names = trajectories(reader, '/consistent/coordinates')
    points = {}
    for _, msg, _, _ in reader.messages('/consistent/markers'):
        try:
            points[stamp_to_ns(msg.header.stamp)] = markers_from_cloud(msg, model.n_points)
        except FrameError:
            continue
    return np.array(raw_t), np.array(raw).reshape(len(raw), model.n_markers, 3), est, names, \
        points


def plot(path, coordinates, out_png, model=None, params=None, input_topic=INPUT_TOPIC):
    """
    Plot raw against consistent (and true) kinematics of chosen coordinates, and segment errors.

    One row per coordinate with its position, velocity and acceleration: raw
    (marker coordinates and angles from the raw markers; derivatives by
    central differences), consistent (``/consistent/coordinates``) and, if the
    bag has it, the truth. A last row: for each distance of the model
    (``model.pairs``) the error ``|p_i - p_j| - L`` of the raw markers and of
    ``/consistent/markers`` over time.

    Parameters
    ----------
    path : str or Path
        A processed bag.
    coordinates : sequence of str
        Names from ``model.coordinate_names``.
    out_png : str or Path
    model : Model, str or Path, optional
        The model the bag was processed with; else the ``model`` of ``params``.
    params : Params, str or Path, optional

    Returns
    -------
    Path
        The figure written.

    """
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt

    model = as_model(model, params)
    input_topic = absolute_topic(input_topic)
    reader = BagReader(path)
    topics = reader.topics()
    for topic in (input_topic, '/consistent/coordinates', '/consistent/markers'):
        if topic not in topics:
            raise BagError(f'{path}: no topic {topic}'
                           + (' (run kc_bag process first)' if topic != input_topic else ''))
    all_names = tuple(model.coordinate_names)
    unknown = [c for c in coordinates if c not in all_names]
    if not coordinates or unknown:
        raise ParamError(f'coordinates: {unknown or "none given"}; the model {model.source} has '
                         f'{list(all_names)}')
    raw_ns, raw, est, names, points = _read_plot_data(reader, model, input_topic)
    if tuple(names) != all_names:
        raise BagError(f'{path}: /consistent/coordinates has {list(names)}, the model '
                       f'{model.source} has {list(all_names)}; give the model used')
    if len(raw_ns) < 4:
        raise BagError(f'{path}: {input_topic} has {len(raw_ns)} usable frames; need 4')
    raw_t = raw_ns / NS_PER_S
    Q = raw_coordinates(model, raw)
    QD, QDD = central_differences(raw_t, Q)
    est_ns = np.array(sorted(est))
    est_t = est_ns / NS_PER_S
    E = [np.array([est[ns][i] for ns in est_ns]) for i in range(3)]
    truth = None
    if '/truth/coordinates' in topics:
        tr, tr_names = trajectories(reader, '/truth/coordinates')
        if set(tr_names) == set(all_names):
            order = [tr_names.index(n) for n in all_names]
            tr_ns = np.array(sorted(tr))
            truth = (tr_ns / NS_PER_S, [np.array([tr[ns][i][order] for ns in tr_ns])
                                        for i in range(3)])

    rows = len(coordinates) + 1
    fig, axes = plt.subplots(rows, 3, figsize=(15, 2.6 * rows), squeeze=False)
    units = ('', '/s', '/s$^2$')
    for r, name in enumerate(coordinates):
        j = all_names.index(name)
        unit = 'rad' if j >= model.n_points * model.dimension else 'm'
        for c, (label, raw_v) in enumerate(zip(('position', 'velocity', 'acceleration'),
                                               (Q, QD, QDD))):
            ax = axes[r, c]
            ax.plot(raw_t, raw_v[:, j], color='0.6', lw=0.8, label='raw')
            if truth is not None:
                ax.plot(truth[0], truth[1][c][:, j], color='k', lw=1.0, ls='--', label='truth')
            ax.plot(est_t, E[c][:, j], color='C0', lw=1.2, label='consistent')
            ax.set_title(f'{name} {label}', fontsize=9)
            ax.set_ylabel(f'{unit}{units[c]}')
            ax.grid(alpha=0.3)
            if r == 0 and c == 0:
                ax.legend(fontsize=8)
    gs = axes[-1, 0].get_gridspec()
    for ax in axes[-1]:
        ax.remove()
    ax = fig.add_subplot(gs[-1, :])
    raw_points = np.full((len(raw), model.n_points, 3), np.nan)
    raw_points[:, :model.n_markers] = raw
    raw_err = segment_errors(model, raw_points)
    p_ns = np.array(sorted(points))
    con = np.array([points[ns] for ns in p_ns]).reshape(len(p_ns), model.n_points, 3)
    con_err = segment_errors(model, con)
    all_pts = model.point_names + model.fixed_names
    labels = [f'{all_pts[a]}-{all_pts[b]}' for a, b in model.pairs]

    def peak(e):
        return np.nanmax(np.abs(e)) if np.isfinite(e).any() else float('nan')

    if len(labels) <= 8:
        for k, label in enumerate(labels):
            ax.plot(raw_t, raw_err[:, k], color=f'C{k}', lw=0.8, alpha=0.6,
                    label=f'{label} raw (max {peak(raw_err[:, k]):.3g} m)')
            ax.plot(p_ns / NS_PER_S, con_err[:, k], color=f'C{k}', lw=1.4, ls='--',
                    label=f'{label} consistent (max {peak(con_err[:, k]):.2g} m)')
    else:
        for err, ls, what in ((raw_err, '-', 'raw'), (con_err, '--', 'consistent')):
            t = raw_t if what == 'raw' else p_ns / NS_PER_S
            with np.errstate(all='ignore'):
                worst = np.nanmax(np.abs(err), axis=1) if err.size else err
            ax.plot(t, worst, ls=ls, label=f'{what}: max over {len(labels)} distances '
                                           f'(max {peak(err):.3g} m)')
    ax.set_title('constraint violation |p_i - p_j| - L per segment, raw vs consistent',
                 fontsize=9)
    ax.set_xlabel('time (s)')
    ax.set_ylabel('m')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.suptitle(f'{Path(path).name}: raw vs consistent ({model.name})', fontsize=11)
    fig.tight_layout()
    out_png = Path(out_png)
    try:
        save_figure(fig, out_png, dpi=90)
    except OSError as exc:
        raise BagError(f'{out_png}: cannot write: {exc.strerror or exc}') from exc
    finally:
        plt.close(fig)
    return out_png


def run(args):
    """``kc_bag plot``."""
    out = plot(args.input, args.coordinates, args.output, model=args.model, params=args.params,
               input_topic=args.input_topic)
    print(f'{out}: written')
    return 0
