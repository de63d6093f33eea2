"""The one reader that gives each message's writer GID under every rclpy executor: the
plant side's readers (``ulel_sim.plant_base``: /estop, /torque_command, /reference,
/disturbance) and the controller/PSO side's (:func:`ulel_session.authority.create_gid_subscription`,
:class:`~ulel_session.authority.EstopReaders`, :class:`~ulel_session.authority.LockedReader`).

rclpy Jazzy's MessageInfo has no ``publisher_gid``; the reader gets it by taking the
serialized message with ``rcl_take_serialized_message`` (ctypes,
``ulel_session.rcl_take._ctypes_take``). A subclass of the subscription handle does not
work: rclpy's C++ ``EventsExecutor`` (the graph's default executor, ``ULEL_EXECUTOR``)
calls the handle's C++ ``take_message`` directly and fails on that subclass
(``SystemError: null argument to internal routine`` at the first message), and the
single-threaded executor costs the lockstep loop about half its speed (30 s lockstep
session: plant loop 9.6 s against 5.0 s).

:class:`GidReader` is a ``rclpy.waitable.Waitable`` owning a plain rcl subscription: both
executors drive a waitable through Python (``add_to_wait_set`` / ``is_ready`` /
``take_data`` / ``execute``; the EventsExecutor registers the subscription's new-message
callback and pokes the waitable), so the take is ours: the ctypes take with the
full ``rmw_message_info_t``. Samples the EventsExecutor marked read when it registered its
callback are taken by the ordinary take (``publisher_gid`` None: a writer lock accepts them
only from a sole matched writer), and a wall timer per node (:data:`POLL_PERIOD`) drains
every reader as a safety net: under load the EventsExecutor was seen never to signal samples
that arrived before it registered (a lost start of a look-ahead stream), so such a sample is
late by at most the period, never lost (``poll=True``). The data readers hand the CDR bytes
as they are (:func:`raw_bytes`) to the wire decoders (:mod:`ulel_session.wire`: a fast path
for the graph's own layouts, the full checks for any other writer).
"""
from __future__ import annotations

import struct

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.serialization import deserialize_message
from rclpy.qos import QoSProfile
from rclpy.type_support import check_is_valid_msg_type
from rclpy.waitable import NumberOfEntities, Waitable

from . import rcl_take

#: period of the safety-net poll of a node's GID readers (s)
POLL_PERIOD = 0.05


def raw_bytes(buf: bytes) -> bytes:
    """The parse hook of the data readers: the CDR bytes as they are (the wire decoders
    read them, :meth:`ulel_session.wire.ArrayLayout.decode`)."""
    return buf


