"""QoS profiles <-> rosbag2 ``offered_qos_profiles`` YAML (rosbag2_storage/qos.cpp, metadata version 9)."""
from __future__ import annotations

from typing import Any, Dict, List

from .common import BagError, _one_line

# ---------------------------------------------------------------------------------------------
# QoS profiles (rosbag2_storage/src/rosbag2_storage/qos.cpp, metadata version 9)
# ---------------------------------------------------------------------------------------------

# rmw enum values (rmw/types.h) -> rmw_qos_*_policy_to_str names; UNKNOWN -> "unknown".
_HISTORY = {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'}
_RELIABILITY = {0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown',
                4: 'best_available'}
_DURABILITY = {0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown',
               4: 'best_available'}
_LIVELINESS = {0: 'system_default', 1: 'automatic', 3: 'manual_by_topic', 4: 'unknown',
               5: 'best_available'}
_POLICIES = {'history': _HISTORY, 'reliability': _RELIABILITY, 'durability': _DURABILITY,
             'liveliness': _LIVELINESS}
_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')
# rmw_qos_profile_default
_QOS_DEFAULT = {
    'history': 'keep_last', 'depth': 10, 'reliability': 'reliable', 'durability': 'volatile',
    'deadline': {'sec': 0, 'nsec': 0}, 'lifespan': {'sec': 0, 'nsec': 0},
    'liveliness': 'system_default', 'liveliness_lease_duration': {'sec': 0, 'nsec': 0},
    'avoid_ros_namespace_conventions': False,
}
_QOS_KEYS = tuple(_QOS_DEFAULT)


def _policy_name(kind: str, value: Any) -> str:
    table = _POLICIES[kind]
    if isinstance(value, str):
        v = value.strip().lower()
        if v in table.values():
            return v
        raise BagError(f'invalid QoS {kind} {value!r} (one of {sorted(set(table.values()))})')
    try:
        number = int(value.value if hasattr(value, 'value') else value)
    except (TypeError, ValueError):
        raise BagError(f'invalid QoS {kind} {value!r}') from None
    return table.get(number, 'unknown')


def _duration(kind: str, value: Any) -> Dict[str, int]:
    if value is None:
        return {'sec': 0, 'nsec': 0}
    if isinstance(value, dict):
        return {'sec': int(value.get('sec', 0)), 'nsec': int(value.get('nsec', 0))}
    if isinstance(value, (tuple, list)) and len(value) == 2:
        return {'sec': int(value[0]), 'nsec': int(value[1])}
    ns = getattr(value, 'nanoseconds', value)  # rclpy.duration.Duration
    if isinstance(ns, bool) or not isinstance(ns, int):
        raise BagError(f'invalid QoS {kind} {value!r} (int nanoseconds, {{sec, nsec}} or '
                       f'Duration)')
    # rmw_time_t from nanoseconds; 2**63-1 ns gives RMW_DURATION_INFINITE {9223372036, 854775807}
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def qos_profile_to_dict(profile: Any) -> Dict[str, Any]:
    """Normalize one QoS profile to the field layout rosbag2 (Jazzy) serializes.

    Parameters
    ----------
    profile : dict, int or QoSProfile-like
        A dict with any of the keys ``history, depth, reliability, durability, deadline,
        lifespan, liveliness, liveliness_lease_duration, avoid_ros_namespace_conventions``
        (policies as rmw enum ints, IntEnums or names such as ``'reliable'``; durations as
        int nanoseconds, ``{'sec', 'nsec'}`` or objects with ``.nanoseconds``); an ``int``
        meaning ``keep_last(depth)`` of the rmw default profile; or any object with those
        attributes, e.g. an ``rclpy.qos.QoSProfile`` (read by attribute: no rclpy import).
        Missing fields take the values of ``rmw_qos_profile_default``.

    Returns
    -------
    dict
        Ordered as ``YAML::convert<Rosbag2QoS>::encode``: policies as lowercase names,
        durations as ``{'sec': int, 'nsec': int}``.
    """
    if isinstance(profile, bool):
        raise BagError(f'invalid QoS profile {profile!r}')
    if isinstance(profile, int):
        src: Dict[str, Any] = {'depth': profile}
    elif isinstance(profile, dict):
        unknown = set(profile) - set(_QOS_KEYS)
        if unknown:
            raise BagError(f'unknown QoS field(s) {sorted(unknown)}')
        src = profile
    else:
        src = {k: getattr(profile, k) for k in _QOS_KEYS if hasattr(profile, k)}
        if not src:
            raise BagError(f'invalid QoS profile {profile!r}')
    out: Dict[str, Any] = {}
    for key in _QOS_KEYS:
        value = src.get(key, _QOS_DEFAULT[key])
        if key in _POLICIES:
            out[key] = _policy_name(key, value)
        elif key in _DURATIONS:
            out[key] = _duration(key, value)
        elif key == 'depth':
            out[key] = int(value)
        else:
            out[key] = bool(value)
    return out


def _as_profile_list(profiles: Any) -> List[Dict[str, Any]]:
    if profiles is None:
        return []
    if isinstance(profiles, (list, tuple)):
        return [qos_profile_to_dict(p) for p in profiles]
    return [qos_profile_to_dict(profiles)]


def qos_profiles_yaml(profiles: Any) -> str:
    """rosbag2's ``offered_qos_profiles`` string for MCAP channel metadata.

    The text is what ``rosbag2_storage::serialize_rclcpp_qos_vector`` produces in Jazzy
    (``YAML::Dump`` of a block sequence, version-9 enum names, no trailing newline), e.g.::

        - history: keep_last
          depth: 10
          reliability: reliable
          ...
          avoid_ros_namespace_conventions: false

    Parameters
    ----------
    profiles : None, profile or sequence of profiles
        Each as accepted by :func:`qos_profile_to_dict`. ``None`` or ``[]`` gives ``'[]'``.

    Returns
    -------
    str
        The YAML text.
    """
    plist = _as_profile_list(profiles)
    if not plist:
        return '[]'
    lines: List[str] = []
    for p in plist:
        first = True
        for key in _QOS_KEYS:
            lead = '- ' if first else '  '
            first = False
            value = p[key]
            if key in _DURATIONS:
                lines.append(f'{lead}{key}:')
                lines.append(f'    sec: {value["sec"]}')
                lines.append(f'    nsec: {value["nsec"]}')
            elif isinstance(value, bool):
                lines.append(f'{lead}{key}: {"true" if value else "false"}')
            else:
                lines.append(f'{lead}{key}: {value}')
    return '\n'.join(lines)


def parse_qos_profiles(value: Any) -> List[Dict[str, Any]]:
    """Parse ``offered_qos_profiles`` from channel metadata or metadata.yaml.

    Parameters
    ----------
    value : str, list or None
        A YAML string (metadata version <= 8 used enum ints, version 9 names) or an already
        loaded list of dicts.

    Returns
    -------
    list of dict
        Normalized profiles (see :func:`qos_profile_to_dict`); ``[]`` for empty input.
    """
    if value is None or value == '':
        return []
    if isinstance(value, str):
        import yaml
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise BagError(f'invalid offered_qos_profiles YAML: {_one_line(exc)}') from None
    if value is None:
        return []
    if not isinstance(value, list):
        raise BagError('offered_qos_profiles is not a list')
    out = []
    for item in value:
        if not isinstance(item, dict):
            raise BagError('offered_qos_profiles entry is not a mapping')
        out.append(qos_profile_to_dict({k: v for k, v in item.items() if k in _QOS_KEYS}))
    return out


def qos_profile_from_dict(profile: Any):
    """Build an ``rclpy.qos.QoSProfile`` from a profile (imports rclpy lazily).

    Parameters
    ----------
    profile : dict, int or QoSProfile-like
        As accepted by :func:`qos_profile_to_dict`.

    Returns
    -------
    rclpy.qos.QoSProfile
    """
    from rclpy.duration import Duration
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                           ReliabilityPolicy)
    p = qos_profile_to_dict(profile)

    def enum(cls, table, name):
        number = {v: k for k, v in table.items()}.get(name, 0)
        return cls(number)

    def dur(d):
        return Duration(seconds=d['sec'], nanoseconds=d['nsec'])

    return QoSProfile(
        history=enum(HistoryPolicy, _HISTORY, p['history']),
        depth=p['depth'],
        reliability=enum(ReliabilityPolicy, _RELIABILITY, p['reliability']),
        durability=enum(DurabilityPolicy, _DURABILITY, p['durability']),
        deadline=dur(p['deadline']), lifespan=dur(p['lifespan']),
        liveliness=enum(LivelinessPolicy, _LIVELINESS, p['liveliness']),
        liveliness_lease_duration=dur(p['liveliness_lease_duration']),
        avoid_ros_namespace_conventions=p['avoid_ros_namespace_conventions'])
