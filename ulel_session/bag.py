"""rosbag2 (ROS 2 Jazzy) compatible MCAP bags: write, read, inspect, recover.

A ULEL session is recorded as a rosbag2 bag directory::

    <directory>/
        metadata.yaml          rosbag2 metadata, version 9 (Jazzy)
        session_0.mcap         MCAP, profile ``ros2``
        session_1.mcap         (only when splitting)

Each MCAP file carries what ``rosbag2_storage_mcap`` writes, so ``ros2 bag info``,
``ros2 bag play``, Foxglove, PlotJuggler and ``rosbags`` open it:

* one Schema per message type: name ``pkg/msg/Type``, encoding ``ros2msg``, data the full
  definition text built exactly like rosbag2's ``LocalMessageDefinitionSource`` (see
  :func:`message_definition`);
* one Channel per topic: message encoding ``cdr``, metadata ``offered_qos_profiles`` (the
  YAML that ``rosbag2_storage::serialize_rclcpp_qos_vector`` writes) and ``topic_type_hash``
  (``RIHS01_...``);
* messages as the CDR bytes given to :meth:`BagWriter.write`, never re-encoded;
* a Metadata record named ``rosbag2`` with ``serialized_metadata`` (the bag metadata as
  ``YAML::convert<BagMetadata>::encode`` lays it out) and ``ROS_DISTRO``;
* zstd / lz4 / uncompressed chunks with message indexes, chunk indexes, statistics, summary
  and summary offsets (written by the ``mcap`` package's writer).

This module imports no rclpy: type hashes and definitions are plain file reads under
``<prefix>/share/<pkg>/msg/``. Only :func:`decode`, :func:`message_class` and
:func:`qos_profile_from_dict` import rclpy / message packages, lazily.

Sources followed (ros2/rosbag2, read while writing this module):

* ``rosbag2_cpp/src/rosbag2_cpp/message_definitions/local_message_definition_source.cpp`` and
  ``rosbag2_cpp/test/rosbag2_cpp/test_local_message_definition_source.cpp``: full text
  algorithm;
* ``rosbag2_storage_mcap/src/mcap_storage.cpp``: schema/channel/metadata records;
* ``rosbag2_storage/src/rosbag2_storage/qos.cpp``: QoS YAML keys and enum encoding;
* ``rosbag2_storage/include/rosbag2_storage/yaml.hpp``: metadata layout;
* ``rosbag2_cpp/src/rosbag2_cpp/writers/sequential_writer.cpp``: split rules, per-file and
  bag metadata bookkeeping, file naming ``<name>_<index>.mcap``;
* ``rosbag2_py/src/rosbag2_py/format_bag_metadata.cpp``: ``ros2 bag info`` text.
"""
from __future__ import annotations

import heapq
import json
import os
import re
import shutil
import struct
import sys
import threading
import time
import zlib
from pathlib import Path
from typing import (Any, Dict, Iterable, Iterator, List, NamedTuple, Optional, Sequence, Tuple,
                    Union)

__all__ = [
    'BagError', 'BagTruncatedError', 'BagMessage', 'BagWriter', 'BagReader',
    'schema_text', 'message_definition', 'type_hash', 'split_type_name', 'find_interface_file',
    'qos_profiles_yaml', 'qos_profile_to_dict', 'parse_qos_profiles', 'qos_profile_from_dict',
    'recover', 'reindex', 'format_info', 'decode', 'message_class',
    'ROS_DISTRO', 'METADATA_VERSION', 'DEFAULT_CHUNK_SIZE',
]

ROS_DISTRO = 'jazzy'
"""The ROS distribution written into bags."""
METADATA_VERSION = 9
"""rosbag2 metadata version of Jazzy (QoS enums as strings, QoS list in metadata.yaml)."""
DEFAULT_CHUNK_SIZE = 768 * 1024
"""MCAP chunk size: the default of the MCAP C++ writer used by rosbag2_storage_mcap."""
MAX_RECURSION_DEPTH = 50
"""``ROSBAG2_CPP_LOCAL_MESSAGE_DEFINITION_SOURCE_MAX_RECURSION_DEPTH``."""

MCAP_MAGIC = b'\x89MCAP0\r\n'
_SEPARATOR = '=' * 80
_STORAGE_ID = 'mcap'
_LIBRARY_NAME = 'ulel_session.bag'


class BagError(Exception):
    """A bag or bag file cannot be used; the message names the file and the reason."""


class BagTruncatedError(BagError):
    """An MCAP file ends without summary and footer (e.g. the recorder was killed)."""


class BagMessage(NamedTuple):
    """One recorded message, as read back from a bag.

    Attributes
    ----------
    topic : str
        Topic name.
    type_name : str
        Message type, e.g. ``'sensor_msgs/msg/JointState'``.
    data : bytes
        The CDR bytes exactly as recorded.
    log_time_ns : int
        Receive (log) time in nanoseconds.
    publish_time_ns : int
        Publish (send) time in nanoseconds.
    """

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


# ---------------------------------------------------------------------------------------------
# Interface files: lookup, full definition text, type hash
# ---------------------------------------------------------------------------------------------

_ROS_NAME = r'[a-zA-Z][a-zA-Z0-9_]*'
_TYPE_NO_NAMESPACE = re.compile(rf'({_ROS_NAME})/({_ROS_NAME})')
_TYPE_WITH_NAMESPACE = re.compile(rf'({_ROS_NAME})/({_ROS_NAME})/({_ROS_NAME})')
# rosbag2's regexes, with ``\s`` spelled out as the C-locale ``isspace`` set that std::regex
# uses for ``char`` (Python's ``\s`` would also match Unicode spaces).
_WS = '[ \\t\\n\\v\\f\\r]'
_MSG_FIELD_TYPE_REGEX = re.compile(
    rf'(?:^|\n){_WS}*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?{_WS}+')
_IDL_FIELD_TYPE_REGEX = re.compile(
    rf'(?:^|\n)#include{_WS}+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8',
    'int16', 'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string'})


class _DefinitionNotFound(Exception):
    pass


class _TypenameNotUnderstood(Exception):
    pass


def split_type_name(type_name: str) -> Tuple[str, str, str]:
    """Split a ROS interface type name into package, namespace and name.

    Parameters
    ----------
    type_name : str
        ``'pkg/msg/Type'`` or ``'pkg/Type'`` (namespace ``msg`` implied), as accepted by
        rosbag2's ``LocalMessageDefinitionSource::load_message_spec``.

    Returns
    -------
    tuple of str
        ``(package, namespace, name)``.

    Raises
    ------
    BagError
        If the name has neither form.
    """
    m = _TYPE_NO_NAMESPACE.fullmatch(type_name)
    if m:
        return m.group(1), 'msg', m.group(2)
    m = _TYPE_WITH_NAMESPACE.fullmatch(type_name)
    if m:
        return m.group(1), m.group(2), m.group(3)
    raise BagError(f'invalid message type name {type_name!r} (expected pkg/msg/Type)')


def _prefixes() -> List[str]:
    """Install prefixes searched for ``share/<pkg>``: sys.prefix, then AMENT_PREFIX_PATH."""
    out: List[str] = []
    candidates = [sys.prefix] + os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
    for p in candidates:
        if p and p not in out:
            out.append(p)
    return out


def find_interface_file(type_name: str, extension: str = '.msg') -> Optional[Path]:
    """Locate an interface file such as ``share/sensor_msgs/msg/JointState.msg``.

    Parameters
    ----------
    type_name : str
        ``'pkg/msg/Type'`` or ``'pkg/Type'``.
    extension : str
        ``'.msg'``, ``'.idl'`` or ``'.json'`` (type description with RIHS01 hashes).

    Returns
    -------
    pathlib.Path or None
        The first existing file under ``sys.prefix/share`` then each ``AMENT_PREFIX_PATH``
        entry's ``share`` (the PyPI wheels install messages into the venv and set no
        AMENT_PREFIX_PATH; a colcon install sets it).
    """
    pkg, ns, name = split_type_name(type_name)
    for prefix in _prefixes():
        f = Path(prefix, 'share', pkg, ns, name + extension)
        if f.is_file():
            return f
    return None


