"""The plant-side node base shared by ``plant_sim`` and ``hardware_bridge``.

Everything the two plant sides have in common lives here once: the start barrier
(:class:`ulel_session.graph.PlantBarrier`), the input intake through one
:class:`~ulel_sim.supervisor.InputGate` (decode, plausibility, staleness, single writer),
the e-stop (authority's :class:`~ulel_session.authority.EstopReaders`: three /estop readers
covering every writer QoS, the ``~/estop`` service, per-source book; the tick takes them
itself right before it commits each sample's torque, :meth:`PlantNodeBase.choose`, and a
stop's log lines wait until that torque went out), ``~/rearm``, the
:class:`~ulel_sim.supervisor.PlantSupervisor` (mode, watchdog, limits, recovery, torque of
sample k), live limit changes through :meth:`PlantSupervisor.reconfigure`, QoS-mismatch
errors on the safety topics, real-time statistics, the progress/start-timeout timer, the end
of the session and the plant-side /diagnostics keys (the same for plant_sim and the bridge).

A backend provides:

``needs_initial_state()``
    True while the initial state (from /reference(0)) is still missing.
``set_initial_state(q0)``
    Build the plant from ``q0`` (rad, shape (2,)).
``begin()``
    Bring-up after the barrier (may raise: exit 4); then the base starts the loop.
``rt_tick(now)``
    One real-time period (integrate with ``self.choose()``, publish).
``lockstep_ready()`` / ``lockstep_step()``
    (plant_sim only) step when the command and disturbance of step ``k`` are in.
``state()``
    The newest measured ``(q, qd)``.
``on_safe(reason)``, ``backend_rearm() -> (ok, why)``, ``backend_end()``,
``backend_reconfigure(cfg, names)``, ``backend_check(trial, names) -> reason | None``,
``backend_diagnostics(v)``.

Writers: /torque_command, /disturbance and /reference are accepted from one writer each,
locked at the start onto the node named by ``writer.<topic>`` (the controller, the reference
generator) or, if none is found, onto the first writer heard. A message of any other writer
is refused (``rejected <topic> unknown_writer``), raised as ERROR, and with
``writer_policy: go_safe`` (default) puts the plant in its latched safe state (faulted).
"""
from __future__ import annotations

import copy
import sys
import threading
import time

import numpy as np
from rclpy.clock import Clock, ClockType
from std_msgs.msg import Float64MultiArray, Int64, String
from std_srvs.srv import Trigger

from ulel_session import authority as A
from ulel_session import factory
from ulel_session import config as C
from ulel_session import graph as G
from ulel_session import rt

from ulel_session.estop_waiter import EstopWaiter
from ulel_session.gid_reader import GidReader, raw_bytes
from .plant_record import PlantRecord
from .supervisor import (InputGate, Mode, PlantSupervisor, Refused, SupervisorConfig,
                         WRITER_POLICIES)

#: which node's writer each gated topic is locked onto at the start
WRITERS = {G.TORQUE_COMMAND: G.CONTROLLER, G.DISTURBANCE: G.REFERENCE_GENERATOR,
           G.REFERENCE: G.REFERENCE_GENERATOR}
#: safety topics of the plant side whose incompatible QoS is an ERROR
_QOS_TOPICS = (G.TORQUE_COMMAND, G.JOINT_STATES)


