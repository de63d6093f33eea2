"""The plant side's own record of what it applied: crash-safe, bounded, block-appended.

A recorder that is killed, frozen or starved loses samples of the bag; the arm got its
torque all the same. The plant side (``plant_sim`` and ``hardware_bridge``, through
:class:`ulel_sim.plant_base.PlantNodeBase`) therefore keeps its own account, one record per
sample it applied, in a file of the session folder (``plant_record.bin``), which
``ulel-analyze`` and ``ulel-report`` merge with the bag (:func:`merge_into_trace`).

File layout (little-endian; version 1)
--------------------------------------
``header``
    8 bytes magic ``ULELPREC``, ``u32`` version, ``u32`` header length ``H`` (bytes, the
    whole header, a multiple of 8), then a UTF-8 JSON object padded with spaces to ``H``:
    ``fields`` (the column names below), ``record_bytes`` (96), ``dt`` (s),
    ``modes`` (mode code -> name), ``block_records``, ``max_samples`` and ``info``.
``blocks``, each written with one ``write`` call
    16 bytes: magic ``BLK1``, ``u32`` record count ``n``, ``u32`` CRC-32 of the payload,
    ``u32`` 0; then the payload, ``n`` records of 12 ``float64``:
    ``k, wall_s, q_shoulder, q_elbow, qd_shoulder, qd_elbow, cmd_k, cmd_shoulder,
    cmd_elbow, u_shoulder, u_elbow, mode``.
``end``
    on a clean close, a block header with magic ``END1`` and ``n = 0``.

``k`` is the sample, ``wall_s`` the plant's monotonic clock when it chose the torque,
``q, qd`` the state the supervisor judged (rad, rad/s), ``cmd_k, cmd`` the newest valid
/torque_command it held (its step, N m; NaN before the first), ``u`` the torque applied over
the sample (N m, after the supervisor and the last-line limit), ``mode`` the supervisor's mode
(code into ``modes``).

A process killed mid-write leaves at most a torn last block: the reader stops at the first
short or CRC-failing block and keeps every block before it (``truncated`` then says so).
At most ``max_samples`` records are kept (the session's length; later ones are counted
in :attr:`PlantRecord.dropped`). A write error (disk full) stops the record (``error``),
never the plant. With ``background=True`` (the plant side in real time) the blocks are
written by a thread of their own: a ``write`` that the kernel throttles while the disk is
busy with other work blocked a real-time tick for 100 ms, a lost SYNC; the tick only hands
the block over, and at most :data:`MAX_QUEUED` blocks wait (more are dropped and counted).
Layer 0: numpy and :mod:`ulel_session.rt` only.
"""
from __future__ import annotations

import collections
import json
import os
import struct
import threading
import time
import zlib

import numpy as np

from ulel_session import rt

from .supervisor import Mode

MAGIC = b'ULELPREC'
VERSION = 1
FIELDS = ('k', 'wall_s', 'q_shoulder', 'q_elbow', 'qd_shoulder', 'qd_elbow', 'cmd_k',
          'cmd_shoulder', 'cmd_elbow', 'u_shoulder', 'u_elbow', 'mode')
COL = {f: i for i, f in enumerate(FIELDS)}
RECORD_BYTES = 8 * len(FIELDS)
MODES = tuple(m.value for m in Mode)
MODE_CODE = {m: float(i) for i, m in enumerate(Mode)}
#: modes in which the plant applied its safe torque
SAFE_MODE_NAMES = ('watchdog_safe', 'estopped', 'limit_tripped', 'faulted')
_BLOCK = struct.Struct('<4sIII')
FILE_NAME = 'plant_record.bin'
#: blocks waiting for the background writer at most (60 s at 250 records a block)
MAX_QUEUED = 60


