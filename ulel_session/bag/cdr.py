"""The one CDR fast path: fields read straight from little-endian CDR bytes (no rclpy).

Used by the session reader (:mod:`ulel_session.bag_trace`), the recorder and the live view
to avoid a full rclpy deserialization per message. Every parser returns ``None`` when the
bytes are not plain little-endian CDR of the expected shape, so the caller falls back to
rclpy (:func:`ulel_session.bag.decode`).
"""
from __future__ import annotations

import struct
from typing import Callable, Optional

import numpy as np

_U32 = struct.Struct('<I')
#: builtin_interfaces/Time in little-endian CDR (sec int32, nanosec uint32)
STAMP = struct.Struct('<iI')
_F64 = struct.Struct('<d')


def _is_le_cdr(b: bytes) -> bool:
    return len(b) >= 12 and b[0] == 0 and b[1] == 1


def stamp_ns(b: bytes) -> Optional[int]:
    """``builtin_interfaces/Time`` at the start of a message (``Header.stamp`` of a
    JointState, ``clock`` of a rosgraph_msgs/Clock) in ns, or ``None``."""
    if not _is_le_cdr(b):
        return None
    sec, nsec = STAMP.unpack_from(b, 4)
    if sec < 0 or nsec >= 1_000_000_000:
        return None
    return sec * 1_000_000_000 + nsec


def fma(b: bytes):
    """Parse a Float64MultiArray: ``(layout key, float64 view)`` or ``None``.

    The key is ``((label, size, stride), ..., data_offset)`` (labels as bytes); the view is
    a read-only ``(count,)`` array on ``b``.
    """
    parsed = fma_data_offset(b)
    if parsed is None:
        return None
    key, pos, count = parsed
    return key, np.frombuffer(b, dtype='<f8', count=count, offset=pos)


def scan_float64_multi_array(b) -> tuple[list, int, int, int]:
    """The one parser of a little-endian CDR std_msgs/Float64MultiArray: ``(dims, data_offset,
    pos, count)``, ``dims`` a list of ``(label bytes, size, stride)``, ``data_offset`` the
    layout field, ``pos`` the byte offset of ``data[0]`` in ``b`` and ``count`` the number of
    values. Raises ``ValueError`` saying why when ``b`` is not one (the values may not fit in
    ``b``: callers check ``pos + 8 * count`` against the length they require).
    Used by :func:`fma_data_offset` (bags) and :func:`ulel_session.wire.parse_cdr_float64_multi_array`
    (any writer on the graph)."""
    if len(b) < 16 or b[0] != 0 or b[1] != 1:
        raise ValueError('not little-endian CDR')
    try:
        u32 = _U32.unpack_from
        ndim = u32(b, 4)[0]
        if ndim > 64:
            raise ValueError(f'{ndim} dims')
        pos = 8
        dims = []
        for _ in range(ndim):
            pos += -(pos - 4) % 4
            n = u32(b, pos)[0]
            label = bytes(b[pos + 4:pos + 3 + n]) if n else b''
            pos += 4 + n
            pos += -(pos - 4) % 4
            size, stride = u32(b, pos)[0], u32(b, pos + 4)[0]
            pos += 8
            dims.append((label, size, stride))
        pos += -(pos - 4) % 4
        data_offset = u32(b, pos)[0]
        count = u32(b, pos + 4)[0]
    except struct.error as exc:
        raise ValueError(f'truncated ({exc})') from None
    pos += 8
    aligned = pos + (-(pos - 4)) % 8           # data[0] is 8-aligned
    # rclpy pads an empty array to that alignment as well; another writer may not
    if count or aligned <= len(b):
        pos = aligned
    return dims, data_offset, pos, count


def fma_data_offset(b: bytes):
    """``(layout key, byte offset of data[0], count)`` of a Float64MultiArray that fills
    ``b`` exactly, or ``None``."""
    try:
        dims, data_offset, pos, count = scan_float64_multi_array(b)
    except ValueError:
        return None
    if pos + 8 * count != len(b):
        return None
    return tuple(dims) + (data_offset,), pos, count


def joint_state(b: bytes):
    """Parse a JointState: ``(stamp ns, names, position, velocity, effort)`` or ``None``."""
    if not _is_le_cdr(b):
        return None
    try:
        u32 = _U32.unpack_from
        sec, nsec = STAMP.unpack_from(b, 4)
        pos = 12
        n = u32(b, pos)[0]
        pos += 4 + n                                    # frame_id
        pos += -(pos - 4) % 4
        count = u32(b, pos)[0]
        pos += 4
        names = []
        for _ in range(count):
            pos += -(pos - 4) % 4
            n = u32(b, pos)[0]
            names.append(b[pos + 4:pos + 3 + n].decode())
            pos += 4 + n
        seqs = []
        for _ in range(3):
            pos += -(pos - 4) % 4
            count = u32(b, pos)[0]
            pos += 4
            if count:
                pos += -(pos - 4) % 8
            seqs.append(np.frombuffer(b, dtype='<f8', count=count, offset=pos))
            pos += 8 * count
    except (struct.error, ValueError, UnicodeDecodeError):
        return None
    if pos != len(b):
        return None
    return sec * 1_000_000_000 + nsec, names, seqs[0], seqs[1], seqs[2]


