"""
Read TRC marker files, the tab-separated text format of Motion Analysis.

As written and read by OpenSim (``TRCFileAdapter``). Positions are converted to metres;
axes are kept as in the file (OpenSim and Motion-Analysis TRC files are usually Y-up).
"""

from pathlib import Path

import numpy as np

from kc_ros.core.errors import BagError
from kc_ros.io.mocap_trial import metres_per_unit, MocapTrial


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
        If the file cannot be read (missing, a directory), is not a TRC file,
        its header is incomplete or not numeric, it has no markers, the marker
        count disagrees with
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
    if num_markers == 0:
        raise BagError(f'{path}, line 3: NumMarkers=0, the file holds no marker to read')
    units = header['Units']
    scale = metres_per_unit(units, f'{path}, line 3')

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