class PlantRecord:
    """Writer of the record (see the module docstring).

    Parameters
    ----------
    path : str or path
        File to create (replaced if it exists).
    dt : float
        Sample time (s), stored in the header.
    max_samples : int
        At most this many records are written.
    block_records : int
        Records per block (one ``write`` each; 250 = 1 s at 250 Hz).
    info : dict
        Stored in the header (e.g. the node name, the mode).
    background : bool
        Write the blocks from a thread of their own (see the module docstring).
    """

    def __init__(self, path, dt: float, max_samples: int, block_records: int = 250,
                 info=None, background: bool = False):
        self.path = str(path)
        self._queue: collections.deque = collections.deque()
        self._queued = 0                      # records in the queue or being written
        self._wake = threading.Condition(threading.Lock())
        self._thread = None
        self._stop = False
        self.max_samples = int(max_samples)
        self.block_records = max(1, int(block_records))
        self.rows: list[tuple] = []
        self.written = 0
        self.dropped = 0
        self.blocks = 0
        self.error = None
        self.closed = False
        head = {'fields': list(FIELDS), 'record_bytes': RECORD_BYTES, 'dt': float(dt),
                'modes': list(MODES), 'block_records': self.block_records,
                'max_samples': self.max_samples, 'info': info or {}}
        text = json.dumps(head).encode()
        size = 16 + len(text)
        size += (-size) % 8
        header = MAGIC + struct.pack('<II', VERSION, size) + text.ljust(size - 16, b' ')
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND,
                          0o644)
        self._write(header)
        if background:
            self._thread = threading.Thread(target=self._run, name='ulel.record', daemon=True)
            self._thread.start()

    def add(self, k: int, q, qd, latest, u, mode) -> None:
        """One sample: ``latest`` the supervisor's newest command ``(k, u)`` or None,
        ``mode`` a :class:`~ulel_sim.supervisor.Mode`."""
        if (self.written + self._queued + len(self.rows) >= self.max_samples
                or self.error is not None):
            self.dropped += 1
            return
        if latest is None:
            ck, c0, c1 = -1.0, np.nan, np.nan
        else:
            ck, c = latest
            c0, c1 = c[0], c[1]
        self.rows.append((k, time.monotonic(), q[0], q[1], qd[0], qd[1], ck, c0, c1,
                          u[0], u[1], MODE_CODE[mode]))
        if len(self.rows) >= self.block_records:
            self.flush()

    def flush(self) -> None:
        """Append the held records as one block."""
        if not self.rows or self.error is not None:
            return
        payload = np.asarray(self.rows, dtype='<f8').tobytes()
        n = len(self.rows)
        self.rows = []
        block = _BLOCK.pack(b'BLK1', n, zlib.crc32(payload), 0) + payload
        if self._thread is None:
            self._append(block, n)
            return
        with self._wake:
            if len(self._queue) >= MAX_QUEUED:
                self.dropped += n
                return
            self._queue.append((block, n))
            self._queued += n
            self._wake.notify()

    def _append(self, block: bytes, n: int) -> None:
        if self._write(block):
            self.written += n
            self.blocks += 1

    def _run(self):
        rt.background_thread('ulel.record')
        while True:
            with self._wake:
                while not self._queue and not self._stop:
                    self._wake.wait()
                if not self._queue:
                    return
                block, n = self._queue[0]
            self._append(block, n)
            with self._wake:
                self._queue.popleft()
                self._queued -= n
                self._wake.notify_all()

    def close(self) -> None:
        """Flush, write the end marker, fsync, close (idempotent)."""
        if self.closed:
            return
        self.flush()
        if self._thread is not None:
            with self._wake:
                self._stop = True
                self._wake.notify_all()
            self._thread.join()
        self._write(_BLOCK.pack(b'END1', 0, 0, 0))
        self.closed = True
        try:
            os.fsync(self.fd)
        except OSError:
            pass
        os.close(self.fd)

    def _write(self, data: bytes) -> bool:
        if self.error is not None:
            return False
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self.fd, view):]
            return True
        except OSError as exc:
            self.error = f'{self.path}: {exc}'
            return False

    def diagnostic_values(self) -> dict:
        v = {'record_samples': self.written + self._queued + len(self.rows),
             'record_dropped': self.dropped}
        if self.error:
            v['record_error'] = self.error
        return v


def read_plant_record(path):
    """Read a record file.

    Returns
    -------
    (ndarray, dict)
        The records, shape (N, 12) (columns :data:`FIELDS`), every complete block in file
        order; and the header plus ``complete`` (the end marker was written),
        ``truncated`` (a torn or corrupt block ended the reading) and ``blocks``.

    Raises
    ------
    ValueError
        Not a plant record (magic, version or header).
    """
    with open(path, 'rb') as f:
        data = f.read()
    if len(data) < 16 or data[:8] != MAGIC:
        raise ValueError(f'{path}: not a plant record (magic)')
    version, size = struct.unpack_from('<II', data, 8)
    if version != VERSION or size < 16 or size > len(data):
        raise ValueError(f'{path}: plant record version {version}, header {size} bytes: '
                         f'not readable here')
    try:
        head = json.loads(data[16:size].decode())
    except ValueError as exc:
        raise ValueError(f'{path}: plant record header: {exc}') from None
    rb = int(head.get('record_bytes', RECORD_BYTES))
    if rb != RECORD_BYTES or list(head.get('fields', [])) != list(FIELDS):
        raise ValueError(f'{path}: plant record of another layout ({rb} bytes a record)')
    parts, pos, complete, truncated, blocks = [], size, False, False, 0
    while pos < len(data):
        if pos + _BLOCK.size > len(data):
            truncated = True
            break
        magic, n, crc, _ = _BLOCK.unpack_from(data, pos)
        if magic == b'END1':
            complete = True
            break
        end = pos + _BLOCK.size + n * rb
        if magic != b'BLK1' or end > len(data):
            truncated = True
            break
        payload = data[pos + _BLOCK.size:end]
        if zlib.crc32(payload) != crc:
            truncated = True
            break
        parts.append(np.frombuffer(payload, dtype='<f8').reshape(n, len(FIELDS)))
        blocks += 1
        pos = end
    rec = np.concatenate(parts) if parts else np.zeros((0, len(FIELDS)))
    return rec, dict(head, complete=complete, truncated=truncated, blocks=blocks)


