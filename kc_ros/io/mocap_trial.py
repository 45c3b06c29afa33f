"""
A motion-capture trial: marker trajectories in metres, and the file length units.

`MocapTrial` is what the TRC and C3D readers (`kc_ros.io.trc`, `kc_ros.io.c3d`) return:
marker positions in metres, shape ``(n_frames, n_markers, 3)``, with NaN for a missing
sample (all three coordinates together), and time in seconds. `metres_per_unit` converts
the length units these files are written in.
"""

from dataclasses import dataclass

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
        first frame at 0. TRC: the file's Time column (see
        :func:`kc_ros.io.trc.read_trc`).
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

    def window(self, window):
        """
        Return the trial over the frames a `FrameWindow` selects.

        Times stay the file's (the first kept frame is not moved to 0) and ``first_frame``
        is the file's number of the first kept frame.

        Raises
        ------
        ParamError
            A bound beyond the trial, or a window that holds no frame.

        """
        if window is None or window.whole:
            return self
        keep = window.indices(relative_ns(self.t))
        return MocapTrial(self.source, self.marker_names, self.rate_hz, self.t[keep],
                          self.markers[keep], self.units, self.first_frame + int(keep[0]))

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


def metres_per_unit(units, where):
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


def relative_ns(t):
    """
    Times in integer nanoseconds from the first frame, as the bag stamps are written.

    Parameters
    ----------
    t : ndarray, shape (n_frames,)
        Seconds.

    Returns
    -------
    ndarray of int64
        ``round(t * 1e9) - round(t[0] * 1e9)`` (``kc_bag import`` stamps frame k at
        ``round(t[k] * 1e9)``, so a window means the same frames on the file and its bag).

    """
    stamps = np.round(np.asarray(t, float) * 1e9).astype(np.int64)
    return stamps - stamps[0] if stamps.size else stamps


