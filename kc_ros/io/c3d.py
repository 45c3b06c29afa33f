"""
Read the 3D marker points of C3D files.

The reader is this module's own, in NumPy: the header, the parameter section and the
3D point data of the C3D format (C3D.org, "The C3D File Format: A Technical User
Guide"), for the three processor types (Intel, DEC, MIPS) and both data formats
(16-bit integers times ``POINT:SCALE``, or 32-bit floats). Every size the file declares
(parameter records, labels, frames) is checked against the file before anything is
read or allocated, so a corrupt, truncated or foreign file is a `BagError` naming the
file and what was expected, never a crash: ezc3d (https://github.com/pyomeca/ezc3d), the
maintained C++ reader, crashes the process on some corrupt parameter sections. The tests
read the real files with ezc3d too, as the oracle.

A sample is missing (NaN, all three coordinates) when its fourth word (the camera mask
and residual) is negative, the C3D mark of an invalid sample, or when a coordinate is
not a finite number. Positions are converted to metres; axes are kept as in the file
(clinical C3D files are usually Z-up, see ``POINT:X_SCREEN`` / ``POINT:Y_SCREEN``).
"""

import math
from pathlib import Path

import numpy as np

from kc_ros.core.errors import BagError
from kc_ros.io.mocap_trial import metres_per_unit, MocapTrial

_BLOCK = 512
# Parameter byte 4 is 83 + processor type: Intel and DEC store integers little-endian
# (DEC floats are VAX F floats), MIPS (SGI) big-endian.
_PROCESSORS = {84: '<', 85: '<', 86: '>'}
_DEC = 85
# The 16-bit last-frame word of a C3D header saturates here for long trials.
_MAX_HEADER_FRAME = 65535
_MAX_RECORDS = 65536
# Frames of a file whose frames hold no data (no points, no analog samples) at most.
_MAX_EMPTY_FRAMES = 10_000_000


class _C3d:
    """The bytes of one C3D file and its processor's byte order."""

    def __init__(self, path, data):
        self.path, self.data = path, data
        self.order, self.dec = '<', False

    def corrupt(self, what):
        return BagError(f'{self.path}: not a readable C3D file ({what})')

    def words(self, offset, count=1, kind='u2'):
        if offset < 0 or offset + 2 * count > len(self.data):
            raise self.corrupt(f'it ends at byte {len(self.data)}, inside its header')
        return np.frombuffer(self.data, self.order + kind, count, offset)

    def floats(self, raw):
        """IEEE or DEC 32-bit floats from bytes, as float64."""
        with np.errstate(invalid='ignore'):     # NaN patterns of corrupt data are NaN
            if not self.dec:
                return np.frombuffer(raw, self.order + 'f4').astype(np.float64)
            # A VAX F float is an IEEE single with its 16-bit halves swapped, times 4.
            halves = np.frombuffer(raw, '<u2').reshape(-1, 2)[:, ::-1].copy()
            return halves.view('<f4').ravel().astype(np.float64) / 4.0


def _header(c3d):
    """The header words (counts unsigned), the processor's byte order set."""
    data = c3d.data
    if len(data) < _BLOCK:
        raise c3d.corrupt(f'{len(data)} bytes, shorter than the {_BLOCK}-byte header')
    if data[1] != 0x50:
        raise c3d.corrupt(f'byte 2 of the header is {data[1]:#04x}, a C3D header has 0x50')
    block = data[0]
    start = (block - 1) * _BLOCK
    if block < 2 or start + 4 > len(data):
        raise c3d.corrupt(f'the header puts the parameters at block {block}, outside the '
                          f'{len(data)}-byte file')
    processor = data[start + 3]
    if processor not in _PROCESSORS:
        raise c3d.corrupt(f'unknown processor type {processor - 83} in the parameter '
                          f'section (1 Intel, 2 DEC, 3 MIPS)')
    c3d.order, c3d.dec = _PROCESSORS[processor], processor == _DEC
    w = c3d.words(0, 12)
    return {'parameters': start, 'points': int(w[1]), 'analog': int(w[2]),
            'first': int(w[3]), 'last': int(w[4]), 'data_block': int(w[8]),
            'scale': float(c3d.floats(c3d.data[12:16])[0]),
            'rate': float(c3d.floats(c3d.data[20:24])[0])}


