"""
Read motion-capture marker trajectories from TRC and C3D files.

Both readers return a :class:`MocapTrial`: marker positions in metres, shape
``(n_frames, n_markers, 3)``, with NaN for a missing sample (all three
coordinates together), and time in seconds.

Axes are kept exactly as in the file; nothing is rotated. OpenSim and
Motion-Analysis TRC files are usually Y-up, clinical C3D files usually Z-up
(see ``POINT:X_SCREEN`` / ``POINT:Y_SCREEN``), so a model built for one
convention needs its own alignment for the other.

TRC is the tab-separated text format of Motion Analysis, as written and read
by OpenSim (``TRCFileAdapter``). C3D is read by `kc_ros.io.c3d`'s own reader
(header, parameters and 3D points, every declared size checked against the
file): a sample whose residual word is negative ("invalid") is NaN, as ezc3d
(https://github.com/pyomeca/ezc3d) returns it. Any file that cannot be read as
expected is a `BagError` naming the file.

`read_mocap` picks the reader by the file's suffix. The trial is
`kc_ros.io.mocap_trial`, the readers `kc_ros.io.trc` and `kc_ros.io.c3d`;
their names are importable from here too.

"""

from pathlib import Path

from kc_ros.core.errors import BagError
from kc_ros.io.c3d import read_c3d
from kc_ros.io.mocap_trial import MocapTrial
from kc_ros.io.trc import read_trc

__all__ = ['MocapTrial', 'read_c3d', 'read_mocap', 'read_trc']


def read_mocap(path):
    """
    Read a TRC or C3D file, chosen by its suffix (case-insensitive).

    Parameters
    ----------
    path : str or Path
        ``.trc`` or ``.c3d`` file.

    Returns
    -------
    MocapTrial
        See :func:`read_trc` and :func:`read_c3d`.

    Raises
    ------
    BagError
        If the suffix is neither, or the reader fails.

    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == '.trc':
        return read_trc(path)
    if suffix == '.c3d':
        return read_c3d(path)
    raise BagError(f'{path}: unknown motion-capture file type {path.suffix!r} '
                   '(expected .trc or .c3d)')