class FrameWindow:
    """
    The frames a ``--start`` / ``--end`` pair selects, half-open: start <= frame < end.

    Each bound is seconds from the first frame of the trial (its time in a TRC or C3D file,
    its log time on the input topic of a bag), e.g. ``1.5``, or ``frame:N``, the 0-based
    index of a frame (a message of the input topic). A missing bound is the trial's start
    or end.

    Parameters
    ----------
    start, end : str, float or None
        The option values.

    Attributes
    ----------
    used : tuple or None
        After `indices` or `messages`: ``(first, last, first_ns, last_ns)``, the indices
        of the first and last selected frames and their times from the trial's first
        frame (ns).

    Raises
    ------
    ParamError
        A malformed or negative bound, or an end not after a start of the same kind
        (the message names the option and the value).

    """

    def __init__(self, start=None, end=None):
        self.start, self.end = _bound('--start', start), _bound('--end', end)
        self.used = None
        s, e = self.start, self.end
        if s is not None and e is not None and s[0] == e[0] and e[1] <= s[1]:
            raise ParamError(f'--end {e[2]} is not after --start {s[2]}: the window '
                             'would hold no frame')

    @property
    def whole(self):
        """True when no bound is given (every frame)."""
        return self.start is None and self.end is None

    def describe(self):
        """The options as given, e.g. ``'--start 1.5 --end frame:400'`` ('' for none)."""
        return ' '.join(f'{name} {b[2]}' for name, b in (('--start', self.start),
                                                         ('--end', self.end)) if b)

    def report(self):
        """
        The options and the frames they selected (after `indices` or `messages`).

        E.g. ``'--start 1 --end frame:300: frames 100-299 (1.000-2.990 s from the first
        frame)'``; '' for the whole trial.
        """
        if self.whole:
            return ''
        if self.used is None:
            return self.describe()
        k0, k1, t0, t1 = self.used
        return (f'{self.describe()}: frames {k0}-{k1} ({t0 / 1e9:.3f}-{t1 / 1e9:.3f} s from '
                'the first frame)')

    def _inside(self, index, rel_ns):
        """Frame `index` at `rel_ns` from the first frame is in the window."""
        for bound, after in ((self.start, True), (self.end, False)):
            if bound is not None:
                value = index if bound[0] == 'frame' else rel_ns
                if (value >= bound[1]) != after:
                    return False
        return True

    def check(self, n_frames, last_ns=None, period_ns=0):
        """
        Refuse bounds beyond the trial.

        Parameters
        ----------
        n_frames : int
            Frames of the trial.
        last_ns : int, optional
            Time of its last frame from its first, ns; if None (not known yet), only the
            frame:N bounds are checked.
        period_ns : int
            Its frame interval, ns: an end of up to ``last_ns + period_ns`` (the duration of
            the trial) is inside.

        Raises
        ------
        ParamError

        """
        last = 0 if last_ns is None else last_ns
        limits = {'--start': (n_frames - 1, last), '--end': (n_frames, last + period_ns)}
        for name, bound in (('--start', self.start), ('--end', self.end)):
            if bound is None:
                continue
            kind, value, text = bound
            if kind != 'frame' and last_ns is None:
                continue
            limit = limits[name][kind != 'frame']
            if value > limit:
                extent = (f'it has {n_frames} frames' if kind == 'frame' else
                          f'it lasts {(last + period_ns) / 1e9:.6g} s')
                at = '' if last_ns is None else f' at {last / 1e9:.6g} s'
                raise ParamError(f'{name} {text} is beyond the trial ({extent}, the last '
                                 f'is frame:{n_frames - 1}{at})')

    def indices(self, rel_ns):
        """
        The frames in the window, for a whole trial in memory.

        Parameters
        ----------
        rel_ns : ndarray of int
            Time of each frame from the first (`relative_ns`).

        Returns
        -------
        ndarray of int
            Indices of the selected frames (consecutive).

        Raises
        ------
        ParamError
            A bound beyond the trial, or a window that holds no frame.

        """
        rel_ns = np.asarray(rel_ns, np.int64)
        n = len(rel_ns)
        if n:
            period = int(np.median(np.diff(rel_ns))) if n > 1 else 0
            self.check(n, int(rel_ns[-1]), period)
        keep = np.array([self._inside(k, int(x)) for k, x in enumerate(rel_ns)], bool)
        if not keep.any():
            raise ParamError(f'{self.describe()}: the window holds no frame of the trial')
        keep = np.flatnonzero(keep)
        self.used = (int(keep[0]), int(keep[-1]), int(rel_ns[keep[0]]), int(rel_ns[keep[-1]]))
        return keep

    def messages(self, items, topic):
        """
        Filter a bag's messages to the window, streaming.

        The frames are the messages of `topic`; a message of another topic is kept when
        its log time lies from the first selected frame's up to (not including) the first
        later frame's. Messages come out in their input order.

        Parameters
        ----------
        items : iterable
            ``(topic, data, log_ns, publish_ns)`` in log-time order
            (`kc_ros.io.bagio.BagReader.messages`).
        topic : str
            The input topic.

        Yields
        ------
        tuple
            The items inside the window.

        Raises
        ------
        ParamError
            Once the input is exhausted: a bound beyond the trial, or no frame selected.

        """
        if self.whole:
            yield from items
            return
        self.used = None
        held, index, first, prev, last, lo = [], 0, None, None, None, None
        for item in items:
            if item[0] != topic:
                held.append(item)       # decided by the next frame's log time
                continue
            log_ns = item[2]
            first = log_ns if first is None else first
            prev, last = last, log_ns
            inside = self._inside(index, log_ns - first)
            if inside:
                lo = log_ns if lo is None else lo
                k0, t0 = self.used[::2] if self.used else (index, log_ns - first)
                self.used = (k0, index, t0, log_ns - first)
            index += 1
            if lo is not None and not inside:
                # the first frame after the window: the bounds lie within the trial
                yield from (h for h in held if lo <= h[2] < log_ns)
                return
            yield from (h for h in held if lo is not None and lo <= h[2])
            held = []
            if inside:
                yield item
        yield from (h for h in held if lo is not None and lo <= h[2])
        if first is not None:
            self.check(index, last - first, 0 if prev is None else last - prev)
        if lo is None:
            raise ParamError(f'{self.describe()}: the window holds no frame of {topic}')


def _bound(option, value):
    """``(kind, value, text)``: ``('frame', N, ...)`` or ``('ns', ns, ...)``; None for none."""
    if value is None:
        return None
    text = str(value).strip()
    if text.lower().startswith('frame:'):
        number = text[len('frame:'):].strip()
        if not number.isdigit():
            raise ParamError(f'{option} {text!r}: frame:N needs a 0-based frame index N, '
                             'a whole number >= 0')
        return 'frame', int(number), text
    try:
        seconds = float(text)
    except ValueError:
        raise ParamError(f'{option} {text!r}: expected seconds from the first frame (e.g. '
                         '1.5) or frame:N (a 0-based frame index, e.g. frame:120)') from None
    if not np.isfinite(seconds) or seconds < 0:
        raise ParamError(f'{option} {text!r}: seconds from the first frame must be a finite '
                         'number >= 0')
    return 'ns', int(round(seconds * 1e9)), text
