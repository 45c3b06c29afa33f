"""
The node's input messages -> model-ordered marker arrays (``input.*`` parameters).

Two input types: ``sensor_msgs/PointCloud2`` (``input.type: pointcloud``), one point per
model marker in model order, or, with ``input.marker_names``, the points named by that list
(any order, other markers among them); and ``mocap4r2_msgs/Markers`` (``input.type:
mocap4r2_markers``, what the MOCAP4ROS2 drivers for Vicon, OptiTrack, Qualisys and Technaid
publish), each marker matched by its ``marker_name`` or, when that is empty, by its
``marker_index`` through ``input.mapping_file``. A model marker that no point or marker
gives, or one at exactly (0, 0, 0) (the drivers' occlusion code), is missing (NaN). With
``input.labelling: full`` a PointCloud2 is unlabelled: its points are taken as they come,
any number in any order (``input.marker_names`` is not used), and the pipeline labels them
(`kc_ros.core.labelling`).
``mocap4r2_msgs`` is optional: its class comes from the allow-list of
`kc_ros.io.bag_types`, imported only when asked for.
"""

from collections import Counter
import re

import numpy as np

from kc_ros.core.errors import ParamError
from kc_ros.core.params import resolve_config_path
from kc_ros.core.yaml_files import load_yaml_file, short_repr
from kc_ros.io.bag_types import message_class
from kc_ros.ros.conversions import markers_from_cloud

POINTCLOUD, MOCAP4R2 = 'pointcloud', 'mocap4r2_markers'
MESSAGE_TYPES = {POINTCLOUD: 'sensor_msgs/msg/PointCloud2',
                 MOCAP4R2: 'mocap4r2_msgs/msg/Markers'}
INSTALL_HINT = ('install the message package mocap4r2_msgs: in this project '
                '`bash ../shared/ros2/setup.sh VENV` (VENV the virtual environment, e.g. '
                '.venv), in a ROS 2 workspace the mocap4r2_msgs package (MOCAP4ROS2 project)')
MAX_UNKNOWN = 100   # distinct unknown names counted; beyond, only the total