def _load_spec(type_id: str, fmt: str, cache: Dict[Tuple[str, str], Tuple[str, List[str]]]):
    """Text and sorted dependencies of one definition (``load_message_spec``)."""
    key = (type_id, fmt)
    if key in cache:
        return cache[key]
    m = _TYPE_NO_NAMESPACE.fullmatch(type_id) or _TYPE_WITH_NAMESPACE.fullmatch(type_id)
    if m is None:
        raise _TypenameNotUnderstood(type_id)
    package = m.group(1)
    f = find_interface_file(type_id, '.' + fmt)
    if f is None:
        raise _DefinitionNotFound(type_id)
    # Byte-exact: read binary, no newline translation, no comment stripping (rosbag2 reads
    # the whole file with an istreambuf_iterator and stores it verbatim).
    text = f.read_bytes().decode('utf-8', errors='surrogateescape')
    deps = set()
    if fmt == 'msg':
        for match in _MSG_FIELD_TYPE_REGEX.finditer(text):
            t = match.group(1)
            if t in _PRIMITIVE_TYPES:
                continue
            deps.add(t if '/' in t else f'{package}/{t}')
    else:
        for match in _IDL_FIELD_TYPE_REGEX.finditer(text):
            deps.add(match.group(1))
    # std::set<std::string>: byte-wise lexicographic order (ASCII names: same as sorted()).
    spec = (text, sorted(deps))
    cache[key] = spec
    return spec


def _delimiter(type_id: str, fmt: str) -> str:
    return f"{_SEPARATOR}\n{'MSG' if fmt == 'msg' else 'IDL'}: {type_id}\n"


def message_definition(type_name: str) -> Tuple[str, str]:
    """Full message definition of a type, exactly as rosbag2 (Jazzy) stores it in a schema.

    This follows ``LocalMessageDefinitionSource::get_full_text`` in
    ``rosbag2_cpp/src/rosbag2_cpp/message_definitions/local_message_definition_source.cpp``
    (checked against its test ``test_local_message_definition_source.cpp``):

    * the root ``.msg`` file text, verbatim (comments and trailing newline kept);
    * dependencies are the field types found by ``MSG_FIELD_TYPE_REGEX``
      ``(?:^|\\n)\\s*([a-zA-Z0-9_/]+)(?:\\[[^\\]]*\\])?\\s+``, primitives dropped, names without
      ``/`` prefixed with the current package; they are kept in a ``std::set`` (sorted);
    * depth-first: for each dependency not seen before anywhere in this text, append ``"\\n"``,
      a line of 80 ``=``, a line ``MSG: <name as written in the .msg, e.g. std_msgs/Header>``,
      then that dependency's text with its own dependencies appended recursively;
    * no ``.msg`` anywhere in the tree: fall back to ``.idl`` (encoding ``ros2idl``, the root
      also preceded by a delimiter, ``IDL:`` lines); nothing found or a name not understood:
      encoding ``unknown`` and empty text (what rosbag2 writes then).

    Parameters
    ----------
    type_name : str
        e.g. ``'sensor_msgs/msg/JointState'``.

    Returns
    -------
    tuple of str
        ``(encoding, text)`` with encoding ``'ros2msg'``, ``'ros2idl'`` or ``'unknown'``.
    """
    cache: Dict[Tuple[str, str], Tuple[str, List[str]]] = {}
    seen = set()  # shared across the MSG attempt and the IDL fallback, keyed with the format

    def append_recursive(type_id: str, fmt: str, depth: int) -> str:
        if depth <= 0:
            raise BagError(f'reached max recursion depth resolving definition of {type_name}')
        text, deps = _load_spec(type_id, fmt, cache)
        parts = [text]
        for dep in deps:
            if (dep, fmt) not in seen:
                seen.add((dep, fmt))
                parts.append('\n')
                parts.append(_delimiter(dep, fmt))
                parts.append(append_recursive(dep, fmt, depth - 1))
        return ''.join(parts)

    try:
        try:
            return 'ros2msg', append_recursive(type_name, 'msg', MAX_RECURSION_DEPTH)
        except _DefinitionNotFound:
            return 'ros2idl', (_delimiter(type_name, 'idl')
                               + append_recursive(type_name, 'idl', MAX_RECURSION_DEPTH))
    except (_DefinitionNotFound, _TypenameNotUnderstood):
        return 'unknown', ''


def schema_text(type_name: str) -> str:
    """Full ``ros2msg`` definition text of a type (the MCAP schema data rosbag2 writes).

    Parameters
    ----------
    type_name : str
        e.g. ``'sensor_msgs/msg/JointState'``.

    Returns
    -------
    str
        See :func:`message_definition` for the exact layout.

    Raises
    ------
    BagError
        If no ``.msg`` (or ``.idl``) definition of the type or of a dependency is installed.
    """
    encoding, text = message_definition(type_name)
    if encoding == 'unknown':
        raise BagError(f'no message definition found for {type_name!r} under '
                       f'{", ".join(str(Path(p, "share")) for p in _prefixes())}')
    return text


def type_hash(type_name: str) -> str:
    """RIHS01 type hash of a type, read from its installed ``.json`` type description.

    Parameters
    ----------
    type_name : str
        e.g. ``'sensor_msgs/msg/JointState'``.

    Returns
    -------
    str
        ``'RIHS01_<64 hex digits>'``.

    Raises
    ------
    BagError
        If the description file or the entry for the type is missing.
    """
    pkg, ns, name = split_type_name(type_name)
    full = f'{pkg}/{ns}/{name}'
    f = find_interface_file(full, '.json')
    if f is None:
        raise BagError(f'no type description (.json) found for {type_name!r}')
    try:
        doc = json.loads(f.read_text(encoding='utf-8'))
    except (OSError, ValueError) as exc:
        raise BagError(f'{f}: unreadable type description: {exc}') from None
    for entry in doc.get('type_hashes', []):
        if entry.get('type_name') == full:
            return str(entry['hash_string'])
    raise BagError(f'{f}: no type hash for {full}')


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


# ---------------------------------------------------------------------------------------------
# metadata.yaml
# ---------------------------------------------------------------------------------------------

def _yaml_dump(doc: Any) -> str:
    """Block-style YAML close to yaml-cpp's output (indented sequences, ``~`` for null)."""
    import yaml

    class _Dumper(yaml.SafeDumper):
        def increase_indent(self, flow=False, indentless=False):
            return super().increase_indent(flow, False)

    _Dumper.add_representer(
        type(None), lambda dumper, _: dumper.represent_scalar('tag:yaml.org,2002:null', '~'))
    return yaml.dump(doc, Dumper=_Dumper, default_flow_style=False, sort_keys=False,
                     allow_unicode=True, width=1 << 16)


def _bag_metadata(files: List[Dict[str, Any]], topics: List[Dict[str, Any]],
                  ros_distro: str, custom_data: Optional[Dict[str, str]]) -> Dict[str, Any]:
    """The ``BagMetadata`` mapping (``YAML::convert<rosbag2_storage::BagMetadata>::encode``).

    ``files`` items: ``path, start, end, count``; ``topics`` items: ``name, type,
    serialization_format, offered_qos_profiles (list), type_description_hash, count``.
    """
    nonempty = [f for f in files if f['count']]
    start = min((f['start'] for f in nonempty), default=0)
    end = max((f['end'] for f in nonempty), default=0)
    return {
        'version': METADATA_VERSION,
        'storage_identifier': _STORAGE_ID,
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f['count'] for f in files),
        'topics_with_message_count': [
            {'topic_metadata': {
                'name': t['name'],
                'type': t['type'],
                'serialization_format': t['serialization_format'],
                'offered_qos_profiles': list(t['offered_qos_profiles']),
                'type_description_hash': t['type_description_hash'],
            }, 'message_count': t['count']}
            for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f['path'] for f in files],
        'files': [{
            'path': f['path'],
            'starting_time': {'nanoseconds_since_epoch': f['start'] if f['count'] else 0},
            'duration': {'nanoseconds': (f['end'] - f['start']) if f['count'] else 0},
            'message_count': f['count'],
        } for f in files],
        'custom_data': dict(custom_data) if custom_data else None,
        'ros_distro': ros_distro,
    }


def _write_metadata_yaml(directory: Path, meta: Dict[str, Any]) -> Path:
    target = directory / 'metadata.yaml'
    tmp = directory / 'metadata.yaml.tmp'
    tmp.write_text(_yaml_dump({'rosbag2_bagfile_information': meta}), encoding='utf-8')
    os.replace(tmp, target)
    return target


def _one_line(exc: BaseException) -> str:
    """An exception as one line (YAML errors span several)."""
    problem = getattr(exc, 'problem', None)
    mark = getattr(exc, 'problem_mark', None)
    if problem and mark is not None:
        return f'{problem} at line {mark.line + 1}, column {mark.column + 1}'
    return ' '.join(str(exc).split())


