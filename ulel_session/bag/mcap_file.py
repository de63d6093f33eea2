"""The hand-written MCAP parser: summary fast path, sequential scan, salvage of damaged files.

Kept on purpose instead of the ``mcap`` package's reader: measured on a 100 s adaptive session
bag it reads 829k msg/s, against 135k msg/s for ``mcap.reader`` (with mcap-ros2-support) and
413k msg/s for ``rosbags`` (bench/bench_bag.py), and it salvages the complete messages of a
chunk cut off by a killed recorder, which neither of the others does.
"""
from __future__ import annotations

import heapq
import struct
import zlib
from pathlib import Path
from typing import Dict, Iterator, List, NamedTuple, Optional, Tuple

from .common import BagError, BagMessage, BagTruncatedError, MCAP_MAGIC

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

    def map(self, key, value) -> dict:
        """An MCAP map (u32 byte length, then key/value pairs) read with the ``key`` and
        ``value`` readers of this cursor."""
        end = self.o + 4 + self.u32()
        out = {}
        while self.o < end:
            k = key()
            out[k] = value()
        return out

    def str_map(self) -> Dict[str, str]:
        return self.map(self.string, self.string)

    def u16_u64_map(self) -> Dict[int, int]:
        return self.map(self.u16, self.u64)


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
                    f'its complete chunks, or read it as it is with --allow-truncated')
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
            if self._add_schema_or_channel(op, body):
                pass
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
                    if self._add_schema_or_channel(op, body):
                        pass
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

    def _add_schema_or_channel(self, op: int, body: bytes) -> bool:
        """Index a Schema or Channel record (summary and linear scan alike); False for
        any other opcode."""
        if op == _OP_SCHEMA:
            sch = _parse_schema(body)
            self.schemas[sch.id] = sch
            return True
        if op == _OP_CHANNEL:
            ch = _parse_channel(body)
            self.channels[ch.id] = ch
            return True
        return False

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
