"""Streaming rosbag2 MCAP writer (:class:`BagWriter`)."""
from __future__ import annotations

import os
import re
import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

from .common import (DEFAULT_CHUNK_SIZE, ROS_DISTRO, SESSION_END_RECORD, SESSION_RECORD,
                     _LIBRARY_NAME, BagError)
from .interfaces import message_definition, split_type_name, type_hash
from .metadata import _bag_metadata, _write_metadata_yaml, _yaml_dump
from .qos import _as_profile_list, parse_qos_profiles, qos_profiles_yaml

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
    session : dict of str, optional
        Provenance written as an MCAP Metadata record named ``ulel.session``
        (:data:`SESSION_RECORD`) at the start of every file, before any message, so that it
        survives a killed recorder. :meth:`close` adds a ``ulel.session_end`` record
        (:data:`SESSION_END_RECORD`); a file without it was not closed cleanly
        (``complete: false`` in :meth:`BagReader.info`).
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
                 custom_data: Optional[Dict[str, str]] = None, ros_distro: str = ROS_DISTRO,
                 session: Optional[Dict[str, str]] = None):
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
        self._session = {str(k): str(v) for k, v in (session or {}).items()}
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
        # Provenance first, straight to disk (add_metadata flushes; the sink is unbuffered).
        self._writer.add_metadata(SESSION_RECORD, dict(self._session, file_index=str(index)))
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

    def _finish_file(self, last: bool = False) -> None:
        if last:
            self._writer.add_metadata(SESSION_END_RECORD, {
                'complete': 'true', 'message_count': str(self.message_count),
                'end_time_ns': str(time.time_ns())})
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
            self._finish_file(last=True)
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