def _read_metadata_yaml(path: Path) -> Dict[str, Any]:
    import yaml
    try:
        doc = yaml.safe_load(path.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise BagError(f'{path}: unreadable metadata.yaml: {_one_line(exc)}') from None
    info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagError(f'{path}: not a rosbag2 metadata.yaml (no rosbag2_bagfile_information)')
    return info


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------

class _FileSink:
    """Unbuffered binary sink for the mcap writer that counts bytes.

    The mcap writer hands over whole chunks, so writing straight to the OS loses nothing in
    speed, and a killed process leaves every finished chunk on disk for :func:`recover`.
    (Not a RawIOBase on purpose: the mcap writer would wrap that in a BufferedWriter.)
    """

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.size = 0

    def write(self, data) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self.size += total
        return total

    def tell(self) -> int:
        return self.size

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class _Topic:
    __slots__ = ('name', 'type', 'serialization_format', 'qos_yaml', 'qos_list', 'hash',
                 'schema_encoding', 'schema_data', 'channel_id', 'count', 'sequence')

    def as_dict(self) -> Dict[str, Any]:
        return {'name': self.name, 'type': self.type,
                'serialization_format': self.serialization_format,
                'offered_qos_profiles': self.qos_list, 'type_description_hash': self.hash,
                'count': self.count}


class BagWriter:
    """Streaming writer of a rosbag2 (Jazzy) MCAP bag directory.

    Memory stays bounded: messages go into the current chunk and out to disk when the
    chunk is full; only per-topic and per-file counters and one chunk index per chunk are
    kept.

    Parameters
    ----------
    directory : str or os.PathLike
        Bag directory; created if missing. It must not already hold a bag (``*.mcap`` or
        ``metadata.yaml``), like ``ros2 bag record``.
    name : str
        File stem: files are ``<name>_0.mcap``, ``<name>_1.mcap``, ...
    compression : {'zstd', 'lz4', 'none'}
        MCAP chunk compression.
    chunk_size : int
        Uncompressed chunk size in bytes before a chunk is written out.
    split_duration_s : float, optional
        Start a new file when a message is more than this many seconds (log time) after
        the first message of the current file (rosbag2 ``max_bagfile_duration``).
    split_size_bytes : int, optional
        Start a new file when the current file has reached this size on disk (rosbag2
        ``max_bagfile_size``; the size grows chunk by chunk).
    custom_data : dict of str, optional
        ``custom_data`` of the metadata.
    ros_distro : str
        ``ros_distro`` of the metadata and ``ROS_DISTRO`` of the MCAP metadata record.

    Examples
    --------
    >>> with BagWriter('/tmp/run1') as bag:                              # doctest: +SKIP
    ...     bag.add_topic('/joint_states', 'sensor_msgs/msg/JointState', qos=qos)
    ...     bag.write('/joint_states', serialize_message(msg), t_ns, t_ns)
    """

    def __init__(self, directory, name: str = 'session', compression: str = 'zstd',
                 chunk_size: int = DEFAULT_CHUNK_SIZE, split_duration_s: Optional[float] = None,
                 split_size_bytes: Optional[int] = None, *,
                 custom_data: Optional[Dict[str, str]] = None, ros_distro: str = ROS_DISTRO):
        from mcap.writer import CompressionType
        comp = (compression or 'none').lower()
        table = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                 'none': CompressionType.NONE}
        if comp not in table:
            raise BagError(f"invalid compression {compression!r} (use 'zstd', 'lz4' or 'none')")
        if not re.fullmatch(r'[A-Za-z0-9_.\-]+', name or ''):
            raise BagError(f'invalid bag file name {name!r}')
        if chunk_size <= 0:
            raise BagError('chunk_size must be positive')
        if split_duration_s is not None and split_duration_s <= 0:
            raise BagError('split_duration_s must be positive')
        if split_size_bytes is not None and split_size_bytes < 1024:
            # rosbag2_storage_mcap get_minimum_split_file_size()
            raise BagError('split_size_bytes must be at least 1024')
        self.directory = Path(directory)
        if self.directory.exists() and not self.directory.is_dir():
            raise BagError(f'{self.directory}: exists and is not a directory')
        self.directory.mkdir(parents=True, exist_ok=True)
        if (self.directory / 'metadata.yaml').exists() or any(self.directory.glob('*.mcap')):
            raise BagError(f'{self.directory}: already holds a bag; refusing to overwrite')
        self.name = name
        self.compression = comp
        self._compression_type = table[comp]
        self.chunk_size = int(chunk_size)
        self._split_ns = None if split_duration_s is None else int(split_duration_s * 1e9)
        self._split_size = split_size_bytes
        self._custom = dict(custom_data) if custom_data else None
        self._distro = ros_distro
        self._library = f'{_LIBRARY_NAME}; mcap-python {_mcap_version()}'
        self._lock = threading.Lock()
        self._topics: Dict[str, _Topic] = {}
        self._by_id: List[_Topic] = []
        self._files: List[Dict[str, Any]] = []
        self._schema_ids: Dict[str, int] = {}
        self._closed = False
        self._writer = None
        self._sink: Optional[_FileSink] = None
        self._open_file()

    # -- file handling --------------------------------------------------------------------
    def _open_file(self) -> None:
        from mcap.writer import Writer
        index = len(self._files)
        rel = f'{self.name}_{index}.mcap'
        self._sink = _FileSink(self.directory / rel)
        self._writer = Writer(self._sink, chunk_size=self.chunk_size,
                              compression=self._compression_type)
        self._writer.start(profile='ros2', library=self._library)
        self._files.append({'path': rel, 'start': 0, 'end': 0, 'count': 0})
        self._cur = self._files[-1]
        self._schema_ids = {}
        # rosbag2 re-registers every topic in a new split file, in the same order, so the
        # channel ids (handles) stay valid across files.
        for t in self._by_id:
            self._register(t)

    def _register(self, t: _Topic) -> None:
        sid = self._schema_ids.get(t.type)
        if sid is None:
            sid = self._writer.register_schema(t.type, t.schema_encoding, t.schema_data)
            self._schema_ids[t.type] = sid
        cid = self._writer.register_channel(
            t.name, t.serialization_format, sid,
            {'offered_qos_profiles': t.qos_yaml, 'topic_type_hash': t.hash})
        t.channel_id = cid

    def _metadata(self) -> Dict[str, Any]:
        return _bag_metadata(self._files, [t.as_dict() for t in self._by_id], self._distro,
                             self._custom)

    def _finish_file(self) -> None:
        # rosbag2_storage_mcap update_metadata(): a Metadata record named "rosbag2" holding
        # the serialized BagMetadata (cumulative for the bag so far, like SequentialWriter).
        self._writer.add_metadata('rosbag2', {
            'serialized_metadata': _yaml_dump(self._metadata()),
            'ROS_DISTRO': self._distro,
        })
        self._writer.finish()
        self._sink.close()

    def _split(self) -> None:
        self._finish_file()
        self._open_file()

    # -- public API ------------------------------------------------------------------------
    def add_topic(self, topic: str, type_name: str, qos: Any = None, *,
                  serialization_format: str = 'cdr', type_description_hash: Optional[str] = None,
                  definition: Optional[Tuple[str, str]] = None) -> int:
        """Declare a topic (one MCAP channel, and a schema for a new type).

        Parameters
        ----------
        topic : str
            Topic name, e.g. ``'/joint_states'``.
        type_name : str
            ``'pkg/msg/Type'``.
        qos : profile, sequence of profiles, str or None
            The publishers' offered QoS profiles (see :func:`qos_profile_to_dict`), or an
            already serialized ``offered_qos_profiles`` YAML string (kept as is).
        serialization_format : str
            Channel message encoding; ``'cdr'`` for rclpy-serialized messages.
        type_description_hash : str, optional
            ``RIHS01_...``; by default read with :func:`type_hash` (empty if unknown).
        definition : tuple of str, optional
            ``(encoding, text)`` schema override; by default :func:`message_definition`.

        Returns
        -------
        int
            Channel id, usable instead of the topic name in :meth:`write`.

        Raises
        ------
        BagError
            If the topic exists with another type, or the writer is closed.
        """
        with self._lock:
            if self._closed:
                raise BagError(f'{self.directory}: bag writer is closed')
            existing = self._topics.get(topic)
            if existing is not None:
                if existing.type != type_name:
                    raise BagError(f'topic {topic!r} already added with type {existing.type}')
                return existing.channel_id
            if not isinstance(topic, str) or not topic:
                raise BagError(f'invalid topic name {topic!r}')
            split_type_name(type_name)
            t = _Topic()
            t.name = topic
            t.type = type_name
            t.serialization_format = serialization_format
            if isinstance(qos, str):
                t.qos_yaml = qos
                t.qos_list = parse_qos_profiles(qos)
            else:
                t.qos_list = _as_profile_list(qos)
                t.qos_yaml = qos_profiles_yaml(t.qos_list)
            if type_description_hash is None:
                try:
                    type_description_hash = type_hash(type_name)
                except BagError:
                    type_description_hash = ''
            t.hash = type_description_hash
            encoding, text = definition if definition is not None else message_definition(
                type_name)
            t.schema_encoding = encoding
            t.schema_data = (text.encode('utf-8', errors='surrogateescape')
                             if isinstance(text, str) else bytes(text))
            t.count = 0
            t.sequence = 0
            self._register(t)
            self._topics[topic] = t
            self._by_id.append(t)
            assert t.channel_id == len(self._by_id)
            return t.channel_id

    def write(self, topic: Union[str, int], data: bytes, log_time_ns: int,
              publish_time_ns: Optional[int] = None) -> None:
        """Append one serialized message.

        Parameters
        ----------
        topic : str or int
            Topic name or the channel id returned by :meth:`add_topic`.
        data : bytes
            Serialized (CDR) message; written as given, never re-encoded.
        log_time_ns : int
            Receive time in ns (rosbag2 ``recv_timestamp``; drives ordering and splitting).
        publish_time_ns : int, optional
            Send time in ns; defaults to ``log_time_ns``.
        """
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        with self._lock:
            if self._closed:
                raise BagError(f'{self.directory}: bag writer is closed')
            try:
                t = self._topics[topic] if isinstance(topic, str) else self._by_id[topic - 1]
            except (KeyError, IndexError, TypeError):
                raise BagError(f'unknown topic {topic!r}: call add_topic() first') from None
            if log_time_ns < 0 or publish_time_ns < 0:
                raise BagError(f'negative timestamp on {t.name}')
            cur = self._cur
            if cur['count'] and (
                    (self._split_ns is not None and log_time_ns - cur['start'] > self._split_ns)
                    or (self._split_size is not None and self._sink.size >= self._split_size)):
                self._split()
                cur = self._cur
            self._writer.add_message(t.channel_id, log_time_ns, data, publish_time_ns,
                                     t.sequence)
            t.sequence = (t.sequence + 1) & 0xFFFFFFFF
            t.count += 1
            if cur['count']:
                if log_time_ns < cur['start']:
                    cur['start'] = log_time_ns
                elif log_time_ns > cur['end']:
                    cur['end'] = log_time_ns
            else:
                cur['start'] = cur['end'] = log_time_ns
            cur['count'] += 1

    def flush(self) -> None:
        """Write the chunk in progress to disk now (it survives a later crash)."""
        with self._lock:
            if not self._closed:
                self._writer.flush()

    @property
    def files(self) -> List[Path]:
        """Paths of the MCAP files written so far."""
        return [self.directory / f['path'] for f in self._files]

    @property
    def message_count(self) -> int:
        """Number of messages written so far."""
        return sum(f['count'] for f in self._files)

    def close(self) -> Dict[str, Any]:
        """Finish the current file (summary, footer) and write ``metadata.yaml``.

        Returns
        -------
        dict
            The bag metadata written (``rosbag2_bagfile_information`` content).
        """
        with self._lock:
            if self._closed:
                return self._metadata()
            self._closed = True
            self._finish_file()
            meta = self._metadata()
            _write_metadata_yaml(self.directory, meta)
            return meta

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _mcap_version() -> str:
    try:
        from importlib.metadata import version
        return version('mcap')
    except Exception:  # pragma: no cover
        return 'unknown'