def _parameters(c3d, start):
    """Groups of the parameter section: {GROUP: {NAME: (type, dims, raw bytes)}}."""
    data, end = c3d.data, len(c3d.data)
    names, values = {}, {}
    i = start + 4
    for _ in range(_MAX_RECORDS):
        if i + 2 > end:
            raise c3d.corrupt(f'the parameter section ends at byte {end} inside a record')
        size, gid = np.frombuffer(data, 'i1', 2, i)
        if size == 0 or gid == 0:
            break
        name_end = i + 2 + abs(int(size))
        if name_end + 2 > end:
            raise c3d.corrupt(f'a parameter record at byte {i} runs past the end')
        name = data[i + 2:name_end].decode('latin-1').strip().upper()
        offset = int(c3d.words(name_end, 1, 'i2')[0])
        body = name_end + 2
        nxt = name_end + offset
        if offset and nxt <= body:
            raise c3d.corrupt(f'parameter record {name!r} at byte {i} points back to byte '
                              f'{nxt}')
        if gid < 0:
            names[-int(gid)] = name
        else:
            if body + 2 > end:
                raise c3d.corrupt(f'parameter {name!r} runs past the end of the file')
            kind, ndim = int(np.frombuffer(data, 'i1', 1, body)[0]), data[body + 1]
            if kind not in (-1, 1, 2, 4) or ndim > 7:
                raise c3d.corrupt(f'parameter {name!r} has type {kind} and {ndim} '
                                  f'dimensions (types -1, 1, 2, 4; at most 7 dimensions)')
            dims = list(data[body + 2:body + 2 + ndim])
            first = body + 2 + ndim
            stop = first + abs(kind) * math.prod(dims)
            if len(dims) < ndim or stop > (nxt if offset else end):
                raise c3d.corrupt(f'parameter {name!r} declares {abs(kind)} x {dims} bytes, '
                                  f'more than its record holds')
            values.setdefault(int(gid), {})[name] = (kind, dims, data[first:stop])
        if not offset:
            break
        i = nxt
    else:
        raise c3d.corrupt(f'more than {_MAX_RECORDS} parameter records')
    return {names[g]: group for g, group in values.items() if g in names}


def _numbers(c3d, param):
    """The values of a numeric parameter as float64 (None if absent or text)."""
    if param is None or param[0] == -1:
        return None
    kind, _, raw = param
    if kind == 4:
        return c3d.floats(raw)
    return np.frombuffer(raw, c3d.order + ('i2' if kind == 2 else 'u1')).astype(np.float64)


def _texts(param):
    """The strings of a character parameter (None if absent or numeric)."""
    if param is None or param[0] != -1:
        return None
    _, dims, raw = param
    width = dims[0] if dims else 1
    if not width:
        return []
    return [raw[k:k + width].decode('latin-1').strip(' \x00')
            for k in range(0, len(raw), width)]


def _first(c3d, group, name):
    v = _numbers(c3d, group.get(name))
    return float(v[0]) if v is not None and v.size else None


def _count(c3d, group, name):
    """A count stored as a 16-bit word (unsigned: values above 32767 wrap)."""
    v = _first(c3d, group, name)
    if v is None:
        return None
    if not math.isfinite(v) or abs(v) >= 65536:
        raise c3d.corrupt(f'{name} is {v}, not a count')
    return int(v) % 65536


def _frames(c3d, header, groups, frame_bytes, offset):
    """The number of frames the file announces, checked against what it holds."""
    first, last = header['first'], header['last']
    point, trial = groups.get('POINT', {}), groups.get('TRIAL', {})
    counted = _numbers(c3d, point.get('FRAMES'))
    fields = [_numbers(c3d, trial.get(k)) for k in ('ACTUAL_START_FIELD', 'ACTUAL_END_FIELD')]
    if last >= _MAX_HEADER_FRAME and all(f is not None and f.size >= 2
                                         and np.isfinite(f[:2]).all() for f in fields):
        start, stop = (int(f[0]) % 65536 + 65536 * (int(f[1]) % 65536) for f in fields)
        n = stop - start + 1
    elif last >= _MAX_HEADER_FRAME and counted is not None and counted.size \
            and counted[0] > _MAX_HEADER_FRAME:
        n = int(counted[0])
    elif last >= _MAX_HEADER_FRAME:
        n = (len(c3d.data) - offset) // frame_bytes if frame_bytes else 0
    else:
        n = last - first + 1
    if n < 0:
        raise c3d.corrupt(f'the header runs from frame {first} to frame {last}')
    if frame_bytes == 0:
        if n > _MAX_EMPTY_FRAMES:
            raise c3d.corrupt(f'{n} frames that hold no data')
        return n
    held = max(0, len(c3d.data) - offset) // frame_bytes
    if n > held:
        raise BagError(f'{c3d.path}: truncated, the header announces {n} frames but only '
                       f'{held} could be read')
    return n


