"""The node base of the graph: :class:`GraphNode` (config, start barrier, counters,
diagnostics, end) and :class:`PlantBarrier` (the plant side of the start barrier).

The protocol these implement (start barrier, end, QoS) is described in
:mod:`ulel_session.wire`, the wire contract; :mod:`ulel_session.graph` re-exports both
modules. Layer 2 (README, Design): imported by the nodes only.
"""
from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Int64, String

from ulel_control import safety
from ulel_control.predictor import DELAYS

from . import config as C
from .hotlog import HotLog
from .paced import PacedPublisher, PublishBook
from .rt import RtOptions
from .params import NodeConfig
from .wire import (CONTROLLER, DIAGNOSTICS, DIAGNOSTICS_QOS, LATCHED_QOS, PLANT,
                   PSO_SERVER, READY_QOS, RECORDER,
                   REFERENCE, REFERENCE_GENERATOR, SESSION_DONE, SESSION_READY,
                   Counters, MessageError, RingStats, decode_reference, diagnostics_msg, dt_ns,
                   READY_DELAY, parse_ready, qos_for, ready_field, ready_msg, sub_qos)

#: the nodes whose readers the start barrier counts (by node name, once each); a reader of
#: any other node (``ros2 topic echo``, a plotter) never stands in for one of them
GRAPH_READER_NODES = frozenset((PLANT, 'hardware_bridge', REFERENCE_GENERATOR, CONTROLLER,
                                PSO_SERVER))

#: the least of a period (fraction) a real-time answer must leave before its deadline for
#: the pending /diagnostics to go out in that slack (:meth:`GraphNode.in_slack`)
DIAG_SLACK = 0.5


def vector_value(v) -> str:
    """A vector as one /diagnostics value: comma-separated, 6 significant digits."""
    return ','.join(f'{float(x):.6g}' for x in v)


def realtime_factory(cls):
    """The node factory ``main()`` gives :func:`ulel_session.rosenv.run_node`: builds
    ``cls(**kwargs)``, then its ``apply_realtime()`` (in lockstep the priority alone) in
    the calling thread, the one that spins (never in a constructor: a test process keeps
    its scheduling)."""
    def make(**kwargs):
        node = cls(**kwargs)
        node.apply_realtime()
        return node
    return make