# ---------------------------------------------------------------------------------------------
# Reading: a small MCAP parser (summary fast path, sequential scan for damaged files)
# ---------------------------------------------------------------------------------------------

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_STATISTICS, _OP_METADATA = 7, 8, 11, 12
_OP_METADATA_INDEX, _OP_DATA_END = 13, 15
_REC = struct.Struct('<BQ')
_MSG = struct.Struct('<HIQQ')
_FOOTER_LEN = 9 + 20
_RAW_RUN_LIMIT = 4 << 20


class _Cursor:
    __slots__ = ('b', 'o')

    def __init__(self, b: bytes, o: int = 0):
        self.b = b
        self.o = o

    def u16(self) -> int:
        v = struct.unpack_from('<H', self.b, self.o)[0]
        self.o += 2
        return v

    def u32(self) -> int:
        v = struct.unpack_from('<I', self.b, self.o)[0]
        self.o += 4
        return v

    def u64(self) -> int:
        v = struct.unpack_from('<Q', self.b, self.o)[0]
        self.o += 8
        return v

    def raw(self, n: int) -> bytes:
        if self.o + n > len(self.b):
            raise struct.error('record field runs past its record')
        v = self.b[self.o:self.o + n]
        self.o += n
        return bytes(v)

    def string(self) -> str:
        return self.raw(self.u32()).decode('utf-8', errors='replace')

    def str_map(self) -> Dict[str, str]:
        end = self.o + 4 + self.u32()
        out = {}
        while self.o < end:
            k = self.string()
            out[k] = self.string()
        return out

    def u16_u64_map(self) -> Dict[int, int]:
        end = self.o + 4 + self.u32()
        out = {}
        while self.o < end:
            k = self.u16()
            out[k] = self.u64()
        return out


class _Schema(NamedTuple):
    id: int
    name: str
    encoding: str
    data: bytes


class _Channel(NamedTuple):
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: Dict[str, str]


def _parse_schema(body: bytes) -> _Schema:
    c = _Cursor(body)
    return _Schema(c.u16(), c.string(), c.string(), c.raw(c.u32()))


def _parse_channel(body: bytes) -> _Channel:
    c = _Cursor(body)
    return _Channel(c.u16(), c.u16(), c.string(), c.string(), c.str_map())


class _Chunk:
    """Where a group of messages lives: a chunk record, a partial chunk or a run of
    top-level message records."""

    __slots__ = ('kind', 'offset', 'length', 'start', 'end', 'compression', 'channel_ids',
                 'counts', 'order')

    def __init__(self, kind, offset, length, start, end, compression='', channel_ids=None,
                 counts=None):
        self.kind = kind              # 'chunk' | 'partial' | 'raw'
        self.offset = offset          # record (chunk) or first record (raw) offset
        self.length = length          # bytes available from offset
        self.start = start
        self.end = end
        self.compression = compression
        self.channel_ids = channel_ids  # set or None (unknown)
        self.counts = counts            # {channel_id: n} or None
        self.order = 0


def _decompress(compression: str, data: bytes, size: int, partial: bool = False) -> bytes:
    if compression == '':
        return data
    if compression == 'zstd':
        import zstandard
        if partial:
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == 'lz4':
        import lz4.frame
        if partial:
            return lz4.frame.LZ4FrameDecompressor().decompress(data)
        return lz4.frame.decompress(data)
    raise BagError(f'unsupported chunk compression {compression!r}')


def _parse_chunk_header(body: bytes):
    """(start, end, uncompressed_size, crc, compression, records_offset, records_len)."""
    c = _Cursor(body)
    start, end, usize, crc = c.u64(), c.u64(), c.u64(), c.u32()
    comp = c.string()
    rlen = c.u64()
    return start, end, usize, crc, comp, c.o, rlen


