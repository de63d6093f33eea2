"""Command authority: who may stop the arm, who may command it.

Two parts: the pure one is :mod:`ulel_session.authority_core` (re-exported here), so that
the rclpy-free supervisor imports it without this module's rclpy helpers:

**Pure** (no rclpy; unit-tested alone): :class:`EstopBook` (the e-stop per source) and
:class:`WriterLock` (the single-writer rule of a command topic), described there.

**rclpy helpers** (rclpy imported lazily, inside the functions)

* :func:`create_gid_subscription` - a subscription whose ``(msg, info)`` callback gets
  ``info['publisher_gid']`` (hex str). rclpy Jazzy 7.1.x does not give it: its MessageInfo
  dict has only ``source_timestamp``, ``received_timestamp``, ``publication_sequence_number``
  and ``reception_sequence_number`` (``_rclpy_pybind11`` ``Subscription.take_message``;
  ``publisher_gid`` came with ros2/rclpy#1466, rolling, June 2025). So the reader takes
  the serialized message itself with ``rcl_take_serialized_message`` (ctypes on
  ``librcl``), which fills the full ``rmw_message_info_t`` (GID included), and
  deserializes it with
  :func:`rclpy.serialization.deserialize_message`. The reader is a Waitable of the node
  (the C++ EventsExecutor takes a plain Subscription's messages in C++, out of reach;
  Waitables it runs through their Python ``take_data``). When ``librcl`` cannot be loaded
  it falls back to the plain take and ``publisher_gid`` is ``None``.
* :func:`writer_gids` - the GIDs (hex) and node names of a topic's writers, from the graph
  (``get_publishers_info_by_topic``; ``endpoint_gid`` is the same 16 bytes).
* :class:`EstopReaders` - the e-stop of one node: three ``/estop`` readers (reliable
  transient-local, reliable volatile, best-effort volatile: between them every writer QoS
  is matched, ``ros2 topic pub --once`` (reliable volatile) and best-effort included), a
  message heard by several readers counted once (dedupe on GID and publication sequence
  number), the ``~/estop`` service (``std_srvs/Trigger``: assert only; re-arm stays
  ``~/rearm``, which is the node's), incompatible-QoS events on /estop reported and
  latched as a stop.
* :func:`qos_event_callbacks` - ``SubscriptionEventCallbacks`` / ``PublisherEventCallbacks``
  whose incompatible-QoS handler reports the topic and policy (the nodes raise an ERROR in
  /diagnostics; on /estop it is also a stop).
* :class:`LockedReader` - a :class:`WriterLock` wired to a :func:`create_gid_subscription`.
"""
from __future__ import annotations

import collections
import contextlib
import time

# the pure part (no rclpy) lives in authority_core; its names are part of this module's API
from .authority_core import (SAFETY_TOPICS, SERVICE_SOURCE, UNIDENTIFIED,  # noqa: F401
                             EstopBook, EstopSource, WriterLock, gid_hex, qos_source)
# the GID take (ctypes on librcl) is shared with ulel_session.gid_reader
from .rcl_take import (RCL_RET_OK, RCL_RET_SUBSCRIPTION_TAKE_FAILED,  # noqa: F401
                       _ctypes_take, _take_with_gid, message_gid)


# ====================================================================== rclpy helpers
# Everything below imports rclpy inside the functions: importing this module is rclpy-free.

def create_gid_subscription(node, msg_type, topic: str, callback, qos_profile,
                            event_callbacks=None, callback_group=None, raw: bool = False):
    """A subscription whose ``callback(msg, info)`` gets the writer GID as
    ``info['publisher_gid']`` (hex str; None when ``librcl`` could not be loaded): a
    :class:`ulel_session.gid_reader.GidReader` (a Waitable of ``node``, not in
    ``node.subscriptions``; ``reader.destroy()`` removes it), the reader the plant side
    uses too. ``raw``: the callback gets the CDR bytes (the wire decoders read them;
    no message object is built).
    """
    from .gid_reader import GidReader, raw_bytes
    return GidReader(node, msg_type, topic, callback, qos_profile,
                     event_callbacks=event_callbacks or _no_events(),
                     callback_group=callback_group, poll=True,
                     parse=raw_bytes if raw else None)


def _no_events():
    from rclpy.event_handler import SubscriptionEventCallbacks
    return SubscriptionEventCallbacks()


