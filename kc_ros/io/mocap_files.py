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
by OpenSim (``TRCFileAdapter``). C3D is read with ``ezc3d``
(https://github.com/pyomeca/ezc3d), the maintained reader; it already
returns NaN for samples whose residual word is negative ("invalid"), and
this module masks ``residual < 0`` again so the rule does not depend on the
reader's version.

"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kc_ros.core.errors import BagError, ParamError

# Metres per file unit; keys are compared in lower case.
_METRES_PER_UNIT = {
    'mm': 1e-3, 'millimeter': 1e-3, 'millimeters': 1e-3, 'millimetre': 1e-3,
    'millimetres': 1e-3,
    'cm': 1e-2, 'centimeter': 1e-2, 'centimeters': 1e-2, 'centimetre': 1e-2,
    'centimetres': 1e-2,
    'm': 1.0, 'meter': 1.0, 'meters': 1.0, 'metre': 1.0, 'metres': 1.0,
}

# The 16-bit last-frame word of a C3D header saturates here for long trials.
_C3D_MAX_HEADER_FRAME = 65535


@dataclass(frozen=True, eq=False)
class MocapTrial:
    """
    Marker trajectories of one motion-capture trial.

    Attributes
    ----------
    source : str
        Path of the file the trial was read from.
    marker_names : tuple of str
        Marker labels as in the file, in column order.
    rate_hz : float
        Sample rate in Hz (TRC ``DataRate``, C3D ``POINT:RATE``).
    t : ndarray, shape (n_frames,)
        Time of each frame in seconds. C3D: ``frame_index / rate_hz`` with the
        first frame at 0. TRC: the file's Time column (see :func:`read_trc`).
    markers : ndarray, shape (n_frames, n_markers, 3)
        Marker positions in metres, float64, axes as in the file; NaN marks a
        missing sample (all three coordinates).
    units : str
        Length unit the file was written in (``'mm'``, ``'m'``, ...).
    first_frame : int
        Number of the first frame as written in the file (TRC ``Frame#`` of
        the first row, C3D header first-frame word, usually 1).

    Notes
    -----
    Equality is identity (``eq=False``): comparing arrays element-wise has no
    single truth value.

    """

    source: str
    marker_names: tuple
    rate_hz: float
    t: np.ndarray
    markers: np.ndarray
    units: str
    first_frame: int

    def __post_init__(self):
        """
        Check that the shapes agree and coerce the fields to their types.

        Raises
        ------
        ParamError
            If a shape or the rate is inconsistent.

        """
        names = tuple(str(n) for n in self.marker_names)
        markers = np.asarray(self.markers, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64)
        if markers.ndim != 3 or markers.shape[2] != 3:
            raise ParamError(
                f'markers must have shape (n_frames, n_markers, 3), got {markers.shape}')
        if markers.shape[1] != len(names):
            raise ParamError(
                f'marker_names has {len(names)} names but markers has '
                f'{markers.shape[1]} columns')
        if t.shape != (markers.shape[0],):
            raise ParamError(
                f't must have shape ({markers.shape[0]},) to match markers, got {t.shape}')
        rate = float(self.rate_hz)
        if not np.isfinite(rate) or rate <= 0.0:
            raise ParamError(f'rate_hz must be a positive number, got {self.rate_hz!r}')
        object.__setattr__(self, 'source', str(self.source))
        object.__setattr__(self, 'marker_names', names)
        object.__setattr__(self, 'rate_hz', rate)
        object.__setattr__(self, 't', t)
        object.__setattr__(self, 'markers', markers)
        object.__setattr__(self, 'units', str(self.units))
        object.__setattr__(self, 'first_frame', int(self.first_frame))

    @property
    def n_frames(self):
        """Number of frames."""
        return self.markers.shape[0]

    @property
    def n_markers(self):
        """Number of markers."""
        return self.markers.shape[1]

    @property
    def missing_fraction(self):
        """
        Fraction of (frame, marker) samples that are missing (NaN).

        A sample counts once however many of its coordinates are NaN; a trial
        without samples has a missing fraction of 0.0.

        """
        if self.markers.size == 0:
            return 0.0
        return float(np.isnan(self.markers).any(axis=2).mean())

    def select(self, names, source_label=None):
        """
        Return a trial holding only the named markers, in the given order.

        Each name is looked up in tiers, and the first tier with a match
        decides: (1) the exact label; (2) the exact part after the last
        ``':'`` of a prefixed C3D label such as ``'Subject:LASI'``; (3) either
        of these compared case-insensitively. Two or more matches within the
        deciding tier are an error, never a silent pick.

        Parameters
        ----------
        names : sequence of str
            Marker names wanted, e.g. the markers of a model, in model order.
        source_label : str, optional
            Where ``names`` come from (e.g. ``'model gait2392.yaml'``); only
            used to make error messages say who asked for the markers.

        Returns
        -------
        MocapTrial
            Same source, rate, time, units and first frame; ``marker_names``
            are the file's labels of the selected columns.

        Raises
        ------
        BagError
            If names are missing from the file (the message lists the missing
            names and all names the file has), ambiguous, or two names resolve
            to the same file marker.
        ParamError
            If ``names`` is a single string, holds a non-string or a duplicate.

        """
        if isinstance(names, (str, bytes)):
            raise ParamError(f'names must be a sequence of marker names, not the string {names!r}')
        names = list(names)
        for name in names:
            if not isinstance(name, str):
                raise ParamError(f'marker names must be strings, got {name!r}')
        seen = set()
        duplicates = [n for n in names if n in seen or seen.add(n)]
        if duplicates:
            raise ParamError(f'names lists markers more than once: {duplicates}')

        asker = f' (asked for by {source_label})' if source_label else ''
        columns, missing = [], []
        for name in names:
            candidates = _match_marker(name, self.marker_names)
            if not candidates:
                missing.append(name)
            elif len(candidates) > 1:
                labels = [self.marker_names[i] for i in candidates]
                raise BagError(
                    f'{self.source}: marker name {name!r}{asker} is ambiguous, it matches '
                    f'{labels}; use the full label')
            else:
                columns.append(candidates[0])
        if missing:
            raise BagError(
                f'{self.source}: {len(missing)} marker(s){asker} not in the file: {missing}; '
                f'the file has {len(self.marker_names)}: {list(self.marker_names)}')
        by_column = {}
        for name, column in zip(names, columns):
            if column in by_column:
                raise BagError(
                    f'{self.source}: marker names {by_column[column]!r} and {name!r}{asker} '
                    f'both match file marker {self.marker_names[column]!r}')
            by_column[column] = name

        return MocapTrial(
            source=self.source,
            marker_names=tuple(self.marker_names[i] for i in columns),
            rate_hz=self.rate_hz,
            t=self.t.copy(),
            markers=self.markers[:, columns, :].copy(),
            units=self.units,
            first_frame=self.first_frame,
        )


def _match_marker(name, labels):
    """
    Return the column indices of ``labels`` that match ``name``.

    Parameters
    ----------
    name : str
        Wanted marker name.
    labels : sequence of str
        Marker labels of the file.

    Returns
    -------
    list of int
        Indices of the deciding tier (see :meth:`MocapTrial.select`); empty
        if no tier matches.

    """
    stems = [label.rsplit(':', 1)[1] if ':' in label else None for label in labels]
    exact = [i for i, label in enumerate(labels) if label == name]
    if exact:
        return exact
    prefixed = [i for i, stem in enumerate(stems) if stem == name]
    if prefixed:
        return prefixed
    folded = name.casefold()
    return [
        i for i, (label, stem) in enumerate(zip(labels, stems))
        if label.casefold() == folded or (stem is not None and stem.casefold() == folded)
    ]


def _metres_per_unit(units, where):
    """
    Return the factor converting ``units`` to metres.

    Parameters
    ----------
    units : str
        Unit string from the file.
    where : str
        File (and line) for the error message.

    Returns
    -------
    float
        Metres per file unit.

    Raises
    ------
    BagError
        If the unit is not a known length unit.

    """
    try:
        return _METRES_PER_UNIT[units.strip().lower()]
    except KeyError:
        raise BagError(
            f'{where}: unknown length unit {units!r} (expected mm, cm or m)') from None


def _read_text(path):
    """
    Return the lines of a text file, with any line ending removed.

    Parameters
    ----------
    path : Path
        File to read.

    Returns
    -------
    list of str
        Lines of the file.

    Raises
    ------
    BagError
        If the file cannot be opened.

    """
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise BagError(f'{path}: cannot read the file ({exc.strerror or exc})') from exc
    try:
        text = raw.decode('utf-8-sig')
    except UnicodeDecodeError:
        # Old Windows exports carry Latin-1 marker names; Latin-1 decodes any byte.
        text = raw.decode('latin-1')
    # splitlines() takes \n, \r\n and a lone \r alike.
    return text.splitlines()


def _trc_header(path, lines):
    """
    Parse the first three lines of a TRC file.

    Parameters
    ----------
    path : Path
        File, for error messages.
    lines : list of str
        Lines of the file.

    Returns
    -------
    dict
        Header values by key (``'DataRate'``, ``'NumFrames'``, ...) as strings.

    Raises
    ------
    BagError
        If the file is not a TRC file or the header is incomplete.

    """
    if not lines or not lines[0].lstrip().startswith('PathFileType'):
        raise BagError(f"{path}, line 1: not a TRC file (expected 'PathFileType' first)")
    if len(lines) < 3:
        raise BagError(f'{path}, line {len(lines) + 1}: TRC header ends early')
    keys = [k.strip() for k in lines[1].split('\t')]
    values = [v.strip() for v in lines[2].split('\t')]
    header = {}
    for i, key in enumerate(keys):
        if key:
            header[key] = values[i] if i < len(values) else ''
    for key in ('DataRate', 'NumFrames', 'NumMarkers', 'Units'):
        if key not in header:
            raise BagError(f'{path}, line 2: TRC header has no {key!r} field')
        if not header[key]:
            raise BagError(f'{path}, line 3: TRC header value {key!r} is missing')
    return header


def _header_number(path, header, key, kind):
    """
    Convert one TRC header value to a number.

    Parameters
    ----------
    path : Path
        File, for error messages.
    header : dict
        Header values from :func:`_trc_header`.
    key : str
        Header field.
    kind : type
        ``float`` or ``int``.

    Returns
    -------
    float or int
        The value, positive (``DataRate``) or non-negative (counts).

    Raises
    ------
    BagError
        If the value is not a number of that kind.

    """
    text = header[key]
    try:
        value = float(text)
    except ValueError:
        raise BagError(
            f'{path}, line 3: TRC header value {key}={text!r} is not a number') from None
    if kind is int:
        if not np.isfinite(value) or value != int(value) or value < 0:
            raise BagError(
                f'{path}, line 3: TRC header value {key}={text!r} is not a count')
        return int(value)
    if not np.isfinite(value) or value <= 0.0:
        raise BagError(f'{path}, line 3: TRC header value {key}={text!r} must be positive')
    return value


def _trc_time(frames, time, rate_hz, time_texts):
    """
    Return frame times, undoing the rounding of the Time column.

    TRC writers round Time: OpenSim's ``subject01_walk1.trc`` has 0.000000,
    0.017000, 0.033000 at 60 Hz (1 ms steps padded with zeros), so
    differences of the column jitter by 2 % of the frame period. The
    resolution is the last non-zero decimal printed in any row. If the column
    agrees with ``time[0] + (frame - frame[0]) / rate_hz`` to within that
    resolution, the exact grid is what the file means and is returned;
    otherwise (real, irregular time stamps) the column is returned as written.

    Parameters
    ----------
    frames : ndarray of int, shape (n_frames,)
        Frame numbers.
    time : ndarray, shape (n_frames,)
        Time column in seconds.
    rate_hz : float
        Data rate.
    time_texts : list of str
        The Time fields as written, to find their resolution.

    Returns
    -------
    ndarray, shape (n_frames,)
        Time in seconds.

    """
    if time.size == 0:
        return time
    if any('e' in s.lower() for s in time_texts):
        return time  # exponent notation: no fixed printed resolution to undo
    # Trailing zeros are padding: OpenSim prints 0.017000, a value rounded to 1 ms.
    decimals = max(len(s.partition('.')[2].rstrip('0')) for s in time_texts)
    if decimals == 0:
        return time
    grid = time[0] + (frames - frames[0]) / rate_hz
    # The anchor time[0] and each sample are each off by up to half a unit of the
    # last printed digit, so their difference is off by up to one unit.
    resolution = 10.0 ** (-decimals)
    if np.all(np.abs(time - grid) <= resolution * (1.0 + 1e-6)):
        return grid
    return time


def read_trc(path):
    """
    Read a TRC (Motion Analysis / OpenSim) marker file.

    The layout is: a ``PathFileType`` line; a line of header keys
    (``DataRate CameraRate NumFrames NumMarkers Units OrigDataRate
    OrigDataStartFrame OrigNumFrames``) and a line of their values; a line
    ``Frame#  Time  name1 <tab><tab> name2 ...``; a line ``X1 Y1 Z1 X2 ...``;
    optionally a blank line; then one tab-separated row per frame.

    Empty fields are missing samples (NaN); a row with fewer fields than
    markers has its trailing markers missing; trailing tabs, blank lines and
    Windows or old Mac line endings are accepted. If a coordinate of a marker
    is missing, the whole sample is set to NaN. Positions are converted from
    ``Units`` (mm, cm or m) to metres; axes are kept as in the file
    (OpenSim: Y up).

    Time comes from the Time column. When that column is just
    ``frame / DataRate`` rounded to its printed decimals, the unrounded grid
    is used instead (see :func:`_trc_time`), so that frame intervals are exact.

    Parameters
    ----------
    path : str or Path
        TRC file.

    Returns
    -------
    MocapTrial
        The trial, ``first_frame`` being the ``Frame#`` of the first row.

    Raises
    ------
    BagError
        If the file cannot be read, is not a TRC file, its header is
        incomplete or not numeric, the marker count disagrees with
        ``NumMarkers``, the row count disagrees with ``NumFrames``, or a row
        holds a non-numeric value, too many values, or a time that does not
        increase. The message names the file and the line number.

    """
    path = Path(path)
    lines = _read_text(path)
    header = _trc_header(path, lines)
    rate_hz = _header_number(path, header, 'DataRate', float)
    num_frames = _header_number(path, header, 'NumFrames', int)
    num_markers = _header_number(path, header, 'NumMarkers', int)
    units = header['Units']
    scale = _metres_per_unit(units, f'{path}, line 3')

    if len(lines) < 4:
        raise BagError(f'{path}, line 4: TRC file has no marker-name line')
    name_fields = [f.strip() for f in lines[3].split('\t')]
    if len(name_fields) < 2 or name_fields[0].lower() != 'frame#' \
            or name_fields[1].lower() != 'time':
        raise BagError(f"{path}, line 4: expected 'Frame#' and 'Time' columns first, "
                       f'got {lines[3][:40]!r}')
    names = tuple(f for f in name_fields[2:] if f)
    if len(names) != num_markers:
        raise BagError(f'{path}, line 4: {len(names)} marker names but the header says '
                       f'NumMarkers={num_markers}')

    n_columns = 2 + 3 * len(names)
    frames, time, time_texts, rows = [], [], [], []
    # Line 5 holds the X1 Y1 Z1 axis labels; data follow, after an optional blank line.
    for line_no, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        fields = [f.strip() for f in line.split('\t')]
        while len(fields) > n_columns and not fields[-1]:
            fields.pop()  # trailing tabs
        if len(fields) > n_columns:
            raise BagError(f'{path}, line {line_no}: {len(fields)} values but '
                           f'{len(names)} markers allow at most {n_columns}')
        if len(fields) < 2 or not fields[0] or not fields[1]:
            raise BagError(f'{path}, line {line_no}: row has no Frame# and Time')
        values = np.full(n_columns, np.nan)
        for column, text in enumerate(fields):
            if not text:
                continue
            try:
                values[column] = float(text)
            except ValueError:
                what = ('Frame#', 'Time')[column] if column < 2 else \
                    f'{"XYZ"[(column - 2) % 3]} of marker {names[(column - 2) // 3]!r}'
                raise BagError(f'{path}, line {line_no}: {what} is not a number: '
                               f'{text!r}') from None
        if np.isinf(values).any():
            raise BagError(f'{path}, line {line_no}: row holds an infinite value')
        if np.isnan(values[:2]).any():
            raise BagError(f'{path}, line {line_no}: Frame# or Time is NaN')
        if values[0] != np.round(values[0]):
            raise BagError(f'{path}, line {line_no}: Frame# {fields[0]!r} is not an integer')
        if time and not values[1] > time[-1]:
            raise BagError(f'{path}, line {line_no}: Time {fields[1]} does not increase '
                           f'(previous row {time[-1]})')
        frames.append(int(values[0]))
        time.append(values[1])
        time_texts.append(fields[1])
        rows.append(values[2:])

    if len(rows) != num_frames:
        raise BagError(f'{path}: {len(rows)} data rows but the header says '
                       f'NumFrames={num_frames} (truncated file?)')
    markers = np.array(rows, dtype=np.float64).reshape(len(rows), len(names), 3) * scale
    markers[np.isnan(markers).any(axis=2)] = np.nan
    t = _trc_time(np.array(frames, dtype=np.float64), np.array(time, dtype=np.float64),
                  rate_hz, time_texts)
    return MocapTrial(
        source=str(path),
        marker_names=names,
        rate_hz=rate_hz,
        t=t,
        markers=markers,
        units=units,
        first_frame=frames[0] if frames else 1,
    )


def _c3d_header_frame_count(path):
    """
    Return the frame count that the raw C3D header announces.

    ezc3d rewrites its header to the frames it could read, so a truncated
    file would load silently with fewer frames; the raw header words keep
    the count the writer meant.

    Parameters
    ----------
    path : Path
        C3D file that ezc3d has already opened.

    Returns
    -------
    int or None
        ``last - first + 1`` from header words 4 and 5, or None if the header
        cannot tell (saturated 16-bit word of a long trial, unknown processor).

    """
    with open(path, 'rb') as stream:
        head = stream.read(512)
        if len(head) < 10:
            return None
        stream.seek((head[0] - 1) * 512)
        parameter_head = stream.read(4)
    if len(parameter_head) < 4:
        return None
    # Parameter byte 4 is 83 + processor type: 1 Intel, 2 DEC (both little-endian
    # integers), 3 MIPS (big-endian).
    byteorder = {84: 'little', 85: 'little', 86: 'big'}.get(parameter_head[3])
    if byteorder is None:
        return None
    first = int.from_bytes(head[6:8], byteorder)
    last = int.from_bytes(head[8:10], byteorder)
    if last >= _C3D_MAX_HEADER_FRAME or last < first:
        return None
    return last - first + 1


def _c3d_labels(point_group, n_points, path):
    """
    Return the labels of the 3D points, joining LABELS, LABELS2, ... .

    Parameters
    ----------
    point_group : dict
        ezc3d's ``parameters['POINT']``.
    n_points : int
        Number of points in the data.
    path : Path
        File, for error messages.

    Returns
    -------
    tuple of str
        One label per point, whitespace stripped.

    Raises
    ------
    BagError
        If there are fewer labels than points.

    """
    labels = list(point_group['LABELS']['value']) if 'LABELS' in point_group else []
    i = 2
    while f'LABELS{i}' in point_group:
        labels.extend(point_group[f'LABELS{i}']['value'])
        i += 1
    if len(labels) < n_points:
        raise BagError(f'{path}: POINT:LABELS has {len(labels)} labels for {n_points} points')
    # Writers often reserve more labels than POINT:USED; only the first n_points are data.
    return tuple(str(label).strip() for label in labels[:n_points])


def read_c3d(path):
    """
    Read the 3D marker points of a C3D file with ezc3d.

    Analog channels, force plates and rotations are not read. Samples that
    ezc3d returns as NaN, or whose residual is negative (the C3D mark of an
    invalid sample), are NaN. Positions are converted from ``POINT:UNITS``
    (mm, cm or m) to metres; axes are kept as in the file (clinical C3D:
    Z up). Time is ``frame_index / POINT:RATE``, the first frame at 0.

    Parameters
    ----------
    path : str or Path
        C3D file.

    Returns
    -------
    MocapTrial
        The trial, ``first_frame`` being the header's first frame (1-based
        as in the file).

    Raises
    ------
    BagError
        If the file is missing, not a C3D file, corrupt or truncated, or
        lacks ``POINT:RATE``, ``POINT:UNITS`` or enough ``POINT:LABELS``.
        The message names the file.

    """
    # ezc3d is imported here so that the TRC path works without it.
    import ezc3d

    path = Path(path)
    if not path.is_file():
        raise BagError(f'{path}: no such file')
    try:
        c3d = ezc3d.c3d(str(path))
        points = np.asarray(c3d['data']['points'], dtype=np.float64)
        residuals = np.asarray(c3d['data']['meta_points'].get('residuals', np.empty(0)))
        point_group = c3d['parameters']['POINT']
        header_points = c3d['header']['points']
    except Exception as exc:  # ezc3d raises OSError or RuntimeError, as a rule
        raise BagError(f'{path}: not a readable C3D file ({exc})') from exc

    if points.ndim != 3 or points.shape[0] < 3:
        raise BagError(f'{path}: unexpected point array shape {points.shape}')
    n_points, n_frames = points.shape[1], points.shape[2]
    announced = _c3d_header_frame_count(path)
    if announced is not None and n_frames < announced:
        raise BagError(f'{path}: truncated, the header announces {announced} frames but '
                       f'only {n_frames} could be read')

    rate_values = point_group.get('RATE', {}).get('value', [])
    rate_hz = float(rate_values[0]) if len(rate_values) else float(header_points['frame_rate'])
    if not np.isfinite(rate_hz) or rate_hz <= 0.0:
        raise BagError(f'{path}: POINT:RATE {rate_hz} is not a positive rate')
    unit_values = point_group.get('UNITS', {}).get('value', [])
    if not len(unit_values) or not str(unit_values[0]).strip():
        raise BagError(f'{path}: POINT:UNITS is missing')
    units = str(unit_values[0]).strip()
    scale = _metres_per_unit(units, f'{path}, POINT:UNITS')
    names = _c3d_labels(point_group, n_points, path)

    # ezc3d: (4, n_points, n_frames), homogeneous row 3 dropped.
    markers = np.transpose(points[:3], (2, 1, 0)) * scale
    invalid = np.isnan(markers).any(axis=2)
    if residuals.shape == (1, n_points, n_frames):
        invalid |= residuals[0].T < 0
    markers[invalid] = np.nan
    return MocapTrial(
        source=str(path),
        marker_names=names,
        rate_hz=rate_hz,
        t=np.arange(n_frames) / rate_hz,
        markers=markers,
        units=units,
        first_frame=int(header_points['first_frame']) + 1,  # ezc3d counts from 0
    )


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
