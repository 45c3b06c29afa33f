"""Exceptions of kc_ros: one base, a subclass per kind of bad input."""


class KcError(Exception):
    """Base of every error kc_ros raises on bad input."""


class ModelError(KcError):
    """A model file (or model dictionary) is invalid."""


class ParamError(KcError):
    """A parameter value is invalid; the message names the parameter."""


class FrameError(KcError):
    """An input frame cannot be used; the message says why."""


class BagError(KcError):
    """A bag or mocap file cannot be read or written; the message names the file."""