def merge_into_trace(tr, rec, head):
    """Fill what the bag lacks from the plant's record; say where each series came from.

    The applied torque ``tr.u_applied`` (and ``q``, ``qd``) of a sample the bag does not have
    (NaN: a lost or unrecorded message, or past the recording's end) is taken from the
    record; a record longer than the bag extends the trace (the controller's series of
    those samples stay NaN).

    Parameters
    ----------
    tr : ulel_session.trace.Trace
        From the bag (modified in place, or replaced when extended).
    rec, head : the result of :func:`read_plant_record`.

    Returns
    -------
    (Trace, dict)
        The trace and the account: ``samples``, ``complete``, ``truncated``,
        ``first_missing`` (the first sample missing from the record, None), ``safe_samples``
        and ``mode_samples`` (by mode name), ``max_abs_u`` (N m per joint),
        ``filled_from_record`` (``u_applied``, ``q``, ``qd``: samples taken from it) and
        ``sources`` (series -> ``'bag'``, ``'plant record'`` or ``'bag + plant record'``).
    """
    from dataclasses import fields, replace
    k = rec[:, COL['k']].astype(np.int64) if len(rec) else np.zeros(0, np.int64)
    ok = k >= 0
    k, rec = k[ok], rec[ok]
    n_rec = int(k.max()) + 1 if len(k) else 0
    n = len(tr.t)
    if n_rec > n:                    # the bag ends early (recorder killed or starved)
        grow = n_rec - n
        dt = float(head.get('dt') or (tr.t[1] - tr.t[0] if n > 1 else 0.004))
        kw = {}
        for f in fields(tr):
            a = getattr(tr, f.name)
            if f.name == 't':
                kw['t'] = np.arange(n_rec) * dt
            elif isinstance(a, np.ndarray) and a.shape[:1] == (n,):
                pad = np.full((grow,) + a.shape[1:], 0.0 if f.name == 'increment' else np.nan)
                kw[f.name] = np.concatenate([a, pad])
        tr = replace(tr, **kw)
        n = n_rec
    have = np.zeros(n, bool)
    have[k[k < n]] = True
    filled = {}
    for name, cols in (('u_applied', ('u_shoulder', 'u_elbow')),
                       ('q', ('q_shoulder', 'q_elbow')), ('qd', ('qd_shoulder', 'qd_elbow'))):
        a = getattr(tr, name)
        vals = np.full((n, 2), np.nan)
        vals[k[k < n]] = rec[k < n][:, [COL[c] for c in cols]]
        gap = ~np.all(np.isfinite(a), axis=1) & have
        a[gap] = vals[gap]
        filled[name] = int(gap.sum())
    sources = {}
    for name in ('u_applied', 'q', 'qd'):
        m = filled[name]
        sources[name] = 'bag' if m == 0 else 'plant record' if m == n else \
            'bag + plant record'
    modes = list(head.get('modes') or MODES)
    codes = rec[:, COL['mode']].astype(int) if len(rec) else np.zeros(0, int)
    by_mode = {modes[c] if 0 <= c < len(modes) else str(c): int((codes == c).sum())
               for c in np.unique(codes)}
    missing = np.flatnonzero(~have)
    u = rec[:, [COL['u_shoulder'], COL['u_elbow']]]
    account = {
        'samples': int(have.sum()), 'complete': bool(head.get('complete')),
        'truncated': bool(head.get('truncated')),
        'first_missing': int(missing[0]) if len(missing) else None,
        'safe_samples': int(sum(v for m, v in by_mode.items() if m in SAFE_MODE_NAMES)),
        'mode_samples': by_mode,
        'max_abs_u': np.abs(u).max(axis=0).tolist() if len(u) else None,
        'filled_from_record': filled, 'sources': sources}
    return tr, account
