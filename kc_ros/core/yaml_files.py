"""
The one YAML reader of kc_ros, for parameters files and model files, with bounds.

A file the reader accepts is small (at most `MAX_BYTES`, and `MAX_NODES` values, which
bounds the time to read it), UTF-8, nested at most `MAX_DEPTH` collections deep, without
anchors or aliases (an alias bomb of 493 bytes expands to gigabytes), and its mapping keys
are strings, each once per mapping.
Scalars are read as in YAML 1.1 (PyYAML's safe schema) and, as ROS reads them, the
YAML 1.2 spellings of floats too (``1.0e6``, ``1e3``, ``1E-3``, ``.5``); a timestamp
stays a string, and tags outside plain data (``!!set``, ``!!binary``, ``!!omap``,
``!!pairs``, application tags) are refused. Every problem is raised as the error
class the caller gives (`ParamError` for parameters files, `ModelError` for model
files), on one line naming the file and, where known, the line.
"""

from pathlib import Path
import re

import yaml
from yaml.composer import Composer
from yaml.constructor import ConstructorError, SafeConstructor
from yaml.events import AliasEvent, MappingStartEvent, SequenceStartEvent
from yaml.nodes import MappingNode, ScalarNode
from yaml.resolver import Resolver

from kc_ros.core.errors import KcError

MAX_BYTES = 1 << 20   # 1 MiB: the largest shipped file is 9 kB
MAX_DEPTH = 32        # nested collections; a parameters file needs 4
# Values (scalars and collections): reading one costs 10-90 us, so this bounds the time to
# about 0.2 s (libyaml) or 2 s (PyYAML alone); the largest shipped file (config/chain40.yaml)
# has 1161.
MAX_NODES = 20_000
_MAX_INT_DIGITS = 100


class _Refused(yaml.MarkedYAMLError):
    """Valid YAML that the reader does not accept (an alias, too deep, a key that is no string)."""


class _Bounds:
    """The bounds of this module (module docstring), over PyYAML's composer and constructor."""

    def __init__(self):
        self._depth = self._nodes = 0

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, AliasEvent) or event.anchor is not None:
            sign = '*' if isinstance(event, AliasEvent) else '&'
            raise _Refused(None, None, f'anchors and aliases are not supported '
                           f'({sign}{event.anchor}); write the value out', event.start_mark)
        self._nodes += 1
        if self._nodes > MAX_NODES:
            raise _Refused(None, None, f'more than {MAX_NODES} values', event.start_mark)
        if not isinstance(event, (MappingStartEvent, SequenceStartEvent)):
            return super().compose_node(parent, index)
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise _Refused(None, None, f'nested deeper than {MAX_DEPTH} levels',
                               event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        if not isinstance(node, MappingNode):   # !!map on a scalar
            raise ConstructorError(None, None, f'expected a mapping, found a {node.id}',
                                   node.start_mark)
        self.flatten_mapping(node)   # '<<' merge keys of inline mappings
        mapping = {}
        for key_node, value_node in node.value:
            key = self.construct_object(key_node, deep=deep)
            if not isinstance(key, str):
                raise _Refused(None, None, f'mapping key {short_repr(key)} '
                               f'({type(key).__name__}) is not a string; quote it',
                               key_node.start_mark)
            if key in mapping:
                raise _Refused(None, None, f'duplicate key {short_repr(key)}', key_node.start_mark)
            mapping[key] = self.construct_object(value_node, deep=deep)
        return mapping

    def construct_object(self, node, deep=False):
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, LookupError, TypeError, ArithmeticError) as exc:
            # an explicit tag on a scalar it does not fit: !!bool x, !!float x
            raise _Refused(None, None, f'cannot read {short_repr(node.value)} as '
                           f'{node.tag.rsplit(":", 1)[-1]} ({type(exc).__name__})',
                           node.start_mark) from exc

    def construct_yaml_int(self, node):
        # Python refuses to convert integers of more than 4300 digits (ValueError)
        if isinstance(node, ScalarNode) and len(node.value) > _MAX_INT_DIGITS:
            raise _Refused(None, None, f'integer of {len(node.value)} characters '
                           f'(at most {_MAX_INT_DIGITS})', node.start_mark)
        return SafeConstructor.construct_yaml_int(self, node)


_Bounds.yaml_constructors = {
    tag: constructor for tag, constructor in SafeConstructor.yaml_constructors.items()
    if tag is None or tag.rsplit(':', 1)[-1] in ('null', 'bool', 'float', 'str', 'seq', 'map')}
_Bounds.yaml_constructors.update({'tag:yaml.org,2002:int': _Bounds.construct_yaml_int,
                                  'tag:yaml.org,2002:timestamp':
                                  SafeConstructor.construct_yaml_str})
_Bounds.yaml_implicit_resolvers = {
    first: list(resolvers) for first, resolvers in Resolver.yaml_implicit_resolvers.items()}
# Exponents without a sign or without a point (1.0e6, 1e3), as YAML 1.2 and ROS read them.
_FLOAT = re.compile(r'''^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$''', re.X)
for _first in '-+0123456789.':
    _Bounds.yaml_implicit_resolvers.setdefault(_first, []).append(
        ('tag:yaml.org,2002:float', _FLOAT))


