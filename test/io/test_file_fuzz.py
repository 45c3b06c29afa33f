"""
Fuzzing of the TRC and C3D readers and of the calibration entry point that reads them.

Whatever the bytes (random, a small valid file written here with one to a few changes,
a copy of a real file of ../shared/data changed), reading gives a trial or a KcError
that names the file, never another exception. A trial read is checked for the
invariants every reader promises. The C3D formats are checked against files written
here from the format description (three processors, integer and float data), the DEC
float against its known bit pattern.
"""

from pathlib import Path
import struct

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest

from kc_ros import load_model
from kc_ros.core.errors import BagError, KcError
from kc_ros.io.c3d import read_c3d
from kc_ros.io.mocap_files import read_mocap
from kc_ros.io.trc import read_trc

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / 'shared' / 'data'
# Derandomized: the same examples every run (a failure reproduces as it is).
FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])
NAMES = ['LASI', 'RASI', 'SACR']
rng = np.random.default_rng(20240917)
POINTS_MM = rng.uniform(-1500.0, 1500.0, (5, 3, 3))


def trc_text(names=NAMES, points=POINTS_MM, rate=100.0):
    """A TRC file as OpenSim writes it (tabs, a blank line before the rows)."""
    n, m, _ = points.shape
    lines = ['PathFileType\t4\t(X/Y/Z)\tsmall.trc',
             'DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t'
             'OrigDataStartFrame\tOrigNumFrames',
             f'{rate:.2f}\t{rate:.2f}\t{n}\t{m}\tmm\t{rate:.2f}\t1\t{n}',
             'Frame#\tTime\t' + '\t\t\t'.join(names) + '\t\t\t',
             '\t\t' + '\t'.join(f'{a}{j + 1}' for j in range(m) for a in 'XYZ') + '\t', '']
    for i in range(n):
        lines.append('\t'.join([str(i + 1), f'{i / rate:.6f}']
                               + [f'{v:.6f}' for v in points[i].ravel()]) + '\t')
    return '\n'.join(lines) + '\n'


def c3d_bytes(labels=NAMES, points=POINTS_MM, residuals=None, processor=84, floats=True,
              scale=0.1, rate=100.0, units='mm', first=1):
    """
    A C3D file of 3D points, laid out as the C3D format description says.

    The header block, one parameter block (group POINT: USED, SCALE, RATE, DATA_START,
    FRAMES, UNITS, LABELS), then the frames: X, Y, Z and the residual word per point,
    as 32-bit floats (``floats``; the scale stored negative) or 16-bit integers (the
    coordinates divided by ``scale``). ``processor``: 84 Intel, 85 DEC, 86 MIPS.
    """
    order = '>' if processor == 86 else '<'
    n, m, _ = points.shape
    residuals = np.zeros((n, m)) if residuals is None else residuals
    stored_scale = -abs(scale) if floats else abs(scale)

    def f32(values):
        values = np.asarray(values, np.float64).ravel()
        if processor != 85:
            return values.astype(order + 'f4').tobytes()
        # DEC F float: the IEEE single of 4 x, its 16-bit halves swapped.
        halves = (values * 4.0).astype('<f4').view('<u2').reshape(-1, 2)[:, ::-1]
        return halves.astype('<u2').tobytes()

    def i16(values):
        return np.asarray(values).astype(order + 'i2').tobytes()

    def record(name, gid, body):
        return (struct.pack('bb', len(name), gid) + name.encode() + i16([2 + len(body)])
                + body)

    def param(name, kind, dims, raw):
        return record(name, 1, struct.pack('bB', kind, len(dims)) + bytes(dims) + raw + b'\0')

    width = max(len(x) for x in labels)
    block = b''.join([
        record('POINT', -1, b'\0'),
        param('USED', 2, [], i16([m])),
        param('SCALE', 4, [], f32([stored_scale])),
        param('RATE', 4, [], f32([rate])),
        param('DATA_START', 2, [], i16([3])),
        param('FRAMES', 2, [], i16([n])),
        param('UNITS', -1, [len(units)], units.encode()),
        param('LABELS', -1, [width, len(labels)],
              b''.join(x.ljust(width).encode() for x in labels)),
    ])
    block = bytes([1, 0x50, 1, processor]) + block + b'\0\0'
    head = (bytes([2, 0x50]) + i16([m, 0, first, first + n - 1, 0]) + f32([stored_scale])
            + i16([3, 0]) + f32([rate]))
    frames = np.concatenate([points, residuals[..., None]], axis=2)
    if floats:
        data = f32(frames)
    else:
        xyz = np.round(frames[..., :3] / scale)
        data = i16(np.concatenate([xyz, frames[..., 3:]], axis=2))
    return head.ljust(512, b'\0') + block.ljust(512, b'\0') + data


