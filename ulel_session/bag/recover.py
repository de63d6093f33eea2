"""Recovery (killed recorder) and reindexing, acting only on the bag or file named."""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from .common import (DEFAULT_CHUNK_SIZE, ROS_DISTRO, SESSION_END_RECORD, SESSION_INFO_KEY,
                     SESSION_RECORD, _LIBRARY_NAME, BagError)
from .mcap_file import _McapFile
from .metadata import _bag_metadata, _write_metadata_yaml, _yaml_dump
from .qos import parse_qos_profiles
from .reader import _bag_files
from .writer import _FileSink, _mcap_version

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


def _old_meta_fields(meta: Optional[Dict[str, Any]], mfs: Sequence[_McapFile] = ()
                     ) -> Tuple[str, Optional[Dict[str, str]]]:
    """``ros_distro`` and ``custom_data`` of the old metadata.yaml; without one (killed
    recorder), the session info from the provenance record written at start."""
    if not meta:
        for mf in mfs:
            for name, data in mf.metadata:
                if name == SESSION_RECORD and data.get('session_info'):
                    return ROS_DISTRO, {SESSION_INFO_KEY: data['session_info']}
        return ROS_DISTRO, None
    return str(meta.get('ros_distro') or ROS_DISTRO), meta.get('custom_data') or None


def _named_files(path: Path) -> Tuple[Path, List[Path], Optional[Dict[str, Any]]]:
    """The bag named by ``path`` and nothing else.

    A directory: its bag. One ``.mcap`` file: that file, plus the other files of its bag
    only when the directory's metadata.yaml lists it with them; an unrelated ``.mcap``
    beside it is never taken in.
    """
    if not (path.is_file() and path.suffix == '.mcap'):
        return _bag_files(path)
    directory = path.parent
    if (directory / 'metadata.yaml').is_file():
        try:
            d, files, meta = _bag_files(directory)
        except BagError:
            d, files, meta = directory, [], None
        if any(f.resolve() == path.resolve() for f in files):
            return d, files, meta
    return directory, [path], None


def reindex(path, *, allow_truncated: bool = False) -> Dict[str, Any]:
    """Regenerate ``metadata.yaml`` of a bag directory from its MCAP files.

    Parameters
    ----------
    path : str or os.PathLike
        Bag directory, or one ``.mcap`` file (then that file only, with the other files
        of its bag when metadata.yaml lists them; never an unrelated neighbour). All
        files must be complete (use :func:`recover` first) unless ``allow_truncated``.
    allow_truncated : bool
        Count a truncated file up to its last complete chunk.

    Returns
    -------
    dict
        The metadata written.
    """
    directory, files, meta = _named_files(Path(path))
    mfs = [_McapFile(p, allow_truncated=allow_truncated) for p in files]
    distro, custom = _old_meta_fields(meta, mfs)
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
        for name, data in mf.metadata:     # provenance survives; no end record is invented
            if name not in ('rosbag2', SESSION_END_RECORD):
                w.add_metadata(name, dict(data))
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
    directory, files, meta = _named_files(srcp)
    distro, custom = _old_meta_fields(
        meta, [_McapFile(p, allow_truncated=True) for p in files[:1]])
    out_dir = directory if dst is None else Path(dst)
    created = None
    if dst is not None:
        if out_dir.exists() and not out_dir.is_dir():
            raise BagError(f'{out_dir}: --out exists and is not a directory')
        if out_dir.exists() and ((out_dir / 'metadata.yaml').exists()
                                 or any(out_dir.glob('*.mcap'))):
            raise BagError(f'{out_dir}: already holds a bag; refusing to overwrite')
        if not out_dir.exists():
            created = out_dir
        out_dir.mkdir(parents=True, exist_ok=True)
    try:
        return _recover_into(files, out_dir, dst, distro, custom, salvage_partial)
    except BaseException:
        if created is not None:          # no half-written output left behind
            shutil.rmtree(created, ignore_errors=True)
        raise


def _recover_into(files, out_dir: Path, dst, distro, custom, salvage_partial: bool):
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
