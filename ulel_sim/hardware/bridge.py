"""CANopen bridge core: CiA 402 drives in cyclic synchronous torque mode, without rclpy.

:class:`Bridge` owns a ``canopen.Network`` on a python-can bus and one ``RemoteNode`` per
joint. :meth:`Bridge.start` configures each drive over SDO (device type and rated-torque
checks, max torque, heartbeat producer, consumer heartbeat on the bridge's own heartbeat,
mode of operation, PDO mapping of :data:`ulel_sim.hardware.od.PDO_LAYOUT`), starts NMT and
walks the CiA 402 state machine to *Operation enabled*. The caller then calls
:meth:`Bridge.tick` once per period (250 Hz); one tick is::

    checks before sending  late cycle (:mod:`.gaps`: gap, burst, loss), heartbeat age, EMCY
    torque                 safe or limp ? 0 : last-line limit (non-finite -> 0, clip), as
                           Plant.limit_torque; converted to per mille (or mA)
    RPDO per drive         controlword + target, then SYNC
    wait                   for every drive's TPDOs, up to response_timeout
    checks after           missing TPDO, statusword not Operation enabled, EMCY, heartbeat
                           NMT state, joint limits

Any check that fails puts the bridge in its **safe state**, latched, with a reason string:
from then on every tick sends zero torque with the safe controlword (quick stop, or disable
voltage) to all drives, and keeps sending SYNC so the healthy drives see it at once. A fault
seen by the "after" checks of tick ``k`` gives zero torque at SYNC ``k+1``; one seen by the
"before" checks (heartbeat timeout, overrun, an EMCY already received) at SYNC ``k``: zero
torque within one cycle either way. :meth:`request_rearm` walks the drives back to
*Operation enabled* through the RPDO controlword over the next ticks (fault reset, shutdown,
switch on, enable operation), so the cycle never stalls on SDO.

The bridge also produces its own heartbeat from the tick (every ``master_heartbeat_ms``),
which the drives consume (0x1016): if the process or the loop dies, the drives fault by
themselves within ``drive_consumer_timeout_ms``.

Time: ``clock`` (default ``time.monotonic``) dates ticks and heartbeats; tests pass a
manual clock advanced by one period per tick, so every timeout counts cycles. Waiting for
TPDOs is the only wall-clock wait (``response_timeout``). Cycle time, jitter and SYNC ->
TPDO latency are measured in :class:`ulel_session.stats.CycleStats`.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import canopen
import numpy as np

from ulel_session.stats import CycleStats  # the cycle figures, on the nodes' RingStats
from ulel_sim.integrate import limit_torque  # the one last-line filter, as plant_sim's

from . import cia402, loopback
from . import od as OD
from .cia402 import Command, State, decode_statusword, describe_fault
from .bridge_config import SAFE_ACTIONS, TORQUE_MODES, BridgeConfig  # noqa: F401
from .gaps import LIMP, LOSS, GapPolicy, GapVerdict
from .units import DriveUnits, JointConfig

log = logging.getLogger(__name__)

NMT_STATE_NAMES = {0: 'boot-up', 4: 'STOPPED', 5: 'OPERATIONAL', 127: 'PRE-OPERATIONAL'}
NOTIFIER_CYCLE = 0.05
#: reason of the bridge's safe state for an e-stop (the node's and :meth:`Bridge.stop_at_once`'s)
STOP_REASON = '/estop'
#: the drive actual each TPDO object updates (the joint's attribute; both torque actuals
#: are ``torque_raw``, the torque mode maps one of them)
TPDO_FIELDS = {OD.POSITION_ACTUAL: 'position', OD.VELOCITY_ACTUAL: 'velocity',
               OD.TORQUE_ACTUAL: 'torque_raw', OD.CURRENT_ACTUAL: 'torque_raw',
               OD.STATUSWORD: 'statusword', OD.MODES_DISPLAY: 'mode_display'}
#: SDO client command specifier of an expedited download of 2 bytes (CiA 301)
SDO_DOWNLOAD_2 = 0x2B
#: s to let the answers of an immediate stop's SDO downloads arrive before a confirmed one
SDO_SETTLE = 0.05


class BridgeError(RuntimeError):
    """Bring-up or configuration of the drives failed (the message says which and why)."""


# ----------------------------------------------------------------------------- results


@dataclass
class TickResult:
    """What one tick did and measured (joint order of the config)."""

    cycle: int
    q: np.ndarray                  # rad, from position actual
    qd: np.ndarray                 # rad/s, from velocity actual
    effort: np.ndarray             # N m, from torque (or current) actual
    commanded: np.ndarray          # N m sent this cycle (after limit / safe state)
    raw_target: tuple              # the integers written (per mille or mA)
    controlwords: tuple
    statuswords: tuple
    states: tuple                  # cia402.State per drive
    fresh: bool                    # every drive answered this SYNC
    safe: bool
    reason: str | None
    latency: float | None          # s, SYNC -> last TPDO (wall)
    period: float | None           # s, since the previous tick (clock)
    limp: bool = False             # zero torque, drives enabled: a burst of late cycles


@dataclass(eq=False)
class _Joint:
    cfg: JointConfig
    node: canopen.RemoteNode
    rpdo_cob: int = 0                  # RPDO1: controlword | target (od.pdo_struct)
    rpdo_struct: object = None
    tpdo: dict = field(default_factory=dict)      # n -> (struct, TPDO_FIELDS in mapping order)
    subs: list = field(default_factory=list)      # (cob id, callback) we subscribed
    position: int = 0
    velocity: int = 0
    torque_raw: int = 0
    statusword: int = 0
    mode_display: int = 0
    got: set = field(default_factory=set)
    hb_time: float | None = None
    hb_state: int | None = None
    controlword: int = 0
    missed: int = 0


# ----------------------------------------------------------------------------- bridge


class Bridge:
    """The CANopen side of ``hardware_bridge`` (see the module docstring)."""

    def __init__(self, config: BridgeConfig, clock: Callable[[], float] = time.monotonic,
                 bus=None):
        self.cfg = config
        self.clock = clock
        self._bus = bus
        self.network: canopen.Network | None = None
        self.joints: list[_Joint] = []
        self.stats = CycleStats(config.period)
        self.counters = {k: 0 for k in (
            'cycles', 'emcy', 'heartbeat_lost', 'missed_responses', 'malformed_pdos', 'overruns',
            'state_faults', 'nmt_faults', 'joint_limit', 'rejected_commands', 'limited',
            'safe_entries', 'rearms', 'rearm_failures', 'immediate_stops',
            'immediate_stop_failures')}
        self.safe = True                      # no torque until start() succeeded
        self.reason: str | None = 'not started'
        self.reasons: list[str] = []
        self.emcy_log: list[tuple[str, int, float]] = []   # (joint, code, clock)
        self.cycle = 0
        self.started = False
        self.last: TickResult | None = None
        self._lock = threading.Lock()
        self._answered = threading.Condition(self._lock)
        self._expected: set = set()
        self._pending_faults: list[str] = []
        self._last_tick: float | None = None
        self._last_hb_sent: float | None = None
        self._rearm_left = 0
        self._rearm_note = ''
        self._sync_sent = 0.0
        self._sdo_async_at: float | None = None
        self._stopped_at_once = False        # stop_at_once's SDO stop sent, not rearmed since
        #: managed bridge (bringup): the controlword of the safe state while held
        #: (inactive; shutdown: no torque), after ``hold_after_quick_stop`` quick-stop ticks
        self.hold_controlword: int | None = None
        self.hold_after_quick_stop = 0
        self.gap = GapVerdict('ok', 0.0)      # this cycle's timing (.gaps)
        self.gaps = self._gap_policy()

    def _gap_policy(self) -> GapPolicy:
        c = self.cfg
        return GapPolicy(c.period, c.gap_periods, c.overrun_periods, c.burst_late_periods,
                         c.burst_window, c.recover_cycles, c.grace_cycles)

    # ------------------------------------------------------------------ life cycle

    def open(self) -> 'Bridge':
        """Connect to the bus and add one RemoteNode per joint (no traffic yet)."""
        if self.network is not None:
            return self
        net = canopen.Network(self._bus)
        net.NOTIFIER_CYCLE = NOTIFIER_CYCLE
        try:
            for j in self.cfg.joints:
                odict = self.cfg.eds_path or OD.make_od(j.node_id)
                node = canopen.RemoteNode(j.node_id, odict)
                node.sdo.RESPONSE_TIMEOUT = self.cfg.sdo_timeout
                net.add_node(node)
                jt = _Joint(j, node)
                self.joints.append(jt)
                node.emcy.add_callback(lambda e, jt=jt: self._on_emcy(jt, e))
                node.nmt.add_heartbeat_callback(lambda s, jt=jt: self._on_heartbeat(jt, s))
            if self._bus is None:
                kw = {} if self.cfg.interface in loopback.BUSES else dict(
                    bitrate=self.cfg.bitrate)
                loopback.connect_network(net, self.cfg.interface, self.cfg.channel, **kw)
            else:
                net.connect()
            self.network = net
        except BaseException:
            self.network = net
            self.close()
            raise
        return self

    def close(self) -> None:
        """Leave the bus (idempotent). Call :meth:`stop` first to disable the drives."""
        net, self.network = self.network, None
        self.started = False
        if net is None:
            return
        loopback.disconnect_network(net, 'bridge', log)

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        try:
            self.stop()
        finally:
            self.close()

    # ------------------------------------------------------------------ callbacks

    def _on_emcy(self, jt: _Joint, entry) -> None:
        code = int(entry.code)
        with self._lock:
            self.emcy_log.append((jt.cfg.name, code, self.clock()))
            if code & 0xFF00 == 0:              # error reset: informative only
                return
            self.counters['emcy'] += 1
            self._pending_faults.append(f'drive {jt.cfg.name} (node {jt.cfg.node_id}) EMCY '
                                        f'{describe_fault(code)}')

    def _on_heartbeat(self, jt: _Joint, state: int) -> None:
        with self._lock:
            jt.hb_time = self.clock()
            if state != 5 and jt.hb_state is None:
                jt.hb_state = state             # keep the first bad one (boot-up, ...)

    def _on_tpdo(self, jt: _Joint, n: int, data) -> None:
        st, attrs = jt.tpdo[n]
        if len(data) != st.size:             # not our mapping: no answer (counted)
            self.counters['malformed_pdos'] += 1
            return
        vals = st.unpack(data)
        with self._answered:
            for attr, v in zip(attrs, vals):
                if attr is not None:
                    setattr(jt, attr, v)
            key = (jt.cfg.node_id, n)
            if key in self._expected:
                self._expected.discard(key)
                jt.got.add(n)
                if not self._expected:
                    self._answered.notify_all()

    # ------------------------------------------------------------------ bring-up

    @staticmethod
    def _where(jt: _Joint) -> str:
        return f'drive {jt.cfg.name} (node {jt.cfg.node_id})'

    def _rd(self, jt: _Joint, index: int, sub: int | None = None) -> int:
        """SDO read; failures become a BridgeError naming the drive and the object."""
        self._settle_sdo()
        try:
            v = jt.node.sdo[index] if sub is None else jt.node.sdo[index][sub]
            return v.raw
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            raise BridgeError(f'{self._where(jt)}: SDO read of 0x{index:04X}'
                              f'{"" if sub is None else f":{sub}"} failed: {exc}') from exc

    def _wr(self, jt: _Joint, index: int, value: int, sub: int | None = None) -> None:
        """SDO write; failures become a BridgeError naming the drive and the object."""
        self._settle_sdo()
        try:
            v = jt.node.sdo[index] if sub is None else jt.node.sdo[index][sub]
            v.raw = value
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            raise BridgeError(f'{self._where(jt)}: SDO write of 0x{index:04X}'
                              f'{"" if sub is None else f":{sub}"} = {value} failed: '
                              f'{exc}') from exc

    def _wait_change(self, jt: _Joint, st: State, timeout: float) -> State:
        """Poll the statusword over SDO until the state differs from ``st``."""
        end = time.monotonic() + timeout
        while True:
            now_st = decode_statusword(self._rd(jt, OD.STATUSWORD))
            if now_st is not st or time.monotonic() > end:
                return now_st
            time.sleep(0.001)

    def _configure(self, i: int, jt: _Joint) -> None:
        cfg, node, name = self.cfg, jt.node, jt.cfg.name
        u: DriveUnits = jt.cfg.units
        where = f'drive {name} (node {jt.cfg.node_id})'
        dev = self._rd(jt, OD.DEVICE_TYPE)
        if dev & 0xFFFF != 0x0192:
            raise BridgeError(f'{where}: device type 0x{dev:08X} is not a CiA 402 drive')
        node.nmt.state = 'PRE-OPERATIONAL'
        if cfg.check_rated_torque:
            rated = self._rd(jt, OD.RATED_TORQUE)
            if rated != u.rated_torque_od:
                raise BridgeError(
                    f'{where}: motor rated torque 0x6076 = {rated}, config '
                    f'{name}.rated_torque gives {u.rated_torque_od} '
                    f'({u.rated_torque} N m / {u.rated_torque_unit} N m per LSB): '
                    f'torque scaling would be wrong')
        # drive-side limit just above the bridge's own (the bridge clips first)
        lim = min(cfg.torque_limit[i], u.max_joint_torque)
        self._wr(jt, OD.MAX_TORQUE, min(0xFFFF, abs(u.torque_to_permille(lim)) + 1))
        self._wr(jt, OD.QUICK_STOP_OPTION, 2)
        self._wr(jt, OD.TARGET_TORQUE, 0)
        self._wr(jt, OD.CURRENT_SETPOINT, 0)
        self._wr(jt, OD.PRODUCER_HEARTBEAT, cfg.heartbeat_period_ms)
        if cfg.drive_consumer_timeout_ms:
            self._wr(jt, OD.CONSUMER_HEARTBEAT,
                     (cfg.master_node_id << 16) | cfg.drive_consumer_timeout_ms, 1)
        self._wr(jt, OD.COMM_CYCLE_PERIOD, round(cfg.period * 1e6))
        mode = OD.TORQUE_MODES[cfg.torque_mode]
        st = decode_statusword(self._rd(jt, OD.STATUSWORD))
        if st is State.OPERATION_ENABLED:
            # a drive left enabled by a previous run: disable before changing its mode
            self._wr(jt, OD.CONTROLWORD, cia402.CONTROLWORD[Command.SHUTDOWN])
        self._wr(jt, OD.MODES_OF_OPERATION, mode)
        shown = self._rd(jt, OD.MODES_DISPLAY)
        if shown != mode:
            raise BridgeError(f'{where}: modes of operation display is {shown}, '
                              f'wanted {mode} ({cfg.torque_mode})')
        # PDO mapping
        rx, tx = OD.PDO_LAYOUT[cfg.torque_mode]
        for maps, layout in ((node.rpdo.map, rx), (node.tpdo.map, tx)):
            for n, m in maps.items():
                m.clear()
                m.cob_id = m.predefined_cob_id
                m.trans_type = 1
                m.enabled = n <= len(layout)
                if m.enabled:
                    for index, bits in layout[n - 1]:
                        m.add_variable(index, 0, bits)
                try:
                    m.save()
                except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
                    raise BridgeError(f'{where}: writing the mapping of '
                                      f'{m.com_record.od.name} failed: {exc}') from exc
        # the cyclic frames are packed and unpacked with struct (od.pdo_struct), not through
        # python-canopen's PdoVariable (same bytes, a fraction of the cost per cycle)
        od = node.object_dictionary
        try:
            jt.rpdo_struct = OD.pdo_struct(rx[0], od)
            tpdo = {n: (OD.pdo_struct(tx[n - 1], od),
                        tuple(TPDO_FIELDS.get(i) for i, _ in tx[n - 1]))
                    for n in range(1, len(tx) + 1)}
        except ValueError as exc:
            raise BridgeError(f'{where}: {exc}') from None
        assert rx[0][0][0] == OD.CONTROLWORD         # RPDO1 is pack(controlword, target)
        jt.rpdo_cob = node.rpdo.map[1].cob_id
        for cob, cb in jt.subs:                  # a second start(): not twice
            self.network.unsubscribe(cob, cb)
        jt.subs, jt.tpdo = [], tpdo
        for n in tpdo:
            cob = node.tpdo.map[n].cob_id
            cb = (lambda can_id, data, ts, jt=jt, n=n: self._on_tpdo(jt, n, data))
            self.network.subscribe(cob, cb)
            jt.subs.append((cob, cb))

    def _enable(self, jt: _Joint, clear_faults: bool) -> None:
        """Walk one drive to Operation enabled over SDO (before the cycle runs)."""
        name = jt.cfg.name
        where = f'drive {name} (node {jt.cfg.node_id})'
        end = time.monotonic() + self.cfg.bringup_timeout
        prev = 0
        while True:
            st = decode_statusword(self._rd(jt, OD.STATUSWORD))
            if st is State.OPERATION_ENABLED:
                return
            if time.monotonic() > end:
                raise BridgeError(f'{where}: did not reach operation enabled within '
                                  f'{self.cfg.bringup_timeout} s (state {st.value})')
            cw = cia402.next_command(st, prev, allow_fault_reset=clear_faults)
            if cw is None:
                if st is State.FAULT:
                    code = self._rd(jt, OD.ERROR_CODE)
                    raise BridgeError(f'{where} is in FAULT ({describe_fault(code)}); remove '
                                      f'the cause, then start(clear_faults=True)')
                time.sleep(0.002)               # an automatic transition is pending
                continue
            self._wr(jt, OD.CONTROLWORD, cw)
            prev = cw
            self._wait_change(jt, st, 0.1)

    def start(self, clear_faults: bool = False) -> TickResult:
        """Configure and enable every drive; returns the first measurement (over SDO).

        Raises :class:`BridgeError` naming the drive and the reason; a drive in Fault is
        only reset with ``clear_faults=True``.
        """
        self.open()
        for i, jt in enumerate(self.joints):
            self._configure(i, jt)
        self.network.nmt.state = 'OPERATIONAL'      # broadcast: PDOs on
        for jt in self.joints:
            self._enable(jt, clear_faults)
            jt.controlword = cia402.CONTROLWORD[Command.ENABLE_OPERATION]
        return self.start_measurement()

    def start_measurement(self, hold: bool = False) -> TickResult:
        """The first measurement over SDO, the cycle armed; ``hold``: torque stays off
        (the safe state, reason 'held'), as the managed bridge's inactive state."""
        # first measurement over SDO (never hold self._lock across bus I/O: the notifier
        # thread takes it for heartbeats and would then sit on the SDO answers)
        actual = OD.TORQUE_ACTUAL if self.cfg.torque_mode == 'cst' else OD.CURRENT_ACTUAL
        first = [(self._rd(jt, OD.POSITION_ACTUAL), self._rd(jt, OD.VELOCITY_ACTUAL),
                  self._rd(jt, actual), self._rd(jt, OD.STATUSWORD)) for jt in self.joints]
        now = self.clock()
        with self._lock:
            for jt, (pos, vel, tq, sw) in zip(self.joints, first):
                jt.position, jt.velocity, jt.torque_raw, jt.statusword = pos, vel, tq, sw
                jt.hb_time = now                  # heartbeat timeout counts from start
                jt.hb_state = None
                jt.missed = 0
            self._pending_faults.clear()
        self.safe, self.reason, self.reasons = False, None, []
        self._stopped_at_once = False
        if hold:
            self.safe, self.reason = True, 'held: torque off (inactive)'
        self._last_tick = None
        self._last_hb_sent = None
        self.gaps = self._gap_policy()
        self.started = True
        self.last = self._result(np.zeros(len(self.joints)), (0,) * len(self.joints),
                                 True, None, None)
        return self.last

    def stop(self) -> None:
        """Zero torque and disable voltage on every drive (SDO), switch their consumer
        heartbeat off (a planned stop is not a lost master), NMT pre-operational."""
        if self.network is None:
            return
        self.started = False
        self.safe = True
        self.reason = self.reason or 'stopped'
        self._settle_sdo()
        for jt in self.joints:
            try:
                jt.node.sdo[OD.TARGET_TORQUE].raw = 0
                jt.node.sdo[OD.CONTROLWORD].raw = cia402.CONTROLWORD[Command.DISABLE_VOLTAGE]
                if self.cfg.drive_consumer_timeout_ms:
                    # our heartbeat stops with the ticks: a planned stop is not a fault
                    jt.node.sdo[OD.CONSUMER_HEARTBEAT][1].raw = 0
            except Exception as exc:
                log.warning('bridge: could not disable drive %s: %s', jt.cfg.name, exc)
        try:
            self.network.nmt.state = 'PRE-OPERATIONAL'
        except Exception as exc:        # pragma: no cover
            log.warning('bridge: NMT pre-operational failed: %s', exc)

    # ------------------------------------------------------------------ safety

    def enter_safe_state(self, reason: str, counter: str | None = None,
                         defer=None, immediate: bool = False) -> None:
        """Latch the safe state (zero torque from the next SYNC on), recording ``reason``.

        Called by the checks of :meth:`tick`, and by the node (e-stop, stale commands).
        ``defer``: called with the log line's function instead of logging now (the node
        logs after the SYNC that carries the zero torque). ``immediate`` (the node's e-stop
        and latched faults, with ``cfg.immediate_stop``): the safe controlword also goes to
        every drive now, as an expedited SDO download of 0x6040, which a CiA 402 drive obeys
        on reception, not at the next SYNC as its synchronous RPDO; the next SYNC's RPDOs
        carry it too. The SDO answers are not waited for (:meth:`_settle_sdo`).
        """
        if counter:
            self.counters[counter] += 1
        if len(self.reasons) < 100:
            self.reasons.append(reason)
        if self._rearm_left:
            self._rearm_left = 0
            self.counters['rearm_failures'] += 1
            self._rearm_note = f'rearm aborted: {reason}'
        if not self.safe:
            self.safe = True
            self.reason = reason
            self.counters['safe_entries'] += 1
            if immediate and self.cfg.immediate_stop and not self._stopped_at_once:
                self._stop_by_sdo()
            if defer is not None:
                defer(lambda: log.error('bridge: safe state: %s', reason))
            else:
                log.error('bridge: safe state: %s', reason)

    def safe_controlword(self) -> int:
        """The controlword of the safe state (``cfg.safe_action``)."""
        return cia402.CONTROLWORD[Command.QUICK_STOP if self.cfg.safe_action == 'quick_stop'
                                  else Command.DISABLE_VOLTAGE]

    def stop_at_once(self) -> None:
        """An e-stop word was just taken (on the taker's thread, which does not wait for
        the node's lock or the tick): the expedited SDO stop of :meth:`enter_safe_state`
        (``cfg.immediate_stop``) goes now, before the safe state is latched; a CiA 402
        drive obeys it on reception. Until a rearm, the bridge reads the drives' leaving
        Operation enabled as this stop (the safe state with reason :data:`STOP_REASON`,
        not a state fault), enters that safe state at its next tick if nothing did before,
        and does not send the SDO stop again."""
        if not self.cfg.immediate_stop:
            return
        self._stopped_at_once = True       # before the frames: a tick may read their effect
        if not self._stop_by_sdo():
            self._stopped_at_once = False

    def _stop_by_sdo(self) -> bool:
        """The safe controlword to every drive now: one expedited SDO download request
        each (0x600 + id; 2 bytes to 0x6040:0), sent on the caller's thread without waiting
        for the answers. A frame that cannot be sent is counted; the next SYNC carries the
        same controlword anyway. Returns whether it was sent (a started bridge, not held)."""
        net = self.network
        if not self.started or net is None or self.hold_controlword is not None:
            return False
        cw = self.safe_controlword()
        frame = bytes((SDO_DOWNLOAD_2, OD.CONTROLWORD & 0xFF, OD.CONTROLWORD >> 8, 0,
                       cw & 0xFF, cw >> 8, 0, 0))
        for jt in self.joints:
            try:
                net.send_message(0x600 + jt.cfg.node_id, frame)
                self.counters['immediate_stops'] += 1
            except Exception as exc:        # the bus is sick: the SYNC path still stops
                self.counters['immediate_stop_failures'] += 1
                log.warning('bridge: immediate stop of %s not sent: %s', jt.cfg.name, exc)
        self._sdo_async_at = time.monotonic()
        return True

    def _settle_sdo(self) -> None:
        """Before a confirmed SDO transfer: let the answers of an immediate stop arrive
        (:data:`SDO_SETTLE` s after it), then drop them, so none is taken for the answer of
        the transfer."""
        if self._sdo_async_at is None:
            return
        wait = self._sdo_async_at + SDO_SETTLE - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self._sdo_async_at = None
        for jt in self.joints:
            jt.node.sdo.responses = queue.Queue()

    def _check_before(self, now: float) -> None:
        # a gap is ridden through, a burst limps, a loss latches (.gaps; not judged in the
        # first grace_cycles: a 45 ms first SYNC after bring-up must not latch the session)
        v = self.gap = self.gaps.observe(
            self.cycle, None if self._last_tick is None else now - self._last_tick)
        if self._last_tick is None:
            # the heartbeat timeout counts from the first cycle, as lateness does (drives
            # that clock their heartbeats by SYNC send none before it)
            with self._lock:
                for jt in self.joints:
                    if jt.hb_time is not None:
                        jt.hb_time = max(jt.hb_time, now)
        if v.kind == LOSS:
            self.enter_safe_state(v.text, 'overruns')
        elif v.text and v.kind != 'gap':
            log.warning('bridge: %s', v.text)
        self._check_async(now)

    def _check_async(self, now: float) -> None:
        with self._lock:
            faults, self._pending_faults = self._pending_faults, []
            hb = [(jt, jt.hb_time, jt.hb_state) for jt in self.joints]
        for f in faults:
            self.enter_safe_state(f)
        if self.cfg.heartbeat_period_ms:
            for jt, t, st in hb:
                if t is not None and now - t > self.cfg.heartbeat_timeout:
                    with self._lock:
                        jt.hb_time = None       # report once; rearm needs a new heartbeat
                    self.enter_safe_state(
                        f'drive {jt.cfg.name} (node {jt.cfg.node_id}) heartbeat lost: '
                        f'none for {(now - t) * 1e3:.1f} ms (timeout '
                        f'{self.cfg.heartbeat_timeout * 1e3:.1f} ms)', 'heartbeat_lost')
                elif st is not None and st != 5:
                    with self._lock:
                        jt.hb_state = None
                    self.enter_safe_state(
                        f'drive {jt.cfg.name} (node {jt.cfg.node_id}) heartbeat reports NMT '
                        f'{NMT_STATE_NAMES.get(st, st)}', 'nmt_faults')

    def _check_after(self, fresh_by_joint) -> None:
        cfg = self.cfg
        for jt, fresh in zip(self.joints, fresh_by_joint):
            if not fresh:
                jt.missed += 1
                self.counters['missed_responses'] += 1
                if jt.missed >= cfg.max_missed_responses:
                    self.enter_safe_state(
                        f'drive {jt.cfg.name} (node {jt.cfg.node_id}) did not answer SYNC '
                        f'{self.cycle} within {cfg.response_timeout * 1e3:.1f} ms '
                        f'({jt.missed} in a row)')
                continue
            jt.missed = 0
            st = decode_statusword(jt.statusword)
            if not self.safe and not self._rearm_left and st is not State.OPERATION_ENABLED:
                if self._stopped_at_once:       # the drive obeyed stop_at_once's SDO
                    self.enter_safe_state(STOP_REASON)
                    continue
                self.enter_safe_state(
                    f'drive {jt.cfg.name} (node {jt.cfg.node_id}) left operation enabled: '
                    f'{st.value} (statusword 0x{jt.statusword:04X})', 'state_faults')
        if cfg.joint_limits is not None and not self.safe:
            q = self._q()
            lo, hi = cfg.joint_limits
            for i, jt in enumerate(self.joints):
                if not (lo[i] <= q[i] <= hi[i]):
                    self.enter_safe_state(
                        f'joint {jt.cfg.name} at {q[i]:.4f} rad is outside its hard limits '
                        f'[{lo[i]}, {hi[i]}]', 'joint_limit')

    # ------------------------------------------------------------------ rearm

    def request_rearm(self) -> tuple[bool, str]:
        """Start bringing the drives back to Operation enabled over the next ticks.

        Refused while a drive's heartbeat is missing. Succeeds (safe state cleared) once
        every drive reports Operation enabled; fails after ``rearm_timeout_cycles`` ticks.
        The caller (the node) checks its own conditions (e-stop released, within limits).
        """
        if not self.started:
            return False, 'bridge not started'
        if self.hold_controlword is not None:
            return False, 'drives held (inactive): activate the bridge first'
        if not self.safe:
            return True, 'not in safe state'
        now = self.clock()
        with self._lock:
            missing = [jt.cfg.name for jt in self.joints
                       if self.cfg.heartbeat_period_ms and (
                           jt.hb_time is None or now - jt.hb_time > self.cfg.heartbeat_timeout)]
            self._pending_faults.clear()
        if missing:
            return False, f'no heartbeat from drive(s) {", ".join(missing)}'
        self._rearm_left = self.cfg.rearm_timeout_cycles
        self._rearm_note = 'rearming'
        return True, 'rearming: fault reset / enable through the controlword'

    @property
    def rearm_status(self) -> str:
        return self._rearm_note

    def _rearm_step(self) -> None:
        """One tick of the rearm walk (controlwords are set for this tick's RPDO)."""
        states = [decode_statusword(jt.statusword) for jt in self.joints]
        if all(s is State.OPERATION_ENABLED for s in states) and all(
                jt.controlword == cia402.CONTROLWORD[Command.ENABLE_OPERATION]
                for jt in self.joints):
            self._rearm_left = 0
            self.safe, self.reason = False, None
            self._stopped_at_once = False
            self.counters['rearms'] += 1
            self._rearm_note = 'rearmed'
            log.warning('bridge: rearmed, drives enabled')
            return
        self._rearm_left -= 1
        if self._rearm_left <= 0:
            self.counters['rearm_failures'] += 1
            self._rearm_note = ('rearm failed: ' + ', '.join(
                f'{jt.cfg.name} {s.value}' for jt, s in zip(self.joints, states)))
            self.reason = self._rearm_note
            return
        for jt, s in zip(self.joints, states):
            cw = cia402.next_command(s, jt.controlword, allow_fault_reset=True)
            if cw is not None:
                jt.controlword = cw

    # ------------------------------------------------------------------ the cycle

    def _q(self) -> np.ndarray:
        return np.array([jt.cfg.units.counts_to_rad(jt.position) for jt in self.joints])

    def _result(self, commanded, raw, fresh, latency, period) -> TickResult:
        mode = self.cfg.torque_mode
        eff = [jt.cfg.units.permille_to_torque(jt.torque_raw) if mode == 'cst'
               else jt.cfg.units.current_ma_to_torque(jt.torque_raw) for jt in self.joints]
        return TickResult(
            cycle=self.cycle, q=self._q(),
            qd=np.array([jt.cfg.units.velocity_to_rad_s(jt.velocity) for jt in self.joints]),
            effort=np.array(eff), commanded=np.asarray(commanded, dtype=float),
            raw_target=tuple(raw), controlwords=tuple(jt.controlword for jt in self.joints),
            statuswords=tuple(jt.statusword for jt in self.joints),
            states=tuple(decode_statusword(jt.statusword) for jt in self.joints),
            fresh=fresh, safe=self.safe, reason=self.reason, latency=latency, period=period)

    def _command(self, u) -> np.ndarray:
        n = len(self.joints)
        try:
            arr = np.asarray(u, dtype=float).reshape(n)
        except (TypeError, ValueError):
            self.counters['rejected_commands'] += 1
            return np.zeros(n)
        if not np.all(np.isfinite(arr)):
            self.counters['rejected_commands'] += 1
        out = np.array(limit_torque(arr, self.cfg.torque_limit))
        if np.any(out != np.where(np.isfinite(arr), arr, 0.0)):
            self.counters['limited'] += 1
        return out

    def tick(self, u) -> TickResult:
        """One cycle at the current ``clock()``: apply ``u`` (N m per joint), SYNC, read.

        ``u`` goes through the last-line limit; in the safe state it is ignored and zero
        torque is sent. Returns the actuals the drives reported for this SYNC.
        """
        if not self.started or self.network is None:
            raise BridgeError('bridge not started')
        t0 = time.perf_counter()
        now = self.clock()
        period = None if self._last_tick is None else now - self._last_tick
        self._check_before(now)
        self._last_tick = now
        cfg = self.cfg
        if self._stopped_at_once and not self.safe:
            self.enter_safe_state(STOP_REASON)    # the drives have been told already
        if self._rearm_left:
            self._rearm_step()
        if self.safe:
            cmd = np.zeros(len(self.joints))
            if not self._rearm_left:
                safe_cw = self.safe_controlword()
                if self.hold_controlword is not None:
                    if self.hold_after_quick_stop > 0:
                        self.hold_after_quick_stop -= 1
                    else:
                        safe_cw = self.hold_controlword
                for jt in self.joints:
                    jt.controlword = safe_cw
        else:
            cmd = self._command(u) if self.gap.kind != LIMP else np.zeros(len(self.joints))
            for jt in self.joints:
                jt.controlword = cia402.CONTROLWORD[Command.ENABLE_OPERATION]
        raw = []
        for jt, tau in zip(self.joints, cmd):
            uu = jt.cfg.units
            r = uu.torque_to_permille(tau) if cfg.torque_mode == 'cst' \
                else uu.torque_to_current_ma(tau)
            raw.append(r)
        net = self.network
        with self._lock:
            self._expected = {(jt.cfg.node_id, n) for jt in self.joints for n in jt.tpdo}
            for jt in self.joints:
                jt.got = set()
        for jt, r in zip(self.joints, raw):
            net.send_message(jt.rpdo_cob, jt.rpdo_struct.pack(jt.controlword, r))
        if cfg.drive_consumer_timeout_ms and (
                self._last_hb_sent is None
                or now - self._last_hb_sent >= cfg.master_heartbeat_ms * 1e-3 - 1e-9):
            net.send_message(0x700 + cfg.master_node_id, [5])
            self._last_hb_sent = now
        t_sync = time.perf_counter()
        net.sync.transmit()
        with self._answered:
            self._answered.wait_for(lambda: not self._expected, cfg.response_timeout)
            latency = time.perf_counter() - t_sync if not self._expected else None
            fresh_by = [len(jt.got) == len(jt.tpdo) for jt in self.joints]
            self._expected = set()
        self._check_async(now)          # EMCYs first: the most telling reason
        self._check_after(fresh_by)
        self.counters['cycles'] += 1
        res = self._result(cmd, raw, all(fresh_by), latency, period)
        res.limp = self.gap.kind == LIMP and not self.safe
        self.last = res
        self.cycle += 1
        self.stats.add(period, latency, time.perf_counter() - t0)
        return res

    # ------------------------------------------------------------------ diagnostics

    def diagnostics(self) -> dict:
        """Counters, state and timing figures as a flat mapping of strings (for
        diagnostic_msgs KeyValue)."""
        out = {k: str(v) for k, v in {**self.counters, **self.gaps.counters}.items()}
        out['gap_max_ms'] = f'{self.gaps.gap_max * 1e3:.3f}'
        out['limp'] = str(self.gaps.limp)
        out['safe'] = str(self.safe)
        out['reason'] = self.reason or ''
        out['rearm'] = self._rearm_note
        if self.last is not None:
            for jt, st, sw in zip(self.joints, self.last.states, self.last.statuswords):
                out[f'{jt.cfg.name}.state'] = st.value
                out[f'{jt.cfg.name}.statusword'] = f'0x{sw:04X}'
        for k, (mean, mx) in self.stats.brief().items():
            out[f'{k}_mean_ms'] = f'{mean:.3f}'
            out[f'{k}_max_ms'] = f'{mx:.3f}'
        return out