def check_trial(trial, path):
    """The invariants of a trial read from a file."""
    assert trial.source == str(path)
    n, m = trial.n_frames, trial.n_markers
    assert trial.markers.shape == (n, m, 3) and trial.t.shape == (n,)
    assert len(trial.marker_names) == m >= 1
    assert np.isfinite(trial.rate_hz) and trial.rate_hz > 0
    missing = np.isnan(trial.markers)
    assert np.array_equal(missing.any(axis=2), missing.all(axis=2))
    assert not np.isinf(trial.markers).any()


def only_kc_errors(read, path):
    """Read; a KcError must name the file; anything else fails the test."""
    try:
        trial = read(path)
    except KcError as exc:
        assert str(path) in str(exc)
        return None
    check_trial(trial, path)
    return trial


def mutate(data, edits):
    """Apply (position fraction, kind, bytes) edits: overwrite, insert, delete, truncate."""
    out = bytearray(data)
    for where, kind, chunk in edits:
        i = int(where * len(out))
        if kind == 0:
            out[i:i + len(chunk)] = chunk
        elif kind == 1:
            out[i:i] = chunk
        elif kind == 2:
            del out[i:i + 1 + len(chunk)]
        else:
            del out[i:]
    return bytes(out)


EDITS = st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 3),
                           st.binary(min_size=1, max_size=6)), min_size=1, max_size=4)
TEXT_EDITS = st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 3),
                                st.sampled_from([b'\t', b'\n', b'\r', b'', b'-', b'.', b'e9',
                                                 b'nan', b'inf', b'1e400', b'0', b'\t\t',
                                                 b'\xff\xfe', b'\x00', b'999999999999'])
                                | st.binary(min_size=1, max_size=4)),
                      min_size=1, max_size=4)


@pytest.fixture(scope='module')
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp('fuzz')


# -- the files written here are read back -------------------------------------------------
def test_small_trc_reads_back(folder):
    path = folder / 'small.trc'
    path.write_text(trc_text())
    trial = read_trc(path)
    np.testing.assert_allclose(trial.markers, POINTS_MM * 1e-3, atol=1e-9)
    assert trial.marker_names == tuple(NAMES)


@pytest.mark.parametrize('processor', [84, 85, 86], ids=['Intel', 'DEC', 'MIPS'])
@pytest.mark.parametrize('floats', [True, False], ids=['float', 'integer'])
def test_c3d_processors_and_formats(folder, processor, floats):
    residuals = np.zeros((5, 3))
    residuals[2, 1] = -1.0                         # invalid
    path = folder / f'p{processor}{floats}.c3d'
    path.write_bytes(c3d_bytes(residuals=residuals, processor=processor, floats=floats,
                               first=7))
    trial = read_c3d(path)
    # integers: the coordinate in units of POINT:SCALE, stored as a 32-bit float
    expected = POINTS_MM * 1e-3 if floats else \
        np.round(POINTS_MM / 0.1) * float(np.float32(0.1)) * 1e-3
    missing = np.isnan(trial.markers).any(axis=2)
    assert missing.sum() == 1 and missing[2, 1]
    np.testing.assert_allclose(trial.markers[~missing], expected[~missing],
                               rtol=1e-6 if floats else 1e-12)
    assert trial.marker_names == tuple(NAMES) and trial.units == 'mm'
    assert trial.rate_hz == 100.0 and trial.first_frame == 7
    np.testing.assert_allclose(trial.t, np.arange(5) / 100.0)


def test_dec_float_bit_pattern(folder):
    # 1.0 as a DEC F float is the words 0x4080, 0x0000 (little-endian bytes 80 40 00 00)
    data = bytearray(c3d_bytes(processor=85))
    start = 1024
    data[start:start + 4] = bytes([0x80, 0x40, 0x00, 0x00])
    path = folder / 'dec.c3d'
    path.write_bytes(bytes(data))
    assert read_c3d(path).markers[0, 0, 0] == pytest.approx(1e-3, rel=1e-12)


# -- what a reader must refuse, and how ---------------------------------------------------
def test_directory_and_missing_file(folder):
    for read in (read_trc, read_c3d, read_mocap):
        for path in (folder / 'dir.trc', folder / 'dir.c3d'):
            path.mkdir(exist_ok=True)
            with pytest.raises(BagError, match=str(path)):
                read(path)
        with pytest.raises(BagError, match='absent'):
            read(folder / 'absent.c3d' if read is read_c3d else folder / 'absent.trc')


def test_wrong_encoding(folder):
    path = folder / 'utf16.trc'
    path.write_bytes(trc_text().encode('utf-16'))
    with pytest.raises(BagError, match=f"{path}, line 1: not a TRC file"):
        read_trc(path)
    latin = folder / 'latin.trc'
    latin.write_bytes(trc_text(names=['LASI', 'Genou_dét', 'SACR']).encode('latin-1'))
    assert read_trc(latin).marker_names[1] == 'Genou_dét'