class _McapFile:
    """Index of one MCAP file: schemas, channels, message groups, metadata, statistics."""

    def __init__(self, path: Path, allow_truncated: bool = False, salvage_partial: bool = False,
                 verify_crc: bool = True):
        self.path = Path(path)
        self.schemas: Dict[int, _Schema] = {}
        self.channels: Dict[int, _Channel] = {}
        self.chunks: List[_Chunk] = []
        self.metadata: List[Tuple[str, Dict[str, str]]] = []
        self.counts: Dict[int, int] = {}
        self.message_count = 0
        self.start = 0
        self.end = 0
        self.profile = ''
        self.library = ''
        self.truncated = False
        self.indexed = False
        self.valid_end = 0
        self.dropped_bytes = 0
        self.salvaged_messages = 0
        self.verify_crc = verify_crc
        try:
            self.size = self.path.stat().st_size
        except FileNotFoundError:
            raise BagError(f'{self.path}: no such file') from None
        except OSError as exc:
            raise BagError(f'{self.path}: cannot open: {exc.strerror or exc}') from None
        if self.path.is_dir():
            raise BagError(f'{self.path}: is a directory, not an MCAP file')
        if self.size == 0:
            raise BagError(f'{self.path}: empty file (0 bytes), not an MCAP file')
        try:
            with open(self.path, 'rb') as f:
                self._open(f, allow_truncated, salvage_partial)
        except OSError as exc:
            raise BagError(f'{self.path}: cannot read: {exc.strerror or exc}') from None

    # -- helpers ----------------------------------------------------------------------------
    def _err(self, why: str) -> BagError:
        return BagError(f'{self.path}: {why}')

    def _open(self, f, allow_truncated: bool, salvage_partial: bool) -> None:
        head = f.read(8)
        if head != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(head):
                raise BagTruncatedError(f'{self.path}: truncated MCAP file ({self.size} bytes, '
                                        f'nothing recorded)')
            raise self._err('not an MCAP file (bad magic bytes)')
        self._read_header(f)
        footer = self._read_footer(f)
        if footer is not None and footer[0]:
            try:
                self._read_summary(f, footer[0])
            except (struct.error, UnicodeDecodeError, BagError) as exc:
                raise self._err(f'corrupt MCAP summary section ({exc})') from None
            if self.chunks or self.message_count == 0 and self._has_stats:
                self.indexed = True
                self.valid_end = self.size
                return
        if footer is None:
            self.truncated = True
            if not allow_truncated:
                # Count what a scan could still read, so the message can say it.
                raise BagTruncatedError(
                    f'{self.path}: truncated MCAP file (no summary/footer; the recorder was '
                    f'probably killed). Run `ulel-bag recover {self.path}` to rebuild it from '
                    f'its complete chunks, or open it with allow_truncated=True')
        self._scan(f, salvage_partial)

    def _read_header(self, f) -> None:
        hdr = f.read(9)
        if len(hdr) < 9:
            raise BagTruncatedError(f'{self.path}: truncated MCAP file (no header record)')
        op, ln = _REC.unpack(hdr)
        if op != _OP_HEADER or ln > self.size:
            raise self._err('not an MCAP file (no header record after the magic bytes)')
        body = f.read(ln)
        if len(body) < ln:
            raise BagTruncatedError(f'{self.path}: truncated MCAP file (partial header)')
        c = _Cursor(body)
        try:
            self.profile = c.string()
            self.library = c.string()
        except struct.error:
            raise self._err('corrupt MCAP header record') from None

    def _read_footer(self, f) -> Optional[Tuple[int, int]]:
        if self.size < 8 + _FOOTER_LEN + 8 + 9:
            return None
        f.seek(self.size - 8 - _FOOTER_LEN)
        tail = f.read(_FOOTER_LEN + 8)
        if tail[-8:] != MCAP_MAGIC:
            return None
        op, ln = _REC.unpack_from(tail, 0)
        if op != _OP_FOOTER or ln != 20:
            return None
        summary_start, summary_offset_start, _crc = struct.unpack_from('<QQI', tail, 9)
        if summary_start and not (8 < summary_start <= self.size - 8 - _FOOTER_LEN):
            raise self._err('corrupt MCAP footer (summary offset out of range)')
        return summary_start, summary_offset_start

    def _read_summary(self, f, summary_start: int) -> None:
        self._has_stats = False
        f.seek(summary_start)
        buf = f.read(self.size - 8 - _FOOTER_LEN - summary_start)
        off = 0
        meta_offsets = []
        while off + 9 <= len(buf):
            op, ln = _REC.unpack_from(buf, off)
            body = buf[off + 9:off + 9 + ln]
            if len(body) < ln:
                raise BagError('summary record runs past the footer')
            if op == _OP_SCHEMA:
                s = _parse_schema(body)
                self.schemas[s.id] = s
            elif op == _OP_CHANNEL:
                ch = _parse_channel(body)
                self.channels[ch.id] = ch
            elif op == _OP_STATISTICS:
                c = _Cursor(body)
                self.message_count = c.u64()
                c.u16(), c.u32(), c.u32(), c.u32(), c.u32()
                self.start, self.end = c.u64(), c.u64()
                self.counts = c.u16_u64_map()
                self._has_stats = True
            elif op == _OP_CHUNK_INDEX:
                c = _Cursor(body)
                start, end, offset, length = c.u64(), c.u64(), c.u64(), c.u64()
                index_offsets = c.u16_u64_map()
                c.u64()
                comp = c.string()
                if offset + length > summary_start:
                    raise BagError('chunk index points past the data section')
                self.chunks.append(_Chunk('chunk', offset, length, start, end, comp,
                                          set(index_offsets) if index_offsets else None))
            elif op == _OP_METADATA_INDEX:
                c = _Cursor(body)
                meta_offsets.append((c.u64(), c.u64()))
            off += 9 + ln
        for offset, length in meta_offsets:
            f.seek(offset)
            rec = f.read(length)
            if len(rec) == length and rec[0] == _OP_METADATA:
                c = _Cursor(rec, 9)
                self.metadata.append((c.string(), c.str_map()))
        if self.chunks and not self._has_stats:
            # Counts need a pass over the chunks; let the scan compute everything.
            self.chunks.clear()
        for i, ch in enumerate(self.chunks):
            ch.order = i

    def _add_group(self, g: _Chunk, counts: Dict[int, int]) -> None:
        g.order = len(self.chunks)
        g.counts = counts
        g.channel_ids = set(counts)
        self.chunks.append(g)
        n = sum(counts.values())
        if n:
            self.start = g.start if not self.message_count else min(self.start, g.start)
            self.end = g.end if not self.message_count else max(self.end, g.end)
        self.message_count += n
        for cid, k in counts.items():
            self.counts[cid] = self.counts.get(cid, 0) + k

    def _scan(self, f, salvage_partial: bool) -> None:
        """Sequential pass over the data section; stops at the first incomplete record."""
        self.schemas.clear()
        self.channels.clear()
        self.chunks.clear()
        self.metadata.clear()
        self.counts = {}
        self.message_count = 0
        size = self.size
        f.seek(8)
        off = 8
        run: Optional[_Chunk] = None
        run_counts: Dict[int, int] = {}
        clean_end = False

        def close_run():
            nonlocal run, run_counts
            if run is not None:
                self._add_group(run, run_counts)
            run, run_counts = None, {}

        while off + 9 <= size:
            f.seek(off)
            op, ln = _REC.unpack(f.read(9))
            end = off + 9 + ln
            if op == _OP_FOOTER:
                clean_end = True
                break
            if end > size:
                if op == _OP_CHUNK and salvage_partial:
                    close_run()
                    self._salvage(f, off, size - off - 9)
                break
            if op == _OP_DATA_END:
                off = end
                clean_end = True
                break
            if op == _OP_MESSAGE:
                body = f.read(min(ln, 22))
                if len(body) < 22:
                    break
                cid, _seq, lt, _pt = _MSG.unpack_from(body)
                if run is None:
                    run = _Chunk('raw', off, 0, lt, lt)
                run.length = end - run.offset
                run.start = min(run.start, lt)
                run.end = max(run.end, lt)
                run_counts[cid] = run_counts.get(cid, 0) + 1
                if run.length >= _RAW_RUN_LIMIT:
                    close_run()
                off = end
                continue
            close_run()
            if op in (_OP_SCHEMA, _OP_CHANNEL, _OP_METADATA, _OP_CHUNK):
                body = f.read(ln)
                try:
                    if op == _OP_SCHEMA:
                        s = _parse_schema(body)
                        self.schemas[s.id] = s
                    elif op == _OP_CHANNEL:
                        ch = _parse_channel(body)
                        self.channels[ch.id] = ch
                    elif op == _OP_METADATA:
                        c = _Cursor(body)
                        self.metadata.append((c.string(), c.str_map()))
                    elif not self._scan_chunk(off, ln, body):
                        break
                except (struct.error, UnicodeDecodeError):
                    break
            off = end
        close_run()
        self.valid_end = off
        if not clean_end:
            self.truncated = True
        self.dropped_bytes = max(0, size - off) if self.truncated else 0

    def _scan_chunk(self, off: int, ln: int, body: bytes) -> bool:
        start, end, usize, crc, comp, roff, rlen = _parse_chunk_header(body)
        if roff + rlen > len(body):
            return False
        try:
            records = _decompress(comp, body[roff:roff + rlen], usize)
        except BagError:
            raise
        except Exception:
            return False
        if len(records) != usize or (crc and zlib.crc32(records) != crc):
            return False
        counts: Dict[int, int] = {}
        _parse_records(records, None, None, counts, self)
        self._add_group(_Chunk('chunk', off, 9 + ln, start, end, comp), counts)
        return True

    def _salvage(self, f, off: int, available: int) -> None:
        """Messages of a chunk cut short: decompress what is there, keep complete records."""
        f.seek(off + 9)
        body = f.read(available)
        try:
            start, end, usize, crc, comp, roff, rlen = _parse_chunk_header(body)
            records = _decompress(comp, body[roff:roff + rlen], usize, partial=True)
        except Exception:
            return
        counts: Dict[int, int] = {}
        times = _parse_records(records, None, None, counts, self)
        if counts:
            g = _Chunk('partial', off, 9 + available, times[0], times[1], comp)
            self._add_group(g, counts)
            self.salvaged_messages = sum(counts.values())

    # -- message access ---------------------------------------------------------------------
    def group_messages(self, f, g: _Chunk, cids: Optional[set]) -> List[tuple]:
        """Messages of one group as ``(log_time, channel_id, publish_time, data)``, sorted."""
        f.seek(g.offset)
        if g.kind == 'raw':
            records = f.read(g.length)
        else:
            raw = f.read(g.length)
            if len(raw) < 9:
                raise self._err(f'chunk at offset {g.offset} is cut short')
            body = raw[9:]
            start, end, usize, crc, comp, roff, rlen = _parse_chunk_header(body)
            if g.kind == 'partial':
                records = _decompress(comp, body[roff:roff + rlen], usize, partial=True)
            else:
                if roff + rlen > len(body):
                    raise self._err(f'chunk at offset {g.offset} is cut short')
                try:
                    records = _decompress(comp, body[roff:roff + rlen], usize)
                except BagError:
                    raise
                except Exception as exc:
                    raise self._err(f'chunk at offset {g.offset} does not decompress '
                                    f'({exc})') from None
                if self.verify_crc and crc and zlib.crc32(records) != crc:
                    raise self._err(f'chunk at offset {g.offset} fails its CRC check')
        out: List[tuple] = []
        _parse_records(records, cids, out, None, None)
        out.sort(key=_first)
        return out


