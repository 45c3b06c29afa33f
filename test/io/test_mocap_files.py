"""Tests of kc_ros.io.mocap_files: TRC and C3D readers and marker selection."""

from pathlib import Path

import numpy as np
import pytest

from kc_ros.core.errors import BagError, ParamError
from kc_ros.io.mocap_files import MocapTrial, read_c3d, read_mocap, read_trc

DATA = Path(__file__).resolve().parents[2].parent / 'shared' / 'data'
WALK = 'opensim_gait2392_subject01_walk1.trc'
STATIC = 'opensim_gait2392_subject01_static.trc'
C3D = 'c3dorg_Sample01_Eb015pr.c3d'


def real_file(name):
    """
    Return the path of a real data file, or skip the test if it is absent.

    Parameters
    ----------
    name : str
        File name in ``../shared/data``.

    Returns
    -------
    Path
        Path of the file.

    """
    path = DATA / name
    if not path.is_file():
        pytest.skip(f'real data file {path} is absent (shared data folder not mounted)')
    return path


def write_trc(path, names, frames_mm, units='mm', newline='\n', times=None, blanks=(),
              rows_override=None, num_frames=None, rate=100.0):
    """
    Write a TRC file the way OpenSim does (trailing tab, blank line before data).

    Parameters
    ----------
    path : Path
        File to write.
    names : list of str
        Marker names.
    frames_mm : ndarray, shape (n_frames, n_markers, 3)
        Positions in ``units``.
    units : str
        Units header value.
    newline : str
        Line ending.
    times : ndarray, optional
        Time column; default ``frame_index / rate``, printed with 6 decimals.
    blanks : iterable of (frame, marker, axis)
        Fields written empty.
    rows_override : dict, optional
        Data-row index -> row text replacing the generated row.
    num_frames : int, optional
        NumFrames header value; default the number of frames.
    rate : float
        DataRate in Hz.

    Returns
    -------
    Path
        ``path``.

    """
    n_frames, n_markers, _ = frames_mm.shape
    if times is None:
        times = np.arange(n_frames) / rate
    if num_frames is None:
        num_frames = n_frames
    blanks = set(blanks)
    lines = [
        f'PathFileType\t4\t(X/Y/Z)\t{path.name}',
        'DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t'
        'OrigDataStartFrame\tOrigNumFrames',
        f'{rate:.2f}\t{rate:.2f}\t{num_frames}\t{n_markers}\t{units}\t{rate:.2f}\t1\t'
        f'{num_frames}',
        'Frame#\tTime\t' + '\t\t\t'.join(names) + '\t\t\t',
        '\t\t' + '\t'.join(f'{a}{j + 1}' for j in range(n_markers) for a in 'XYZ') + '\t',
        '',
    ]
    for i in range(n_frames):
        fields = [str(i + 1), f'{times[i]:.6f}']
        for j in range(n_markers):
            for k in range(3):
                fields.append('' if (i, j, k) in blanks else f'{frames_mm[i, j, k]:.6f}')
        row = '\t'.join(fields) + '\t'
        if rows_override and i in rows_override:
            row = rows_override[i]
        lines.append(row)
    path.write_bytes((newline.join(lines) + newline).encode('utf-8'))
    return path


@pytest.fixture
def synthetic_mm():
    """Return seeded marker positions in mm, shape (6, 3, 3), and their names."""
    rng = np.random.default_rng(20240611)
    return ['LASI', 'RASI', 'Top.Head'], rng.uniform(-1500.0, 1500.0, size=(6, 3, 3))