class _PyLoader(_Bounds, Composer, yaml.reader.Reader, yaml.scanner.Scanner,
                yaml.parser.Parser, SafeConstructor, Resolver):
    """The bounded loader on PyYAML's own scanner and parser."""

    def __init__(self, stream):
        yaml.reader.Reader.__init__(self, stream)
        yaml.scanner.Scanner.__init__(self)
        yaml.parser.Parser.__init__(self)
        Composer.__init__(self)
        SafeConstructor.__init__(self)
        Resolver.__init__(self)
        _Bounds.__init__(self)


try:   # libyaml's scanner and parser, 4 times faster than PyYAML's (the same events)
    from yaml._yaml import CParser

    class _CLoader(_Bounds, Composer, CParser, SafeConstructor, Resolver):
        """The bounded loader on libyaml's scanner and parser."""

        def __init__(self, stream):
            CParser.__init__(self, stream)
            Composer.__init__(self)
            SafeConstructor.__init__(self)
            Resolver.__init__(self)
            _Bounds.__init__(self)

    _Loader = _CLoader
except ImportError:   # PyYAML built without libyaml
    _Loader = _PyLoader


def short_repr(value, limit=120):
    """``repr`` of a value for a message, cut to `limit` characters (a value can be huge)."""
    try:
        text = repr(value)
    except Exception:   # a value given in code whose repr fails must not hide the message
        text = f'<{type(value).__name__}>'
    return text if len(text) <= limit else f'{text[:limit - 3]}...'


def load_yaml_file(path, error=KcError, what='YAML file'):
    """
    Read one YAML file within the bounds of this module.

    Parameters
    ----------
    path : str or Path
    error : type, optional
        The `KcError` subclass raised (`ParamError`, `ModelError`).
    what : str, optional
        What the file is, for the messages (``'parameters file'``, ``'model file'``).

    Returns
    -------
    object
        The document: a dict, list, str, int, float, bool or None (None for an empty file).

    Raises
    ------
    KcError
        Of class `error`: ``'{path}: cannot read {what} (...)'``, ``'{path}: {what} is too
        large ...'``, ``'{path}: not UTF-8 text ...'``, ``'{path}: not valid YAML: line L,
        column C: ...'`` or ``'{path}: line L, column C: ...'`` (a bound).

    """
    path = Path(path)
    try:
        if path.is_dir():
            raise IsADirectoryError(21, 'is a directory')
        with open(path, 'rb') as f:   # a pipe (--params <(...)) is fine; /dev/zero is bounded
            raw = f.read(MAX_BYTES + 1)
    except (OSError, ValueError) as exc:   # ValueError: a NUL in the name
        raise error(f'{path}: cannot read {what} ({getattr(exc, "strerror", None) or exc})') \
            from None
    if len(raw) > MAX_BYTES:
        try:
            size = path.stat().st_size
        except OSError:
            size = 0
        size = f'{size} bytes' if size > MAX_BYTES else f'more than {MAX_BYTES} bytes'
        raise error(f'{path}: {what} is too large ({size}; at most {MAX_BYTES} bytes)')
    try:
        text = raw.decode('utf-8')
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b'\n') + 1
        raise error(f'{path}: not UTF-8 text (line {line}: byte 0x{raw[exc.start]:02x} at '
                    f'offset {exc.start}); save the file as UTF-8') from None
    return load_yaml_text(text, str(path), error)


def load_yaml_text(text, name, error=KcError, loader_class=None):
    """
    Read YAML text within the bounds of this module (but `MAX_BYTES`, which is the caller's).

    Parameters
    ----------
    text : str
    name : str
        What the text is (a file name, ``"parameter override 'x:=1'"``), first in messages.
    error : type, optional
        The `KcError` subclass raised.
    loader_class : type, optional
        The loader (libyaml's parser if PyYAML has it, else PyYAML's; the tests run both).

    Returns
    -------
    object

    """
    loader_class = loader_class or _Loader
    loader = None
    try:
        loader = loader_class(text)
        return loader.get_single_data()
    except yaml.MarkedYAMLError as exc:
        raise error(f'{name}: {_describe(exc)}') from None
    except yaml.reader.ReaderError as exc:   # a character YAML does not allow
        line = text[:exc.position].count('\n') + 1
        raise error(f'{name}: not valid YAML: line {line}: unacceptable character '
                    f'#x{exc.character:04x} ({exc.reason})') from None
    except yaml.YAMLError as exc:
        raise error(f'{name}: not valid YAML ({" ".join(str(exc).split())})') from None
    except Exception as exc:   # a case of PyYAML's none of the above foresees: still bad input
        raise error(f'{name}: not valid YAML ({type(exc).__name__}: {exc})') from exc
    finally:
        if loader is not None and hasattr(loader, 'dispose'):
            loader.dispose()


def _describe(exc):
    """A marked YAML error on one line: ``not valid YAML: line 3, column 7: problem``."""
    mark = exc.problem_mark or exc.context_mark
    where = f'line {mark.line + 1}, column {mark.column + 1}: ' if mark is not None else ''
    problem = '; '.join(' '.join(str(part).split()) for part in (exc.context, exc.problem)
                        if part)
    return f'{where}{problem}' if isinstance(exc, _Refused) else \
        f'not valid YAML: {where}{problem}'