def _first(item):
    return item[0]


def _parse_records(buf: bytes, cids: Optional[set], out: Optional[list],
                   counts: Optional[Dict[int, int]], owner: Optional[_McapFile]):
    """Walk the records of a chunk body (or a run of top-level records).

    Appends ``(log_time, channel_id, publish_time, data)`` to ``out`` (filtered by
    ``cids``), counts per channel into ``counts``, registers schemas/channels on ``owner``;
    returns the (min, max) log time seen. Stops at the first incomplete record.
    """
    off = 0
    n = len(buf)
    unpack_rec = _REC.unpack_from
    unpack_msg = _MSG.unpack_from
    tmin = tmax = None
    append = out.append if out is not None else None
    while off + 9 <= n:
        op, ln = unpack_rec(buf, off)
        body = off + 9
        end = body + ln
        if end > n:
            break
        if op == _OP_MESSAGE:
            if ln < 22:
                break
            cid, _seq, lt, pt = unpack_msg(buf, body)
            if append is not None and (cids is None or cid in cids):
                append((lt, cid, pt, buf[body + 22:end]))
            if counts is not None:
                counts[cid] = counts.get(cid, 0) + 1
                if tmin is None or lt < tmin:
                    tmin = lt
                if tmax is None or lt > tmax:
                    tmax = lt
        elif owner is not None and op == _OP_SCHEMA:
            s = _parse_schema(buf[body:end])
            owner.schemas[s.id] = s
        elif owner is not None and op == _OP_CHANNEL:
            ch = _parse_channel(buf[body:end])
            owner.channels[ch.id] = ch
        off = end
    return (tmin or 0, tmax or 0)


def _iter_file(mf: _McapFile, topics: Optional[set], start_ns: Optional[int],
               end_ns: Optional[int]) -> Iterator[BagMessage]:
    """Messages of one file in log-time order (ties in file order), chunk by chunk."""
    if topics is None:
        cids = None
    else:
        cids = {c.id for c in mf.channels.values() if c.topic in topics}
        if not cids:
            return
    groups = [g for g in mf.chunks
              if (cids is None or g.channel_ids is None or g.channel_ids & cids)
              and (start_ns is None or g.end >= start_ns)
              and (end_ns is None or g.start < end_ns)]
    groups.sort(key=lambda g: (g.start, g.order))
    info = {}
    for c in mf.channels.values():
        s = mf.schemas.get(c.schema_id)
        info[c.id] = (c.topic, s.name if s else '')
    lo = -1 if start_ns is None else start_ns
    hi = None if end_ns is None else end_ns
    heap: List[tuple] = []
    i = 0
    with open(mf.path, 'rb') as f:
        while True:
            if i < len(groups) and (not heap or groups[i].start <= heap[0][0]):
                msgs = mf.group_messages(f, groups[i], cids)
                if msgs:
                    heapq.heappush(heap, (msgs[0][0], groups[i].order, 0, msgs))
                i += 1
                continue
            if not heap:
                return
            if len(heap) == 1:
                # No overlap: stream this group up to the start of the next one.
                _, order, pos, msgs = heap[0]
                limit = groups[i].start if i < len(groups) else None
                n = len(msgs)
                while pos < n and (limit is None or msgs[pos][0] < limit):
                    lt, cid, pt, data = msgs[pos]
                    pos += 1
                    if lt >= lo and (hi is None or lt < hi):
                        topic, type_name = info[cid]
                        yield BagMessage(topic, type_name, data, lt, pt)
                if pos < n:
                    heap[0] = (msgs[pos][0], order, pos, msgs)
                else:
                    heap.clear()
                continue
            _, order, pos, msgs = heap[0]
            lt, cid, pt, data = msgs[pos]
            if pos + 1 < len(msgs):
                heapq.heapreplace(heap, (msgs[pos + 1][0], order, pos + 1, msgs))
            else:
                heapq.heappop(heap)
            if lt >= lo and (hi is None or lt < hi):
                topic, type_name = info[cid]
                yield BagMessage(topic, type_name, data, lt, pt)


def _natural_key(p: Path):
    return [int(s) if s.isdigit() else s for s in re.split(r'(\d+)', p.name)]


def _bag_files(path: Path) -> Tuple[Path, List[Path], Optional[Dict[str, Any]]]:
    """Resolve a bag path to (directory, mcap files, metadata.yaml content or None)."""
    if not path.exists():
        raise BagError(f'{path}: no such file or directory')
    if path.is_file() and path.name == 'metadata.yaml':
        path = path.parent
    if path.is_file():
        return path.parent, [path], None
    meta_path = path / 'metadata.yaml'
    meta = None
    if meta_path.is_file():
        meta = _read_metadata_yaml(meta_path)
        storage = meta.get('storage_identifier', _STORAGE_ID)
        if storage != _STORAGE_ID:
            raise BagError(f'{path}: storage {storage!r} is not supported (only mcap)')
        rel = meta.get('relative_file_paths') or [
            f.get('path') for f in meta.get('files') or [] if isinstance(f, dict)]
        files = []
        for r in rel:
            p = path / str(r)
            if not p.exists():
                # rosbag2 stores paths relative to the bag directory; older bags prefix the
                # bag directory name itself.
                alt = path / Path(str(r)).name
                if not alt.exists():
                    raise BagError(f'{path}: metadata.yaml lists {r}, which does not exist')
                p = alt
            files.append(p)
        if not files:
            files = sorted(path.glob('*.mcap'), key=_natural_key)
    else:
        files = sorted(path.glob('*.mcap'), key=_natural_key)
    if not files:
        raise BagError(f'{path}: not a bag (no metadata.yaml and no .mcap files)')
    return path, files, meta