class GidReader(Waitable):
    """A subscription as a waitable whose ``callback(msg, info)`` gets
    ``info['publisher_gid']`` (hex str; None for a sample taken without it, see the module
    docstring). Looks like a Subscription to the rest of the code: ``topic_name``,
    ``get_publisher_count()``, ``handle``, ``msg_type``, ``take()``.

    Parameters
    ----------
    node : rclpy.node.Node
    msg_type, topic, qos_profile
        As ``create_subscription`` (an int depth: reliable volatile keep-last).
    callback : callable(msg, info: dict)
    event_callbacks : SubscriptionEventCallbacks, optional
        QoS event handlers (e.g. :func:`ulel_session.authority.qos_event_callbacks`).
    parse : callable(bytes), optional
        Turns the CDR bytes into the message given to ``callback`` (default:
        ``deserialize_message``; :func:`raw_bytes` for the data topics).
    callback_group : rclpy.callback_groups.CallbackGroup, optional
    poll : bool
        Also drained by the node's safety-net poll timer (module docstring); the
        controller/PSO side's readers use it (as before the merge). The plant side's do
        not: with it, plant readers outlived ``destroy_node`` in a test process (later tests
        saw extra matched subscriptions); the cause is not pinned down yet.
    """

    def __init__(self, node, msg_type, topic: str, callback, qos_profile,
                 event_callbacks=None, parse=None, callback_group=None, poll: bool = False):
        if callback_group is None:
            callback_group = node.default_callback_group
        super().__init__(callback_group)
        if isinstance(qos_profile, int):
            qos_profile = QoSProfile(depth=qos_profile)
        check_is_valid_msg_type(msg_type)       # imports the type support
        self.node = node
        self.msg_type = msg_type
        self.topic = topic
        self.callback = callback
        self.parse = parse
        self.qos_profile = qos_profile
        with node.handle:
            self.handle = _rclpy.Subscription(node.handle, msg_type, topic,
                                              qos_profile.get_c_qos_profile())
        self._t = rcl_take._ctypes_take()
        self._buf = self._t.buffer() if self._t else None
        self._info = self._t.MessageInfo() if self._t else None
        self._index = None
        self._ready = False
        self.removed = False
        #: executors holding this waitable (the EventsExecutor enters it while it has the
        #: subscription's callback registered, and exits when it has cleared it)
        self._held = 0
        self._free_pending = False
        #: held around a take when set (a reader taken from two threads: one buffer)
        self.take_lock = None
        self.polled = 0                  # messages the safety-net poll delivered
        node.add_waitable(self)
        self.event_handlers = (event_callbacks.create_event_handlers(
            callback_group, self.handle, topic) if event_callbacks else [])
        for h in self.event_handlers:
            node.add_waitable(h)
        if poll:
            _watch(node, self)

    # ------------------------------------------------------------------ endpoint API

    @property
    def topic_name(self) -> str:
        with self.handle:
            return self.handle.get_topic_name()

    def get_publisher_count(self) -> int:
        if self.handle is None:
            return 0
        with self.handle:
            return self.handle.get_publisher_count()

    def take(self, fast: bool = False):
        """``(msg, info)`` of the next queued message, or None. ``fast``: the GID take
        only, with the GIL held (no plain take after an empty one: a tick's poll; what it
        leaves, the executor takes)."""
        if self.take_lock is None:
            return self._take(fast)
        with self.take_lock:
            return self._take(fast)

    def _take(self, fast=False):
        if self.handle is None:
            return None
        with self.handle:
            if self._t:
                got = rcl_take._take_with_gid(self._t, self.handle, self._buf, self._info,
                                              self.msg_type, True, keep_gil=fast)
                if got is not None:
                    data, info = got
                    msg = None
                    if self.parse is not None:
                        try:
                            msg = self.parse(data)
                        except (ValueError, struct.error):
                            msg = None
                    if msg is None:
                        msg = deserialize_message(data, self.msg_type)
                    return msg, info
                if fast:
                    return None
            got = self.handle.take_message(self.msg_type, False)
        if got is None:
            return None
        msg, info = got
        info = dict(info)
        info['publisher_gid'] = rcl_take.message_gid(info)
        return msg, info

    def remove(self):
        """Stop delivering (the waitables leave the node); the rcl subscription stays until
        :meth:`destroy`, so an executor that still holds a ready event for it (the
        EventsExecutor's queue) finds a live handle. Call :meth:`destroy` later (a timer
        period after), from the executor thread."""
        if self.removed:
            return
        self.removed = True
        readers = getattr(self.node, '_ulel_gid_readers', [])
        if self in readers:
            readers.remove(self)
        for w in [self] + list(self.event_handlers):
            try:
                self.node.remove_waitable(w)
            except ValueError:
                pass

    def destroy(self):
        """Remove (if not yet) and free the rcl subscription and the buffer: now, or when
        the last executor holding this waitable lets it go.

        The EventsExecutor learns of a removal only when its queue runs (a stop right
        after :meth:`remove`, or a loaded executor, leaves that for later) and then clears
        the callback it set on the rcl subscription; freed before that, the clear fails
        ("subscription's implementation is invalid"), its bookkeeping is left half done
        and its shutdown aborts the process (``std::terminate``) or crashes it."""
        self.remove()
        if self.handle is None:
            return
        if self._held:
            self._free_pending = True
            return
        self._free()

    def _free(self):
        for h in self.event_handlers:
            h.destroy()
        self.handle.destroy_when_not_in_use()
        self.handle = None
        buf, self._buf = self._buf, None
        if buf is not None:
            self._t.rcutils.rcutils_uint8_array_fini(self._t.byref(buf))

    # ------------------------------------------------------------------ Waitable

    def __enter__(self):
        self._held += 1
        if self.handle is not None:
            self.handle.__enter__()

    def __exit__(self, t, v, tb):
        self._held -= 1
        if self.handle is not None:
            self.handle.__exit__(t, v, tb)
            if self._free_pending and not self._held:
                self._free()

    def get_num_entities(self):
        return NumberOfEntities(num_subs=1)

    def add_to_wait_set(self, wait_set):
        if self.handle is not None:
            with self.handle:
                self._index = wait_set.add_subscription(self.handle)

    def is_ready(self, wait_set):
        if self.removed:                 # an event queued before the removal: a no-op take
            return True
        if self._index is not None and wait_set.is_ready('subscription', self._index):
            self._ready = True
        return self._ready

    def take_data(self):
        # take whatever is queued, ready flag or not: the EventsExecutor calls this on the
        # subscription's new-message event without a wait set in which it shows ready (a
        # take gated on is_ready left every sample to the 50 ms poll)
        self._ready = False
        return None if self.removed else self.take()

    async def execute(self, taken_data):
        if taken_data is not None and not self.removed:
            self.callback(taken_data[0], taken_data[1])


def _watch(node, reader):
    """The safety net (module docstring): one wall timer per node takes what its GID
    readers hold every :data:`POLL_PERIOD` (a take that finds nothing costs a few us)."""
    readers = getattr(node, '_ulel_gid_readers', None)
    if readers is None:
        readers = node._ulel_gid_readers = []

        def poll():
            for r in list(readers):
                while not r.removed:
                    got = r.take()
                    if got is None:
                        break
                    r.polled += 1
                    r.callback(got[0], got[1])
        node.create_timer(POLL_PERIOD, poll)
    readers.append(reader)