class PlantNodeBase(G.PlantBarrier, G.GraphNode):
    """Common part of plant_sim and hardware_bridge (see the module docstring)."""

    def __init__(self, name: str, sections=None, **kwargs):
        super().__init__(name, sections=sections, **kwargs)
        p = self.params
        self.declare_plant_options()
        self.safe_damping = p.local('safe_damping')
        hold = p.local('watchdog_hold_periods')
        grace = p.local('grace_cycles')
        self.grace_cycles = grace        # also: jitter/latency figures start after it
        policy = p.local('writer_policy')
        recovery = p.local('recovery')
        self.rt_thread = p.local('rt.thread')
        self.rephase_late = p.local('rt.rephase_late')
        self.diag_in_slack = True        # after the sample's command (GraphNode.in_slack)
        self.record_file = p.local('record_file')
        self.record: PlantRecord | None = None     # opened at the start (_maybe_start)
        self.rt_warnings: list[str] = []
        self.tick_thread = None
        self.estop_waiter = None
        self._gc = None
        # inputs (executor thread) and the tick (its own thread with rt.thread) share state
        self.lock = threading.RLock()
        # log lines held while a real-time tick commits its torque (defer)
        self._deferred: list | None = None
        if policy not in WRITER_POLICIES:
            raise C.ConfigError(f'writer_policy: one of {WRITER_POLICIES}, got {policy!r}')
        self.counters.declare('in ' + G.TORQUE_COMMAND, 'late_commands', 'rephased_ticks',
                              'qos_errors', 'disturbance_missing', 'writer_refusals')
        try:
            scfg = SupervisorConfig(
                torque_limit=tuple(self.cfg['plant']['torque_limit']),
                limits=factory.joint_limits(self.cfg), safe_damping=self.safe_damping,
                realtime=self.realtime, watchdog_hold_periods=hold,
                watchdog_periods=self.watchdog_periods, grace_cycles=grace,
                recovery=recovery, writer_policy=policy)
        except ValueError as exc:
            raise C.ConfigError(str(exc)) from None
        # authority's e-stop readers, all three GID readers (as the plant's data readers);
        # applied under the node's lock: the tick takes them itself (choose)
        self.estop = A.EstopReaders(self, on_stop=self._on_stop,
                                    on_qos_error=self._on_qos_error, latched_gid=True,
                                    lock=self.lock, on_stop_word=self.stop_at_once)
        self.sup = PlantSupervisor(scfg, self.counters, self.estop, log=self._log)
        dt = self.dt
        self.gate = InputGate({
            G.TORQUE_COMMAND: lambda m: G.decode_torque(m, dt),
            G.DISTURBANCE: lambda m: (lambda k, d, kind: (k, (d, kind)))(
                *G.decode_disturbance(m, dt)),
            G.REFERENCE: lambda m: G.decode_reference(m, dt)}, self.counters)
        self.params.add_check(self._check_params)
        self.done_pub = self.create_publisher(Int64, G.SESSION_DONE, G.LATCHED_QOS)
        self._flush_pubs.append(self.done_pub)
        self.create_subscription(String, G.SESSION_READY, self._on_ready_msg, G.READY_QOS)
        # the plant side's contract: the command delay it applies, declared on the latched
        # /session/ready (a controller started later still reads it; no per-step traffic)
        self.ready_fields[G.READY_DELAY] = self.command_delay_samples()
        self.create_service(Trigger, '~/rearm', self._on_rearm)
        self.k = 0
        self.dist: dict[int, tuple] = {}
        self.cmd: dict[int, np.ndarray] = {}     # lockstep commands by step
        self.latest_dist = None
        self.ready_nodes: dict[str, tuple] = {}
        self.pub_time = np.full(4096, np.nan)
        self.pub_step = np.full(4096, -1, dtype=np.int64)
        self.jitter = G.RingStats()
        self.latency = G.RingStats()
        self.last_tick = None
        self.tick_timer = None
        self.tick_count = 0
        self.wall_started = None
        self._subs: dict[str, object] = {}
        self._retired: list = []         # (time removed, GidReader) to destroy later
        self.progress_timer = self.create_timer(0.25, self._check_progress)

    # ------------------------------------------------------------------ compat views

    started = property(lambda self: self.sup.started)
    ended = property(lambda self: self.sup.ended)
    estopped = property(lambda self: self.sup.mode is Mode.ESTOPPED)
    limit_tripped = property(lambda self: self.sup.mode is Mode.LIMIT_TRIPPED)
    safe = property(lambda self: self.sup.safe)
    limits = property(lambda self: self.sup.cfg.limits)
    torque_limit = property(lambda self: np.asarray(self.sup.cfg.torque_limit))

    def _log(self, level, text):
        # the supervisor speaks from the tick: every transition is said (no throttle), by
        # the hot log's thread (rclpy's logger costs the tick a millisecond)
        self.defer(lambda: self.hot.log('error' if level == 'error' else 'info', text,
                                        throttle=0.0))

    def defer(self, fn) -> None:
        """Run ``fn`` (a log line) after this tick's torque went out when called while the
        tick handles a stop it took itself (:meth:`choose`), else now: nothing but the
        torque comes between the stop and the zero (the hot log's queue is cheap, the text
        is not built for free)."""
        if self._deferred is not None:
            self._deferred.append(fn)
        else:
            fn()

    def _flush_deferred(self) -> None:
        todo, self._deferred = self._deferred, None
        for fn in todo or ():
            fn()

    # ------------------------------------------------------------------ endpoints

    def gated_subscription(self, topic: str, callback, drain: bool = False):
        """A reader of ``topic`` whose ``callback(msg, gid, n_writers)`` gets the writer
        GID (authority's take); ``drain``: also take what is already queued."""
        holder = []

        def cb(msg, info):
            sub = holder[0]
            gid = A.message_gid(info)
            callback(msg, gid, None if gid is not None else sub.get_publisher_count())
            while drain:
                got = sub.take()
                if got is None:
                    return
                g = A.message_gid(got[1])
                callback(got[0], g, None if g is not None else sub.get_publisher_count())
        ev = A.qos_event_callbacks(topic, self._on_qos_error) if topic in _QOS_TOPICS \
            else None
        sub = GidReader(self, Float64MultiArray, topic, cb, G.sub_qos(topic, self.realtime),
                        event_callbacks=ev, parse=raw_bytes)
        holder.append(sub)
        self.require_writers(sub, 1)
        self._subs[topic] = sub
        return sub

    def plant_endpoints(self, js_pub):
        """The readers every plant side has (the backend made its /joint_states writer)."""
        self.js_pub = js_pub
        self.gated_subscription(G.TORQUE_COMMAND, self._on_torque)
        self.gated_subscription(G.DISTURBANCE, self._on_disturbance, drain=True)
        # /reference only until the start: its step 0 is the initial state when q0 is empty
        self.ref_sub = self.gated_subscription(G.REFERENCE, self._on_reference)

    def _take(self, topic, msg, gid=None, n=None, **kw):
        try:
            return self.gate.take(topic, msg, gid=gid, n_writers=n, **kw)
        except Refused as exc:
            if exc.reason in InputGate.WRITER_REASONS:
                self.counters.inc('writer_refusals')
                self.hot.error(f'{exc}: refused')
                if self.sup.refused_writer(topic, str(exc)):
                    self.on_safe(self.sup.reason)
            else:
                self.hot.warning(f'{topic}: refused a message ({exc})')
            return None

    # ------------------------------------------------------------------ inputs

    def _on_torque(self, msg, gid=None, n=None):
        with self.lock:
            self._on_torque_locked(msg, gid, n)

    def _on_torque_locked(self, msg, gid, n):
        now = time.perf_counter()
        got = self._take(G.TORQUE_COMMAND, msg, gid, n,
                         k_now=None if self.realtime else self.k,
                         k_max=self.k if self.realtime else None)
        if got is None:
            return
        k, u = got
        if not self.realtime:
            self.lockstep_command(k, u)
            self.busy.add(time.perf_counter() - now)
            return
        i = k % self.pub_time.size
        if self.pub_step[i] == k and k > self.grace_cycles:
            self.latency.add(now - self.pub_time[i], k)
        if k < self.k:
            self.counters.inc('late_commands')      # its sample was already integrated
        self.sup.command(k, u)
        if k == self.k:                     # this sample's command is in: the most slack
            self.in_slack(None if self.last_tick is None
                          else self.dt - (now - self.last_tick))

    def _on_disturbance(self, msg, gid=None, n=None):
        with self.lock:
            self._on_disturbance_locked(msg, gid, n)

    def _on_disturbance_locked(self, msg, gid, n):
        t0 = time.perf_counter()
        got = self._take(G.DISTURBANCE, msg, gid, n, k_now=self.k)
        if got is None:
            return
        k, (d, kind) = got
        if k in self.dist:
            self.counters.reject(G.DISTURBANCE, 'stale')
            return
        self.dist[k] = (np.array(d), kind)
        if self.realtime:
            if self.latest_dist is None or k > self.latest_dist[0]:
                self.latest_dist = (k, self.dist[k][0], kind)
            return
        self.lockstep_advance()
        self.busy.add(time.perf_counter() - t0)

    def _on_reference(self, msg, gid=None, n=None):
        with self.lock:
            self._on_reference_locked(msg, gid, n)

    def _on_reference_locked(self, msg, gid, n):
        got = self._take(G.REFERENCE, msg, gid, n)
        if got is None:
            return
        k, ref = got
        if k == 0 and self.needs_initial_state():
            self.set_initial_state([float(ref[0, 0]), float(ref[0, 1])])
            self._maybe_start()

    def disturbance_of(self, k: int):
        """Disturbance of sample ``k`` (held t_k -> t_k+1), or the newest before it."""
        dd = self.dist.pop(k, None)
        if dd is None:
            self.counters.inc('disturbance_missing')
            ld = self.latest_dist
            dd = (ld[1], ld[2]) if ld is not None and ld[0] <= k else (np.zeros(2),
                                                                       'acceleration')
        for j in [j for j in self.dist if j < k]:
            del self.dist[j]
        return dd

    def make_plant(self, q0=None):
        cfg = self.cfg
        if q0 is not None:
            cfg = copy.deepcopy(cfg)
            cfg['plant']['q0'] = list(q0)
        return factory.make_plant(cfg)

    def warm_up(self):
        """Load (or compile) the integrator once, so the first step is not slow."""
        self.make_plant([0.5, 0.5]).step(np.zeros(2), np.zeros(2))

    # ------------------------------------------------------------------ start

    def _maybe_start(self):
        if self.started or not self.ready or self.finished.done():
            return
        if self.missing_participants() or self.needs_initial_state() \
                or not self.start_allowed():
            return
        for topic, sub in list(self._subs.items()):
            why = None if sub is None else self.gate.locks[topic].lock_from_graph(
                A.writer_gids(self, topic), self._writer_node(topic))
            if why is not None:
                self.get_logger().info(f'{why}: locking onto the first writer heard')
        self.sup.start()
        self._open_record()
        self.ref_sub.remove()               # freed by the progress timer (see GidReader)
        self._retired.append((time.monotonic(), self.ref_sub))
        self._subs.pop(G.REFERENCE, None)
        self.ref_sub = None
        try:
            self.begin()
        except Exception as exc:             # BridgeError, CAN errors: say which and why
            self.get_logger().error(f'bring-up failed: {exc}')
            self.sup.fail(f'bring-up failed: {exc}')
            self.finish(4, f'drive bring-up failed: {exc}')
            return
        self.wall_started = time.monotonic()
        self.get_logger().info(f'start: {self.n_steps} steps of {self.dt * 1e3:g} ms, '
                               f'{self.status_message}, participants '
                               f'{", ".join(sorted(self.ready_nodes))}')
        self.publish_diagnostics()          # 'started' at once (the launcher's timeline)
        if self.realtime:
            # a stop latches the moment it reaches the reader, not at the next tick (where
            # the torque is applied at a SYNC, that wait was the stop's latency)
            self.estop_waiter = EstopWaiter(
                self.estop, self.context,
                priority=self.rt.priority if self.rt.active and self.rt.priority else None
            ).start()
        if self.n_steps <= 0:
            self._end()
        elif self.realtime and self.rt_thread:
            self._start_tick_thread()
        elif self.realtime:
            self.rt.after_startup()          # gc frozen once everything is built
            # a clock of its own: under the EventsExecutor every clock has one timers manager
            # that re-arms its wake-up after each dispatch; sharing it with the 0.5 s
            # diagnostics timer made a tick 1.5-3 ms late every 0.5 s (traced with
            # sched_switch), and steady time is the loop's clock anyway
            self.tick_timer = self.create_timer(self.dt, self._tick,
                                                clock=Clock(clock_type=ClockType.STEADY_TIME))
        else:
            self.publish_state()

    def _open_record(self):
        if not self.record_file:
            return
        try:
            self.record = PlantRecord(self.record_file, self.dt, max(self.n_steps, 1),
                                      info={'node': self.get_name(), 'mode': self.mode_name},
                                      background=self.realtime)
        except OSError as exc:           # the session runs without it, and says so
            self.get_logger().error(f'record_file: cannot create it ({exc}); no plant record')

    def _close_record(self):
        if self.record is not None:
            self.record.close()
            if self.record.error:
                self.get_logger().error(f'plant record: {self.record.error}')

    def _writer_node(self, topic):
        ns = self.get_namespace().rstrip('/')
        return f'{ns}/{WRITERS[topic]}'

    # ------------------------------------------------------------------ real time

    def stamp_published(self, k):
        i = k % self.pub_time.size
        self.pub_time[i] = time.perf_counter()
        self.pub_step[i] = k

    def apply_realtime(self) -> list[str]:
        """Real time with the executor's timer tick (``rt.thread`` false): SCHED_FIFO
        ``rt.priority`` for the calling (executor) thread and the middleware's threads just
        below it, mlockall, the gc policy from the start on; lockstep: the priority alone
        (``rt.lockstep``). Call from ``main()``, in the thread that spins (never in a
        constructor: a test process keeps its scheduling)."""
        if self.realtime and self.rt_thread:
            return []
        what = 'ticking' if self.realtime else 'stepping'
        for w in self.rt.apply_for(self.realtime):
            self.get_logger().warning(f'{w}: {what} at normal priority')
        self.rt_warnings += self.rt.warnings
        return self.rt.warnings

    def _start_tick_thread(self):
        for w in (rt.lock_memory(),):
            if w:
                self.rt_warnings.append(w)
        # the tick needs the GIL: a 5 ms switch interval (Python's default) would let the
        # executor thread hold it for more than a period
        sys.setswitchinterval(min(sys.getswitchinterval(), rt.SWITCH_INTERVAL))
        self._gc = rt.GcPolicy('between')
        self._gc.after_startup()
        self.tick_thread = rt.TickThread(self.period_ns, lambda k, deadline: self._tick(),
                                         priority=self.rt.priority,
                                         after_tick=self._gc.between_ticks,
                                         name=f'{self.get_name()}-tick')
        self.tick_thread.start()
        self.tick_thread.started_rt.wait(1.0)
        self.rt_warnings += self.tick_thread.warnings
        for w in self.rt_warnings:
            self.get_logger().warning(f'{w}: ticking at normal priority')

    def _stop_tick_thread(self):
        if self.tick_thread is not None:
            self.tick_thread.stop()
        if self._gc is not None:
            self._gc.restore()
            self._gc = None

    def close(self):
        if self.estop_waiter is not None:
            self.estop_waiter.stop()
        self._stop_tick_thread()
        self._close_record()
        if self.rt.active:
            self.rt.gc.restore()
        while self._retired:
            self._retired.pop(0)[1].destroy()

    def _tick(self):
        with self.lock:
            self._tick_locked()

    def _tick_locked(self):
        t0 = time.perf_counter()
        if self.last_tick is not None:
            period = t0 - self.last_tick
            if self.tick_count > self.grace_cycles:
                self.jitter.add(abs(period - self.dt), self.k)        # steady state
            if (self.rephase_late and self.tick_timer is not None
                    and period > (1.0 + self.rephase_late) * self.dt):
                # the SYNC's phase follows a late tick: on the fixed grid the next tick came
                # early by as much and the controller's answer to this state missed it
                # (about 1.3 misses per late tick on a VM losing 1-5 % of its CPU to steal,
                # 0.7 after)
                self.tick_timer.reset()
                self.counters.inc('rephased_ticks')
        self.last_tick = t0
        if self.ended:
            return
        try:
            self.rt_tick(t0)
        finally:
            self.busy.add(time.perf_counter() - t0)
            self._flush_deferred()
        if self.tick_thread is None:
            self.rt.between_ticks()          # young collection in the slack (rt.gc)

    def choose(self, q, qd) -> np.ndarray:
        """The supervisor's torque for sample ``self.k`` (entering a safe mode calls
        :meth:`on_safe`). The /estop readers are taken first, on this thread: a stop that
        has reached them is obeyed by this sample, whether or not the executor has
        dispatched it yet (the tick thread and the lockstep step do not wait for it)."""
        if self.realtime and self._deferred is None:   # a stop's log lines: after the torque
            self._deferred = []
        self.estop.take_pending()
        was = self.sup.mode
        u = self.sup.choose(self.k, q, qd)
        if self.sup.mode is not was and self.sup.safe:
            self.on_safe(self.sup.reason)
        if self.record is not None:          # what the arm gets, whatever the recorder does
            self.record.add(self.k, q, qd, self.sup.latest, u, self.sup.mode)
        return u

    # ------------------------------------------------------------------ safety

    def stop_at_once(self):
        """A stop word was taken and is about to be applied: what the backend does for it
        before the node's lock, which the tick holds for its whole cycle (nothing here;
        the bridge sends the drives its expedited SDO stop). Any thread, no lock held."""

    def _on_stop(self, source, detail):
        with self.lock:
            self._on_stop_locked(source, detail)

    def _on_stop_locked(self, source, detail):
        self.sup.on_estop(source, detail)
        self.on_safe(self.sup.reason)
        k = self.k
        self.defer(lambda: self.hot.error(f'e-stop ({detail}): safe state from step {k}',
                                          throttle=0.0))

    def _on_estop(self, msg, source: str = 'local'):
        """In-process e-stop word (tests, tools): as a message of writer ``source``."""
        self.estop.receive(bool(msg.data), source)

    def _on_qos_error(self, topic, text):
        self.counters.inc('qos_errors')
        self.qos_error = text
        self.hot.error(text)

    def _on_rearm(self, request, response):
        with self.lock:
            return self._on_rearm_locked(request, response)

    def _on_rearm_locked(self, request, response):
        q, qd = self.state()
        ok, why = self.sup.may_rearm(q, qd)
        if ok:
            ok, why2 = self.backend_rearm()
            if not ok:
                why = why2
        if ok:
            ok, why = self.sup.rearm(q, qd)
        response.success, response.message = ok, why
        if ok:
            self.get_logger().info(f'~/rearm: {why}')
        else:
            self.get_logger().warning(f'~/rearm: {why}')
        return response

    def _check_params(self, trial, names):
        """Plant-side checks of live changes (:meth:`NodeConfig.add_check`, after the
        schema's): supervisor fields and the backend's own limits; the reason names the
        parameter, None accepts."""
        if 'plant.torque_limit' in names:
            try:
                SupervisorConfig(torque_limit=tuple(trial['plant']['torque_limit']),
                                 limits=self.sup.cfg.limits)
            except ValueError as exc:
                return str(exc)
        return self.backend_check(trial, names)

    def on_config_change(self, cfg, names):
        changes = {}
        if any(n.startswith('limits.') for n in names):
            changes['limits'] = factory.joint_limits(cfg)
        if 'plant.torque_limit' in names:
            changes['torque_limit'] = tuple(cfg['plant']['torque_limit'])
        for opt in ('safe_damping', 'watchdog_periods', 'watchdog_hold_periods'):
            if opt in names:               # node options ruled by RUNTIME_RULES
                changes[opt] = self.get_parameter(opt).value
        if changes:
            with self.lock:
                self.sup.reconfigure(**changes)
            self.backend_reconfigure(cfg, names)
            self.get_logger().info(f'applied live change of {", ".join(sorted(names))}')

    # ------------------------------------------------------------------ progress / end

    def _check_progress(self):
        now = time.monotonic()
        # retired readers are freed 0.2 s later; in real time only at close(): deleting
        # a DDS endpoint takes milliseconds, a tick would wait for it
        while self._retired and now - self._retired[0][0] > 0.2 and (
                not self.realtime or self.ended):
            self._retired.pop(0)[1].destroy()
        if self.finished.done():
            return
        if not self.started:
            if self.start_timeout and now - self.wall_start > self.start_timeout:
                why = self.unmatched() + [f'no /session/ready from {m}'
                                          for m in self.missing_participants()]
                if self.needs_initial_state():
                    why.append('no /reference(0) for the initial state')
                self.get_logger().error('start barrier not met after '
                                        f'{self.start_timeout:g} s: {"; ".join(why)}')
                self.finish(2, 'start barrier not met: ' + '; '.join(why))
            return
        th = self.tick_thread
        if th is not None and th.error is not None and not self.ended:
            msg = f'tick thread failed: {th.error!r}'
            self.get_logger().error(msg)
            self.sup.fail(msg)
            self.done_pub.publish(G.done_msg(self.k))
            self.finish(1, msg)
            return
        if now - getattr(self, '_last_progress_log', 0.0) >= 2.0:
            # a progress line for launchers (session.sh shows it); wall timer, off the data path
            self._last_progress_log = now
            self.hot.info(f'progress: step {self.k}/{self.n_steps}', throttle=0.0)
        self.check_stall(now)

    def on_publish_stalled(self, topic, waited, error):
        # the plant side ends the session (latched /session/done) with the reason
        msg = self.stalled_reason(topic, waited, error)
        self.get_logger().error(msg)
        self.sup.fail(msg)
        self.done_pub.publish(G.done_msg(self.k))
        self.finish(3, msg)

    def check_stall(self, now):
        """Lockstep backends: end the session when a step waits too long."""

    def lockstep_stall(self, now):
        """The lockstep backends' stall rule: ``last_progress`` is ``(k, t)``, ``t`` None
        until the first check after step ``k`` began; a step that waited longer than
        ``lockstep_timeout`` for its command or disturbance ends the session (exit 3),
        naming what is missing and how many writers it has."""
        k, t = self.last_progress
        if t is None:
            self.last_progress = (k, now)
        elif now - t > self.lockstep_timeout:
            missing = []
            if self.k not in self.cmd:
                missing.append(f'/torque_command({self.k}) (writers: '
                               f'{self.count_publishers(G.TORQUE_COMMAND)})')
            if self.k not in self.dist:
                missing.append(f'/disturbance({self.k}) (writers: '
                               f'{self.count_publishers(G.DISTURBANCE)})')
            msg = (f'lockstep stalled at step {self.k}: waited {now - t:.1f} s for '
                   f'{" and ".join(missing) or "?"}')
            self.get_logger().error(msg)
            self.sup.fail(msg)
            self.done_pub.publish(G.done_msg(self.k))
            self.finish(3, msg)

    def _end(self):
        if self.tick_timer is not None:
            self.tick_timer.cancel()
        if self.tick_thread is not None:
            self.tick_thread.stop()         # from the tick itself: ends after this tick
        self.sup.end()
        self.backend_end()
        self._close_record()
        wall = time.monotonic() - (self.wall_started or self.wall_start)
        self.done_pub.publish(G.done_msg(self.k))
        self.get_logger().info(f'session done: {self.k} steps in {wall:.2f} s wall '
                               f'({self.k * self.dt / max(wall, 1e-9):.1f}x real time)')
        self.finish(0, f'done: {self.k} steps')

    def on_done(self, steps):       # the plant side is the one that says it
        pass

    def command_delay_samples(self) -> int:
        """Samples between a state and the first sample its command acts on, beyond the
        zero-order hold (plant_sim: ``plant.command_delay_samples``)."""
        return int(self.cfg['plant']['command_delay_samples'])

    # ------------------------------------------------------------------ diagnostics

    def diagnostic_values(self):
        v = super().diagnostic_values()
        v.update(self.sup.diagnostic_values())
        v.update(self.estop.diagnostic_values())
        v['step'] = self.k
        v['command_delay_samples'] = self.ready_fields.get(G.READY_DELAY)
        v['started'] = self.started
        v['estopped'] = self.estopped
        v['safe_state'] = self.safe
        v['limit_tripped'] = self.limit_tripped
        for topic, lock in self.gate.locks.items():
            v[f'writer {topic}'] = lock.locked or ''
        if self.wall_started is not None:
            v['wall_s'] = time.monotonic() - self.wall_started
        # always the key (empty once started): a reader that merges statuses (the
        # launcher does) must not keep a stale list from before the start
        v['waiting_for'] = '' if self.started else ', '.join(self.missing_participants())
        if self.record is not None:
            v.update(self.record.diagnostic_values())
        if self.realtime:
            for name, st in (('period_jitter_s', self.jitter), ('latency_s', self.latency)):
                for key, val in st.summary(self.recent()).items():
                    v[f'{name}.{key}'] = val
                if st.max_tag is not None:
                    v[f'{name}.max_at_step'] = st.max_tag
        if self.tick_thread is not None:
            v.update({f'rt.{k}': val for k, val in self.tick_thread.stats.as_dict().items()})
            v['rt.warnings'] = '; '.join(self.rt_warnings)
        self.backend_diagnostics(v)
        return v

    def diagnostic_level(self) -> int:
        if self.exit_code:
            return 2
        level = self.sup.diagnostic_level()
        if self.counters.get('qos_errors') or self.counters.get('writer_refusals'):
            level = 2
        return level

    # ------------------------------------------------------------------ backend defaults

    def lockstep_command(self, k, u):
        """The command of lockstep step ``k`` (shape (2,), N m): queued, then the backend
        advances; a second command of the same step is refused as stale."""
        if k in self.cmd:
            self.counters.reject(G.TORQUE_COMMAND, 'stale')
            return
        self.cmd[k] = np.array(u)
        self.lockstep_advance()

    def take_step_inputs(self):
        """The command and the disturbance ``(d, kind)`` of step :attr:`k`, taken out of
        their queues and the command handed to the supervisor; None while one is missing
        (the step waits)."""
        k = self.k
        u = self.cmd.get(k)
        dd = self.dist.get(k)
        if u is None or dd is None:
            return None
        del self.cmd[k]
        del self.dist[k]
        self.sup.command(k, u)
        return u, dd

    def start_allowed(self) -> bool:
        """False holds the start (a managed backend that is not active)."""
        return True

    def lockstep_advance(self):
        pass

    def on_safe(self, reason: str):
        pass

    def backend_rearm(self):
        return True, ''

    def backend_end(self):
        pass

    def backend_reconfigure(self, cfg, names):
        pass

    def backend_check(self, trial, names):
        return None

    def backend_diagnostics(self, v):
        pass