class MarkerInput:
    """
    Converts the messages of one input type to marker arrays in a model's order.

    Parameters
    ----------
    params : Params
        ``input.type``, ``input.marker_names``, ``input.mapping_file``.
    input_type : str, optional
        ``'pointcloud'`` or ``'mocap4r2_markers'`` in place of ``input.type`` (a bag's
        schema decides it there).

    Attributes
    ----------
    kind : str
        The input type.
    msg_class : type
        The message class to subscribe to or deserialize.
    unknown : collections.Counter
        Names (or ``'#index'``) of the markers ignored because no model marker has them (at
        most `MAX_UNKNOWN` distinct ones); ``unknown_total`` counts them all.

    Raises
    ------
    ParamError
        ``mocap4r2_msgs`` not installed (with how to install it), or a bad mapping file.

    """

    def __init__(self, params, input_type=None):
        self.kind = input_type or params['input.type']
        self.names = tuple(params['input.marker_names'])
        self.unlabelled = params['input.labelling'] == 'full'
        self.unknown, self.unknown_total = Counter(), 0
        self._orders = {}   # model marker names -> order of this input
        self.mapping = {}
        if params['input.mapping_file']:   # read whatever the type: a bad file is refused
            self.mapping = load_mapping(resolve_config_path(
                params['input.mapping_file'], params.base_dir, 'input.mapping_file'))
        if self.kind == MOCAP4R2:
            try:
                self.msg_class = message_class(MESSAGE_TYPES[MOCAP4R2])
            except ImportError as exc:
                raise ParamError(f'input.type {MOCAP4R2}: mocap4r2_msgs cannot be imported '
                                 f'({exc}); {INSTALL_HINT}') from None
        else:
            self.msg_class = message_class(MESSAGE_TYPES[POINTCLOUD])

    def check(self, model):
        """Raise ParamError if ``input.marker_names`` names no marker of `model`."""
        if self.kind == POINTCLOUD and self.names and not (self._order(model) >= 0).any():
            raise ParamError(f'input.marker_names: none of {short_repr(list(self.names))} '
                             f'is a marker of the model ({", ".join(model.marker_names)})')

    def markers(self, msg, model):
        """
        Marker positions of one message in `model`'s order.

        Returns
        -------
        markers : ndarray, shape (model.n_markers, 3)
            Metres; NaN rows for missing markers. With ``input.labelling: full``, a
            PointCloud2's points as they come, shape (n_points, 3).

        Raises
        ------
        FrameError
            A cloud that cannot be read (`markers_from_cloud`; ``'point_count'`` when its
            points are not as many as ``input.marker_names`` or the model's markers).

        """
        if self.kind == MOCAP4R2:
            return self._from_mocap4r2(msg, model)
        if self.unlabelled:     # the points as they come: (width * height, 3)
            return markers_from_cloud(msg, int(msg.width) * int(msg.height))
        if not self.names:
            return markers_from_cloud(msg, model.n_markers)
        points = markers_from_cloud(msg, len(self.names))
        order = self._order(model)
        out = np.full((model.n_markers, 3), np.nan)
        listed = order >= 0
        out[listed] = points[order[listed]]
        return out

    def _order(self, model):
        """For each model marker, its position in ``input.marker_names`` (-1: absent)."""
        order = self._orders.get(model.marker_names)
        if order is None:
            where = {name: i for i, name in enumerate(self.names)}
            order = np.array([where.get(n, -1) for n in model.marker_names], dtype=int)
            self._orders[model.marker_names] = order
        return order

    def _from_mocap4r2(self, msg, model):
        index = self._orders.get(model.marker_names)
        if index is None:
            index = self._orders[model.marker_names] = {
                n: i for i, n in enumerate(model.marker_names)}
        out = np.full((model.n_markers, 3), np.nan)
        seen = np.zeros(model.n_markers, dtype=int)
        for marker in msg.markers:
            name = marker.marker_name or self.mapping.get(int(marker.marker_index))
            i = index.get(name)
            if i is None:
                self._count_unknown(name or f'#{int(marker.marker_index)}')
                continue
            seen[i] += 1
            p = marker.translation
            out[i] = (p.x, p.y, p.z)
        # occluded: (0, 0, 0), not finite, or given twice in one frame (which one is right?)
        bad = ~(np.isfinite(out).all(axis=1) & out.any(axis=1)) | (seen > 1)
        out[bad] = np.nan
        return out

    def report(self):
        """/diagnostics key-values of the names that matched no model marker (none: {})."""
        if not self.unknown_total:
            return {}
        names = ', '.join(f'{n} ({c})' for n, c in self.unknown.most_common(10))
        more = len(self.unknown) - 10
        return {'input.unknown_markers': str(self.unknown_total),
                'input.unknown_names': names + (f' and {more} more' if more > 0 else '')}

    def _count_unknown(self, name):
        self.unknown_total += 1
        if name in self.unknown or len(self.unknown) < MAX_UNKNOWN:
            self.unknown[name] += 1


def load_mapping(path):
    """
    Read ``input.mapping_file``: a YAML mapping of marker index -> model marker name.

    The indices are the keys, quoted as the project's YAML files need (``'7': LASI``).

    Raises
    ------
    ParamError
        Not a mapping of distinct integers to distinct non-empty strings.

    """
    data = load_yaml_file(path, ParamError, 'marker mapping file')
    if not isinstance(data, dict) or not data:
        raise ParamError(f'{path}: a marker mapping file must be a non-empty mapping of marker '
                         f'index to marker name ("7": LASI), got {short_repr(data)}')
    out = {}
    for key, name in data.items():
        if not re.fullmatch(r'-?[0-9]{1,10}', key) or not isinstance(name, str) or not name:
            raise ParamError(f'{path}: entry {short_repr(key)}: {short_repr(name)}: expected '
                             'an integer marker index and a non-empty marker name')
        out[int(key)] = name
    twice = [n for n, c in Counter(out.values()).items() if c > 1]
    if twice:
        raise ParamError(f'{path}: marker name {short_repr(twice[0])} is given to several '
                         'indices')
    return out
