"""Exceptions of kc_ros: one base, a subclass per kind of bad input."""


class KcError(Exception):
    """Base of every error kc_ros raises on bad input."""


class ModelError(KcError):
    """A model file (or model dictionary) is invalid."""


class ParamError(KcError):
    """A parameter value is invalid; the message names the parameter."""


class FrameError(KcError):
    """
    An input frame cannot be used; the message says why, ``reason`` in one word.

    Reasons of the pipeline: ``'time'``, ``'stamp_order'``, ``'shape'``,
    ``'all_missing'``, ``'calibrating'``, ``'smoother'``; of the stream
    (`kc_ros.core.stream.Stream`): ``'stamp_jump'`` (`kc_ros.core.stamps.StampGuard`),
    ``'restart'`` (held by the pipeline when the parameters changed); of message
    conversion (`kc_ros.ros.conversions`): ``'bad_stamp'`` (`stamp_to_sec`) and, of a
    `CloudFormatError`, ``'point_count'``, ``'fields'``, ``'datatype'``,
    ``'endianness'``, ``'layout'``, ``'truncated'``. A frame refused leaves the estimator
    state as it was (``'calibrating'`` frames aside: they calibrate the model).
    """

    def __init__(self, message, reason='frame'):
        super().__init__(message)
        self.reason = reason


class BagError(KcError):
    """A bag or mocap file cannot be read or written; the message names the file."""