def writer_gids(node, topic: str) -> dict[str, str]:
    """``{gid hex: 'namespace/node'}`` of the writers of ``topic`` in the graph."""
    out = {}
    for info in node.get_publishers_info_by_topic(topic):
        ns = info.node_namespace.rstrip('/')
        out[gid_hex(info.endpoint_gid)] = f'{ns}/{info.node_name}'
    return out


def qos_event_callbacks(topic: str, report, publisher: bool = False):
    """Event callbacks whose incompatible-QoS handler calls ``report(topic, text)``.

    Parameters
    ----------
    topic : str
    report : callable(str, str)
        Called with the topic and a one-line description (policy and total count).
    publisher : bool
        ``PublisherEventCallbacks`` (else ``SubscriptionEventCallbacks``).
    """
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks

    def on_incompatible(event):
        try:
            from rclpy.qos import qos_policy_name_from_kind
            policy = qos_policy_name_from_kind(event.last_policy_kind)
        except Exception:   # pragma: no cover - older rclpy
            policy = str(getattr(event, 'last_policy_kind', '?'))
        side = 'offered' if publisher else 'requested'
        report(topic, f'{topic}: incompatible QoS ({side} {policy}, '
                      f'{event.total_count} in all): that endpoint is not heard')

    if publisher:
        return PublisherEventCallbacks(incompatible_qos=on_incompatible,
                                       use_default_callbacks=False)
    return SubscriptionEventCallbacks(incompatible_qos=on_incompatible,
                                      use_default_callbacks=False)


def unheard_writers(node, topic: str, profiles) -> list[str]:
    """Writers of ``topic`` (``'node(gid8)'``) whose QoS matches none of ``profiles``."""
    from rclpy.qos import QoSCompatibility, qos_check_compatible
    out = []
    for info in node.get_publishers_info_by_topic(topic):
        if all(qos_check_compatible(info.qos_profile, p)[0] == QoSCompatibility.ERROR
               for p in profiles):
            out.append(f'{info.node_name}({gid_hex(info.endpoint_gid)[:8]})')
    return out