def _labels(c3d, point, n_points):
    """POINT:LABELS, LABELS2, ...: one label per point."""
    labels, i = [], 2
    labels += _texts(point.get('LABELS')) or []
    while f'LABELS{i}' in point:
        labels += _texts(point[f'LABELS{i}']) or []
        i += 1
    if len(labels) < n_points:
        raise BagError(f'{c3d.path}: POINT:LABELS has {len(labels)} labels for '
                       f'{n_points} points')
    # Writers often reserve more labels than POINT:USED; only the first n_points are data.
    return tuple(labels[:n_points])


def read_c3d(path):
    """
    Read the 3D marker points of a C3D file.

    Analog channels, force plates and rotations are not read. Samples whose fourth word
    is negative (the C3D mark of an invalid sample), or with a coordinate that is not a
    finite number, are NaN. Positions are converted from ``POINT:UNITS`` (mm, cm or m)
    to metres; axes are kept as in the file (clinical C3D: Z up). Time is
    ``frame_index / POINT:RATE``, the first frame at 0.

    Parameters
    ----------
    path : str or Path
        C3D file.

    Returns
    -------
    MocapTrial
        The trial, ``first_frame`` being the header's first frame (1-based as in the file).

    Raises
    ------
    BagError
        If the file is missing, a directory, not a C3D file, corrupt (a size or a
        parameter it declares does not fit) or truncated, holds no 3D points, or lacks
        ``POINT:UNITS``, a positive rate or enough ``POINT:LABELS``. The message names the
        file.

    """
    path = Path(path)
    if path.is_dir():
        raise BagError(f'{path}: is a directory, not a C3D file')
    if not path.is_file():
        raise BagError(f'{path}: no such file')
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BagError(f'{path}: cannot read the file ({exc.strerror or exc})') from None
    c3d = _C3d(path, data)
    header = _header(c3d)
    groups = _parameters(c3d, header['parameters'])
    point = groups.get('POINT', {})
    n_points = header['points']
    used = _count(c3d, point, 'USED')
    if used is not None and used != n_points:
        raise c3d.corrupt(f'POINT:USED is {used} but the header says {n_points} points')
    if not n_points:
        raise BagError(f'{path}: holds no 3D points (POINT:USED 0), no marker to read')
    block = header['data_block']
    offset = (block - 1) * _BLOCK
    if offset <= header['parameters']:
        raise c3d.corrupt(f'the data start at block {block}, not after the parameters')
    scale = header['scale']
    if not math.isfinite(scale):
        raise c3d.corrupt('the header scale factor is not a number')
    is_float = scale < 0
    word = 4 if is_float else 2
    n_values = 4 * n_points + header['analog']
    n_frames = _frames(c3d, header, groups, n_values * word, offset)

    rate = _first(c3d, point, 'RATE')
    rate = header['rate'] if rate is None else rate
    if not math.isfinite(rate) or rate <= 0.0:
        raise BagError(f'{path}: POINT:RATE {rate} is not a positive rate')
    units = (_texts(point.get('UNITS')) or [''])[0]
    if not units:
        raise BagError(f'{path}: POINT:UNITS is missing')
    unit = metres_per_unit(units, f'{path}, POINT:UNITS')
    names = _labels(c3d, point, n_points)

    count = n_frames * n_values
    if is_float:
        values = c3d.floats(data[offset:offset + 4 * count])
        factor = 1.0
    else:
        values = np.frombuffer(data, c3d.order + 'i2', count, offset).astype(np.float64)
        param_scale = _first(c3d, point, 'SCALE')
        factor = abs(param_scale if param_scale else scale)
    values = values.reshape(n_frames, n_values)[:, :4 * n_points].reshape(n_frames, n_points, 4)
    with np.errstate(over='ignore', invalid='ignore'):
        markers = values[:, :, :3] * (factor * unit)
    invalid = ~np.isfinite(markers).all(axis=2) | ~(values[:, :, 3] >= 0)
    markers[invalid] = np.nan
    return MocapTrial(source=str(path), marker_names=names, rate_hz=rate,
                      t=np.arange(n_frames) / rate, markers=markers, units=units,
                      first_frame=header['first'])