class BagReader:
    """Read a rosbag2 MCAP bag: a bag directory (with or without metadata.yaml) or one file.

    Parameters
    ----------
    path : str or os.PathLike
        Bag directory, its ``metadata.yaml``, or a single ``.mcap`` file.
    allow_truncated : bool
        Read files that end without summary/footer (killed recorder) sequentially up to
        their last complete chunk instead of raising :class:`BagTruncatedError`.

    Raises
    ------
    BagError
        Missing path, not a bag, not MCAP, empty or corrupt file; :class:`BagTruncatedError`
        for a truncated file unless ``allow_truncated``.

    Notes
    -----
    Messages are streamed chunk by chunk; overlapping chunks (out-of-order log times) are
    merged with a heap, so memory holds only the chunks that overlap in time.
    """

    def __init__(self, path, *, allow_truncated: bool = False):
        self.path = Path(path)
        self.directory, paths, self.metadata = _bag_files(self.path)
        self._files = [_McapFile(p, allow_truncated=allow_truncated) for p in paths]
        self.allow_truncated = allow_truncated
        for mf in self._files:
            if mf.profile and mf.profile != 'ros2':
                raise BagError(f'{mf.path}: MCAP profile {mf.profile!r} is not ros2')

    # -- structure --------------------------------------------------------------------------
    @property
    def files(self) -> List[Path]:
        """The MCAP files of the bag, in order."""
        return [mf.path for mf in self._files]

    @property
    def truncated(self) -> bool:
        """True if any file lacks its summary/footer (only with ``allow_truncated``)."""
        return any(mf.truncated for mf in self._files)

    def _channels(self) -> Dict[str, Tuple[_Channel, _McapFile]]:
        out: Dict[str, Tuple[_Channel, _McapFile]] = {}
        for mf in self._files:
            for ch in sorted(mf.channels.values(), key=lambda c: c.id):
                out.setdefault(ch.topic, (ch, mf))
        return out

    def topics(self) -> Dict[str, Tuple[str, int]]:
        """Topics with type and message count over all files.

        Returns
        -------
        dict
            ``{topic: (type_name, count)}`` in channel order.
        """
        out: Dict[str, List[Any]] = {}
        for mf in self._files:
            for ch in sorted(mf.channels.values(), key=lambda c: c.id):
                s = mf.schemas.get(ch.schema_id)
                entry = out.setdefault(ch.topic, [s.name if s else '', 0])
                entry[1] += mf.counts.get(ch.id, 0)
        return {k: (v[0], v[1]) for k, v in out.items()}

    def type_of(self, topic: str) -> str:
        """Message type of a topic (``KeyError`` if absent)."""
        return self.topics()[topic][0]

    def qos_profiles(self, topic: str) -> List[Dict[str, Any]]:
        """Offered QoS profiles recorded for a topic (normalized dicts)."""
        ch, _ = self._channels()[topic]
        return parse_qos_profiles(ch.metadata.get('offered_qos_profiles', ''))

    def channel_metadata(self, topic: str) -> Dict[str, str]:
        """Raw MCAP channel metadata of a topic."""
        ch, _ = self._channels()[topic]
        return dict(ch.metadata)

    def definition(self, type_name: str) -> Tuple[str, str]:
        """``(encoding, text)`` of the schema recorded for a type."""
        for mf in self._files:
            for s in mf.schemas.values():
                if s.name == type_name:
                    return s.encoding, s.data.decode('utf-8', errors='surrogateescape')
        raise KeyError(type_name)

    def file_metadata(self) -> List[Optional[Dict[str, Any]]]:
        """Per file: the decoded ``rosbag2`` metadata record (serialized_metadata) or None."""
        import yaml
        out = []
        for mf in self._files:
            doc = None
            for name, data in mf.metadata:
                if name == 'rosbag2' and data.get('serialized_metadata'):
                    doc = yaml.safe_load(data['serialized_metadata'])
            out.append(doc)
        return out

    @property
    def ros_distro(self) -> str:
        """``ros_distro`` from metadata.yaml or the MCAP ``rosbag2`` records ('' if none)."""
        if self.metadata and self.metadata.get('ros_distro'):
            return str(self.metadata['ros_distro'])
        for mf in self._files:
            for name, data in mf.metadata:
                if name == 'rosbag2' and data.get('ROS_DISTRO'):
                    return data['ROS_DISTRO']
        return ''

    # -- messages ---------------------------------------------------------------------------
    def messages(self, topics: Optional[Iterable[str]] = None, *, start_ns: Optional[int] = None,
                 end_ns: Optional[int] = None) -> Iterator[BagMessage]:
        """Iterate messages in log-time order across all files.

        Parameters
        ----------
        topics : iterable of str or str, optional
            Only these topics (all by default).
        start_ns, end_ns : int, optional
            Half-open log-time window ``[start_ns, end_ns)``.

        Yields
        ------
        BagMessage
            ``(topic, type_name, data, log_time_ns, publish_time_ns)``; ties in log time
            keep file order.
        """
        if isinstance(topics, str):
            topics = [topics]
        tset = None if topics is None else set(topics)
        gens = [_iter_file(mf, tset, start_ns, end_ns) for mf in self._files]
        if len(gens) == 1:
            return gens[0]
        return heapq.merge(*gens, key=_log_time)

    def __iter__(self) -> Iterator[BagMessage]:
        return self.messages()

    def message_count(self) -> int:
        """Total number of messages."""
        return sum(mf.message_count for mf in self._files)

    # -- summary ----------------------------------------------------------------------------
    def info(self) -> Dict[str, Any]:
        """Bag summary, the content of ``ros2 bag info``.

        Returns
        -------
        dict
            Keys: ``path, files`` (list of dicts: ``path, size, message_count, start_ns,
            end_ns, duration_ns, chunks, compression, truncated, dropped_bytes``),
            ``bag_size, storage_identifier, ros_distro, profile, library, start_ns,
            end_ns, duration_ns, message_count, topics`` (list of dicts: ``name, type, count,
            serialization_format, offered_qos_profiles, type_description_hash``),
            ``compression`` (sorted chunk compressions, ``'none'`` for uncompressed),
            ``chunk_count, truncated``.
        """
        files = []
        for mf in self._files:
            comps = sorted({g.compression or 'none' for g in mf.chunks if g.kind != 'raw'})
            files.append({
                'path': str(mf.path), 'size': mf.size, 'message_count': mf.message_count,
                'start_ns': mf.start, 'end_ns': mf.end,
                'duration_ns': mf.end - mf.start if mf.message_count else 0,
                'chunks': sum(1 for g in mf.chunks if g.kind != 'raw'),
                'compression': comps, 'truncated': mf.truncated,
                'dropped_bytes': mf.dropped_bytes,
            })
        nonempty = [f for f in files if f['message_count']]
        start = min((f['start_ns'] for f in nonempty), default=0)
        end = max((f['end_ns'] for f in nonempty), default=0)
        topics = []
        for topic, (ch, mf) in self._channels().items():
            s = mf.schemas.get(ch.schema_id)
            try:
                qos = parse_qos_profiles(ch.metadata.get('offered_qos_profiles', ''))
            except BagError:
                qos = []
            topics.append({
                'name': topic, 'type': s.name if s else '',
                'count': self.topics()[topic][1],
                'serialization_format': ch.message_encoding,
                'offered_qos_profiles': qos,
                'type_description_hash': ch.metadata.get('topic_type_hash', ''),
            })
        return {
            'path': str(self.path),
            'files': files,
            'bag_size': sum(f['size'] for f in files),
            'storage_identifier': _STORAGE_ID,
            'ros_distro': self.ros_distro,
            'profile': self._files[0].profile,
            'library': self._files[0].library,
            'start_ns': start, 'end_ns': end, 'duration_ns': end - start,
            'message_count': sum(f['message_count'] for f in files),
            'topics': topics,
            'compression': sorted({c for f in files for c in f['compression']}),
            'chunk_count': sum(f['chunks'] for f in files),
            'truncated': any(f['truncated'] for f in files),
        }

    def close(self) -> None:
        """Nothing to release (files are opened per iteration); for symmetry."""

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _log_time(m: BagMessage) -> int:
    return m.log_time_ns


# ---------------------------------------------------------------------------------------------
# ros2 bag info text
# ---------------------------------------------------------------------------------------------

def _format_size(size: int) -> str:
    value = float(size)
    units = ['B', 'KiB', 'MiB', 'GiB', 'TiB']
    i = 0
    while value >= 1024 and i < 4:
        value /= 1024
        i += 1
    return f'{value:.0f} {units[i]}' if i == 0 else f'{value:.1f} {units[i]}'


def _format_time(ns: int) -> str:
    ms = ns // 1_000_000
    sec, frac = divmod(ms, 1000)
    lt = time.localtime(sec)
    return f'{time.strftime("%b %e %Y %H:%M:%S", lt)}.{frac:03d} ({sec}.{frac:03d})'


def format_info(info: Dict[str, Any]) -> str:
    """Render :meth:`BagReader.info` like ``ros2 bag info`` (format_bag_metadata.cpp).

    Parameters
    ----------
    info : dict
        As returned by :meth:`BagReader.info`.

    Returns
    -------
    str
        Multi-line text (fields padded to 19 columns, one topic per line), plus a
        ``Compression`` line and a warning line for truncated files.
    """
    pad = ' ' * 19
    lines = ['']
    names = [Path(f['path']).name for f in info['files']]
    lines.append('Files:             ' + (names[0] if names else ''))
    lines.extend(pad + n for n in names[1:])
    lines.append('Bag size:          ' + _format_size(info['bag_size']))
    lines.append('Storage id:        ' + info['storage_identifier'])
    lines.append('ROS Distro:        ' + (info['ros_distro'] or 'unknown'))
    dur_ms = info['duration_ns'] // 1_000_000
    lines.append(f'Duration:          {dur_ms // 1000}.{dur_ms % 1000:03d}s')
    lines.append('Start:             ' + _format_time(info['start_ns']))
    lines.append('End:               ' + _format_time(info['end_ns']))
    lines.append(f'Messages:          {info["message_count"]}')
    topic_lines = [f'Topic: {t["name"]} | Type: {t["type"]} | Count: {t["count"]} | '
                   f'Serialization Format: {t["serialization_format"]}' for t in info['topics']]
    lines.append('Topic information: ' + (topic_lines[0] if topic_lines else ''))
    lines.extend(pad + t for t in topic_lines[1:])
    comp = ', '.join(info['compression']) or 'none'
    lines.append(f'Compression:       {comp} ({info["chunk_count"]} chunks)')
    for f in info['files']:
        if f['truncated']:
            lines.append(f'WARNING:           {Path(f["path"]).name} is truncated '
                         f'({f["dropped_bytes"]} bytes unreadable); run `ulel-bag recover`')
    return '\n'.join(lines) + '\n'


# ---------------------------------------------------------------------------------------------
# Recovery and reindexing
# ---------------------------------------------------------------------------------------------