def estop_qos_profiles():
    """The three /estop reader profiles: ``{name: QoSProfile}``."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    rel, be = ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT
    tl, vol = DurabilityPolicy.TRANSIENT_LOCAL, DurabilityPolicy.VOLATILE
    return {name: QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=r,
                             durability=d)
            for name, r, d in (('reliable_transient_local', rel, tl),
                               ('reliable_volatile', rel, vol),
                               ('best_effort_volatile', be, vol))}


def _dedupe_key(info) -> tuple:
    """One message's identity across the e-stop readers: (writer GID, sequence number,
    source timestamp)."""
    return (message_gid(info), info.get('publication_sequence_number'),
            info.get('source_timestamp'))


class EstopReaders:
    """The e-stop inputs of one node (see the module docstring).

    Parameters
    ----------
    node : rclpy.node.Node
    on_stop : callable(source: str, detail: str), optional
        Called when a stop is newly latched (the node zeroes its output, logs, counts).
    on_qos_error : callable(topic: str, text: str), optional
        Called on an incompatible-QoS event of an /estop reader (after it latched a stop).
    topic : str
    service : bool
        Create the ``~/estop`` Trigger service.
    start : bool
        Create the readers and the service now; False: at :meth:`start` (the book works
        from the start either way). A node with many endpoints creates them once its data
        endpoints are matched, so that their discovery does not delay the data streams'.
    latched_gid : bool
        The transient-local reader is a GID reader too (polled by the safety net, so a stop
        latched before the executor ran is still taken, attributed to its writer). The
        plant side uses it (its other readers are GID readers on the same poll); the
        controller and PSO keep a plain subscription there (a transient-local GID reader
        stalled their other readers under the EventsExecutor, see :meth:`start`).
    lock : threading.RLock, optional
        Held while a message is applied (the node's own lock: the plant side's tick thread
        takes the readers itself, :meth:`take_pending`, while the executor may dispatch
        them too). A take never holds it: a reader's take is its own and locked.
    on_stop_word : callable(), optional
        Called for every stop word not heard before, by the thread that took it, before
        ``lock`` is taken to apply it (and for a ``~/estop`` call): the plant side's action
        that must not wait for its tick (the bridge's expedited SDO stop). Every stop word
        latches, so it is only an earlier start of what applying it does.

    Attributes
    ----------
    book : EstopBook
    readers : dict
        ``{profile name: Subscription}``.
    heard, duplicates : int
        Messages taken / dropped as already heard on another reader.
    taken_by_poll : int
        Messages :meth:`take_pending` took (before the executor dispatched them).
    last_stop : tuple or None
        ``(time.monotonic(), how)`` of the newest stop latched (``how``: 'poll' for
        :meth:`take_pending`, else 'executor'); the e-stop bench's split.
    last_taken : tuple or None
        ``(time.monotonic(), key)`` when the first copy of the newest stop word (``key``:
        writer GID, sequence number, source timestamp) was taken, before ``on_stop_word``
        (its latch, ``last_stop``, may wait for the lock).
    """

    DEDUPE = 256
    #: a volatile reader's copy of a stop the transient-local reader heard first (s)
    PLAIN_DUP_S = 1.0

    def __init__(self, node, on_stop=None, on_qos_error=None, topic: str = '/estop',
                 service: bool = True, start: bool = True, latched_gid: bool = False,
                 lock=None, on_stop_word=None):
        self.node = node
        self.lock = lock
        self.on_stop_word = on_stop_word
        self._queue = collections.deque()        # (msg, info, how) taken, not yet applied
        self.taken_by_poll = 0
        self.last_stop = None
        self.last_taken = None
        self._polling: str | bool = False        # who takes: 'poll', 'waiter' (or False)
        self.topic = topic
        self.book = EstopBook()
        self.on_stop = on_stop
        self.on_qos_error = on_qos_error
        self.heard = 0
        self.duplicates = 0
        self.qos_errors = 0
        self._seen = collections.OrderedDict()        # (gid, seq) -> None
        self._plain_last: dict[str, float] = {}      # gid -> when the TL reader heard a stop
        self._newest: dict[str, int] = {}             # gid -> newest seq applied
        self._writers: set[str] = set()               # sources that are graph writers
        self.readers = {}
        self.profiles = estop_qos_profiles()
        self.latched_gid = latched_gid
        self.want_service = service
        self.service = None
        self.started_ns = 0
        if start:
            self.start()

    def start(self):
        """Create the readers and the ``~/estop`` service (once)."""
        if self.readers or self.service is not None:
            return
        from rclpy.qos import DurabilityPolicy
        from std_msgs.msg import Bool
        self.started_ns = time.time_ns()
        for name, qos in self.profiles.items():
            events = qos_event_callbacks(self.topic, self._on_qos_event)
            if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL and not self.latched_gid:
                # a plain subscription: a transient-local GID reader stalled other readers
                # of the process under the EventsExecutor (lockstep /reference lost, 1 run in
                # 2). It serves the samples latched before it existed; the live ones come
                # with their GID on the volatile readers (a TL writer matches them too).
                # (one-argument callback: rclpy 7.1's EventsExecutor raises SystemError
                # 'null argument to internal routine' on a (msg, info) callback)
                self.readers[name] = self.node.create_subscription(
                    Bool, self.topic, self._on_latched_msg, qos, event_callbacks=events)
                continue
            self.readers[name] = create_gid_subscription(
                self.node, Bool, self.topic, self._on_msg, qos, event_callbacks=events)
            if self.lock is not None:
                # the node's lock around every take too: one buffer per reader (the tick's
                # take and the executor's must not share it at once), and a stop the
                # executor takes while a tick runs waits for that tick only, never holds
                # the tick's own take empty-handed for longer than the take itself
                self.readers[name].take_lock = self.lock
        if self.want_service:
            from std_srvs.srv import Trigger
            self.service = self.node.create_service(Trigger, '~/estop', self._on_service)

    # ---------------------------------------------------------------- inputs

    def _on_latched_msg(self, msg):
        """A sample of the plain transient-local reader (a one-argument callback: rclpy 7.1's
        EventsExecutor has no message info for a plain subscription, and raises SystemError
        on a ``(msg, info)`` callback). Without a source timestamp a latched sample cannot
        be told from a live one, so a stop (true) always counts, attributed to the only
        transient-local writer (else a pulse); a release (false) is taken only with its
        GID and sequence number from a volatile reader, so a late copy here can never undo
        a newer stop. A live sample heard here and on a volatile reader counts once."""
        if not msg.data:
            return
        tl = [gid_hex(i.endpoint_gid) for i in self.node.get_publishers_info_by_topic(
            self.topic) if int(i.qos_profile.durability) == 1]     # TRANSIENT_LOCAL
        gid = tl[0] if len(tl) == 1 else None
        src = self.book.sources.get(gid) if gid is not None else None
        if src is not None and src.asserting:
            self.duplicates += 1                      # heard with its GID already
            return
        self._on_msg(msg, {'publisher_gid': gid, 'source_timestamp': time.time_ns(),
                           'publication_sequence_number': None})
        if gid is not None:
            self._plain_last[gid] = time.monotonic()

    #: the readers :meth:`take_pending` takes: the best-effort volatile one matches every
    #: writer QoS (a best-effort reader matches reliable and best-effort writers, a volatile
    #: one transient-local and volatile writers), so every live stop comes through it; what
    #: it might drop (best effort) the reliable readers still deliver through the executor
    TICK_READERS = ('best_effort_volatile',)

    def take_pending(self, names=None, how: str = 'poll') -> int:
        """Take and apply what the GID readers ``names`` (default :data:`TICK_READERS`)
        hold now, without the executor (one non-blocking take, GIL held, when they hold
        nothing). The plant side calls it right before it commits each sample's torque, so
        a stop that has reached the reader is obeyed by that sample whatever the executor
        dispatches first. Returns the count taken."""
        from .gid_reader import GidReader
        n = 0
        self.apply_queued()
        for name in (self.TICK_READERS if names is None else names):
            r = self.readers.get(name)
            if not isinstance(r, GidReader):
                continue
            while not r.removed:
                got = r.take(fast=True)
                if got is None:
                    break
                n += 1
                self._submit(got[0], got[1], how)
        self.taken_by_poll += n
        return n

    def _submit(self, msg, info, how):
        """Apply a message taken by this thread: queued, ``on_stop_word`` for a new stop,
        then applied under the lock with whatever else is queued, by this thread or by one
        that took the lock first (:meth:`apply_queued`): each once, in the order taken."""
        self._queue.append((msg, info, how))
        self._early(msg, info)
        self.apply_queued()

    def apply_queued(self) -> None:
        """Apply the messages other threads took and queued (under the lock: the tick
        calls it when it finds the drives stopped by a stop word not yet applied)."""
        ctx = self.lock if self.lock is not None else contextlib.nullcontext()
        with ctx:
            while self._queue:
                try:
                    msg, info, how = self._queue.popleft()
                except IndexError:    # without a lock another thread may have popped it
                    return
                self._polling = how
                try:
                    self._on_msg_locked(msg, info)
                finally:
                    self._polling = False

    def _early(self, msg, info):
        """``on_stop_word`` for a stop word this book has not applied yet (read without
        the lock: at worst a copy heard on two readers at once calls it twice)."""
        if not msg.data:
            return
        key = _dedupe_key(info)
        if key in self._seen:
            return
        if self.last_taken is None or self.last_taken[1] != key:
            self.last_taken = (time.monotonic(), key)     # its first copy
        if self.on_stop_word is not None:
            self.on_stop_word()

    def _on_msg(self, msg, info):
        self._submit(msg, info, False)

    def _on_msg_locked(self, msg, info):
        key = _dedupe_key(info)
        gid, seq = key[0], key[1]
        if key in self._seen:
            self.duplicates += 1
            return
        self._seen[key] = None
        if len(self._seen) > self.DEDUPE:
            self._seen.popitem(last=False)
        t_plain = self._plain_last.pop(gid, None) if gid is not None else None
        if (t_plain is not None and msg.data and seq is not None
                and time.monotonic() - t_plain < self.PLAIN_DUP_S):
            self.duplicates += 1      # the stop the transient-local reader heard first
        else:
            self.heard += 1
        source = gid or UNIDENTIFIED
        if gid is not None:
            self._writers.add(gid)
        stop = bool(msg.data)
        if gid is None:          # no release can be attributed to it: a pulse
            if stop and self.book.stop(source, f'{self.topic} seq {seq} (writer unknown)'):
                self._stopped(source, f'{self.topic} true from an unidentified writer')
            return
        newer = seq is None or seq > self._newest.get(source, -1)
        if newer and seq is not None:
            self._newest[source] = seq
        if stop:
            prev = self.book.sources.get(source)
            prev = prev.asserting if prev is not None else False
            # every stop latches, even one overtaken on another reader by a newer word
            if self.book.update(source, True, f'{self.topic} seq {seq}'):
                self._stopped(source, f'{self.topic} true from writer {source}')
            if not newer:
                # the writer's newest word (already applied) stands
                self.book.sources[source].asserting = prev
        elif newer:
            self.book.update(source, False, f'{self.topic} seq {seq}')

    def receive(self, stop: bool, source: str = 'direct'):
        """A stop word of ``source`` given in-process (tests, a node's own watchdog)."""
        if self.book.update(source, bool(stop), 'in-process') and stop:
            self._stopped(source, f'{self.topic} true from {source}')

    def _on_service(self, request, response):
        if self.on_stop_word is not None:
            self.on_stop_word()
        new = self.book.stop(SERVICE_SOURCE, 'service call')
        if new:
            self._stopped(SERVICE_SOURCE, '~/estop service call')
        response.success = True
        response.message = 'stopped' if new else 'stopped (a stop was already latched)'
        return response

    def _on_qos_event(self, topic, text):
        # One reader not matching a writer is expected (a volatile writer does not match the
        # transient-local reader); an error only when no reader of ours hears that writer.
        deaf = unheard_writers(self.node, self.topic, self.profiles.values())
        if not deaf:
            return
        self.qos_errors += 1
        text = (f'{self.topic}: writer(s) {", ".join(deaf)} match none of the e-stop '
                f'readers ({text})')
        source = qos_source(topic)
        if self.book.stop(source, text):
            self._stopped(source, text)
        if self.on_qos_error is not None:
            self.on_qos_error(topic, text)

    def _stopped(self, source, detail):
        self.last_stop = (time.monotonic(), self._polling or 'executor')
        if self.on_stop is not None:
            self.on_stop(source, detail)

    # ---------------------------------------------------------------- re-arm

    def refresh_presence(self):
        """Writers that left the graph become pulses (a re-arm may clear their stop)."""
        present = set(writer_gids(self.node, self.topic))
        for name in self._writers - present:
            self.book.gone(name)

    def may_release(self) -> tuple[bool, str]:
        self.refresh_presence()
        return self.book.may_release()

    def rearm(self) -> tuple[bool, str]:
        """Release the e-stop part of the node's latch (the node checks its own state
        first: positions inside limits, ...)."""
        self.refresh_presence()
        return self.book.rearm()

    @property
    def latched(self) -> bool:
        return self.book.latched

    def diagnostic_values(self) -> dict:
        v = self.book.diagnostic_values()
        v['estop.heard'] = self.heard
        v['estop.duplicates'] = self.duplicates
        v['estop.qos_errors'] = self.qos_errors
        v['estop.taken_at_tick'] = self.taken_by_poll
        return v


class LockedReader:
    """A command reader that accepts messages of one writer only (:class:`WriterLock`).

    Parameters
    ----------
    node : rclpy.node.Node
    msg_type, topic, qos_profile
    callback : callable(msg)
        Called with each accepted message.
    on_refused : callable(reason: str, text: str)
        Called with each refused message's reason and a one-line description.
    expected_node : str, optional
        :meth:`lock_now` locks onto this node's writer of the topic (default: the only
        writer in the graph). Before a lock, the first writer heard is taken.
    event_callbacks : optional
        Passed to the subscription (e.g. :func:`qos_event_callbacks`).
    drain : bool
        Each wake-up also takes every message already queued (a look-ahead stream).
    plain : bool
        A plain rclpy subscription, no GID: a message is refused (``second_writer``)
        whenever more than one writer is matched. For a bursty look-ahead stream: a GID
        reader (a Waitable) lost the first burst of /reference under the EventsExecutor in
        separate processes (1 run in 3; not understood yet), a plain one never did.
    raw : bool
        The callback gets the message's CDR bytes (default): the wire decoders
        (:mod:`ulel_session.wire`) read them, with a fast path for the graph's own
        layouts; no message object is converted per sample.
    """

    def __init__(self, node, msg_type, topic, callback, qos_profile, on_refused,
                 expected_node: str | None = None, event_callbacks=None, drain: bool = False,
                 plain: bool = False, raw: bool = True):
        self.node = node
        self.msg_type = msg_type
        self.topic = topic
        self.callback = callback
        self.on_refused = on_refused
        self.expected_node = expected_node
        self.drain = drain
        self.lock = WriterLock(topic)
        self.plain = plain
        self.raw = raw
        if plain:
            self.sub = node.create_subscription(msg_type, topic, self._on_plain, qos_profile,
                                                event_callbacks=event_callbacks, raw=raw)
        else:
            self.sub = create_gid_subscription(node, msg_type, topic, self._on_msg,
                                               qos_profile, event_callbacks=event_callbacks,
                                               raw=raw)

    def lock_now(self) -> str | None:
        """Lock onto the owner's writer found in the graph (at the start barrier).

        Candidates are the writers of the expected node (none of it in the graph: every
        writer). A writer already heard (first message) that is a candidate stays locked;
        else exactly one candidate is locked. Several candidates (a stale graph entry of a
        restarted owner, or a node spoofing the owner's name): the first of them heard is
        locked, the others refused. Several writers and none of the expected node: every
        message is refused (``no_lock``). Returns None, or the refusal's description.
        """
        if self.plain:
            return None                  # no GIDs: the rule is "one matched writer"
        writers = writer_gids(self.node, self.topic)
        cand = dict(writers)
        if self.expected_node is not None:
            want = self.expected_node
            if not want.startswith('/'):
                want = f'{self.node.get_namespace().rstrip("/")}/{want}'
            own = {g: n for g, n in writers.items() if n == want}
            if own or len(writers) > 1:
                cand = own
        lk = self.lock
        if lk.locked is not None and lk.locked in cand:
            return None
        if len(cand) == 1:
            lk.lock(next(iter(cand)))
            return None
        if cand:
            lk.locked, lk.allowed, lk.lock_on_first = None, set(cand), True
            return None
        if not writers:
            return None
        lk.locked, lk.lock_on_first = None, False
        who = ', '.join(f'{n}({g[:8]})' for g, n in writers.items())
        return (f'{self.topic}: no writer of {self.expected_node} among {who}: refusing '
                f'{self.topic} from any writer')

    def _on_plain(self, msg):
        self._one(msg, None)
        if not self.drain:
            return
        while True:
            with self.sub.handle:
                got = self.sub.handle.take_message(self.msg_type, self.raw)
            if got is None:
                return
            self._one(got[0], None)

    def _on_msg(self, msg, info):
        self._one(msg, info)
        if not self.drain:
            return
        while True:
            got = self.sub.take()
            if got is None:
                return
            self._one(got[0], got[1])

    def _one(self, msg, info):
        gid = message_gid(info)
        n = None if gid is not None else self.sub.get_publisher_count()
        reason = self.lock.check(gid, n)
        if reason is not None:
            self.on_refused(reason, self.lock.describe(gid))
            return
        self.callback(msg)


class CommandAuthority:
    """Mixin of a graph node (``GraphNode``): command inputs locked onto their owner's
    writer, incompatible-QoS reports, and the authority errors that make /diagnostics ERROR.

    Call :meth:`init_authority` in the constructor, :meth:`locked_reader` for each command
    input, :meth:`lock_writers` when the start barrier holds (``on_ready``), and add
    :meth:`authority_values` to the diagnostics. Uses the node's ``counters``,
    ``require_writers`` and logger.
    """

    def init_authority(self):
        self.authority_errors: list[str] = []
        self.locked: dict[str, LockedReader] = {}

    def locked_reader(self, msg_type, topic: str, callback, owner: str, qos_profile,
                      drain: bool = False, plain: bool = False) -> LockedReader:
        """A reader of ``topic`` accepting ``owner``'s writer only (barrier: 1 writer)."""
        lr = LockedReader(
            self, msg_type, topic, callback, qos_profile,
            lambda reason, text: self._refused_writer(topic, reason, text),
            expected_node=owner, drain=drain, plain=plain,
            event_callbacks=qos_event_callbacks(topic, self.on_qos_error)
            if topic in SAFETY_TOPICS else None)
        self.locked[topic] = lr
        self.require_writers(lr.sub, 1)
        return lr

    def lock_writers(self):
        """Lock each command input onto its owner's writer found in the graph."""
        for lr in self.locked.values():
            why = lr.lock_now()
            if why is not None:
                self.authority_error(why)

    def _refused_writer(self, topic, reason, text):
        self.counters.reject(topic, reason)
        self.authority_error(text)

    def on_qos_error(self, topic: str, text: str):
        """An incompatible QoS on a safety topic: counted, an authority error."""
        self.counters.inc(f'qos_incompatible {topic}')
        self.authority_error(text)

    def authority_error(self, text: str):
        if len(self.authority_errors) < 20:
            self.authority_errors.append(text)
        self.hot.error(text)

    def authority_values(self) -> dict:
        v = {f'writer_lock {t}': lr.lock.locked or '' for t, lr in self.locked.items()}
        v['authority_errors'] = ' | '.join(self.authority_errors[-3:])
        return v