@pytest.mark.parametrize('count', ['999999999999999', '1e300'])
def test_trc_huge_declared_frames(folder, count):
    path = folder / 'huge.trc'
    path.write_text(trc_text().replace('\t5\t3\tmm', f'\t{count}\t3\tmm'))
    with pytest.raises(BagError, match=f'{path}: 5 data rows but the header says NumFrames'):
        read_trc(path)


def test_no_markers(folder):
    path = folder / 'none.trc'
    path.write_text(trc_text(names=[], points=np.zeros((3, 0, 3))))
    with pytest.raises(BagError, match=f'{path}, line 3: NumMarkers=0'):
        read_trc(path)
    c3d = folder / 'none.c3d'
    c3d.write_bytes(c3d_bytes(labels=[''], points=np.zeros((3, 0, 3))))
    with pytest.raises(BagError, match=f'{c3d}: holds no 3D points'):
        read_c3d(c3d)


def test_calibration_entry_point_refuses_a_file_without_markers(folder):
    # kc_bag calibrate read this file and then failed with an IndexError
    from kc_ros.bag.calibrate import calibrate_trial, read_trial
    model = load_model(ROOT / 'config' / 'fourbar.yaml')
    path = folder / 'empty_static.trc'
    path.write_text(trc_text(names=[], points=np.zeros((3, 0, 3))))
    with pytest.raises(BagError, match=str(path)):
        calibrate_trial(model, read_trial(path))


def test_c3d_huge_declared_sizes(folder):
    good = c3d_bytes()
    # a last frame of 60000: 60000 frames announced, 5 in the file
    data = bytearray(good)
    data[8:10] = struct.pack('<H', 60000)
    path = folder / 'long.c3d'
    path.write_bytes(bytes(data))
    with pytest.raises(BagError, match=f'{path}: truncated, the header announces 60000 '
                                       'frames but only 5 could be read'):
        read_c3d(path)
    # a LABELS parameter declaring 255 x 255 labels in a record of 12 bytes
    data = bytearray(good)
    at = data.index(b'LABELS') + len('LABELS') + 2 + 2
    data[at:at + 2] = bytes([255, 255])
    path.write_bytes(bytes(data))
    with pytest.raises(BagError, match=f"{path}: not a readable C3D file \\(parameter "
                                       f"'LABELS' declares"):
        read_c3d(path)
    # 30000 points announced in the header and POINT:USED
    data = bytearray(good)
    data[2:4] = struct.pack('<H', 30000)
    at = data.index(b'USED') + len('USED') + 2 + 2
    data[at:at + 2] = struct.pack('<h', 30000)
    path.write_bytes(bytes(data))
    with pytest.raises(BagError, match=f'{path}: truncated, the header announces 5 frames '
                                       'but only 0'):
        read_c3d(path)


# -- hypothesis: random bytes and mutations ------------------------------------------------
@FUZZ
@given(st.binary(max_size=2048), st.sampled_from(['.trc', '.c3d', '.TRC', '.C3D']))
def test_random_bytes(folder, data, suffix):
    path = folder / f'random{suffix}'
    path.write_bytes(data)
    only_kc_errors(read_mocap, path)


@FUZZ
@given(TEXT_EDITS)
def test_mutated_small_trc(folder, edits):
    path = folder / 'mutated.trc'
    path.write_bytes(mutate(trc_text().encode(), edits))
    only_kc_errors(read_trc, path)


@FUZZ
@given(EDITS, st.sampled_from([84, 85, 86]), st.booleans())
def test_mutated_small_c3d(folder, edits, processor, floats):
    path = folder / 'mutated.c3d'
    path.write_bytes(mutate(c3d_bytes(processor=processor, floats=floats), edits))
    only_kc_errors(read_c3d, path)


REAL = [DATA / name for name in ('opensim_gait2392_subject01_walk1.trc',
                                 'c3dorg_Sample01_Eb015pr.c3d', 'opensim_walking5.c3d')]
_real_bytes = {}


def real_bytes(path):
    if not path.is_file():
        pytest.skip(f'real data file {path} is absent (shared data folder not mounted)')
    if path not in _real_bytes:
        _real_bytes[path] = path.read_bytes()
    return _real_bytes[path]


@pytest.mark.parametrize('source', REAL, ids=[p.suffix for p in REAL])
@FUZZ
@given(edits=EDITS, head=st.booleans())
def test_mutated_real_files(folder, source, edits, head):
    data = real_bytes(source)
    if head:        # the header and parameters, where a change breaks the most
        cut = 6000 / len(data)
        edits = [(w * cut, k, c) if k != 3 else (w, k, c) for w, k, c in edits]
    path = folder / f'real{source.suffix}'
    path.write_bytes(mutate(data, edits))
    only_kc_errors(read_mocap, path)