def write_c3d(path, labels, points_mm, rate=100.0, units='mm', residuals=None,
              first_frame=0):
    """
    Write a C3D file with ezc3d.

    Parameters
    ----------
    path : Path
        File to write.
    labels : list of str
        Point labels.
    points_mm : ndarray, shape (n_frames, n_points, 3)
        Positions in ``units``; NaN is written as ezc3d writes it.
    rate : float
        POINT:RATE.
    units : str
        POINT:UNITS.
    residuals : ndarray, shape (n_frames, n_points), optional
        Residuals; -1 marks an invalid sample.
    first_frame : int
        ezc3d's 0-based first frame.

    Returns
    -------
    Path
        ``path``.

    """
    ezc3d = pytest.importorskip('ezc3d')
    n_frames, n_points, _ = points_mm.shape
    c3d = ezc3d.c3d()
    c3d['parameters']['POINT']['RATE']['value'] = [rate]
    c3d['parameters']['POINT']['LABELS']['value'] = list(labels)
    c3d['parameters']['POINT']['UNITS']['value'] = [units]
    points = np.ones((4, n_points, n_frames))
    points[:3] = np.transpose(points_mm, (2, 1, 0))
    c3d['data']['points'] = points
    if residuals is not None:
        c3d['data']['meta_points']['residuals'] = residuals.T[np.newaxis].astype(float)
    c3d['header']['points']['first_frame'] = first_frame
    # ezc3d appends '.c3d' to any other suffix, even '.C3D'; write, then rename.
    written = path.with_name(path.name + '.tmp.c3d')
    c3d.write(str(written))
    written.rename(path)
    return path


# --- real files ------------------------------------------------------------------------------


def test_real_walk_trc():
    trial = read_trc(real_file(WALK))
    assert trial.markers.shape == (151, 41, 3)
    assert len(trial.marker_names) == 41
    assert trial.marker_names[:3] == ('R.ASIS', 'L.ASIS', 'V.Sacral')
    assert trial.marker_names[-1] == 'Top.Head'
    assert trial.rate_hz == 60.0
    assert trial.units == 'mm'
    assert trial.first_frame == 1
    assert not np.isnan(trial.markers).any()
    assert trial.missing_fraction == 0.0
    # Metres: a standing adult fits in a 3 m box and the head is above 1.5 m (Y up).
    assert np.abs(trial.markers).max() < 3.0
    head = trial.markers[:, trial.marker_names.index('Top.Head'), 1]
    assert np.all((head > 1.5) & (head < 2.0))
    # First row of the file: R.ASIS 617.247620 1055.275020 170.781980 mm.
    np.testing.assert_allclose(trial.markers[0, 0], [0.61724762, 1.05527502, 0.17078198],
                               rtol=0, atol=1e-12)


def test_real_walk_time_is_exact_grid():
    # The file prints Time rounded to 1 ms (0.017000, 0.033000, ...); the reader
    # recovers the exact 1/60 s grid, which the rounded column matches within 1 ms.
    trial = read_trc(real_file(WALK))
    np.testing.assert_allclose(np.diff(trial.t), 1.0 / 60.0, rtol=0, atol=1e-12)
    assert trial.t[0] == 0.0
    assert trial.t[-1] == pytest.approx(2.5, abs=1e-12)
    lines = real_file(WALK).read_text().splitlines()
    printed = np.array([float(line.split('\t')[1]) for line in lines[6:] if line.strip()])
    assert np.abs(printed - trial.t).max() <= 0.5e-3 + 1e-12


def test_real_static_trc():
    trial = read_mocap(real_file(STATIC))
    assert trial.markers.shape == (300, 49, 3)
    assert trial.rate_hz == 60.0
    assert 'R.Knee.Lat' in trial.marker_names and 'L.Ankle.Med' in trial.marker_names
    assert not np.isnan(trial.markers).any()
    assert np.abs(trial.markers).max() < 3.0


