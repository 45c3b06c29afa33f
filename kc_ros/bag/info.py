"""
``kc_bag info``: what a bag holds, like ``ros2 bag info``.
"""

from kc_ros.bag.common import json_text
from kc_ros.io.bagio import BagReader
from kc_ros.io.layout import NS_PER_S


def info(path):
    """
    Describe a bag: header, duration, and per topic its type, count, rate and QoS.

    Returns
    -------
    dict
        ``BagReader.summary()`` plus ``path``, ``duration_s`` and ``topics``: topic ->
        dict of ``type``, ``count``, ``rate_hz`` (messages per second over the bag's
        duration), ``qos`` (reliability/durability of the first offer).

    """
    reader = BagReader(path)
    out = reader.summary()
    duration = (out['end_ns'] - out['start_ns']) / NS_PER_S
    out.update(path=str(path), duration_s=duration, topics={})
    for topic, t in sorted(reader.topics().items()):
        rate = (t.message_count - 1) / duration if duration > 0 and t.message_count > 1 else None
        qos = t.qos_profiles[0] if t.qos_profiles else {}
        out['topics'][topic] = {'type': t.msg_type, 'count': t.message_count, 'rate_hz': rate,
                                'qos': f"{qos.get('reliability', '?')}/"
                                       f"{qos.get('durability', '?')}" if qos else '-'}
    return out


def format_info(d):
    """Text of `info`, like ``ros2 bag info``."""
    lines = [f"Files:       {d['path']}",
             f"Profile:     {d['profile']} ({d['library']})",
             f"Complete:    {'yes' if d['complete'] else 'NO: ' + str(d['error'])}",
             f"Duration:    {d['duration_s']:.3f} s",
             f"Start:       {d['start_ns'] / 1e9:.9f} s",
             f"End:         {d['end_ns'] / 1e9:.9f} s",
             f"Messages:    {d['message_count']}",
             'Topics:']
    width = max([len(t) for t in d['topics']] + [5])
    type_width = max([len(v['type']) for v in d['topics'].values()] + [4])
    lines.append(f"  {'topic':<{width}}  {'type':<{type_width}}  {'count':>8}  "
                 f"{'rate (Hz)':>9}  qos")
    for topic, v in d['topics'].items():
        rate = '-' if v['rate_hz'] is None else f"{v['rate_hz']:.3f}"
        lines.append(f"  {topic:<{width}}  {v['type']:<{type_width}}  {v['count']:>8}  "
                     f"{rate:>9}  {v['qos']}")
    return '\n'.join(lines)


def run(args):
    """``kc_bag info``."""
    d = info(args.input)
    print(json_text(d) if args.json else format_info(d))
    return 0