def fma_meaning(prefix: bytes) -> np.ndarray:
    """True at the bytes of a Float64MultiArray's CDR up to its data (encapsulation,
    layout, data count) that are not alignment padding: rclpy's serializer leaves the
    padding undefined, the graph's writers zero it. Raises ``ValueError`` if ``prefix``
    is not one."""
    dims, _, pos, _ = scan_float64_multi_array(prefix + bytes(8))
    meaning = np.ones(len(prefix), dtype=bool)
    at = 8
    for label, _, _ in dims:
        at += -(at - 4) % 4
        at += 4 + len(label) + 1                       # length, label, NUL
        gap = -(at - 4) % 4
        meaning[at:at + gap] = False
        at += gap + 8                                  # size, stride
    meaning[at + 8:pos] = False                        # after data_offset and count
    return meaning


def joint_state_shape(b: bytes):
    """Where a JointState's bytes vary from message to message of one writer:
    ``(size, fixed, effort_at)`` with ``fixed`` (size,) True at the bytes that must repeat
    (everything but the stamp, the three arrays' values and the alignment padding, which
    rclpy's serializer leaves undefined) and ``effort_at`` the byte offset of ``effort[0]``;
    or ``None`` (not little-endian CDR of a JointState)."""
    if joint_state(b) is None:
        return None
    fixed = np.ones(len(b), dtype=bool)
    fixed[4:12] = False                                 # stamp
    u32 = _U32.unpack_from

    def align(pos, n):
        gap = -(pos - 4) % n
        fixed[pos:pos + gap] = False
        return pos + gap
    pos = 12
    pos += 4 + u32(b, pos)[0]                           # frame_id
    pos = align(pos, 4)
    count = u32(b, pos)[0]
    pos += 4
    for _ in range(count):
        pos = align(pos, 4)
        pos += 4 + u32(b, pos)[0]
    at = []
    for _ in range(3):
        pos = align(pos, 4)
        count = u32(b, pos)[0]
        pos += 4
        if count:
            pos = align(pos, 8)
        at.append(pos)
        fixed[pos:pos + 8 * count] = False
        pos += 8 * count
    return len(b), fixed, at[2]


class SampleTime:
    """Log time of a lockstep recording: each message's own sample (sim) time.

    rosbag2 with ``use_sim_time`` stamps a message with the latest ``/clock``; a recorder
    draining several topics in batches would then stamp a whole batch with one time. Here a
    message that carries its sample is stamped with it exactly (JointState / Clock stamp,
    ``step * dt`` of a step-indexed Float64MultiArray); any other message (diagnostics,
    e-stop, ``/session/done``) gets the latest sim time seen, i.e. it follows ``/clock``.

    Parameters
    ----------
    period_ns : int
        Sample time ``dt`` in ns.
    """

    __slots__ = ('period_ns', 'now', '_fma_cache')

    def __init__(self, period_ns: int):
        self.period_ns = int(period_ns)
        self.now = 0
        self._fma_cache = {}

    def for_type(self, type_name: str) -> Callable[[bytes], int]:
        """A function ``data -> log time ns`` for messages of ``type_name``."""
        if type_name in ('sensor_msgs/msg/JointState', 'rosgraph_msgs/msg/Clock'):
            return self._stamped
        if type_name == 'std_msgs/msg/Float64MultiArray':
            cache = {}
            return lambda b: self._stepped(b, cache)
        return self._latest

    def _advance(self, t: int) -> int:
        if t > self.now:
            self.now = t
        return t

    def _latest(self, b: bytes) -> int:
        return self.now

    def _stamped(self, b: bytes) -> int:
        t = stamp_ns(b)
        return self.now if t is None else self._advance(t)

    def _stepped(self, b: bytes, cache: dict) -> int:
        # The offset of data[0] only depends on the layout, fixed per topic: cached by size.
        n = len(b)
        off = cache.get(n)
        if off is None:
            parsed = fma_data_offset(b)
            if parsed is None or parsed[2] == 0:
                return self.now
            off = cache[n] = parsed[1]
        s = _F64.unpack_from(b, off)[0]
        if not (0.0 <= s < 2.0 ** 52) or s != int(s):
            return self.now
        return self._advance(int(s) * self.period_ns)