def test_real_c3d():
    trial = read_c3d(real_file(C3D))
    assert trial.markers.shape == (450, 26, 3)
    assert trial.rate_hz == 50.0
    assert trial.units == 'mm'
    assert trial.first_frame == 1
    np.testing.assert_allclose(trial.t, np.arange(450) / 50.0, rtol=0, atol=1e-12)
    names = set(trial.marker_names)
    for prefix, count in [('RTH', 4), ('LTH', 4), ('RSK', 4), ('LSK', 4), ('RFT', 3),
                          ('LFT', 3), ('PV', 3)]:
        assert {f'{prefix}{i}' for i in range(1, count + 1)} <= names
    # The fourth pelvis marker is labelled in lower case in this file.
    assert 'pv4' in names
    # 226 of 26 x 450 samples are invalid: 1.93 %.
    assert np.isnan(trial.markers).any(axis=2).sum() == 226
    assert trial.missing_fraction == pytest.approx(226 / 11700, abs=1e-12)
    assert trial.missing_fraction == pytest.approx(0.019, abs=0.001)
    # Missing samples are missing in all three coordinates.
    assert np.array_equal(np.isnan(trial.markers).any(axis=2),
                          np.isnan(trial.markers).all(axis=2))
    assert np.nanmax(np.abs(trial.markers)) < 3.0


def test_real_c3d_against_ezc3d_and_residuals():
    ezc3d = pytest.importorskip('ezc3d')
    path = real_file(C3D)
    raw = ezc3d.c3d(str(path))
    points_mm = np.transpose(raw['data']['points'][:3], (2, 1, 0))
    invalid = raw['data']['meta_points']['residuals'][0].T < 0
    trial = read_c3d(path)
    assert np.array_equal(np.isnan(trial.markers[:, :, 0]), invalid)
    np.testing.assert_allclose(trial.markers[~invalid], points_mm[~invalid] * 1e-3,
                               rtol=0, atol=1e-12)
    # One interior gap of 12 frames (PV2, frames 343-354).
    pv2 = np.isnan(trial.markers[:, trial.marker_names.index('PV2'), 0])
    assert pv2[343:355].all() and not pv2[342] and not pv2[355]


def test_real_select_in_model_order():
    trial = read_trc(real_file(WALK))
    wanted = ['L.ASIS', 'R.ASIS', 'Top.Head', 'V.Sacral']
    part = trial.select(wanted)
    assert part.marker_names == tuple(wanted)
    columns = [trial.marker_names.index(n) for n in wanted]
    assert np.array_equal(part.markers, trial.markers[:, columns])
    assert np.array_equal(part.t, trial.t)
    assert part.rate_hz == trial.rate_hz and part.source == trial.source

    c3d = read_c3d(real_file(C3D))
    pelvis = c3d.select(['PV1', 'PV2', 'PV3', 'PV4'])
    assert pelvis.marker_names == ('PV1', 'PV2', 'PV3', 'pv4')
    np.testing.assert_array_equal(pelvis.markers[:, 3],
                                  c3d.markers[:, c3d.marker_names.index('pv4')])


def test_real_select_missing_lists_file_names():
    # The walking trial lacks the knee and ankle calibration markers of the static trial.
    trial = read_trc(real_file(WALK))
    with pytest.raises(BagError) as info:
        trial.select(['R.ASIS', 'R.Knee.Lat', 'L.Ankle.Med'], source_label='model gait2392')
    message = str(info.value)
    assert WALK in message
    assert "['R.Knee.Lat', 'L.Ankle.Med']" in message
    assert 'model gait2392' in message
    assert 'the file has 41' in message
    for name in trial.marker_names:
        assert repr(name) in message


# --- synthetic TRC ---------------------------------------------------------------------------


