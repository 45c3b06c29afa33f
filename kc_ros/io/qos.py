"""
QoS of bag topics: the ``offered_qos_profiles`` channel metadata of rosbag2.

`qos_yaml` writes the metadata of one publisher as rosbag2 Jazzy does;
`qos_profiles_from_metadata` reads it back (also the integer policies of older bags), and
`qos_profile_from_metadata` chooses the QoS to replay a topic with, as ``ros2 bag play``.
"""

import copy
import functools

import yaml

# RMW_DURATION_INFINITE: what the graph reports for an unset deadline, lifespan, lease
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}
_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')
# integer policies of bags before metadata version 9 (Humble)
_OLD_ENUMS = {'history': ('system_default', 'keep_last', 'keep_all'),
              'reliability': ('system_default', 'reliable', 'best_effort'),
              'durability': ('system_default', 'transient_local', 'volatile')}


def qos_yaml(qos='reliable', depth=10):
    """
    ``offered_qos_profiles`` YAML of one publisher, in the layout of rosbag2 Jazzy.

    ``qos`` is ``'reliable'`` or ``'best_effort'`` (volatile, keep_last ``depth``),
    or a profile (dict, or an ``rclpy.qos.QoSProfile``) with any of its keys;
    durations as ``{'sec', 'nsec'}`` (or rclpy Durations), unset = infinite.

    """
    if isinstance(qos, str):
        if qos not in ('reliable', 'best_effort'):
            raise ValueError(f"qos must be 'reliable', 'best_effort' or a profile, got {qos!r}")
        qos = {'reliability': qos}
    values = {'history': 'keep_last', 'depth': depth, 'reliability': 'reliable',
              'durability': 'volatile', 'deadline': None, 'lifespan': None,
              'liveliness': 'automatic', 'liveliness_lease_duration': None,
              'avoid_ros_namespace_conventions': False}
    for key in values:
        value = qos.get(key) if isinstance(qos, dict) else getattr(qos, key, None)
        values[key] = values[key] if value is None else value
    lines = []
    for key, value in values.items():
        if key in _DURATIONS:
            ns = getattr(value, 'nanoseconds', None)
            if ns is not None:  # rclpy Duration; 0 means unset
                value = dict(zip(('sec', 'nsec'), divmod(ns, 10**9))) if ns > 0 else None
            value = value or _INFINITE
            lines += [f'{key}:', f"  sec: {int(value['sec'])}", f"  nsec: {int(value['nsec'])}"]
        elif key == 'depth':
            lines.append(f'depth: {int(value)}')
        elif key == 'avoid_ros_namespace_conventions':
            lines.append(f'{key}: {str(bool(value)).lower()}')
        else:  # enum name of rclpy policies, e.g. ReliabilityPolicy.BEST_EFFORT
            lines.append(f"{key}: {str(getattr(value, 'name', value)).lower()}")
    return '- ' + '\n  '.join(lines)


@functools.lru_cache(maxsize=64)
def _parsed(text):
    """The YAML of an ``offered_qos_profiles`` text (libyaml's parser where installed; the
    topics of a bag share a few texts)."""
    return yaml.load(text, Loader=getattr(yaml, 'CSafeLoader', yaml.SafeLoader))


def qos_profiles_from_metadata(metadata):
    """List of profile dicts from channel metadata (dict) or ``offered_qos_profiles`` text."""
    text = metadata.get('offered_qos_profiles', '') if isinstance(metadata, dict) else metadata
    profiles = copy.deepcopy(_parsed(text)) if text else []
    if not isinstance(profiles, list) or not all(isinstance(p, dict) for p in profiles):
        raise ValueError('offered_qos_profiles is not a list of QoS profiles')
    for profile in profiles:
        for key, names in _OLD_ENUMS.items():
            if isinstance(profile.get(key), int):
                profile[key] = names[profile[key]] if profile[key] < 3 else 'unknown'
    return profiles


def qos_profile_from_metadata(metadata):
    """
    The QoS to replay a topic with, as a plain dict for an rclpy ``QoSProfile``.

    As ``ros2 bag play``: the recorded offer if all publishers agree on
    reliability and durability, else reliable and volatile; depth 10 unless the
    offer is keep_last with a positive depth. Keys: ``reliability``
    ('reliable' | 'best_effort'), ``durability`` ('volatile' | 'transient_local'),
    ``history`` ('keep_last' | 'keep_all'), ``depth``.

    """
    profile = {'reliability': 'reliable', 'durability': 'volatile', 'history': 'keep_last',
               'depth': 10}
    offers = qos_profiles_from_metadata(metadata)
    if not offers:
        return profile
    for key, allowed in (('reliability', ('reliable', 'best_effort')),
                         ('durability', ('volatile', 'transient_local'))):
        found = {p.get(key) for p in offers}
        if len(found) == 1 and found <= set(allowed):
            profile[key] = found.pop()
    history, depth = offers[0].get('history'), offers[0].get('depth')
    if history == 'keep_all':
        profile['history'] = 'keep_all'
    elif history == 'keep_last' and isinstance(depth, int) and depth > 0:
        profile['depth'] = depth
    return profile
