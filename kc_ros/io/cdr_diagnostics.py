"""
CDR of the bag tool's ``diagnostic_msgs/DiagnosticArray``, written straight from the
key-values (no message objects): the bytes of
``kc_ros.io.cdr_message.serialize(kc_ros.ros.conversions.diagnostics_from_stats(...))``
(``test/io/test_bulk.py`` checks them), some fifty times faster.
"""

import struct

import numpy as np

from kc_ros.io.cdr_message import ENCAPSULATION
from kc_ros.io.layout import stamp_parts

LEVELS = {'OK': 0, 'WARN': 1, 'ERROR': 2, 'STALE': 3}   # diagnostic_msgs/DiagnosticStatus


def level_byte(value):
    """Diagnostic level byte from 'OK'/'WARN'/'ERROR'/'STALE', 0-3 or a byte."""
    if isinstance(value, bytes) and len(value) == 1:
        return value
    if isinstance(value, str) and value.upper() in LEVELS:
        return bytes([LEVELS[value.upper()]])
    if isinstance(value, (int, np.integer)) and 0 <= value <= 3:
        return bytes([int(value)])
    raise ValueError(f"diagnostic level must be 'OK', 'WARN', 'ERROR', 'STALE' or 0-3, "
                     f'got {value!r}')


def diagnostics_cdr(stats, stamp_ns, node_name, hardware_id):
    """
    CDR bytes of `diagnostics_from_stats` (same arguments, the stamp as integer ns): one
    status named ``f'{node_name}: kinematic consistency'``, a KeyValue per key of
    ``stats`` but ``level`` and ``message``, each with ``str(value)``.
    """
    out = bytearray()
    sec, nanosec = stamp_parts(stamp_ns)
    out += struct.pack('<iII', sec, nanosec, 1) + b'\x00'   # stamp, frame_id ''
    _align(out)
    out += struct.pack('<I', 1) + level_byte(stats.get('level', 'OK'))
    for text in (f'{node_name}: kinematic consistency', str(stats.get('message', '')),
                 str(hardware_id)):
        _string(out, text)
    pairs = [(str(k), str(v)) for k, v in stats.items() if k not in ('level', 'message')]
    _align(out)
    out += struct.pack('<I', len(pairs))
    for key, value in pairs:
        _string(out, key)
        _string(out, value)
    return ENCAPSULATION + bytes(out)


def _align(out):
    out += bytes(-len(out) % 4)


def _string(out, text):
    data = text.encode('utf-8') + b'\x00'
    out += bytes(-len(out) % 4)
    out += struct.pack('<I', len(data)) + data