def test_trc_mm_to_metres_and_blank_sample(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    path = write_trc(tmp_path / 'blank.trc', names, mm, blanks=[(2, 1, 1)])
    trial = read_trc(path)
    assert trial.marker_names == tuple(names)
    assert trial.units == 'mm'
    assert np.isnan(trial.markers[2, 1]).all()  # one blank field -> whole sample missing
    expected = mm * 1e-3
    expected[2, 1] = np.nan
    np.testing.assert_allclose(trial.markers, expected, rtol=0, atol=1e-9)
    assert trial.missing_fraction == pytest.approx(1 / 18)
    np.testing.assert_allclose(trial.t, np.arange(6) / 100.0, rtol=0, atol=1e-15)


@pytest.mark.parametrize('units, scale', [('m', 1.0), ('cm', 1e-2), ('MM', 1e-3)])
def test_trc_units(tmp_path, synthetic_mm, units, scale):
    names, mm = synthetic_mm
    trial = read_trc(write_trc(tmp_path / 'u.trc', names, mm, units=units))
    # Written with 6 decimals.
    np.testing.assert_allclose(trial.markers, mm * scale, rtol=0, atol=0.6e-6 * scale)
    assert trial.units == units


def test_trc_crlf_same_as_lf(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    lf = read_trc(write_trc(tmp_path / 'lf.trc', names, mm, blanks=[(0, 0, 0)]))
    crlf = read_trc(write_trc(tmp_path / 'crlf.trc', names, mm, newline='\r\n',
                              blanks=[(0, 0, 0)]))
    assert b'\r\n' in (tmp_path / 'crlf.trc').read_bytes()
    assert crlf.marker_names == lf.marker_names
    np.testing.assert_array_equal(crlf.markers, lf.markers)
    np.testing.assert_array_equal(crlf.t, lf.t)


def test_trc_short_row_pads_trailing_markers(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    short = '\t'.join(['4', '0.030000'] + [f'{v:.6f}' for v in mm[3, 0]])  # marker 1 only
    trial = read_trc(write_trc(tmp_path / 'short.trc', names, mm, rows_override={3: short}))
    np.testing.assert_allclose(trial.markers[3, 0], mm[3, 0] * 1e-3, rtol=0, atol=1e-9)
    assert np.isnan(trial.markers[3, 1:]).all()
    assert not np.isnan(np.delete(trial.markers, 3, axis=0)).any()


def test_trc_irregular_time_kept(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    times = np.array([0.0, 0.011, 0.019, 0.032, 0.041, 0.049])
    trial = read_trc(write_trc(tmp_path / 'irregular.trc', names, mm, times=times))
    np.testing.assert_array_equal(trial.t, times)


def test_trc_rounded_time_snapped_to_grid(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    exact = 0.5 + np.arange(6) / 60.0
    rounded = np.round(exact, 3)  # 0.500, 0.517, 0.533, ... as OpenSim prints at 60 Hz
    trial = read_trc(write_trc(tmp_path / 'rounded.trc', names, mm, times=rounded, rate=60.0))
    np.testing.assert_allclose(trial.t, exact, rtol=0, atol=1e-12)


def test_trc_time_off_the_rate_grid_kept(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    # 1 ms-rounded times of a 50 Hz clock in a file that claims 60 Hz: not a rounded grid.
    rounded = np.round(np.arange(6) / 50.0, 3)
    trial = read_trc(write_trc(tmp_path / 'offgrid.trc', names, mm, times=rounded, rate=60.0))
    np.testing.assert_array_equal(trial.t, rounded)


def test_trc_garbage_row_names_line(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    # Data row 3 sits on line 9 (5 header lines, one blank line).
    path = write_trc(tmp_path / 'garbage.trc', names, mm,
                     rows_override={2: '3\t0.020000\t1.0\t2.0\tx#!\t4.0'})
    with pytest.raises(BagError, match=r"garbage\.trc, line 9: Z of marker 'LASI' is not a "
                                       r"number: 'x#!'"):
        read_trc(path)


def test_trc_truncated_row_names_line(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    path = write_trc(tmp_path / 'cut.trc', names, mm, rows_override={5: '6\t0.05\t12.5e'})
    with pytest.raises(BagError, match=r'cut\.trc, line 12: X of marker .LASI. is not a number'):
        read_trc(path)


def test_trc_too_many_values(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    row = '\t'.join(['2', '0.010000'] + ['1.0'] * 10)
    path = write_trc(tmp_path / 'wide.trc', names, mm, rows_override={1: row})
    with pytest.raises(BagError, match=r'line 8: 12 values but 3 markers allow at most 11'):
        read_trc(path)


def test_trc_row_count_mismatch(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    path = write_trc(tmp_path / 'few.trc', names, mm, num_frames=7)
    with pytest.raises(BagError, match=r'6 data rows but the header says NumFrames=7'):
        read_trc(path)


def test_trc_time_must_increase(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    times = np.array([0.0, 0.01, 0.02, 0.02, 0.04, 0.05])
    path = write_trc(tmp_path / 'stall.trc', names, mm, times=times)
    with pytest.raises(BagError, match=r'line 10: Time 0.020000 does not increase'):
        read_trc(path)


def test_not_a_trc(tmp_path):
    path = tmp_path / 'notes.trc'
    path.write_text('Just some notes\n1\t2\t3\n')
    with pytest.raises(BagError, match=r'notes\.trc, line 1: not a TRC file'):
        read_trc(path)
    empty = tmp_path / 'empty.trc'
    empty.write_bytes(b'')
    with pytest.raises(BagError, match=r'empty\.trc, line 1: not a TRC file'):
        read_trc(empty)


def test_trc_random_bytes(tmp_path):
    path = tmp_path / 'noise.trc'
    path.write_bytes(np.random.default_rng(7).bytes(2048))
    with pytest.raises(BagError, match=r'noise\.trc'):
        read_trc(path)


@pytest.mark.parametrize('value_line, message', [
    ('abc\t100\t6\t3\tmm\t100\t1\t6', r"line 3: TRC header value DataRate='abc' is not a number"),
    ('100\t100\t\t3\tmm\t100\t1\t6', r"line 3: TRC header value 'NumFrames' is missing"),
    ('100\t100\t6', r"line 3: TRC header value 'NumMarkers' is missing"),
    ('100\t100\t6.5\t3\tmm\t100\t1\t6',
     r"line 3: TRC header value NumFrames='6.5' is not a count"),
    ('-5\t100\t6\t3\tmm\t100\t1\t6', r"line 3: TRC header value DataRate='-5' must be positive"),
    ('100\t100\t6\t3\tinch\t100\t1\t6', r"line 3: unknown length unit 'inch'"),
    ('100\t100\t6\t4\tmm\t100\t1\t6', r'line 4: 3 marker names but the header says NumMarkers=4'),
])
def test_trc_bad_header(tmp_path, synthetic_mm, value_line, message):
    names, mm = synthetic_mm
    path = write_trc(tmp_path / 'hdr.trc', names, mm)
    lines = path.read_text().split('\n')
    lines[2] = value_line
    path.write_text('\n'.join(lines))
    with pytest.raises(BagError, match=message):
        read_trc(path)


def test_trc_missing_file(tmp_path):
    with pytest.raises(BagError, match=r'nowhere\.trc: cannot read the file'):
        read_trc(tmp_path / 'nowhere.trc')


# --- synthetic C3D ---------------------------------------------------------------------------


def test_c3d_invalid_sample_and_units(tmp_path):
    rng = np.random.default_rng(11)
    mm = rng.uniform(-2000.0, 2000.0, size=(8, 3, 3))
    residuals = np.zeros((8, 3))
    residuals[5, 2] = -1.0  # invalid, though its coordinates are finite numbers
    mm_nan = mm.copy()
    mm_nan[1, 0] = np.nan
    path = write_c3d(tmp_path / 'small.c3d', ['LASI', 'RASI', 'SACR'], mm_nan, rate=120.0,
                     residuals=residuals, first_frame=9)
    trial = read_c3d(path)
    assert trial.marker_names == ('LASI', 'RASI', 'SACR')
    assert trial.rate_hz == 120.0
    assert trial.units == 'mm'
    assert trial.first_frame == 10  # ezc3d counts from 0, the file from 1
    np.testing.assert_allclose(trial.t, np.arange(8) / 120.0, rtol=0, atol=1e-15)
    missing = np.isnan(trial.markers).any(axis=2)
    expected_missing = np.zeros((8, 3), dtype=bool)
    expected_missing[1, 0] = expected_missing[5, 2] = True
    assert np.array_equal(missing, expected_missing)
    assert np.isnan(trial.markers[missing]).all()
    # Stored as 32-bit floats.
    np.testing.assert_allclose(trial.markers[~missing], mm[~missing] * 1e-3, rtol=1e-6)
    assert trial.missing_fraction == pytest.approx(2 / 24)


def test_c3d_metres(tmp_path):
    metres = np.random.default_rng(12).uniform(-2.0, 2.0, size=(4, 2, 3))
    trial = read_c3d(write_c3d(tmp_path / 'm.c3d', ['A', 'B'], metres, units='m'))
    np.testing.assert_allclose(trial.markers, metres, rtol=1e-6)


def test_c3d_more_than_255_labels(tmp_path):
    ezc3d = pytest.importorskip('ezc3d')
    n_points = 300
    c3d = ezc3d.c3d()
    c3d['parameters']['POINT']['RATE']['value'] = [100.0]
    c3d['parameters']['POINT']['LABELS']['value'] = [f'M{i}' for i in range(255)]
    c3d.add_parameter('POINT', 'LABELS2', [f'M{i}' for i in range(255, n_points)])
    c3d['parameters']['POINT']['UNITS']['value'] = ['mm']
    c3d['data']['points'] = np.ones((4, n_points, 3))
    path = tmp_path / 'many.c3d'
    c3d.write(str(path))
    trial = read_c3d(path)
    assert trial.marker_names == tuple(f'M{i}' for i in range(n_points))


def test_c3d_prefixed_labels(tmp_path):
    mm = np.random.default_rng(13).uniform(-1.0, 1.0, size=(3, 3, 3))
    trial = read_mocap(write_c3d(tmp_path / 'prefixed.c3d',
                                 ['Subject:LASI', 'Subject:RASI', 'Subject:sacr'], mm))
    part = trial.select(['RASI', 'LASI', 'SACR'])
    assert part.marker_names == ('Subject:RASI', 'Subject:LASI', 'Subject:sacr')
    np.testing.assert_array_equal(part.markers, trial.markers[:, [1, 0, 2]])
    assert trial.select(['Subject:LASI']).marker_names == ('Subject:LASI',)


def test_c3d_random_bytes(tmp_path):
    path = tmp_path / 'noise.c3d'
    path.write_bytes(np.random.default_rng(3).bytes(4096))
    with pytest.raises(BagError, match=r'noise\.c3d: not a readable C3D file'):
        read_c3d(path)


def test_c3d_corrupt_after_header(tmp_path):
    good = write_c3d(tmp_path / 'good.c3d', ['A'], np.zeros((5, 1, 3)))
    path = tmp_path / 'broken.c3d'
    path.write_bytes(good.read_bytes()[:512] + np.random.default_rng(4).bytes(2048))
    with pytest.raises(BagError, match=r'broken\.c3d: not a readable C3D file'):
        read_c3d(path)


def test_c3d_truncated(tmp_path):
    mm = np.random.default_rng(5).uniform(-1.0, 1.0, size=(200, 4, 3))
    full = write_c3d(tmp_path / 'full.c3d', ['A', 'B', 'C', 'D'], mm)
    assert read_c3d(full).markers.shape == (200, 4, 3)
    data = full.read_bytes()
    path = tmp_path / 'cut.c3d'
    path.write_bytes(data[:len(data) - 3000])
    with pytest.raises(BagError, match=r'cut\.c3d: truncated, the header announces 200 frames'):
        read_c3d(path)


def test_c3d_text_file_and_missing_file(tmp_path):
    path = tmp_path / 'text.c3d'
    path.write_text('not a c3d\n')
    with pytest.raises(BagError, match=r'text\.c3d: not a readable C3D file'):
        read_c3d(path)
    with pytest.raises(BagError, match=r'absent\.c3d: no such file'):
        read_c3d(tmp_path / 'absent.c3d')


# --- dispatch --------------------------------------------------------------------------------


def test_read_mocap_dispatch(tmp_path, synthetic_mm):
    names, mm = synthetic_mm
    trc = read_mocap(write_trc(tmp_path / 'UPPER.TRC', names, mm))
    assert trc.markers.shape == (6, 3, 3)
    c3d = read_mocap(write_c3d(tmp_path / 'UPPER.C3D', names, mm))
    assert c3d.marker_names == tuple(names)
    other = tmp_path / 'trial.csv'
    other.write_text('a,b\n')
    with pytest.raises(BagError, match=r"trial\.csv: unknown motion-capture file type '\.csv'"):
        read_mocap(other)


# --- MocapTrial and select -------------------------------------------------------------------


def make_trial(names):
    """Return a 2-frame trial whose marker j sits at (j, j, j) metres."""
    markers = np.broadcast_to(np.arange(len(names), dtype=float)[:, None], (2, len(names), 3))
    return MocapTrial(source='mem.trc', marker_names=tuple(names), rate_hz=10.0,
                      t=np.array([0.0, 0.1]), markers=markers.copy(), units='m',
                      first_frame=1)


def test_select_exact_beats_case_insensitive():
    trial = make_trial(['LASI', 'lasi', 'A:LASI'])
    assert trial.select(['LASI']).markers[0, 0, 0] == 0.0
    assert trial.select(['lasi']).markers[0, 0, 0] == 1.0
    with pytest.raises(BagError, match=r"'Lasi' is ambiguous, it matches \['LASI', 'lasi', "
                                       r"'A:LASI'\]"):
        trial.select(['Lasi'])


def test_select_prefix_ambiguity():
    trial = make_trial(['S1:LASI', 'S2:LASI', 'S1:RASI'])
    assert trial.select(['RASI']).marker_names == ('S1:RASI',)
    with pytest.raises(BagError, match=r"'LASI' \(asked for by model m\) is ambiguous, it "
                                       r"matches \['S1:LASI', 'S2:LASI'\]; use the full label"):
        trial.select(['LASI'], source_label='model m')
    assert trial.select(['S2:LASI']).marker_names == ('S2:LASI',)


def test_select_exact_prefixed_stem_beats_case_insensitive():
    trial = make_trial(['lasi', 'Sub:LASI'])
    assert trial.select(['LASI']).marker_names == ('Sub:LASI',)


def test_select_two_names_one_marker():
    trial = make_trial(['LASI', 'RASI'])
    with pytest.raises(BagError, match=r"'LASI' and 'lasi' both match file marker 'LASI'"):
        trial.select(['LASI', 'lasi'])


def test_select_bad_names():
    trial = make_trial(['LASI', 'RASI'])
    with pytest.raises(ParamError, match=r'not the string'):
        trial.select('LASI')
    with pytest.raises(ParamError, match=r"more than once: \['LASI'\]"):
        trial.select(['LASI', 'RASI', 'LASI'])
    with pytest.raises(ParamError, match=r'must be strings'):
        trial.select(['LASI', 3])


def test_select_empty_and_missing_fraction():
    trial = make_trial(['LASI'])
    empty = trial.select([])
    assert empty.markers.shape == (2, 0, 3)
    assert empty.missing_fraction == 0.0


def test_trial_validates_shapes():
    with pytest.raises(ParamError, match=r'marker_names has 1 names but markers has 2'):
        MocapTrial('x', ('A',), 10.0, np.zeros(2), np.zeros((2, 2, 3)), 'm', 1)
    with pytest.raises(ParamError, match=r'must have shape \(n_frames, n_markers, 3\)'):
        MocapTrial('x', ('A',), 10.0, np.zeros(2), np.zeros((2, 1, 2)), 'm', 1)
    with pytest.raises(ParamError, match=r't must have shape \(2,\)'):
        MocapTrial('x', ('A',), 10.0, np.zeros(3), np.zeros((2, 1, 3)), 'm', 1)
    with pytest.raises(ParamError, match=r'rate_hz must be a positive number'):
        MocapTrial('x', ('A',), 0.0, np.zeros(2), np.zeros((2, 1, 3)), 'm', 1)
