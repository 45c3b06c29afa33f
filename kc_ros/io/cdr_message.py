"""
Any ROS message to CDR bytes with its padding zeroed.

``rclpy.serialization.serialize_message`` leaves the alignment padding of the CDR stream
as it finds it in memory (measured: the bytes after a frame id differ from one process to
the next), so two runs writing the same messages give different files, and a few bytes
of the writer's heap end up in every bag. `serialize` writes the same stream (little
endian CDR, the layout rclpy reads back) from the message's type description
(``SLOT_TYPES``), padding with zeros: the same message gives the same bytes.
"""

import struct

import numpy as np
from rosidl_parser.definition import (AbstractNestedType, AbstractSequence, AbstractString,
                                      AbstractWString, Array, BasicType, NamespacedType)

_BASIC = {'boolean': '?', 'octet': 'B', 'char': 'B', 'uint8': 'B', 'int8': 'b',
          'int16': 'h', 'uint16': 'H', 'int32': 'i', 'uint32': 'I', 'int64': 'q',
          'uint64': 'Q', 'float': 'f', 'double': 'd'}
_DTYPE = {k: np.dtype('<' + v) for k, v in _BASIC.items()}
_PER_ITEM = ('octet', 'char', 'boolean')
ENCAPSULATION = b'\x00\x01\x00\x00'   # CDR, little endian


def serialize(msg):
    """CDR bytes of a ROS message (any type with rosidl Python support), padding zeroed."""
    out = bytearray()
    _message(out, msg)
    return bytes(ENCAPSULATION + out)


def _align(out, size):
    pad = -len(out) % size
    if pad:
        out += bytes(pad)


def _message(out, msg):
    types = type(msg).SLOT_TYPES
    names = type(msg).get_fields_and_field_types()
    if not types:
        out += b'\x00'   # an empty message carries one uint8
        return
    for name, kind in zip(names, types):
        _value(out, kind, getattr(msg, name))


def _value(out, kind, value):
    if isinstance(kind, BasicType):
        fmt = _BASIC[kind.typename]
        _align(out, struct.calcsize(fmt))
        if kind.typename in ('octet', 'char') and isinstance(value, (bytes, str)):
            value = ord(value)
        out += struct.pack('<' + fmt, value)
    elif isinstance(kind, AbstractWString):
        raise TypeError('wstring fields are not supported')
    elif isinstance(kind, AbstractString):
        data = value.encode('utf-8') + b'\x00'
        _align(out, 4)
        out += struct.pack('<I', len(data)) + data
    elif isinstance(kind, NamespacedType):
        _message(out, value)
    elif isinstance(kind, AbstractNestedType):
        if isinstance(kind, AbstractSequence):
            _align(out, 4)
            out += struct.pack('<I', len(value))
        else:
            assert isinstance(kind, Array)
        inner = kind.value_type
        if isinstance(value, (bytes, bytearray, memoryview)):
            out += bytes(value)
        elif isinstance(inner, BasicType) and inner.typename not in _PER_ITEM:
            dtype = _DTYPE[inner.typename]
            _align(out, dtype.itemsize)   # also for an empty sequence, as Fast-CDR does
            out += np.asarray(value, dtype=dtype).tobytes()
        else:
            for item in value:
                _value(out, inner, item)
    else:
        raise TypeError(f'cannot serialize a field of type {kind!r}')