class GraphNode(Node):
    """Common part of the four nodes: config, start barrier, counters, diagnostics, end.

    Subclasses declare their endpoints, register what the start barrier needs with
    :meth:`require_readers` / :meth:`require_writers`, and call :meth:`finish` when their
    session is over (:attr:`finished` is the future ``main()`` spins on).
    """

    def __init__(self, name: str, sections=None, **kwargs):
        super().__init__(name, **kwargs)
        self.counters = Counters('rejected', 'deadline_misses', 'watchdog_trips',
                                 'gains_held')
        self.busy = RingStats()          # wall time spent in data callbacks, per message
        self.finished = Future()
        self.exit_code = 0
        self.status_message = 'starting'
        self.params = NodeConfig(self, sections if sections is not None else
                                 C.NODE_SECTIONS[name], on_change=self._param_changed)
        self.cfg = self.params.cfg
        s = self.cfg['session']
        self.realtime = bool(s['realtime'])
        self.dt = float(s['dt'])
        self.period_ns = dt_ns(self.dt)
        self.n_steps = int(round(s['duration'] / self.dt))
        self.expect_recorder = self.params.local('expect_recorder')
        self.diag_period = self.params.local('diagnostics_period')
        self.exit_on_done = self.params.local('exit_on_done')
        #: real-time options of the executor thread for the nodes on the control path (those
        #: with an ``rt`` group in config.NODE_OPTIONS); None for the others
        self.rt = (RtOptions(self.params) if 'rt.priority' in C.NODE_OPTIONS.get(name, {})
                   else None)
        #: logging for data callbacks and ticks (throttled per call site, emitted by a
        #: background thread: rclpy's logger costs the GIL ~1 ms a call, 38 ms the first)
        self.hot = HotLog(self.get_logger())
        self.publish_book = PublishBook(
            self.counters, self.params.local('publish_timeout'), self.realtime,
            self.on_publish_stalled, self.hot.warning,
            ended=lambda: self.finished.done(), on_blocked=self.publish_diagnostics)
        self.mode_name = 'realtime' if self.realtime else 'lockstep'
        self._readiness: list[tuple[str, object, int]] = []
        self._needs: tuple[str, ...] = ()
        self.ready_fields: dict[str, object] = {}   # declarations sent with /session/ready
        self.ready = False
        self._ready_pub = self.create_publisher(String, SESSION_READY, READY_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, DIAGNOSTICS_QOS)
        self.final_report = False        # diagnostics percentiles over the whole ring
        self._data_pubs = []
        self._flush_pubs = []            # other writers to flush at the end (/session/done)
        self._done_sub = None
        self.done_steps = None
        self._start_timer = self.create_timer(0.02, self._check_ready)
        #: real time, on the control path: /diagnostics waits for the slack after the node's
        #: answer (:meth:`in_slack`) instead of landing on the tick (building the plant side's
        #: costs 1-2 ms; on its 0.5 s timer it delayed a tick every 0.5 s)
        self.diag_in_slack = False
        self._diag_due = 0.0             # monotonic time the timer asked for it (0: not due)
        self._diag_timer = self.create_timer(self.diag_period, self._diag_timer_cb)
        self.wall_start = time.monotonic()

    # -------------------------------------------------------------- endpoints

    def data_publisher(self, msg_type, topic: str, readers: int):
        """A data writer that the barrier matches with ``readers`` (+ recorder) readers.

        No QoS event handlers (each would be one more waitable per executor wake-up; the
        QoS of every endpoint comes from this module, and the barrier reports an endpoint
        that does not match).
        """
        pub = self.create_publisher(msg_type, topic, qos_for(topic, self.realtime),
                                    event_callbacks=PublisherEventCallbacks(
                                        use_default_callbacks=False),
                                    publisher_class=PacedPublisher)
        self.pace(pub)
        self._data_pubs.append(pub)
        self.require_readers(pub, readers)
        return pub

    def data_subscription(self, msg_type, topic: str, callback, writers: int = 1,
                          drain: bool = False, raw: bool = True):
        """A data reader; ``drain``: each wake-up also takes every message already queued
        (one executor pass per burst of a look-ahead stream, not one per message); ``raw``
        (default): the callback gets the CDR bytes, which the wire decoders read."""
        holder = []
        cb = callback
        if drain:
            def cb(msg):
                callback(msg)
                sub = holder[0]
                while True:
                    with sub.handle:
                        got = sub.handle.take_message(msg_type, raw)
                    if got is None:
                        return
                    callback(got[0])
        sub = self.create_subscription(msg_type, topic, cb, sub_qos(topic, self.realtime),
                                       event_callbacks=SubscriptionEventCallbacks(
                                           use_default_callbacks=False), raw=raw)
        holder.append(sub)
        self.require_writers(sub, writers)
        return sub

    def pace(self, pub):
        """Let this node's :class:`~ulel_session.paced.PublishBook` handle a full history
        of ``pub`` (a :class:`~ulel_session.paced.PacedPublisher`): wait for the reader
        (lockstep) or drop and count (real time), never raise."""
        pub.book = self.publish_book
        return pub

    def on_publish_stalled(self, topic: str, waited: float, error: str):
        """A lockstep publish on ``topic`` waited ``publish_timeout`` for a reader in
        vain: end this node's session with the reason (exit 3)."""
        msg = self.stalled_reason(topic, waited, error)
        self.get_logger().error(msg)
        self.finish(3, msg)

    def stalled_reason(self, topic, waited, error) -> str:
        try:
            readers = sorted({i.node_name for i in self.get_subscriptions_info_by_topic(topic)})
        except Exception:  # pragma: no cover - graph query during teardown
            readers = []
        return (f'{topic}: publish blocked {waited:.1f} s by a reliable reader that takes '
                f'nothing ({error}; readers: {", ".join(readers) or "?"})')

    def require_readers(self, pub, n: int):
        """The barrier waits until ``n`` graph nodes (:data:`GRAPH_READER_NODES`, counted
        by node) read ``pub``, plus ``session_recorder`` with ``expect_recorder``, and
        every compatible reader on the topic is matched (so none of them misses step 0)."""
        if n > 0 or self.expect_recorder:
            self._readiness.append(('pub', pub, n))

    def require_writers(self, sub, n: int):
        if n > 0:
            self._readiness.append(('sub', sub, n))

    def set_needs(self, names):
        self._needs = tuple(names)

    def unmatched(self) -> list[str]:
        """Endpoints of this node not yet matched as the barrier needs."""
        out = []
        for kind, ep, n in self._readiness:
            if kind == 'pub':
                why = self._readers_missing(ep, n)
                if why:
                    out.append(f'{ep.topic_name} {why}')
                continue
            have = ep.get_publisher_count()
            if have < n:
                out.append(f'{ep.topic_name} has {have} of {n} writers')
        return out

    def _readers_missing(self, pub, n: int) -> str:
        """'' when ``pub`` has its readers (:meth:`require_readers`), else what is missing."""
        from rclpy.qos import QoSCompatibility, qos_check_compatible
        have = pub.get_subscription_count()
        try:
            infos = self.get_subscriptions_info_by_topic(pub.topic_name)
        except Exception:  # pragma: no cover - graph query while shutting down
            infos = []
        mt = pub.msg_type
        type_name = f'{mt.__module__.split(".")[0]}/msg/{mt.__name__}'
        nodes, compatible = set(), 0
        for info in infos:
            if info.topic_type != type_name:
                continue                     # another type on the name: never matched
            try:
                ok = qos_check_compatible(pub.qos_profile, info.qos_profile)[0] \
                    is not QoSCompatibility.ERROR
            except Exception:  # pragma: no cover - a profile rclpy cannot judge
                ok = True
            if ok:
                compatible += 1
                nodes.add(info.node_name)
        graph = len(nodes & GRAPH_READER_NODES)
        missing = []
        if graph < n:
            missing.append(f'has {graph} of {n} graph reader nodes')
        if self.expect_recorder and RECORDER not in nodes:
            missing.append(f'has no {RECORDER} reader')
        if have < compatible:
            missing.append(f'has {have} of {compatible} readers matched')
        return ', '.join(missing)

    def _check_ready(self):
        if self.ready or self.finished.done():
            return
        if self.unmatched():
            return
        self.ready = True
        self._start_timer.cancel()
        self.destroy_timer(self._start_timer)
        self.status_message = 'ready'
        self.hot.warm()                  # inspect's caches, before the session, not in it
        self.on_ready()
        self._ready_pub.publish(ready_msg(self.get_name(), self._needs, self.ready_fields))

    def on_ready(self):
        """Called once when this node's endpoints are all matched (before it says so)."""

    def apply_realtime(self) -> list[str]:
        """Real time: the ``rt`` options (SCHED_FIFO ``rt.priority``, the middleware's
        threads just below, affinity, mlockall) for the calling thread, the executor's;
        lockstep: the priority alone (``rt.lockstep``, :meth:`RtOptions.apply_lockstep`).
        From ``main()`` (:func:`realtime_factory`), never in a constructor. The warnings."""
        if self.rt is None:
            return []
        for w in self.rt.apply_for(self.realtime):
            self.get_logger().warning(w)
        return self.rt.warnings

    # -------------------------------------------------------------- end of session

    def listen_for_done(self):
        self._done_sub = self.create_subscription(Int64, SESSION_DONE, self._on_done,
                                                  LATCHED_QOS)

    def _on_done(self, msg):
        self.done_steps = int(msg.data)
        self.on_done(self.done_steps)

    def on_done(self, steps: int):
        """/session/done received; default: finish now."""
        if self.exit_on_done:
            self.finish(0, 'session done')

    def finish(self, code: int = 0, message: str = 'finished'):
        """End this node's session: final diagnostics, complete the future.

        Returns at once (it may run in a callback or the tick thread); the process's
        ``main()`` (:func:`ulel_session.rosenv.run_node`) then calls :meth:`flush_writers`
        before it closes the node, so a recorder gets the last samples.
        """
        if self.finished.done():
            return
        self.exit_code = code
        self.status_message = message
        self.final_report = True
        self.publish_diagnostics()
        self.finished.set_result(code)

    def flush_writers(self, timeout: float | None = None) -> bool:
        """Wait (at most ``timeout`` s in all) until every matched reliable reader
        acknowledged what this node wrote (best-effort writers return at once); True when
        all did. Called by ``main()`` before the node is closed and its process exits.

        ``timeout`` None: 1 s in real time or when stopped before its session's end; in
        a lockstep session this node finished, ``publish_timeout``, as long as a
        publish may wait for a reader: a recorder behind (niced, beside busy processes) is
        still taking the last samples from the writers' histories, which die with the
        process (a demo session lost 1,904 of its last /joint_states with 1 s). A session
        whose readers kept up returns at once."""
        from rclpy.duration import Duration
        if timeout is None:
            timeout = self.publish_book.timeout if (
                not self.realtime and self.finished.done() and not self.exit_code) else 1.0
        deadline = time.monotonic() + timeout
        ok = True
        for pub in self._flush_pubs + self._data_pubs + [self._diag_pub]:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                if pub.get_subscription_count():
                    ok = pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))) and ok
            except Exception:  # pragma: no cover - best effort at the end
                ok = False
        return ok

    # -------------------------------------------------------------- diagnostics

    def diagnostic_values(self) -> dict:
        """Counters and figures for /diagnostics; subclasses add their own."""
        v = {'mode': self.mode_name, 'ready': self.ready}
        v.update(sorted(self.counters.c.items()))
        if self.rt is not None:
            v.update(self.rt.diagnostic_values())
        if self.counters.get('publish_blocked') or self.counters.get('publish_failed'):
            v.update(self.publish_book.values())
        b = self.busy.summary(self.recent())
        if b['count']:
            v['busy_total_s'] = self.busy.total
            v['busy_mean_s'] = b['mean']
            v['busy_p99_s'] = b['p99']
        if not self.ready:
            v['unmatched'] = '; '.join(self.unmatched())
        return v

    def recent(self) -> int | None:
        """Window of the percentiles in /diagnostics: the newest 1024 samples while
        running (a cheap report), everything in the final one."""
        return None if self.final_report else 1024

    def diagnostic_level(self) -> int:
        if self.exit_code:
            return 2
        return 1 if (self.counters.get('rejected') or self.counters.get('watchdog_trips')
                     or self.counters.get('deadline_misses')
                     or (self.rt is not None and self.rt.warnings)) else 0

    def _diag_timer_cb(self):
        now = time.monotonic()
        if not (self.diag_in_slack and self.realtime):
            self.publish_diagnostics()
        elif not self._diag_due:
            self._diag_due = now
        elif now - self._diag_due >= 2 * self.diag_period:
            self.publish_diagnostics()   # no answer for two periods (not started, ended)

    def in_slack(self, left: float | None = None):
        """Called by the hot path right after the node's answer went out: the /diagnostics
        the timer asked for, now (the most time before the next deadline). ``left`` (s),
        where the caller knows it: the time to its next deadline; with less than
        :data:`DIAG_SLACK` of a period left the report waits for the next sample's slack
        (a command that came late in its period plus a report of about a millisecond had
        pushed the next SYNC late: half of a bridge session's deadline misses, every 0.5 s)."""
        if self._diag_due and (left is None or left >= DIAG_SLACK * self.dt):
            self.publish_diagnostics()

    def publish_diagnostics(self):
        self._diag_due = 0.0
        try:
            msg = diagnostics_msg(self.get_name(), self.diagnostic_level(), self.status_message,
                                  self.diagnostic_values(),
                                  self.get_clock().now().to_msg())
            self._diag_pub.publish(msg)
        except Exception as exc:  # diagnostics must never take a node down
            self.hot.warning(f'diagnostics: {exc}', throttle=5.0)

    def declared_delay(self, msg) -> tuple[str, int] | None:
        """``(plant side, samples)`` of a /session/ready that declares a command delay;
        None when it declares none, or (refused and counted) when it is not one of the
        delays the law predicts over (``ulel_control.predictor.DELAYS``)."""
        text = msg.data if isinstance(msg.data, str) else ''
        val = ready_field(text, READY_DELAY)
        if val is None:
            return None
        try:
            d = int(val)
        except ValueError:
            d = -1
        if d not in DELAYS:
            self.counters.reject(SESSION_READY, 'bad_delay')
            return None
        return parse_ready(text)[0], d

    def take_reference(self, msg):
        """A /reference decoded and plausible, counted in: ``(k, ref)``; else ``None``
        (rejected and counted by reason)."""
        try:
            k, ref = decode_reference(msg, self.dt)
        except MessageError as exc:
            self.reject(REFERENCE, exc)
            return None
        why = safety.reference_out_of_range(ref)
        if why is not None:
            self.reject(REFERENCE, MessageError('out_of_range', why))
            return None
        self.counters.inc('in ' + REFERENCE)
        return k, ref

    def decode(self, topic: str, decoder, msg, *args):
        """``decoder(msg, *args)`` (a :mod:`ulel_session.wire` decoder); None after refusing
        a malformed message (:meth:`reject`: counted by its reason, logged)."""
        try:
            return decoder(msg, *args)
        except MessageError as exc:
            self.reject(topic, exc)
            return None

    def reject(self, topic: str, exc: Exception):
        reason = getattr(exc, 'reason', type(exc).__name__)
        self.counters.reject(topic, reason)
        self.hot.warning(f'{topic}: refused a message ({exc})')

    # -------------------------------------------------------------- parameters

    def _param_changed(self, cfg, names):
        s = cfg['session']
        self.n_steps = int(round(s['duration'] / self.dt))
        self.on_config_change(cfg, names)

    def on_config_change(self, cfg, names):
        """An accepted parameter change (``names``) is now in ``cfg``."""

    def close(self):
        """Called by ``main()`` before the node is destroyed."""

    def destroy_node(self):
        """Free the GID readers too (raw rcl subscriptions the Node does not track: left
        alive they keep the node's handle, and so its endpoints on the domain, after
        ``destroy_node`` -- a stale ``plant_sim`` reader in the next in-process test)."""
        readers = [w for w in list(self.waitables) if callable(getattr(w, 'destroy', None))
                   and hasattr(w, 'handle')]
        readers += [r for _, r in getattr(self, '_retired', [])]
        for r in readers:
            try:
                r.destroy()
            except Exception:  # pragma: no cover - best effort at teardown
                pass
        self.hot.close()
        return super().destroy_node()



class PlantBarrier:
    """The plant side of the start barrier (plant_sim and hardware_bridge): collect the
    /session/ready of every participant and of what they need, then ``_maybe_start``.

    The node calls :meth:`declare_plant_options` and provides ``ready_nodes`` (dict) and
    ``_maybe_start()``.
    """

    def declare_plant_options(self):
        """The node-local options every plant side has: watchdog, participants, start."""
        p = self.params
        self.watchdog_periods = p.local('watchdog_periods')
        self.participants = p.local('participants')
        self.start_timeout = p.local('start_timeout')

    def _on_ready_msg(self, msg):
        name, needs = parse_ready(msg.data)
        self.ready_nodes[name] = needs
        self._maybe_start()

    def on_ready(self):
        self._maybe_start()

    def missing_participants(self) -> list[str]:
        want = set(self.participants)
        for needs in self.ready_nodes.values():
            want.update(needs)
        return sorted(want - set(self.ready_nodes))
