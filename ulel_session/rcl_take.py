"""The writer GID of a message: ``rcl_take_serialized_message`` through ctypes on librcl.

rclpy 7.1 (Jazzy) gives no ``publisher_gid`` in a message's info (only timestamps and
sequence numbers), so the GID readers (:class:`ulel_session.gid_reader.GidReader`) take each
message themselves with this. Shared by :mod:`ulel_session.gid_reader` and
:mod:`ulel_session.authority`; rclpy is imported inside the functions only, so importing this
module is rclpy-free.
"""
from __future__ import annotations

from .authority_core import gid_hex


_TAKE = None          # the ctypes take (or False when librcl cannot be loaded)


def _ctypes_take():
    """The ctypes binding of ``rcl_take_serialized_message`` (cached; False if absent)."""
    global _TAKE
    if _TAKE is not None:
        return _TAKE
    try:
        _TAKE = _CTake()
    except (OSError, AttributeError):
        _TAKE = False
    return _TAKE


class _CTake:
    """ctypes structures of rcl/rmw (Jazzy: ``RMW_GID_STORAGE_SIZE`` 16)."""

    def __init__(self):
        import ctypes
        import ctypes.util
        import os

        import rclpy
        c = ctypes
        here = os.path.dirname(os.path.dirname(os.path.abspath(rclpy.__file__)))
        libdirs = [os.path.dirname(os.path.dirname(here)), os.path.join(here, 'ros_rclpy.libs')]

        def load(name):
            for d in libdirs:
                p = os.path.join(d, f'lib{name}.so')
                if os.path.exists(p):
                    return c.CDLL(p)
            return c.CDLL(ctypes.util.find_library(name) or f'lib{name}.so')

        self.rcl = load('rcl')
        self.rcutils = load('rcutils')

        class Allocator(c.Structure):
            _fields_ = [('allocate', c.c_void_p), ('deallocate', c.c_void_p),
                        ('reallocate', c.c_void_p), ('zero_allocate', c.c_void_p),
                        ('state', c.c_void_p)]

        class Uint8Array(c.Structure):
            _fields_ = [('buffer', c.POINTER(c.c_uint8)), ('buffer_length', c.c_size_t),
                        ('buffer_capacity', c.c_size_t), ('allocator', Allocator)]

        class Gid(c.Structure):
            _fields_ = [('implementation_identifier', c.c_char_p),
                        ('data', c.c_uint8 * 16)]

        class MessageInfo(c.Structure):
            _fields_ = [('source_timestamp', c.c_int64), ('received_timestamp', c.c_int64),
                        ('publication_sequence_number', c.c_uint64),
                        ('reception_sequence_number', c.c_uint64),
                        ('publisher_gid', Gid), ('from_intra_process', c.c_bool)]

        self.Uint8Array, self.MessageInfo = Uint8Array, MessageInfo
        self.rcutils.rcutils_get_default_allocator.restype = Allocator
        # rmw_serialized_message_init/fini are macros of these
        self.rcutils.rcutils_uint8_array_init.argtypes = [c.POINTER(Uint8Array), c.c_size_t,
                                                          c.POINTER(Allocator)]
        self.rcutils.rcutils_uint8_array_fini.argtypes = [c.POINTER(Uint8Array)]
        self.rcl.rcl_take_serialized_message.argtypes = [
            c.c_void_p, c.POINTER(Uint8Array), c.POINTER(MessageInfo), c.c_void_p]
        self.rcl.rcl_take_serialized_message.restype = c.c_int
        self.reset_error = self.rcutils.rcutils_reset_error
        # the same two functions called with the GIL held (a take never blocks): the plant
        # side's take on its tick thread must not hand the GIL to another thread twice per
        # reader and wait to get it back (``_take_with_gid(..., keep_gil=True)``)
        self.take_gil = c.PyDLL(self.rcl._name).rcl_take_serialized_message
        self.take_gil.argtypes = self.rcl.rcl_take_serialized_message.argtypes
        self.take_gil.restype = c.c_int
        self.reset_error_gil = c.PyDLL(self.rcutils._name).rcutils_reset_error
        self.string_at = c.string_at
        self.byref = c.byref

    def buffer(self, capacity: int = 256):
        buf = self.Uint8Array()
        alloc = self.rcutils.rcutils_get_default_allocator()
        if self.rcutils.rcutils_uint8_array_init(self.byref(buf), capacity, self.byref(alloc)):
            raise MemoryError('rcutils_uint8_array_init failed')
        return buf


RCL_RET_OK = 0
RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401


def _take_with_gid(take, impl, buf, info, msg_type, raw, keep_gil: bool = False):
    """One message of ``impl`` (``_rclpy.Subscription``) with its full message info, or
    None when there is none; ``keep_gil``: the call does not release the GIL."""
    fn = take.take_gil if keep_gil else take.rcl.rcl_take_serialized_message
    ret = fn(impl.pointer, take.byref(buf), take.byref(info), None)
    if ret != RCL_RET_OK:
        (take.reset_error_gil if keep_gil else take.reset_error)()
        if ret == RCL_RET_SUBSCRIPTION_TAKE_FAILED:
            return None
        raise RuntimeError(f'rcl_take_serialized_message failed ({ret})')
    data = take.string_at(buf.buffer, buf.buffer_length)
    if not raw:
        from rclpy.serialization import deserialize_message
        data = deserialize_message(data, msg_type)
    none = 2**64 - 1
    seq, rseq = info.publication_sequence_number, info.reception_sequence_number
    return data, {'source_timestamp': info.source_timestamp,
                  'received_timestamp': info.received_timestamp,
                  'publication_sequence_number': None if seq == none else seq,
                  'reception_sequence_number': None if rseq == none else rseq,
                  'publisher_gid': bytes(info.publisher_gid.data).hex()}


def message_gid(info) -> str | None:
    """The writer GID (hex) of a message's info dict, or None."""
    g = info.get('publisher_gid') if info else None
    if g is None or isinstance(g, str):
        return g
    return gid_hex(getattr(g, 'data', g))
