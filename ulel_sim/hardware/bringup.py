"""The managed bridge's steps on a :class:`~ulel_sim.hardware.bridge.Bridge` (no rclpy).

``hardware_bridge``'s life cycle (and ``ulel-rig``) walks the drives through these:

:func:`configure`
    bus open, every drive configured over SDO (device type, rated torque, max torque,
    heartbeats, mode, PDO mapping: ``Bridge._configure``), its identity (0x1018) checked
    against the rig, NMT operational, the homing state read (statusword bit 15, EPOS's
    "position referenced"); the drives are held in *Ready to switch on* (controlword
    shutdown: no torque) while the bridge ticks (``Bridge.hold_controlword``).
:func:`enable`
    refused (:class:`~ulel_sim.hardware.bridge.BridgeError` naming why) on a joint that is
    not homed or outside its position limits; else every drive is walked to *Operation
    enabled* and the bridge leaves its safe state.
:func:`disable`
    quick stop (zero torque) and back to the hold state: drives stay powered.
:func:`home`
    CiA 402 homing (mode 6, method 0x6098, speeds 0x6099, home offset 0x607C, EPOS's
    current threshold 0x2080) of the given joints, the bridge sending SYNC itself; the
    drives are left homed, in the torque mode, held.
"""
from __future__ import annotations

import time

import numpy as np

from . import cia402
from . import od as OD
from .bridge import Bridge, BridgeError
from .cia402 import Command, State, decode_statusword

SHUTDOWN = cia402.CONTROLWORD[Command.SHUTDOWN]
ENABLE = cia402.CONTROLWORD[Command.ENABLE_OPERATION]


def configure(br: Bridge, identity=None):
    """Configure every drive and hold them without torque; returns the first measurement.

    ``identity``: per joint ``(vendor_id, product_code)`` the drive must report (0x1018:1,
    :2), or None. Raises BridgeError naming the drive and what it found.
    """
    br.open()
    for i, jt in enumerate(br.joints):
        br._configure(i, jt)
        if identity is not None:
            want = tuple(identity[i])
            got = (br._rd(jt, OD.IDENTITY, 1), br._rd(jt, OD.IDENTITY, 2))
            if got != want:
                raise BridgeError(
                    f'{br._where(jt)}: identity vendor 0x{got[0]:X} product 0x{got[1]:X}, '
                    f'the rig file expects vendor 0x{want[0]:X} product 0x{want[1]:X}')
        br._wr(jt, OD.CONTROLWORD, SHUTDOWN)
        # the drives' master-loss watchdog (0x1016) is armed with the torque (enable, arm_watchdog):
        # held drives give no torque, a stalled master then needs no fault
        _consumer(br, jt, False)
    br.network.nmt.state = 'OPERATIONAL'
    br.hold_controlword = SHUTDOWN
    return br.start_measurement(hold=True)


def _consumer(br: Bridge, jt, on: bool) -> None:
    cfg = br.cfg
    if cfg.drive_consumer_timeout_ms:
        br._wr(jt, OD.CONSUMER_HEARTBEAT, (cfg.master_node_id << 16
                                           | cfg.drive_consumer_timeout_ms) if on else 0, 1)


def referenced(br: Bridge) -> list[bool]:
    """Per joint: the drive reports its position referenced to its home (bit 15)."""
    return [bool(jt.statusword & OD.SW_REFERENCED) for jt in br.joints]


def arm_watchdog(br: Bridge) -> None:
    """Arm the drives' master-loss watchdog (0x1016): call once the cycle runs on its
    real-time tick (the drives fault when it stops for ``drive_consumer_timeout_ms``)."""
    for jt in br.joints:
        _consumer(br, jt, True)


def enable(br: Bridge, limits=None, require_homed: bool = True,
           clear_faults: bool = False, watchdog: bool = True) -> None:
    """Torque on: refused on a joint not homed or outside ``limits`` ((lo...), (hi...));
    ``watchdog`` false: the drives' master-loss watchdog is left for :func:`arm_watchdog`
    (a node arms it when its real-time tick takes over)."""
    if br.network is None or not br.started:
        raise BridgeError('not configured: configure the drives first')
    names = [jt.cfg.name for jt in br.joints]
    sws = [br._rd(jt, OD.STATUSWORD) for jt in br.joints]
    for jt, sw in zip(br.joints, sws):
        jt.statusword = sw
    if require_homed:
        missing = [n for n, ok in zip(names, referenced(br)) if not ok]
        if missing:
            raise BridgeError(f'joint(s) {", ".join(missing)} not homed (statusword bit 15 '
                              f'clear): run ulel-rig home first; torque stays off')
    if limits is not None:
        q = np.array([jt.cfg.units.counts_to_rad(br._rd(jt, OD.POSITION_ACTUAL))
                      for jt in br.joints])
        lo, hi = (np.asarray(x, dtype=float) for x in limits)
        for n, qi, a, b in zip(names, q, lo, hi):
            if not a <= qi <= b:
                raise BridgeError(f'joint {n} at {qi:.4f} rad is outside its limits '
                                  f'[{a}, {b}] rad: torque stays off')
    for jt in br.joints:
        if watchdog:
            _consumer(br, jt, True)
        br._enable(jt, clear_faults)
        jt.controlword = ENABLE
    br.hold_controlword = None
    br.safe, br.reason = False, None
    br._pending_faults.clear()
    # the SDO walk took cycles' time: the overrun check starts afresh (grace)
    br._last_tick, br.gaps = None, br._gap_policy()


