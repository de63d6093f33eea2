"""Reading a bag directory or one file (:class:`BagReader`)."""
from __future__ import annotations

import heapq
import re
from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, List, Optional, Tuple

from .common import (SESSION_END_RECORD, SESSION_RECORD, _STORAGE_ID, BagError,
                     BagMessage)
from .mcap_file import _Channel, _McapFile, _iter_file
from .metadata import _read_metadata_yaml
from .qos import parse_qos_profiles

def _natural_key(p: Path):
    return [int(s) if s.isdigit() else s for s in re.split(r'(\d+)', p.name)]


def _bag_files(path: Path) -> Tuple[Path, List[Path], Optional[Dict[str, Any]]]:
    """Resolve a bag path to (directory, mcap files, metadata.yaml content or None).

    ``path``: a bag directory, its metadata.yaml, one .mcap file, or a session folder (the
    output of ``session.sh``/``ulel-batch``: a directory whose ``bag/`` holds the bag).
    """
    if not path.exists():
        raise BagError(f'{path}: no such file or directory')
    if path.is_file() and path.name == 'metadata.yaml':
        path = path.parent
    if (path.is_dir() and not (path / 'metadata.yaml').exists() and not any(path.glob('*.mcap'))
            and (path / 'bag').is_dir()):
        path = path / 'bag'         # a session folder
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

    def records(self, name: str) -> List[Dict[str, str]]:
        """Every MCAP Metadata record named ``name``, file by file, in file order."""
        return [data for mf in self._files for n, data in mf.metadata if n == name]

    @property
    def session(self) -> Dict[str, str]:
        """The provenance record written when the recording started (``{}`` if none)."""
        recs = self.records(SESSION_RECORD)
        return dict(recs[0]) if recs else {}

    @property
    def complete(self) -> bool:
        """True if the recording ended cleanly.

        A bag written with a provenance record is complete when its last file holds the
        ``ulel.session_end`` record written by a clean close (a recovered bag of a killed
        recorder does not); a bag without one (another tool's) when no file is truncated.
        """
        if self.truncated:
            return False
        if not self.records(SESSION_RECORD):
            return True
        last = self._files[-1]
        return any(n == SESSION_END_RECORD and d.get('complete') == 'true'
                   for n, d in last.metadata)

    @property
    def time_base(self) -> str:
        """``'sim'`` (lockstep: log time = sample time), ``'receive'`` or ``''`` (unknown)."""
        return self.session.get('time_base', '')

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
            ``chunk_count, truncated``, ``complete`` (:attr:`complete`), ``time_base``
            (:attr:`time_base`) and ``session`` (the provenance record, :attr:`session`).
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
            'complete': self.complete,
            'time_base': self.time_base,
            'session': self.session,
        }

    def close(self) -> None:
        """Nothing to release (files are opened per iteration); for symmetry."""

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _log_time(m: BagMessage) -> int:
    return m.log_time_ns
