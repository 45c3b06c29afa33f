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