def _topics_from_files(mfs: Sequence[_McapFile]) -> List[Dict[str, Any]]:
    topics: Dict[str, Dict[str, Any]] = {}
    for mf in mfs:
        for ch in sorted(mf.channels.values(), key=lambda c: c.id):
            s = mf.schemas.get(ch.schema_id)
            t = topics.get(ch.topic)
            if t is None:
                try:
                    qos = parse_qos_profiles(ch.metadata.get('offered_qos_profiles', ''))
                except BagError:
                    qos = []
                t = topics[ch.topic] = {
                    'name': ch.topic, 'type': s.name if s else '',
                    'serialization_format': ch.message_encoding,
                    'offered_qos_profiles': qos,
                    'type_description_hash': ch.metadata.get('topic_type_hash', ''),
                    'count': 0}
            t['count'] += mf.counts.get(ch.id, 0)
    return list(topics.values())


def _file_entry(directory: Path, mf: _McapFile) -> Dict[str, Any]:
    try:
        rel = str(mf.path.relative_to(directory))
    except ValueError:
        rel = mf.path.name
    return {'path': rel, 'start': mf.start, 'end': mf.end, 'count': mf.message_count}


def _old_meta_fields(meta: Optional[Dict[str, Any]]) -> Tuple[str, Optional[Dict[str, str]]]:
    if not meta:
        return ROS_DISTRO, None
    return str(meta.get('ros_distro') or ROS_DISTRO), meta.get('custom_data') or None


def reindex(path) -> Dict[str, Any]:
    """Regenerate ``metadata.yaml`` of a bag directory from its MCAP files.

    Parameters
    ----------
    path : str or os.PathLike
        Bag directory (or a file inside it). All files must be complete (use
        :func:`recover` first for truncated ones).

    Returns
    -------
    dict
        The metadata written.
    """
    directory, files, meta = _bag_files(Path(path))
    if Path(path).is_file() and Path(path).suffix == '.mcap':
        files = sorted(directory.glob('*.mcap'), key=_natural_key)
    mfs = [_McapFile(p) for p in files]
    distro, custom = _old_meta_fields(meta)
    new = _bag_metadata([_file_entry(directory, mf) for mf in mfs], _topics_from_files(mfs),
                        distro, custom)
    _write_metadata_yaml(directory, new)
    return new


def _rewrite(mf: _McapFile, out_path: Path, bag_so_far: List[Dict[str, Any]],
             files_so_far: List[_McapFile], distro: str,
             custom: Optional[Dict[str, str]]) -> Dict[str, Any]:
    """Write the readable messages of ``mf`` into a new, complete MCAP file."""
    from mcap.writer import CompressionType, Writer
    comps = [g.compression for g in mf.chunks if g.kind != 'raw']
    comp = comps[0] if comps else 'zstd'
    ctype = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4}.get(
        comp, CompressionType.NONE)
    sink = _FileSink(out_path)
    try:
        w = Writer(sink, chunk_size=DEFAULT_CHUNK_SIZE, compression=ctype)
        w.start(profile=mf.profile or 'ros2',
                library=f'{_LIBRARY_NAME} recover; mcap-python {_mcap_version()}')
        schema_map: Dict[int, int] = {}
        chan_map: Dict[int, int] = {}
        for ch in sorted(mf.channels.values(), key=lambda c: c.id):
            s = mf.schemas.get(ch.schema_id)
            sid = 0
            if s is not None:
                sid = schema_map.get(s.id)
                if sid is None:
                    sid = schema_map[s.id] = w.register_schema(s.name, s.encoding, s.data)
            chan_map[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid,
                                                 dict(ch.metadata))
        entry = {'path': out_path.name, 'start': 0, 'end': 0, 'count': 0}
        counts: Dict[int, int] = {}
        with open(mf.path, 'rb') as f:
            groups = sorted(mf.chunks, key=lambda g: (g.start, g.order))
            for g in groups:
                for lt, cid, pt, data in mf.group_messages(f, g, None):
                    if cid not in chan_map:
                        continue
                    w.add_message(chan_map[cid], lt, data, pt)
                    if entry['count']:
                        entry['start'] = min(entry['start'], lt)
                        entry['end'] = max(entry['end'], lt)
                    else:
                        entry['start'] = entry['end'] = lt
                    entry['count'] += 1
                    counts[cid] = counts.get(cid, 0) + 1
        mf.counts = counts
        files = bag_so_far + [entry]
        w.add_metadata('rosbag2', {
            'serialized_metadata': _yaml_dump(_bag_metadata(
                files, _topics_from_files(files_so_far + [mf]), distro, custom)),
            'ROS_DISTRO': distro})
        w.finish()
    finally:
        sink.close()
    return entry


def recover(src, dst=None, *, salvage_partial: bool = True) -> Dict[str, Any]:
    """Rebuild a bag whose recording was killed: valid MCAP files and a new metadata.yaml.

    Every truncated file (no summary/footer, partial last chunk) is rewritten with all
    messages of its complete chunks (plus, with ``salvage_partial``, the complete messages
    that can be decompressed from the cut-off last chunk). Complete files are kept.

    Parameters
    ----------
    src : str or os.PathLike
        A bag directory or one ``.mcap`` file.
    dst : str or os.PathLike, optional
        Output bag directory (created; must not hold a bag). By default the repair is done
        in place: each truncated file is replaced and the original kept beside it as
        ``<file>.truncated``.
    salvage_partial : bool
        Also keep the complete messages found in the cut-off chunk.

    Returns
    -------
    dict
        ``output`` (bag directory), ``messages`` (total in the repaired bag), ``topics``
        (``{topic: count}``) and ``files``: per file ``path, truncated, messages,
        salvaged_messages, dropped_bytes``.
    """
    srcp = Path(src)
    directory, files, meta = _bag_files(srcp)
    distro, custom = _old_meta_fields(meta)
    out_dir = directory if dst is None else Path(dst)
    if dst is not None:
        if out_dir.exists() and ((out_dir / 'metadata.yaml').exists()
                                 or any(out_dir.glob('*.mcap'))):
            raise BagError(f'{out_dir}: already holds a bag; refusing to overwrite')
        out_dir.mkdir(parents=True, exist_ok=True)
    elif srcp.is_file() and meta is None:
        # One file in place: the bag is every .mcap file of its directory.
        files = sorted(directory.glob('*.mcap'), key=_natural_key)
    results = []
    entries: List[Dict[str, Any]] = []
    final: List[_McapFile] = []
    for p in files:
        mf = _McapFile(p, allow_truncated=True, salvage_partial=salvage_partial)
        target = out_dir / p.name
        report = {'path': str(target), 'truncated': mf.truncated,
                  'salvaged_messages': mf.salvaged_messages, 'dropped_bytes': mf.dropped_bytes}
        if mf.truncated:
            tmp = target.with_name(target.name + '.recovering')
            entry = _rewrite(mf, tmp, list(entries), list(final), distro, custom)
            if dst is None:
                os.replace(p, p.with_name(p.name + '.truncated'))
            os.replace(tmp, target)
            entry['path'] = target.name
            report['messages'] = entry['count']
        else:
            if dst is not None:
                shutil.copy2(p, target)
            entry = _file_entry(out_dir, mf)
            entry['path'] = target.name
            report['messages'] = mf.message_count
        entries.append(entry)
        results.append(report)
        final.append(_McapFile(target))
    new_meta = _bag_metadata(entries, _topics_from_files(final), distro, custom)
    _write_metadata_yaml(out_dir, new_meta)
    return {
        'output': str(out_dir),
        'messages': new_meta['message_count'],
        'topics': {t['topic_metadata']['name']: t['message_count']
                   for t in new_meta['topics_with_message_count']},
        'files': results,
    }


# ---------------------------------------------------------------------------------------------
# Decoding (lazy rclpy)
# ---------------------------------------------------------------------------------------------

def message_class(type_name: str):
    """Python message class of a type, e.g. ``sensor_msgs.msg.JointState`` (lazy import).

    Raises
    ------
    BagError
        If the message package is not importable or has no such type.
    """
    import importlib
    pkg, ns, name = split_type_name(type_name)
    try:
        module = importlib.import_module(f'{pkg}.{ns}')
        return getattr(module, name)
    except (ImportError, AttributeError) as exc:
        raise BagError(f'cannot import message type {type_name}: {exc}') from None


def decode(type_name: str, data: bytes):
    """Deserialize CDR bytes into a ROS message with rclpy (imported lazily).

    Parameters
    ----------
    type_name : str
        e.g. ``'sensor_msgs/msg/JointState'``.
    data : bytes
        Serialized message as stored in the bag.

    Returns
    -------
    object
        The rclpy message instance.
    """
    from rclpy.serialization import deserialize_message
    return deserialize_message(data, message_class(type_name))