def disable(br: Bridge, reason: str = 'deactivated') -> None:
    """Zero torque (quick stop at the next SYNC), then hold: drives stay powered."""
    br.enter_safe_state(reason)
    br.hold_controlword = SHUTDOWN
    br.hold_after_quick_stop = 5
    for jt in br.joints:
        try:
            _consumer(br, jt, False)
        except BridgeError:          # the drive is gone: its own watchdog stops it
            pass


def _sync(br: Bridge, timeout: float) -> bool:
    with br._lock:
        br._expected = {(jt.cfg.node_id, n) for jt in br.joints for n in jt.tpdo}
        for jt in br.joints:
            jt.got = set()
    br.network.sync.transmit()
    with br._answered:
        ok = br._answered.wait_for(lambda: not br._expected, timeout)
        br._expected = set()
    return ok


def home(br: Bridge, joints, homing, *, pace: bool = True, log=None) -> dict:
    """Home ``joints`` (names) with ``homing`` (name -> :class:`rigfile.Homing`) at once.

    The bridge must be configured (:func:`configure`) and not ticking elsewhere; it sends
    SYNC (and its heartbeat) every period itself (``pace``: on the wall clock; false: as
    fast as the drives answer, for virtual drives). Returns ``{joint: position actual
    (counts) after homing}``; raises BridgeError naming the joint on a homing error or a
    timeout. The drives are left in the torque mode, held (no torque).
    """
    sel = [jt for jt in br.joints if jt.cfg.name in joints]
    if len(sel) != len(set(joints)):
        raise BridgeError(f'unknown joint(s) in {sorted(joints)}: the rig has '
                          f'{[jt.cfg.name for jt in br.joints]}')
    cfg = br.cfg
    for jt in sel:
        h, u = homing[jt.cfg.name], jt.cfg.units
        br._wr(jt, OD.CONTROLWORD, SHUTDOWN)
        br._wait_change(jt, State.OPERATION_ENABLED, 0.1)
        br._wr(jt, OD.MODES_OF_OPERATION, OD.MODE_HOMING)
        if br._rd(jt, OD.MODES_DISPLAY) != OD.MODE_HOMING:
            raise BridgeError(f'{br._where(jt)}: does not enter homing mode (0x6060 = 6)')
        br._wr(jt, OD.HOMING_METHOD, h.method)
        br._wr(jt, OD.HOMING_SPEEDS, max(1, abs(u.rad_s_to_velocity(h.speed_search))), 1)
        br._wr(jt, OD.HOMING_SPEEDS, max(1, abs(u.rad_s_to_velocity(h.speed_zero))), 2)
        br._wr(jt, OD.HOMING_CURRENT_THRESHOLD, int(round(h.current_threshold * 1000)))
        br._wr(jt, OD.HOME_OFFSET, h.home_offset)
        br._enable(jt, False)
        br._wr(jt, OD.CONTROLWORD, ENABLE | OD.CW_HOMING_START)
        if log:
            log(f'{jt.cfg.name}: homing, method {h.method} '
                f'({"negative" if h.direction < 0 else "positive"} search at '
                f'{h.speed_search} rad/s)')
    left = {jt.cfg.name: jt for jt in sel}
    cycles = {n: int(np.ceil(homing[n].timeout / cfg.period)) for n in left}
    k, last_hb, t_next = 0, None, time.monotonic()
    while left:
        now = time.monotonic()
        if cfg.drive_consumer_timeout_ms and (last_hb is None or now - last_hb
                                              >= cfg.master_heartbeat_ms * 1e-3):
            br.network.send_message(0x700 + cfg.master_node_id, [5])
            last_hb = now
        if not _sync(br, max(cfg.response_timeout, 0.05)):
            missing = [jt.cfg.name for jt in br.joints if len(jt.got) < len(jt.tpdo)]
            raise BridgeError(f'homing: drive(s) {", ".join(missing) or "?"} did not answer '
                              f'SYNC {k}')
        k += 1
        for n, jt in list(left.items()):
            sw = jt.statusword
            if sw & OD.SW_HOMING_ERROR:
                raise BridgeError(f'{br._where(jt)}: homing error (statusword 0x{sw:04X})')
            st = decode_statusword(sw)
            if st is not State.OPERATION_ENABLED:
                raise BridgeError(f'{br._where(jt)}: left operation enabled while homing '
                                  f'({st.value})')
            if sw & OD.SW_HOMING_ATTAINED:
                del left[n]
            elif k >= cycles[n]:
                raise BridgeError(f'{br._where(jt)}: homing not attained within '
                                  f'{homing[n].timeout} s (homing.timeout)')
        if pace:
            t_next += cfg.period
            time.sleep(max(0.0, t_next - time.monotonic()))
    out = {}
    mode = OD.TORQUE_MODES[cfg.torque_mode]
    for jt in sel:
        br._wr(jt, OD.CONTROLWORD, SHUTDOWN)
        br._wait_change(jt, State.OPERATION_ENABLED, 0.1)
        br._wr(jt, OD.MODES_OF_OPERATION, mode)
        out[jt.cfg.name] = br._rd(jt, OD.POSITION_ACTUAL)
        jt.statusword = br._rd(jt, OD.STATUSWORD)
    return out
