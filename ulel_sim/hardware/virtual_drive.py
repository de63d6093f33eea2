"""Simulated EPOS-like drives on a python-can virtual bus, moving the ULEL plant model.

:class:`VirtualDrives` is one ``canopen.Network`` on its own python-can ``virtual`` bus
(join it with the same ``channel`` name; use one channel per session), holding one
``canopen.LocalNode`` per joint with the dictionary of :mod:`.od`. Each drive runs the
CiA 402 state machine of :mod:`.cia402` on the controlwords it receives (SDO or RPDO) and
serves its dictionary over SDO; the PDO mapping the master writes is re-read from the
dictionary (on NMT start and whenever it changed), so a wrong mapping shows up as wrong data.

The motor and load of *all* joints is one :class:`ulel_sim.integrate.Plant`, stepped once
per SYNC with the torques the drives produce. On SYNC ``k`` every drive, in this order:

1. takes its automatic CiA 402 transitions (fault reaction -> fault, quick stop -> switch
   on disabled), then applies the RPDOs received since SYNC ``k-1`` (synchronous RPDOs);
2. produces a torque only in *Operation enabled* with the configured mode: target
   (per mille, or mA in current mode) limited by 0x6072 and the current limit, else 0;
3. with ``sample='at_sync'`` (default, as real drives) latches position and velocity
   *now* and the torque actual of the period that just ended (``t_k-1 -> t_k``), then the
   plant integrates ``t_k -> t_k+1`` under the new torque;
   with ``sample='after_step'`` it integrates first and reports ``x(t_k+1)`` and the torque
   of ``t_k -> t_k+1`` (torque actual is always the torque of the last period): the bridge
   loop is then the batch loop ``u_k = C(x_k); x_k+1 = f(x_k, u_k)`` exactly (up to the
   integer scaling), which the tests use; ``'at_sync'`` adds the one-period transport
   delay of a real SYNC/PDO cycle;
4. sends its heartbeat when due (``heartbeat_clock='sync'``: every round(T_hb / dt)
   SYNCs, deterministic for tests; ``'timer'``: the canopen producer on a wall-clock
   thread, as a real drive), then TPDOs (unless told to drop them).

``lockstep=True`` (the bridge on the session's step, no wall clock): the physics of the
period that starts at SYNC ``k`` is integrated at SYNC ``k+1``, just before its actuals are
latched (what is reported and applied is the same as ``'at_sync'``; only the moment the
model computes it moves), so :attr:`disturbance` is then the disturbance of the period that
*ends* at the next SYNC: SYNC ``k+1`` needs exactly what ``plant_sim`` needs for its step
``k`` (the command of state ``k`` and the disturbance of sample ``k``). Heartbeats are clocked
by SYNC and the consumer heartbeat is checked on SYNC time (``sync_count * dt``), so a slow
graph between two steps is never a lost master.

Simulated time advances only on SYNC (``plant.k``). Faults: :meth:`inject_fault` (EMCY +
fault reaction at once), :meth:`stop_heartbeat`, :meth:`drop_responses`, plus two drive
watchdogs: an RPDO timeout (``rpdo_timeout_syncs``, SYNC-counted, EMCY 0x8250) and the
consumer heartbeat 0x1016 on the master's heartbeat (wall clock, EMCY 0x8130), which is
what stops the motors when the bridge process itself dies.
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import canopen
import numpy as np
from canopen.nmt import NmtSlave
from canopen.sdo import SdoAbortedError

from ulel_sim.integrate import Plant, rk4_sample, torque_cut_pieces

from . import cia402, drive_pdo, loopback
from . import od as OD
from .cia402 import DriveStateMachine, State
from .units import DEFAULT_JOINTS, JointConfig, round_half_away, saturate
from .virtual_homing import HomingSim

log = logging.getLogger(__name__)

SAMPLE_MODES = ('at_sync', 'after_step')
HEARTBEAT_CLOCKS = ('timer', 'sync')
NMT_OPERATIONAL = 5
NMT_PRE_OPERATIONAL = 127
#: SDO abort: value range of parameter exceeded / general parameter incompatibility.
ABORT_VALUE_RANGE = 0x06090030
ABORT_INCOMPATIBLE = 0x06040043
#: Notifier poll period (s): bounds how long closing a network takes.
NOTIFIER_CYCLE = 0.05


class _DriveNmt(NmtSlave):
    """NMT slave that boots properly on reset commands and can clock heartbeats by SYNC."""

    def __init__(self, node_id, local_node, sync_clocked: bool, on_state):
        super().__init__(node_id, local_node)
        self.sync_clocked = sync_clocked
        self._on_state = on_state
        self.heartbeat_stopped = False

    def on_command(self, can_id, data, timestamp):
        cmd, node_id = data[0], data[1]
        if node_id not in (self.id, 0):
            return
        if cmd in (129, 130):                    # reset node / reset communication
            self.boot()
            return
        old = self._state
        super().on_command(can_id, data, timestamp)
        if self._state != old:
            self._on_state(old, self._state)

    def boot(self):
        """Boot-up message, then pre-operational (heartbeat per 0x1017)."""
        old = self._state
        self.send_command(129)                   # -> INITIALISING: sends the boot-up [0]
        self.send_command(128)                   # -> PRE-OPERATIONAL: starts the heartbeat
        self._on_state(old, self._state)

    def start_heartbeat(self, heartbeat_time_ms: int):
        if self.sync_clocked:
            self._heartbeat_time_ms = heartbeat_time_ms
            return
        self._heartbeat_time_ms = heartbeat_time_ms
        if self.heartbeat_stopped:
            return
        super().start_heartbeat(heartbeat_time_ms)


class _DriveNode(canopen.LocalNode):
    """A LocalNode whose NMT slave is :class:`_DriveNmt`."""

    def __init__(self, node_id, od, sync_clocked, on_state):
        super().__init__(node_id, od)
        # canopen 2.4.1 registers the stock NmtSlave's 0x1017 handler in __init__:
        # replace that slave (and its handler) by ours before the node joins a network
        self._write_callbacks.remove(self.nmt.on_write)
        self.nmt = _DriveNmt(self.id, self, sync_clocked, on_state)
        self.add_write_callback(self.nmt.on_write)


@dataclass
class SyncRecord:
    """What the drives did at one SYNC (for tests and figures)."""

    k: int                      # SYNC index (plant sample) at which it was applied
    target: tuple               # raw target of each drive after the RPDO (per mille or mA)
    applied: np.ndarray         # joint torque produced (N m), shape (n,)
    states: tuple               # cia402.State of each drive after the SYNC's transitions
    responded: tuple            # whether each drive sent its TPDOs


class _Drive:
    """State of one virtual drive (internal)."""

    def __init__(self, cfg: JointConfig, node: _DriveNode, quick_stop_option: int):
        self.cfg = cfg
        self.units = cfg.units
        self.node = node
        self.sm = DriveStateMachine(quick_stop_option)
        self.mode = OD.MODE_NONE
        self.position = 0
        self.velocity = 0
        self.torque_raw = 0          # per mille
        self.current_raw = 0         # mA
        self.drop = 0                # SYNCs left whose TPDOs are dropped (-1: until resumed)
        self.hb_counter = 0
        self.rpdo_last_ts = None
        self.rpdo_missing = 0
        self.consumer = None         # (master node id, time ms) from 0x1016:1
        self.consumer_last = None    # wall time of the last master heartbeat
        self.pdo_dirty = True
        #: enabled TPDOs as (PdoMap, struct or None, [(index, subindex, ODVariable)]), built
        #: when the master rewrites the mapping: see _send_tpdos
        self.tpdo_codec: list = []
        #: enabled RPDOs as (n, PdoMap, frame length or None, [(index, subindex, bytes)]):
        #: see drive_pdo.apply_rpdos
        self.rpdo_codec: list = []
        #: ODVariable of each object the SYNC reads from the store (see _stored)
        self.od_var = {i: node.object_dictionary[i] for i in
                       (OD.TARGET_TORQUE, OD.CURRENT_SETPOINT, OD.MAX_TORQUE)}
        # the simulated rig (``rig=``): position actual = enc_sign * counts(q) + shift, the
        # shift being the encoder's wake-up count until homing sets it (0 without a rig:
        # the drive's counts are its config's, homed)
        self.pos_units = cfg.units
        self.shift = 0
        self.enc_sign = 1
        self.homed = True
        self.homing: HomingSim | None = None
        self.refuse_enable = False
        self.cw_prev = 0


class VirtualDrives:
    """Simulated CiA 402 drives of all joints, sharing one plant, on a virtual CAN bus.

    Parameters
    ----------
    plant : Plant
        The motor+load model of all joints (stepped once per SYNC).
    channel : str
        python-can virtual channel name (one per session).
    joints : sequence of JointConfig
        Names, node ids and scaling, in the plant's joint order.
    sample : {'at_sync', 'after_step'}
        When the TPDO actuals are sampled (see the module docstring).
    heartbeat_clock : {'timer', 'sync'}
    disturbance_kind : {'acceleration', 'torque'}
        Passed to ``Plant.step`` with :attr:`disturbance`.
    rpdo_timeout_syncs : int
        In Operation enabled, fault (EMCY 0x8250) after this many SYNCs without an RPDO;
        0 disables.
    history : int
        SYNC records kept in :attr:`records`.
    lockstep : bool
        Deferred physics and SYNC-clocked heartbeats (see the module docstring); needs
        ``sample='at_sync'`` and ``heartbeat_clock='sync'``.
    consumer_thread : bool
        Check the consumer heartbeat (0x1016) on a wall-clock thread of its own, which also
        faults the drives of a bridge that stopped ticking altogether (a real drive's own
        timer). False: at each SYNC and at each master heartbeat's arrival, before it counts
        (a gap longer than the timeout faults them when the cycle resumes), so no thread of
        normal priority takes the drives' lock or the GIL beside the bridge's tick (in a
        bridge process with a SCHED_FIFO tick, such a thread preempted by a loaded machine
        while holding them stalled the tick). Always False in lockstep (SYNC time).
    interface : {'virtual', 'loopback'}
        The in-process bus: python-can's threaded ``virtual`` (a notifier thread on each
        side, as on a real bus), or :mod:`ulel_sim.hardware.loopback` (frames handled in the
        sender's thread).
    """

    def __init__(self, plant: Plant, channel: str, joints: Sequence[JointConfig] = DEFAULT_JOINTS,
                 *, sample: str = 'at_sync', heartbeat_clock: str = 'timer',
                 disturbance_kind: str = 'acceleration', quick_stop_option: int = 2,
                 rpdo_timeout_syncs: int = 0, history: int = 20_000,
                 interface: str = 'virtual', lockstep: bool = False,
                 consumer_thread: bool = True, rig=None, faults: dict | None = None):
        if sample not in SAMPLE_MODES:
            raise ValueError(f'virtual_drives.sample: must be one of {SAMPLE_MODES}, '
                             f'got {sample!r}')
        if interface not in loopback.BUSES:
            raise ValueError(f'virtual_drives.interface: must be one of {loopback.BUSES}, '
                             f'got {interface!r}')
        if heartbeat_clock not in HEARTBEAT_CLOCKS:
            raise ValueError(f'virtual_drives.heartbeat_clock: must be one of '
                             f'{HEARTBEAT_CLOCKS}, got {heartbeat_clock!r}')
        if lockstep and (sample, heartbeat_clock) != ('at_sync', 'sync'):
            raise ValueError(f"virtual_drives.lockstep: needs sample 'at_sync' and "
                             f"heartbeat_clock 'sync', got {sample!r}, {heartbeat_clock!r}")
        if len(joints) != len(plant.q):
            raise ValueError(f'virtual_drives.joints: {len(joints)} joints for a plant of '
                             f'{len(plant.q)}')
        ids = [j.node_id for j in joints]
        if len(set(ids)) != len(ids):
            raise ValueError(f'virtual_drives.joints: node ids must differ, got {ids}')
        self.plant = plant
        self.channel = channel
        self.joints = tuple(joints)
        self.sample = sample
        self.heartbeat_clock = heartbeat_clock
        self.disturbance_kind = disturbance_kind
        self.quick_stop_option = quick_stop_option
        self.rpdo_timeout_syncs = int(rpdo_timeout_syncs)
        self.interface = interface
        self.lockstep = bool(lockstep)
        self.consumer_thread = bool(consumer_thread) and not self.lockstep
        self._pending = None             # lockstep: torque of the period not yet integrated
        #: Disturbance held over the next sample, per joint (unit per ``disturbance_kind``).
        self.disturbance = np.zeros(len(joints))
        self.records: collections.deque[SyncRecord] = collections.deque(maxlen=history)
        self.sync_count = 0
        self._applied_prev = np.zeros(len(joints))
        #: the sample under way in real time ('at_sync'): (monotonic time of its SYNC,
        #: q and qd at its start, the torque applied, the disturbance and its kind, and per
        #: joint the fraction of the sample its torque acted: 1 until a cut), so a power
        #: stage cut before the next SYNC ends the torque where it was cut
        self._period = None
        #: the wall clock of the period's start and of a cut (tests give their own)
        self.wall: Callable[[], float] = time.monotonic
        #: (SYNC count, joint index, time) of every cut of a drive's power
        #: stage (Operation enabled left) by a controlword, an RPDO's or an SDO's, on
        #: :attr:`wall`
        self.torque_off: collections.deque = collections.deque(maxlen=1000)
        self.emcy_sent: list[tuple[int, int]] = []      # (node id, code)
        self.network: canopen.Network | None = None
        self._drives: list[_Drive] = []
        self._lock = threading.RLock()
        self._monitor: threading.Thread | None = None
        self._stop = threading.Event()
        #: per joint the rig's VirtualJoint (rigfile): hard stop, reference, wake-up counts
        self.rig = None if rig is None else tuple(rig)
        #: {joint name: {'direction': -1, 'refuse_enable': True}}: simulated wiring faults
        self.faults = dict(faults or {})

    # ------------------------------------------------------------------ life cycle

    def open(self) -> 'VirtualDrives':
        """Join the bus, create the drives and boot them (boot-up, pre-operational)."""
        if self.network is not None:
            return self
        net = canopen.Network()
        net.NOTIFIER_CYCLE = NOTIFIER_CYCLE
        try:
            for cfg in self.joints:
                u = cfg.units
                max_pm = saturate(round_half_away(
                    u.current_limit * u.torque_constant / u.rated_torque_exact * 1000.0),
                    (0, 0xFFFF))
                odict = OD.make_od(cfg.node_id, rated_torque_od=u.rated_torque_od,
                                   rated_current_ma=round_half_away(u.current_limit * 1000),
                                   max_torque_permille=max_pm)
                i = len(self._drives)
                node = _DriveNode(cfg.node_id, odict, self.heartbeat_clock == 'sync',
                                  lambda old, new, i=i: self._on_nmt_state(i, old, new))
                d = _Drive(cfg, node, self.quick_stop_option)
                self._set_up_rig(d, i)
                node.add_read_callback(lambda i=i, **kw: self._on_read(i, **kw))
                node.add_write_callback(lambda i=i, **kw: self._on_write(i, **kw))
                self._drives.append(d)
                net.add_node(node)
            self._sample()
            # compile/load the plant's numba kernel now, not inside the first SYNC
            p = self.plant
            rk4_sample(p.p, p.q[0], p.q[1], p.qd[0], p.qd[1], 0.0, 0.0, 0.0, 0.0, p.dt, 1)
            net.subscribe(0x80, self._on_sync)
            loopback.connect_network(net, self.interface, self.channel,
                                     receive_own_messages=False)
            self.network = net
            for d in self._drives:
                d.sm.step()                    # power on: not ready -> switch on disabled
                d.node.nmt.boot()
            self._stop.clear()
            if not self.consumer_thread:       # consumer heartbeat checked at each SYNC
                return self
            self._monitor = threading.Thread(target=self._watch_consumer, daemon=True,
                                             name=f'virtual-drives-{self.channel}')
            self._monitor.start()
        except BaseException:
            self.network = net
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop the drives' timers and leave the bus (idempotent)."""
        self._stop.set()
        if self._monitor is not None:
            self._monitor.join(1.0)
            self._monitor = None
        net, self.network = self.network, None
        if net is None:
            return
        for d in self._drives:
            try:
                d.node.nmt.stop_heartbeat()
            except Exception:       # pragma: no cover - best effort on the way out
                pass
        loopback.disconnect_network(net, 'virtual drives', log)

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ helpers

    def _index(self, joint) -> int:
        if isinstance(joint, str):
            for i, j in enumerate(self.joints):
                if j.name == joint:
                    return i
            raise KeyError(f'no joint named {joint!r}')
        return int(joint)

    def state(self, joint) -> State:
        """CiA 402 state of a joint's drive (name or index)."""
        return self._drives[self._index(joint)].sm.state

    def drive(self, joint) -> _Drive:
        """Internal state of one drive (tests)."""
        return self._drives[self._index(joint)]

    def nmt_state(self, joint) -> str:
        return self._drives[self._index(joint)].node.nmt.state

    def _statusword(self, d: _Drive) -> int:
        follows = d.sm.torque_enabled and d.mode in (OD.MODE_CST, OD.MODE_CURRENT)
        sw = d.sm.statusword(follows=follows)
        if d.homed:
            sw |= OD.SW_REFERENCED
        if d.mode == OD.MODE_HOMING and d.homing is not None:
            sw &= ~OD.SW_HOMING_ATTAINED
            if d.homing.attained:
                sw |= OD.SW_HOMING_ATTAINED | cia402.SW_TARGET_REACHED
            elif d.homing.phase == 'error':
                sw |= OD.SW_HOMING_ERROR
        return sw

    # ------------------------------------------------------------------ the simulated rig

    def _set_up_rig(self, d: _Drive, i: int) -> None:
        from dataclasses import replace
        f = self.faults.get(d.cfg.name, {})
        d.enc_sign = -1 if f.get('direction') == -1 else 1
        d.refuse_enable = bool(f.get('refuse_enable'))
        if self.rig is None:
            return
        vj = self.rig[i]
        u = d.cfg.units
        d.pos_units = replace(u, position_offset=0)
        d.homing = HomingSim(vj.hard_stop, vj.reference_angle, 2 * np.pi / u.gear_ratio,
                             u.direction)
        homed = vj.homed and not f.get('unhomed')
        d.homed = homed
        raw = d.pos_units.rad_to_counts
        d.shift = -raw(vj.reference_angle) if homed else int(vj.wake_counts)
        if d.enc_sign < 0:
            # a reversed encoder reads right where the drive woke (then runs the wrong way)
            q0 = float(self.plant.q[i])
            d.shift += 2 * raw(q0)

    def _homing_start(self, d: _Drive, j: int) -> None:
        u, node = d.cfg.units, d.node
        vs = abs(u.velocity_to_rad_s(node.sdo[OD.HOMING_SPEEDS][1].raw))
        vz = abs(u.velocity_to_rad_s(node.sdo[OD.HOMING_SPEEDS][2].raw))
        d.homed = False
        d.homing.start(float(self.plant.q[j]), node.sdo[OD.HOMING_METHOD].raw, vs, vz)
        self._homing_found(d, d.homing.found)

    def _homing_found(self, d: _Drive, q_ref) -> None:
        if q_ref is None:
            return
        home = d.node.sdo[OD.HOME_OFFSET].raw
        d.shift = home - d.enc_sign * d.pos_units.rad_to_counts(q_ref)
        d.homed = True

    def _homing_tick(self) -> list:
        """Move the joints that are homing (before the SYNC samples); their indices."""
        held = []
        for j, d in enumerate(self._drives):
            h = d.homing
            if h is None:
                continue
            if d.mode != OD.MODE_HOMING or not d.sm.torque_enabled:
                h.stop()
                continue
            if not h.active:
                continue
            self._homing_found(d, h.step(self.plant.dt))
            held.append(j)
        self._homing_hold(held)
        return held

    def _homing_hold(self, held) -> None:
        for j in held:
            h = self._drives[j].homing
            self.plant.q[j] = h.q
            self.plant.qd[j] = h.v

    def _send_emcy(self, d: _Drive, code: int) -> None:
        self.emcy_sent.append((d.cfg.node_id, code))
        if self.network is not None:
            d.node.emcy.send(code, cia402.error_register(code), b'\x00' * 5)

    # ------------------------------------------------------------------ fault hooks

    def inject_fault(self, joint, code: int = 0x2310, persistent: bool = False) -> None:
        """Raise a drive fault now: fault reaction (no torque; Fault at the next SYNC, or
        at once if the power stage was off), EMCY ``code``.

        A ``persistent`` fault refuses fault resets until :meth:`clear_fault_cause`.
        """
        with self._lock:
            d = self._drives[self._index(joint)]
            enabled = d.sm.torque_enabled or d.sm.state is State.QUICK_STOP_ACTIVE
            d.sm.fault(code, persistent)
            if not enabled:
                d.sm.step()          # power stage already off: the reaction is immediate
            self._send_emcy(d, d.sm.fault_code or code)

    def place(self, q) -> None:
        """Put the simulated arm at rest at ``q`` (rad, shape (2,)) and sample it (a node
        configured before the session's initial state came)."""
        with self._lock:
            self.plant.q[:] = q
            self.plant.qd[:] = 0.0
            self._sample()

    def clear_fault_cause(self, joint) -> None:
        with self._lock:
            self._drives[self._index(joint)].sm.clear_fault_cause()

    def stop_heartbeat(self, joint) -> None:
        """The drive stops producing heartbeats (until :meth:`resume_heartbeat`)."""
        with self._lock:
            nmt = self._drives[self._index(joint)].node.nmt
            nmt.heartbeat_stopped = True
            nmt.stop_heartbeat()

    def resume_heartbeat(self, joint) -> None:
        with self._lock:
            nmt = self._drives[self._index(joint)].node.nmt
            nmt.heartbeat_stopped = False
            if nmt._heartbeat_time_ms:
                nmt.start_heartbeat(nmt._heartbeat_time_ms)

    def drop_responses(self, joint, count: int | None = None) -> None:
        """Do not answer the next ``count`` SYNCs with TPDOs (``None``: until resumed)."""
        with self._lock:
            self._drives[self._index(joint)].drop = -1 if count is None else int(count)

    def resume_responses(self, joint) -> None:
        with self._lock:
            self._drives[self._index(joint)].drop = 0

    # ------------------------------------------------------------------ OD callbacks

    def _on_read(self, i, index, subindex, od):
        d = self._drives[i]
        if index == OD.STATUSWORD:
            return self._statusword(d)
        if index == OD.MODES_DISPLAY:
            return d.mode
        if index == OD.POSITION_ACTUAL:
            return d.position
        if index == OD.VELOCITY_ACTUAL:
            return d.velocity
        if index == OD.TORQUE_ACTUAL:
            return d.torque_raw
        if index == OD.CURRENT_ACTUAL:
            return d.current_raw
        if index == OD.ERROR_CODE:
            return d.sm.fault_code
        if index == OD.ERROR_REGISTER:
            return cia402.error_register(d.sm.fault_code)
        return None

    def _on_write(self, i, index, subindex, od, data):
        d = self._drives[i]
        if index == OD.CONTROLWORD:
            with self._lock:
                before = d.sm.state
                cw = od.decode_raw(data)
                if d.refuse_enable and cw & 0x0F == 0x0F:
                    cw = (cw & ~0x0F) | 0x07         # (fault) stays switched on
                d.sm.on_controlword(cw)
                if before in cia402.TORQUE_STATES and not d.sm.torque_enabled:
                    self._power_cut(i)
                start = cw & OD.CW_HOMING_START and not d.cw_prev & OD.CW_HOMING_START
                d.cw_prev = cw
                if start and d.mode == OD.MODE_HOMING and d.sm.torque_enabled \
                        and d.homing is not None:
                    self._homing_start(d, i)
                if before is State.FAULT and d.sm.state is not State.FAULT:
                    self._send_emcy(d, 0x0000)          # error reset
        elif index == OD.MODES_OF_OPERATION:
            mode = od.decode_raw(data)
            if mode not in OD.SUPPORTED_MODE_VALUES:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if d.sm.torque_enabled and mode != d.mode:
                raise SdoAbortedError(ABORT_INCOMPATIBLE)   # no mode change while enabled
            d.mode = mode
        elif OD.RPDO_COMM <= index < OD.TPDO_MAP + 0x200:
            d.pdo_dirty = True
        elif index == OD.CONSUMER_HEARTBEAT and subindex == 1:
            entry = od.decode_raw(data)
            master, ms = (entry >> 16) & 0x7F, entry & 0xFFFF
            d.consumer = (master, ms) if master and ms else None
            d.consumer_last = None
            if d.consumer is not None and self.network is not None:
                self.network.subscribe(0x700 + master, self._on_master_heartbeat)

    def _on_nmt_state(self, i, old, new):
        d = self._drives[i]
        if new == NMT_OPERATIONAL:
            self._reload_pdo(d)
        elif old == NMT_OPERATIONAL and d.sm.torque_enabled:
            with self._lock:                         # 0x6007 = 3: quick stop
                d.sm.on_controlword(cia402.CONTROLWORD[cia402.Command.QUICK_STOP])
                self._power_cut(i)

    def _power_cut(self, i: int) -> None:
        """Drive ``i`` left Operation enabled by a command (lock held): its torque ends
        now. Between two SYNCs in real time ('at_sync': the sample under way was integrated
        at its SYNC with the torque it then had), the sample is integrated again with this
        joint's torque zero from this moment on (:meth:`Plant.resample_pieces`), and the
        torque actual the next SYNC reports is zero; at a SYNC (an RPDO's controlword) the
        torque of the new sample is zero already."""
        now = self.wall()
        self.torque_off.append((self.sync_count, i, now))
        per = self._period
        if per is None or self.lockstep or self.sample != 'at_sync':
            return
        t_sync, q0, qd0, applied, dist, kind, until = per
        if applied[i] == 0.0:
            return
        frac = (now - t_sync) / self.plant.dt
        if frac < until[i]:
            until[i] = max(frac, 0.0)         # the other joints keep their own cut
            self.plant.resample_pieces(q0, qd0, torque_cut_pieces(applied, until), dist,
                                       kind)
        self._applied_prev[i] = 0.0

    def _reload_pdo(self, d: _Drive):
        if not d.pdo_dirty:
            return
        d.node.rpdo.read()
        d.node.tpdo.read()
        d.rpdo_last_ts = {n: m.timestamp for n, m in d.node.rpdo.map.items()}
        d.rpdo_codec, d.tpdo_codec = drive_pdo.codecs(d.node)
        d.pdo_dirty = False

    # ------------------------------------------------------------------ the SYNC cycle

    @staticmethod
    def _stored(d: _Drive, index: int) -> int:
        return drive_pdo.stored(d.node, d.od_var[index])

    def _torque(self, d: _Drive) -> tuple[float, int]:
        """Joint torque this drive produces now (N m) and the raw target it follows."""
        u = d.units
        if d.mode == OD.MODE_CURRENT:
            target = self._stored(d, OD.CURRENT_SETPOINT)
            if not d.sm.torque_enabled:
                return 0.0, target
            lim = round_half_away(u.current_limit * 1000.0)
            ma = max(-lim, min(lim, target))
            return u.current_ma_to_torque(ma), target
        target = self._stored(d, OD.TARGET_TORQUE)
        if not (d.sm.torque_enabled and d.mode == OD.MODE_CST):
            return 0.0, target
        lim = self._stored(d, OD.MAX_TORQUE)
        lim = min(lim, round_half_away(u.current_limit * u.torque_constant
                                       / u.rated_torque_exact * 1000.0))
        pm = max(-lim, min(lim, target))
        return u.permille_to_torque(pm), target

    #: EMCY code of a non-finite simulated state (manufacturer specific)
    NON_FINITE_EMCY = 0xFF10

    def _step_plant(self, tau) -> np.ndarray:
        """One sample of the plant; a non-finite state (e.g. an absurd disturbance) faults
        every drive (EMCY :data:`NON_FINITE_EMCY`) and restores the last finite state at
        rest, so the drives keep answering SYNC (a fault, never a stall)."""
        q0 = self.plant.q.copy()
        applied = self.plant.step(tau, self.disturbance, self.disturbance_kind)
        if np.isfinite(self.plant.q).all() and np.isfinite(self.plant.qd).all() \
                and np.isfinite(applied).all():
            return applied
        self.plant.q[:] = q0
        self.plant.qd[:] = 0.0
        self.non_finite = getattr(self, 'non_finite', 0) + 1
        for d in self._drives:
            if d.sm.torque_enabled:
                d.sm.fault(self.NON_FINITE_EMCY)
                self._send_emcy(d, self.NON_FINITE_EMCY)
        return np.zeros_like(applied)

    def _sample(self, applied=None) -> None:
        q, qd = self.plant.measure()
        for j, d in enumerate(self._drives):
            u = d.units
            d.position = d.enc_sign * d.pos_units.rad_to_counts(float(q[j])) + d.shift
            d.velocity = d.enc_sign * u.rad_s_to_velocity(float(qd[j]))
            tau = 0.0 if applied is None else float(applied[j])
            d.torque_raw = u.torque_to_permille(tau)
            d.current_raw = u.torque_to_current_ma(tau)

    @staticmethod
    def _answers(d: _Drive) -> bool:
        """Whether drive ``d`` answers this SYNC with its TPDOs: operational and not told
        to drop them (a drop of a counted number of SYNCs is counted down here)."""
        if d.node.nmt._state != NMT_OPERATIONAL:
            return False
        if d.drop:
            if d.drop > 0:
                d.drop -= 1
            return False
        return True

    def _send_tpdos(self, i: int, d: _Drive) -> None:
        for m, st, objs in d.tpdo_codec:
            if st is None:
                for var in m.map:
                    if var.length:
                        var.set_data(d.node.get_data(var.index, var.subindex))
                m.transmit()
                continue
            # the live values (as a read of the dictionary gives them), packed at once
            vals = []
            for index, sub, od in objs:
                v = self._on_read(i, index, sub, od)
                vals.append(od.decode_raw(d.node.get_data(index, sub)) if v is None else v)
            self.network.send_message(m.cob_id, st.pack(*vals))

    def _on_sync(self, can_id, data, timestamp):
        with self._lock:
            try:
                self._sync_locked()
            except Exception:                        # never kill the notifier thread
                log.exception('virtual drives: SYNC handling failed')

    def _sync_locked(self):
        self._period = None                          # the sample under way has ended
        n = len(self._drives)
        tau = np.zeros(n)
        targets = []
        for j, d in enumerate(self._drives):
            d.sm.step()
            operational = d.node.nmt._state == NMT_OPERATIONAL
            if operational:
                if d.pdo_dirty:
                    self._reload_pdo(d)
                fresh = drive_pdo.apply_rpdos(d.node, d.rpdo_codec, d.rpdo_last_ts)
                d.rpdo_missing = 0 if fresh else d.rpdo_missing + 1
                if (self.rpdo_timeout_syncs and d.sm.torque_enabled
                        and d.rpdo_missing >= self.rpdo_timeout_syncs):
                    d.sm.fault(0x8250)
                    self._send_emcy(d, 0x8250)
            tau[j], target = self._torque(d)
            if not operational:
                tau[j] = 0.0
            targets.append(target)
        held = self._homing_tick() if self.rig is not None else ()
        if not self.consumer_thread:
            self._check_consumer(self._consumer_now())
        if self.lockstep:
            nf = getattr(self, 'non_finite', 0)
            prev = self._step_plant(self._pending) if self._pending is not None \
                else self._applied_prev
            self._sample(prev)                     # x(t_k), torque of the period before
            if getattr(self, 'non_finite', 0) != nf:
                tau[:] = 0.0                       # the drives faulted on that state
            applied = self.plant.limit_torque(tau)
            self._pending = applied.copy()
        elif self.sample == 'at_sync':
            self._sample(self._applied_prev)       # actuals latched at the SYNC
            start = (self.wall(), self.plant.q.copy(), self.plant.qd.copy())
            applied = self._step_plant(tau)
            self._homing_hold(held)
            self._period = None if held else (*start, applied.copy(),
                                              np.array(self.disturbance, dtype=float),
                                              self.disturbance_kind, np.ones(n))
        else:
            applied = self._step_plant(tau)
            self._homing_hold(held)
            self._sample(applied)
        self._applied_prev = applied.copy()
        # the record and the count before the answers: whoever has a drive's TPDOs of this
        # SYNC finds what the drives did at it (on the threaded bus the bridge's tick
        # returns on the last TPDO, while this thread would still be sending)
        responded = [self._answers(d) for d in self._drives]
        self.records.append(SyncRecord(self.sync_count, tuple(targets), applied.copy(),
                                       tuple(d.sm.state for d in self._drives),
                                       tuple(responded)))
        self.sync_count += 1
        for i, d in enumerate(self._drives):
            nmt = d.node.nmt
            if nmt.sync_clocked and nmt._heartbeat_time_ms and not nmt.heartbeat_stopped:
                every = max(1, round(nmt._heartbeat_time_ms * 1e-3 / self.plant.dt))
                if d.hb_counter % every == 0:
                    self.network.send_message(0x700 + d.cfg.node_id, [nmt._state])
                d.hb_counter += 1
            if responded[i]:
                self._send_tpdos(i, d)

    # ------------------------------------------------------------------ consumer heartbeat

    def _on_master_heartbeat(self, can_id, data, timestamp):
        now = self._consumer_now()
        with self._lock:
            if not self.consumer_thread:
                self._check_consumer(now)          # a gap beyond the timeout: too late
            for d in self._drives:
                if d.consumer is not None and d.consumer[0] == can_id - 0x700:
                    d.consumer_last = now

    def _watch_consumer(self):
        """0x1016 consumer heartbeat: fault (EMCY 0x8130) when the master goes silent.

        Armed by the first heartbeat received (CiA 301), on the wall clock.
        """
        while not self._stop.wait(0.005):
            with self._lock:
                self._check_consumer(time.monotonic())

    def _consumer_now(self) -> float:
        # lockstep: the time of the SYNC a heartbeat precedes (the bridge sends it first)
        return self.sync_count * self.plant.dt if self.lockstep else time.monotonic()

    def _check_consumer(self, now: float) -> None:
        for d in self._drives:
            if d.consumer is None or d.consumer_last is None:
                continue
            if now - d.consumer_last > d.consumer[1] * 1e-3:
                d.consumer_last = None
                if d.sm.state not in cia402.FAULT_STATES:
                    d.sm.fault(0x8130)
                    self._send_emcy(d, 0x8130)


def unique_channel(prefix: str = 'ulel') -> str:
    """A virtual-bus channel name no other session in this process uses."""
    import uuid
    return f'{prefix}-{uuid.uuid4().hex[:12]}'
