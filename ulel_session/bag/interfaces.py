"""Interface files: lookup, full definition text (rosbag2 LocalMessageDefinitionSource), type hash, and the one ``message_class``/``decode`` (lazy rclpy)."""
from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path
from typing import Dict, List, Optional, Tuple

from .common import _SEPARATOR, BagError, MAX_RECURSION_DEPTH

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
    """The definition text of :func:`message_definition` for ``type_name`` (the MCAP schema
    data rosbag2 writes); :class:`BagError` if no ``.msg`` (or ``.idl``) definition of the
    type or of a dependency is installed."""
    encoding, text = message_definition(type_name)
    if encoding == 'unknown':
        raise BagError(f'no message definition found for {type_name!r} under '
                       f'{", ".join(str(Path(p, "share")) for p in _prefixes())}')
    return text


def type_hash(type_name: str) -> str:
    """RIHS01 type hash (``'RIHS01_<64 hex digits>'``) of ``type_name`` (as
    :func:`schema_text` takes it), read from its installed ``.json`` type description;
    :class:`BagError` if the description file or the entry for the type is missing."""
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
