"""Bridge + virtual drives end to end over an in-process CAN bus.

Every test runs on both buses the virtual drives can use (``BUS``, set per test by the
``bus`` fixture): python-can's threaded ``virtual`` interface (a notifier thread on each
side, as on a real bus) and :mod:`ulel_sim.hardware.loopback` (frames handled in the
sender's thread). Every test uses its own channel and shuts both buses down in ``finally``. Time is a
manual clock advanced one period per tick, and the virtual drives clock their heartbeats by
SYNC, so every timeout is counted in cycles; the only wall-clock waits are the bridge's
waits for TPDOs (generous here, they return as soon as the answers are in).
"""
import contextlib
import math
import time
from dataclasses import replace

import can
import can.interfaces.virtual as can_virtual
import numpy as np
import pytest

from ulel_control.st_smc import SuperTwistingController
from ulel_sim.hardware import loopback
from ulel_sim.hardware import od as OD
from ulel_sim.hardware.bridge import BridgeConfig, BridgeError
from ulel_sim.hardware.cia402 import State
from ulel_sim.hardware.units import DEFAULT_JOINTS, DEFAULT_UNITS
from ulel_sim.hardware.rig import virtual_rig
from ulel_sim.integrate import Plant
from ulel_sim.model import ModelParams
from ulel_sim.scenarios import paper_reference

DT = 0.004
OE = State.OPERATION_ENABLED
BUS = ['virtual']          # the bus of the running test (the ``bus`` fixture sets it)


@pytest.fixture(autouse=True, params=loopback.BUSES)
def bus(request):
    BUS[0] = request.param
    yield request.param
    BUS[0] = 'virtual'


class ManualClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def advance(self, periods=1):
        self.t += periods * DT


def make_plant(q0=(0.5, 0.8)):
    return Plant(ModelParams(), dt=DT, substeps=8, q0=q0, torque_limit=(40.0, 20.0))


@contextlib.contextmanager
def rig(sample='at_sync', plant=None, drive_joints=DEFAULT_JOINTS, start=True,
        drives_kw=None, **cfg):
    """Virtual drives + bridge on a fresh channel of the test's bus (``virtual_rig``,
    heartbeats clocked by SYNC, a manual clock); both buses shut down on the way out."""
    base = dict(response_timeout=1.0, drive_consumer_timeout_ms=0, heartbeat_period_ms=20,
                heartbeat_timeout=0.05)
    base.update(cfg)
    clock = ManualClock()
    with virtual_rig(plant or make_plant(), bus=BUS[0], sample=sample,
                     drive_joints=drive_joints, drives_kw=drives_kw, clock=clock, start=start,
                     prefix='ulel-test', **base) as (br, vd):
        yield br, vd, clock
    channel = br.cfg.channel                        # both buses are gone
    assert channel not in can_virtual.channels and not loopback.channel_open(channel)


def tick(br, clock, u):
    clock.advance()
    return br.tick(u)


# ------------------------------------------------------------------ bring-up

def test_reaches_operation_enabled_in_cst_with_the_mapping_written():
    with rig() as (br, vd, clock):
        for j in ('shoulder', 'elbow'):
            d = vd.drive(j)
            assert d.sm.state is OE
            assert d.mode == OD.MODE_CST
            assert vd.nmt_state(j) == 'OPERATIONAL'
            assert d.node.sdo[OD.PRODUCER_HEARTBEAT].raw == 20
            tx = [[v.index for v in m.map] for m in d.node.tpdo.map.values() if m.enabled]
            rx = [[v.index for v in m.map] for m in d.node.rpdo.map.values() if m.enabled]
            assert tx == [[0x6041, 0x6064, 0x6077], [0x606C, 0x6061]]
            assert rx == [[0x6040, 0x6071]]
            assert all(m.trans_type == 1 for m in d.node.tpdo.map.values() if m.enabled)
        r = tick(br, clock, [0.0, 0.0])
        assert r.states == (OE, OE) and r.fresh and not r.safe
        assert r.controlwords == (0x0F, 0x0F)


def test_refuses_a_drive_whose_rated_torque_differs():
    other = (DEFAULT_JOINTS[0], replace(DEFAULT_JOINTS[1],
                                        units=replace(DEFAULT_UNITS['elbow'], rated_torque=0.1)))
    with rig(drive_joints=other, start=False) as (br, vd, clock):
        with pytest.raises(BridgeError, match=r'drive elbow \(node 2\).*rated_torque'):
            br.start()


def test_refuses_a_faulted_drive_unless_told_to_reset():
    with rig(start=False) as (br, vd, clock):
        vd.inject_fault('shoulder', 0x4210)
        with pytest.raises(BridgeError, match=r'shoulder.*FAULT \(0x4210 excess temperature'):
            br.start()
        br.start(clear_faults=True)
        assert vd.state('shoulder') is OE and vd.state('elbow') is OE


# ------------------------------------------------------------------ data path

def test_a_syncs_record_is_there_before_its_answers_go_out():
    """The drives log what they did at a SYNC before they send its TPDOs: on the threaded
    bus the bridge's tick returns on the last TPDO, so a reader of ``records`` right after
    the tick (every test here) would otherwise race the drives' thread for the record."""
    with rig() as (br, vd, clock):
        seen = []
        send = vd._send_tpdos

        def spy(i, d):
            seen.append((vd.sync_count, vd.records[-1].k if vd.records else None))
            return send(i, d)
        vd._send_tpdos = spy
        for _ in range(5):
            tick(br, clock, [1.0, 0.5])
        assert len(seen) == 10, seen
        # at each send the SYNC is counted and its record (index count - 1) is in
        assert all(rec == count - 1 for count, rec in seen), seen


@pytest.mark.parametrize('mode', ['cst', 'current'])
def test_torque_written_arrives_at_the_drive(mode):
    with rig(torque_mode=mode) as (br, vd, clock):
        u = np.array([3.0, -1.5])
        r = tick(br, clock, u)
        rec = vd.records[-1]
        units = [j.units for j in DEFAULT_JOINTS]
        if mode == 'cst':
            want = tuple(x.torque_to_permille(t) for x, t in zip(units, u))
            back = [x.permille_to_torque(n) for x, n in zip(units, want)]
        else:
            want = tuple(x.torque_to_current_ma(t) for x, t in zip(units, u))
            back = [x.current_ma_to_torque(n) for x, n in zip(units, want)]
        assert r.raw_target == want and rec.target == want
        np.testing.assert_allclose(rec.applied, back, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rec.applied, u, atol=max(x.torque_per_permille for x in units))
        # torque actual is latched at the SYNC: the torque of the period that just ended
        np.testing.assert_array_equal(r.effort, [0.0, 0.0])
        r = tick(br, clock, [0.0, 0.0])
        np.testing.assert_allclose(r.effort, back, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(vd.records[-1].applied, [0.0, 0.0])


@pytest.mark.parametrize('sample', ['at_sync', 'after_step'])
def test_actuals_consistent_with_the_plant(sample):
    # elbow mounted the other way round and homed off zero: signs must survive the trip
    elbow = replace(DEFAULT_JOINTS[1], units=replace(DEFAULT_UNITS['elbow'], direction=-1,
                                                     position_offset=-123456))
    joints = (DEFAULT_JOINTS[0], elbow)
    plant = make_plant()
    with rig(sample=sample, plant=plant, drive_joints=joints, joints=joints) as (br, vd, clock):
        lsb_q = np.array([j.units.rad_per_count for j in joints]) / 2 + 1e-12
        lsb_v = np.array([j.units.rad_s_per_velocity_lsb for j in joints]) / 2 + 1e-12
        moved = 0.0
        for k in range(100):
            before = (plant.q.copy(), plant.qd.copy())
            r = tick(br, clock, [8.0 * math.sin(0.05 * k), -3.0])
            q, qd = before if sample == 'at_sync' else (plant.q, plant.qd)
            assert np.all(np.abs(r.q - q) <= lsb_q)
            assert np.all(np.abs(r.qd - qd) <= lsb_v)
            moved = max(moved, float(np.max(np.abs(qd))))
        assert moved > 0.1                           # the arm did move
        assert plant.k == 100 and vd.sync_count == 100


# ------------------------------------------------------------------ faults

def run_until(br, clock, n, u=(5.0, 2.0)):
    for _ in range(n):
        r = tick(br, clock, u)
        assert not r.safe, r.reason
    return r


def first_all_zero_sync(vd, since):
    for rec in vd.records:
        if rec.k >= since and np.all(rec.applied == 0.0):
            return rec.k
    return None


def test_emcy_fault_gives_zero_torque_within_one_cycle():
    with rig() as (br, vd, clock):
        run_until(br, clock, 20)
        k_fault = vd.sync_count                  # the next SYNC is the first after it
        vd.inject_fault('elbow', 0x2310)
        r1 = tick(br, clock, [5.0, 2.0])
        assert vd.records[-1].applied[1] == 0.0  # the faulted drive itself: no torque
        assert r1.safe and 'EMCY 0x2310 continuous over current' in r1.reason
        assert 'elbow' in r1.reason
        r2 = tick(br, clock, [5.0, 2.0])
        np.testing.assert_array_equal(r2.commanded, [0.0, 0.0])
        assert r2.raw_target == (0, 0) and r2.controlwords == (0x02, 0x02)   # quick stop
        assert first_all_zero_sync(vd, k_fault) - k_fault <= 1
        for _ in range(20):                      # and it stays at zero, whatever is asked
            r = tick(br, clock, [40.0, 20.0])
            assert np.all(vd.records[-1].applied == 0.0) and r.safe
        assert vd.state('shoulder') is State.SWITCH_ON_DISABLED     # quick stop done
        assert vd.state('elbow') is State.FAULT
        assert br.counters['emcy'] == 1 and br.counters['safe_entries'] == 1


def test_emcy_seen_before_the_tick_zeroes_that_very_sync():
    with rig() as (br, vd, clock):
        run_until(br, clock, 10)
        vd.inject_fault('shoulder', 0x8611)
        deadline = time.monotonic() + 5.0        # wait for delivery, not for a duration
        while not br.emcy_log and time.monotonic() < deadline:
            time.sleep(0.001)
        assert br.emcy_log
        r = tick(br, clock, [5.0, 2.0])
        assert r.safe and r.raw_target == (0, 0)
        assert np.all(vd.records[-1].applied == 0.0)


def test_lost_heartbeat_gives_zero_torque_within_one_cycle():
    with rig(heartbeat_period_ms=20, heartbeat_timeout=0.05) as (br, vd, clock):
        run_until(br, clock, 100)               # heartbeats every 5 SYNCs: no false alarm
        vd.stop_heartbeat('shoulder')
        jt = br.joints[0]
        last_hb = jt.hb_time
        detected = None
        for k in range(40):
            r = tick(br, clock, [5.0, 2.0])
            expired = clock() - last_hb > 0.05
            if not r.safe:
                assert not expired
                assert vd.records[-1].applied[0] != 0.0
                continue
            detected = clock()
            assert expired
            assert 'shoulder' in r.reason and 'heartbeat lost' in r.reason
            np.testing.assert_array_equal(r.commanded, [0.0, 0.0])
            assert np.all(vd.records[-1].applied[0] == 0.0) or vd.state('shoulder') is not OE
            break
        assert detected is not None
        # detected at the first tick past the timeout: 0.05 s = 12.5 periods -> 13th tick
        assert round((detected - last_hb) / DT) == 13
        r = tick(br, clock, [5.0, 2.0])
        assert np.all(vd.records[-1].applied == 0.0)
        assert br.counters['heartbeat_lost'] == 1
        ok, msg = br.request_rearm()
        assert not ok and 'shoulder' in msg


def test_heartbeat_reporting_a_reboot_is_a_fault():
    with rig(response_timeout=0.2) as (br, vd, clock):
        run_until(br, clock, 10)
        vd.drive('elbow').node.nmt.boot()       # the drive reset itself: boot-up message
        deadline = time.monotonic() + 5.0
        while br.joints[1].hb_state is None and time.monotonic() < deadline:
            time.sleep(0.001)
        r = tick(br, clock, [5.0, 2.0])
        assert r.safe and 'elbow' in r.reason and 'boot-up' in r.reason
        assert np.all(vd.records[-1].applied == 0.0)


def test_missing_tpdo_answer_is_a_missed_sync_deadline():
    with rig(response_timeout=0.2, max_missed_responses=1) as (br, vd, clock):
        run_until(br, clock, 10)
        vd.drop_responses('elbow', 1)
        r = tick(br, clock, [5.0, 2.0])
        assert not r.fresh and r.safe
        assert 'elbow' in r.reason and 'did not answer SYNC' in r.reason
        r = tick(br, clock, [5.0, 2.0])
        assert r.raw_target == (0, 0) and np.all(vd.records[-1].applied == 0.0)


def test_tolerated_missing_answers_are_counted():
    with rig(response_timeout=0.2, max_missed_responses=2) as (br, vd, clock):
        run_until(br, clock, 5)
        vd.drop_responses('shoulder', 1)
        r = tick(br, clock, [5.0, 2.0])
        assert not r.fresh and not r.safe
        r = tick(br, clock, [5.0, 2.0])
        assert r.fresh and not r.safe
        vd.drop_responses('shoulder', 2)
        tick(br, clock, [5.0, 2.0])
        r = tick(br, clock, [5.0, 2.0])
        assert r.safe and '2 in a row' in r.reason
        assert br.counters['missed_responses'] == 3


def test_late_cycle_is_a_missed_sync_deadline():
    with rig(overrun_periods=3.0, grace_cycles=0) as (br, vd, clock):
        run_until(br, clock, 10)
        clock.advance(2.9)                       # 3.9 periods since the last tick
        r = tick(br, clock, [5.0, 2.0])
        assert r.safe and 'SYNC deadline missed' in r.reason
        assert r.raw_target == (0, 0)            # zero already in this SYNC
        assert np.all(vd.records[-1].applied == 0.0)


def test_a_tpdo_frame_of_the_wrong_length_is_counted_not_taken():
    """A frame on a drive's TPDO COB-ID that is not our mapping (another sender, a drive
    mapped differently) is no answer: counted in ``malformed_pdos``; the actuals stay."""
    with rig() as (br, vd, clock):
        r = run_until(br, clock, 5)
        cob = 0x180 + br.joints[0].cfg.node_id
        other = can.Bus(interface=BUS[0], channel=br.cfg.channel) if BUS[0] == 'virtual' \
            else loopback.LoopbackBus(br.cfg.channel)
        try:
            other.send(can.Message(arbitration_id=cob, data=b'\x37\x00', is_extended_id=False))
            end = time.monotonic() + 5
            while br.counters['malformed_pdos'] == 0 and time.monotonic() < end:
                time.sleep(0.001)
        finally:
            other.shutdown()
        assert br.counters['malformed_pdos'] == 1
        assert br.joints[0].statusword == r.statuswords[0]
        r = tick(br, clock, [5.0, 2.0])
        assert not r.safe and r.fresh


def test_default_loss_limit_is_below_the_drives_consumer_timeout():
    """A cycle late by up to 20 periods (80 ms) is a gap, ridden through (``.gaps``); a later
    one is a loss and latches the safe state. The defaults fit together: the loss limit plus
    the bridge's heartbeat period is the drives' consumer timeout (beyond it they fault by
    themselves), and the bridge's heartbeat timeout exceeds the loss limit plus a drive
    heartbeat period (a gap below the limit is never a lost heartbeat)."""
    d = BridgeConfig()
    assert d.overrun_periods == 20.0
    assert d.overrun_periods * d.period * 1e3 + d.master_heartbeat_ms \
        == pytest.approx(d.drive_consumer_timeout_ms)
    assert d.heartbeat_timeout > d.overrun_periods * d.period + d.heartbeat_period_ms * 1e-3
    with rig(grace_cycles=0, heartbeat_timeout=d.heartbeat_timeout,
             heartbeat_period_ms=d.heartbeat_period_ms) as (br, vd, clock):
        run_until(br, clock, 10)
        clock.advance(18.5)                      # 19.5 periods since the last tick
        r = tick(br, clock, [5.0, 2.0])
        assert not r.safe and not r.limp and br.counters['overruns'] == 0, r.reason
        assert br.gaps.counters['gaps'] == 1
        assert vd.records[-1].target[0] != 0     # the command went out
        for _ in range(5):
            r = tick(br, clock, [5.0, 2.0])
        assert not r.safe, r.reason
        clock.advance(19.5)                      # 20.5 periods
        r = tick(br, clock, [5.0, 2.0])
        assert r.safe and 'SYNC deadline missed: 82.0 ms' in r.reason, r.reason
        assert '(loss limit 80.0 ms)' in r.reason and br.counters['overruns'] == 1
        assert r.raw_target == (0, 0)


def test_a_burst_of_gaps_limps_then_recovers():
    """Gaps whose stale time sums beyond ``burst_late_periods`` within ``burst_window``
    cycles: zero torque with the drives enabled (not latched) until ``recover_cycles`` on
    time, then the command again; a single gap never limps."""
    with rig(grace_cycles=0, burst_late_periods=10.0, burst_window=100, recover_cycles=5,
             heartbeat_timeout=0.1, heartbeat_period_ms=10) as (br, vd, clock):
        run_until(br, clock, 10)
        for _ in range(2):                       # 2 x 4 periods stale: 8 < 10
            clock.advance(4)
            r = tick(br, clock, [5.0, 2.0])
            assert not r.limp and vd.records[-1].target[0] != 0
            r = tick(br, clock, [5.0, 2.0])
        clock.advance(4)                         # 12 periods stale in the window
        r = tick(br, clock, [5.0, 2.0])
        assert r.limp and not r.safe and r.raw_target == (0, 0), r
        assert r.states == (OE, OE)              # drives stay enabled
        for i in range(4):
            r = tick(br, clock, [5.0, 2.0])
            assert r.limp and r.raw_target == (0, 0), i
        r = tick(br, clock, [5.0, 2.0])          # the 5th on time
        assert not r.limp and not r.safe and r.raw_target != (0, 0)
        assert br.gaps.counters['limp_entries'] == 1
        assert br.gaps.counters['limp_cycles'] == 5
        assert br.diagnostics()['limp'] == 'False'


def test_last_line_limit_and_non_finite_commands():
    with rig() as (br, vd, clock):
        r = tick(br, clock, [math.nan, 1e6])
        np.testing.assert_array_equal(r.commanded, [0.0, 20.0])
        assert vd.records[-1].target == (0, DEFAULT_UNITS['elbow'].torque_to_permille(20.0))
        r = tick(br, clock, [-math.inf, -1e9])
        np.testing.assert_array_equal(r.commanded, [0.0, -20.0])
        r = tick(br, clock, [1.0, 2.0, 3.0])       # wrong length: nothing reaches a motor
        np.testing.assert_array_equal(r.commanded, [0.0, 0.0])
        assert not r.safe
        assert br.counters['rejected_commands'] == 3
        assert np.max(np.abs([rec.applied for rec in vd.records])[:, 1]) <= 20.0 + 1e-9


def test_joint_limits_are_the_last_line_too():
    with rig(joint_limits=((-1.0, -1.0), (0.52, 2.0))) as (br, vd, clock):
        for _ in range(200):
            r = tick(br, clock, [40.0, 0.0])
            if r.safe:
                break
        assert r.safe and 'shoulder' in r.reason and 'hard limits' in r.reason


# ------------------------------------------------------------------ rearm

def test_rearm_after_fault_reset_restores_torque():
    with rig() as (br, vd, clock):
        run_until(br, clock, 5)
        vd.inject_fault('elbow', 0x2310)
        tick(br, clock, [5.0, 2.0])
        tick(br, clock, [5.0, 2.0])
        ok, _ = br.request_rearm()
        assert ok
        for n in range(20):
            r = tick(br, clock, [5.0, 2.0])
            if not r.safe:
                break
        assert not r.safe and br.rearm_status == 'rearmed' and n <= 6
        r = tick(br, clock, [5.0, 2.0])
        assert r.states == (OE, OE) and np.all(vd.records[-1].applied != 0.0)
        assert (2, 0x0000) in vd.emcy_sent                 # the drive announced its reset


def test_rearm_fails_while_the_fault_persists():
    with rig(rearm_timeout_cycles=20) as (br, vd, clock):
        run_until(br, clock, 5)
        vd.inject_fault('shoulder', 0x4210, persistent=True)
        tick(br, clock, [5.0, 2.0])
        assert br.request_rearm()[0]
        for _ in range(25):
            r = tick(br, clock, [5.0, 2.0])
            assert r.safe and np.all(vd.records[-1].applied == 0.0)
        assert br.rearm_status.startswith('rearm failed') and 'shoulder fault' in br.rearm_status
        assert br.counters['rearm_failures'] == 1


# ------------------------------------------------------------------ drive watchdogs

def test_drive_rpdo_timeout_faults_the_drive():
    with rig(drives_kw=dict(rpdo_timeout_syncs=3)) as (br, vd, clock):
        run_until(br, clock, 5)
        for _ in range(3):                     # SYNC without RPDO: a stalled master
            br.network.sync.transmit()
        deadline = time.monotonic() + 5.0      # both drives fault in the third SYNC's
        while len(vd.emcy_sent) < 2 and time.monotonic() < deadline:   # handling (the
            time.sleep(0.001)                  # threaded bus: on its notifier thread)
        assert vd.state('shoulder') in (State.FAULT_REACTION_ACTIVE, State.FAULT)
        assert (1, 0x8250) in vd.emcy_sent and (2, 0x8250) in vd.emcy_sent


def test_drives_fault_when_the_bridge_stops_its_heartbeat():
    # wall clock on purpose: this is the drive's own watchdog for a dead bridge process
    with rig(drive_consumer_timeout_ms=60, master_heartbeat_ms=8) as (br, vd, clock):
        for _ in range(30):
            clock.advance()
            br.tick([1.0, 1.0])
            time.sleep(DT)
        assert vd.state('shoulder') is OE and vd.state('elbow') is OE
        deadline = time.monotonic() + 5.0      # the bridge "dies": no more ticks
        while time.monotonic() < deadline and (vd.state('shoulder') is OE
                                               or vd.state('elbow') is OE):
            time.sleep(0.005)
        assert (1, 0x8130) in vd.emcy_sent and (2, 0x8130) in vd.emcy_sent
        assert vd.state('shoulder') is not OE and vd.state('elbow') is not OE


# ------------------------------------------------------------------ closed loop

def ref_at(k):
    q, qd, qdd = paper_reference(float(k * DT))
    return np.array([q, qd, qdd])


def classic():
    return SuperTwistingController(ModelParams(), 'classic', gains=(6.0, 4.0, 6.0, 4.0),
                                   lam=5.0, dt=DT, torque_limit=(40.0, 20.0))


def run_plant(n):
    p, c, qs = make_plant(ref_at(0)[0]), classic(), []
    for k in range(n):
        q, qd = p.measure()
        qs.append(q)
        p.step(c.step(q, qd, ref_at(k)).u)
    return np.array(qs)


def run_bridge(n, sample):
    plant = make_plant(ref_at(0)[0])
    qs = []
    with rig(sample=sample, plant=plant) as (br, vd, clock):
        c = classic()
        # 'after_step': SYNC k answers x(t_k+1), the SDO measurement is x(t_0);
        # 'at_sync' (real drives): SYNC k answers x(t_k), so SYNC 0 goes out with zero
        # torque and u(x_k) acts from SYNC k+1 on: one period of transport delay
        m = br.last if sample == 'after_step' else tick(br, clock, [0.0, 0.0])
        for k in range(n):
            qs.append(m.q)
            u = c.step(m.q, m.qd, ref_at(k)).u
            m = tick(br, clock, u)
            assert not m.safe, m.reason
    return np.array(qs)


# Stated bounds (5 s of Eq. 16, classic ST-SMC K1 = K2 = diag(6, 4), lambda 5):
#  after_step (no transport delay): |q_bridge - q_plant| <= 1 mrad, RMS error within 0.2 mrad
#    of plant_sim's (only the integer scaling differs: 9.6 urad, 1 rpm, 1 per mille);
#    measured 0.02 / 0.49 mrad, RMS 0.008 / 0.27 mrad (plant 0.006 / 0.31);
#  at_sync (one period of SYNC/PDO delay, as real drives): |q_bridge - q_plant| <= 8 mrad
#    (start transient; <= 3 mrad after 0.5 s) and RMS tracking error <= 2 mrad per joint;
#    measured 0.25 / 4.6 mrad (0.05 / 1.9 after 0.5 s), RMS 0.04 / 0.96 mrad.
@pytest.mark.parametrize('sample,max_dev,settled_dev,rms_bound', [
    ('after_step', 1e-3, 1e-3, None), ('at_sync', 8e-3, 3e-3, 2e-3)])
def test_closed_loop_tracks_like_the_plant(sample, max_dev, settled_dev, rms_bound):
    n = int(5.0 / DT)
    ref = np.array([ref_at(k)[0] for k in range(n)])
    qp = run_plant(n)
    qb = run_bridge(n, sample)
    dev = np.max(np.abs(qb - qp), axis=0)
    settled = np.max(np.abs(qb - qp)[int(0.5 / DT):], axis=0)
    rms_p = np.sqrt(np.mean((ref - qp) ** 2, axis=0))
    rms_b = np.sqrt(np.mean((ref - qb) ** 2, axis=0))
    assert np.all(dev <= max_dev), (dev, rms_p, rms_b)
    assert np.all(settled <= settled_dev), settled
    if rms_bound is None:
        assert np.all(np.abs(rms_b - rms_p) <= 2e-4), (rms_p, rms_b)
    else:
        assert np.all(rms_b <= rms_bound), (rms_p, rms_b)


# ------------------------------------------------------------------ the ROS node

def _graph(ctx, duration, graph=True, **bridge_params):
    """hardware_bridge --virtual-drives + controller + reference generator, in real time
    (``graph`` false: the bridge alone, waiting for them)."""
    from rclpy.parameter import Parameter

    from ulel_control.controller_node import StSmcController
    from ulel_sim.hardware_node import HardwareBridge
    from ulel_sim.reference_node import ReferenceGenerator
    session = [Parameter('session.realtime', value=True),
               Parameter('session.duration', value=float(duration))]
    # generous timing: this checks the wiring on a loaded test machine, the bench the timing
    loose = dict({'bridge.response_timeout': 0.02, 'bridge.max_missed_responses': 10,
                  'bridge.overrun_periods': 25.0, 'bridge.heartbeat_timeout': 0.5,
                  'bridge.drive_consumer_timeout_ms': 1000, 'watchdog_periods': 25,
                  'bridge.burst_late_periods': 1e6},     # no limp: the gap policy's tests
                 **bridge_params)
    hw = HardwareBridge(context=ctx, parameter_overrides=session + [
        Parameter('virtual_drives', value=True), Parameter('virtual.bus', value=BUS[0]),
        Parameter('autostart', value=True)] + [
        Parameter(k, value=v)
                                                   for k, v in loose.items()])
    if not graph:
        return hw
    ctl = StSmcController(context=ctx, parameter_overrides=list(session))
    ref = ReferenceGenerator(context=ctx, parameter_overrides=list(session))
    return hw, ctl, ref


def _probe(ctx):
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from ulel_session import graph as G
    node = Node('bridge_probe', context=ctx)
    got = {}
    node.create_subscription(
        JointState, G.JOINT_STATES,
        lambda m: got.__setitem__(G.step_of_stamp(m.header.stamp, G.dt_ns(DT)),
                                  (list(m.position), list(m.effort))),
        G.qos_for(G.JOINT_STATES, True))
    return node, got


@pytest.mark.parametrize('sample', ['at_sync', 'after_step'])
def test_node_session_through_virtual_drives_tracks_the_reference(ros_context, executor,
                                                                  sample):
    from conftest import spin_until
    hw, ctl, ref = _graph(ros_context, 2.0, **{'virtual.sample': sample})
    probe, got = _probe(ros_context)
    try:
        for n in (hw, ctl, ref, probe):
            executor.add_node(n)
        assert spin_until(executor, lambda: hw.finished.done(), timeout=60.0), hw.status_message
        assert hw.exit_code == 0, hw.status_message
        assert hw.k == 500
        # no safe state but the one of the end: the session's end deactivates the bridge
        assert hw.bridge.reasons == ['deactivated'], hw.bridge.reasons
        assert hw.lifecycle_state == 'inactive'
        # the last state may still be in flight to the probe when the bridge finishes
        spin_until(executor, lambda: 499 in got, timeout=10.0)
        steps = sorted(got)
        assert steps[0] == 0 and steps[-1] == 499
        assert len(steps) >= 450                  # best-effort reader: a few may be lost
        err = np.array([np.asarray(got[k][0]) - ref_at(k)[0] for k in steps])
        rms = np.sqrt(np.mean(err ** 2, axis=0))
        assert np.all(rms < 0.01), rms           # stated bound: 10 mrad RMS in real time
        v = hw.diagnostic_values()
        assert v['bridge.reason'] == 'deactivated'
        # at_sync: SYNC 0 gives state 0, SYNC 500 ends; after_step: state 0 came over SDO
        # (before the start, configured and active, the bus cycled too: idle_cycles)
        assert int(v['bridge.cycles']) - hw.idle_cycles == (500 if sample == 'after_step'
                                                            else 501)
        assert hw.drives.sync_count == int(v['bridge.cycles'])
    finally:
        for n in (hw, ctl, ref):
            n.close()


def test_node_estop_then_rearm(ros_context, executor):
    from rclpy.node import Node
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger

    from conftest import spin_until
    from ulel_session import graph as G
    hw, ctl, ref = _graph(ros_context, 30.0)
    probe = Node('estop_probe', context=ros_context)
    pub = probe.create_publisher(Bool, G.ESTOP, G.LATCHED_QOS)
    cli = probe.create_client(Trigger, '/hardware_bridge/rearm')
    cli_ctl = probe.create_client(Trigger, '/st_smc_controller/rearm')

    def rearm(client=cli):
        fut = client.call_async(Trigger.Request())
        assert spin_until(executor, fut.done, timeout=10.0)
        return fut.result()

    try:
        for n in (hw, ctl, ref, probe):
            executor.add_node(n)
        assert spin_until(executor, lambda: hw.k > 100, timeout=30.0), hw.status_message
        assert np.any(hw.drives.records[-1].applied != 0.0)
        pub.publish(Bool(data=True))
        assert spin_until(executor, lambda: hw.estopped, timeout=10.0)
        k_stop = hw.drives.sync_count             # the next SYNC must carry zero torque
        assert spin_until(executor, lambda: hw.drives.sync_count > k_stop + 20, timeout=10.0)
        after = [r for r in hw.drives.records if r.k >= k_stop]
        assert all(np.all(r.applied == 0.0) for r in after)
        assert hw.bridge.safe and hw.bridge.reason == '/estop'
        res = rearm()
        assert not res.success and 'estop' in res.message
        pub.publish(Bool(data=False))
        assert spin_until(executor, lambda: not hw.estop.book.asserted, timeout=10.0)
        res = rearm()
        assert res.success, res.message
        assert rearm(cli_ctl).success                # the controller latched the stop too
        assert spin_until(executor, lambda: not hw.bridge.safe, timeout=10.0), \
            hw.bridge.rearm_status
        k_back = hw.drives.sync_count
        assert spin_until(executor, lambda: hw.drives.sync_count > k_back + 5, timeout=10.0)
        assert np.any(hw.drives.records[-1].applied != 0.0)
    finally:
        for n in (hw, ctl, ref):
            n.close()


@pytest.mark.parametrize('params,fragment', [
    ({'session.realtime': False, 'virtual_drives': False}, 'needs virtual_drives true'),
    ({'session.realtime': False, 'virtual.bus': 'virtual'}, "virtual.bus: lockstep needs"),
    ({'session.realtime': False, 'virtual.sample': 'after_step'}, 'virtual.sample: lockstep'),
    ({'plant.command_delay_samples': 1}, 'plant.command_delay_samples: must be 0'),
    ({'drives.elbow.gear_ratio': -1.0}, 'drives.elbow.gear_ratio: '),     # schema range
    ({'drives.shoulder.node_id': 2}, 'node ids must differ'),
    ({'bridge.torque_mode': 'velocity'}, "bridge.torque_mode: 'velocity' is not one of"),
    ({'plant.torque_limit': [900.0, 20.0]}, 'plant.torque_limit'),
    ({'virtual.sample': 'later'}, "virtual.sample: 'later' is not one of"),
])
def test_node_refuses_bad_parameters_naming_them(ros_context, params, fragment):
    from rclpy.parameter import Parameter

    from ulel_session.rosenv import parameter_error
    from ulel_sim.hardware_node import HardwareBridge
    overrides = {'session.realtime': True, 'virtual_drives': True}
    overrides.update(params)
    with pytest.raises(Exception) as e:
        HardwareBridge(context=ros_context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
    line, is_param = parameter_error(e.value)
    assert is_param and fragment in line, line      # main() would exit 2 with this line


def test_virtual_drives_flag_becomes_a_parameter():
    from ulel_sim.hardware_node import ros_args
    assert ros_args(['hardware_bridge', '--virtual-drives']) == \
        ['hardware_bridge', '--ros-args', '-p', 'virtual_drives:=true']
    assert ros_args(['x', '--ros-args', '-p', 'a:=1']) == ['x', '--ros-args', '-p', 'a:=1']


def test_virtual_drives_fault_on_a_non_finite_state_instead_of_stalling():
    """A 1e300 disturbance (refused by the node's gate; here forced onto the drives) turns
    the plant non-finite: the drives fault (EMCY) and keep answering SYNC, state finite."""
    with rig() as (br, vd, clock):
        run_until(br, clock, 5)
        vd.disturbance = np.array([1e300, 0.0])
        vd.disturbance_kind = 'torque'
        results = [tick(br, clock, [0.0, 0.0]) for _ in range(5)]
        assert vd.non_finite >= 1
        assert any(r.safe and 'EMCY' in (r.reason or '') for r in results)
        assert all(r.fresh for r in results[1:])            # still answering SYNC
        assert all(np.isfinite(r.q).all() and np.isfinite(r.qd).all() for r in results)


def test_node_bridge_parity_live_limits_and_disturbance_range(ros_context, executor):
    """plant.torque_limit := 1000 on a running bridge is refused (never FATAL), a tighter
    one is applied; /disturbance beyond DISTURBANCE_ABS_MAX (1e5, 1e300) is refused as on
    plant_sim; a live limits.q_max is applied through the supervisor."""
    from rclpy.parameter import Parameter

    from conftest import spin_until
    from ulel_session import graph as G
    hw, ctl, ref = _graph(ros_context, 30.0)
    try:
        for n in (hw, ctl, ref):
            executor.add_node(n)
        assert spin_until(executor, lambda: hw.k > 50, timeout=30.0), hw.status_message
        res = hw.set_parameters([Parameter('plant.torque_limit', value=[1000.0, 1000.0])])
        assert not res[0].successful and 'plant.torque_limit' in res[0].reason
        res = hw.set_parameters([Parameter('plant.torque_limit', value=[30.0, 15.0])])
        assert res[0].successful, res[0].reason
        assert hw.sup.cfg.torque_limit == (30.0, 15.0)
        assert hw.bridge.cfg.torque_limit == (30.0, 15.0)
        enc = G.DISTURBANCE_LAYOUTS['torque'].encoder()
        for d in (1e5, 1e300):
            hw._on_disturbance(G.encode_disturbance(enc, hw.k + 2, DT, [d, 0.0]))
        assert hw.counters.get(f'rejected {G.DISTURBANCE} out_of_range') == 2
        res = hw.set_parameters([Parameter('limits.q_max', value=[2.0, 2.0])])
        assert res[0].successful, res[0].reason
        assert list(hw.sup.cfg.limits.q_max) == [2.0, 2.0]
        k = hw.k
        assert spin_until(executor, lambda: hw.k > k + 25, timeout=10.0)
        assert np.isfinite(hw.last.q).all() and hw.exit_code == 0
    finally:
        for n in (hw, ctl, ref):
            executor.remove_node(n)
            n.close() if hasattr(n, 'close') else None
            n.destroy_node()


def test_node_bridge_volatile_estop_and_recovery_after_a_limit_trip(ros_context, executor):
    """Bridge parity: a stop as `ros2 topic pub --once` sends it (reliable volatile) gives
    zero torque at the next SYNCs; a live tightening of limits.q_max below the shoulder trips
    the limit (zero torque, drives stay enabled); ~/rearm beyond the limit enters recovery
    (only torque back inside), which ends once the shoulder is inside again (no limit is
    loosened: live limits only tighten)."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger

    from conftest import spin_until
    from ulel_session import graph as G
    hw, ctl, ref = _graph(ros_context, 30.0)
    probe = Node('bridge_estop_probe', context=ros_context)
    pub = probe.create_publisher(Bool, G.ESTOP, 10)         # default QoS: volatile
    cli = probe.create_client(Trigger, '/hardware_bridge/rearm')
    cli_ctl = probe.create_client(Trigger, '/st_smc_controller/rearm')

    def rearm(c=cli):
        fut = c.call_async(Trigger.Request())
        assert spin_until(executor, fut.done, timeout=10.0)
        return fut.result()
    try:
        for n in (hw, ctl, ref, probe):
            executor.add_node(n)
        assert spin_until(executor, lambda: hw.k > 100, timeout=30.0), hw.status_message
        assert spin_until(executor, lambda: pub.get_subscription_count() >= 2)
        pub.publish(Bool(data=True))
        assert spin_until(executor, lambda: hw.estopped, timeout=10.0)
        k_stop = hw.drives.sync_count
        assert spin_until(executor, lambda: hw.drives.sync_count > k_stop + 10, timeout=10.0)
        assert all(np.all(r.applied == 0.0) for r in hw.drives.records if r.k > k_stop)
        pub.publish(Bool(data=False))
        assert spin_until(executor, lambda: not hw.estop.book.asserted, timeout=10.0)
        assert rearm().success and rearm(cli_ctl).success
        assert spin_until(executor, lambda: not hw.bridge.safe, timeout=10.0)
        q = float(hw.last.q[0])
        res = hw.set_parameters([Parameter('limits.q_max', value=[q - 0.05, 2.1])])
        assert res[0].successful, res[0].reason
        assert spin_until(executor, lambda: hw.limit_tripped, timeout=10.0)
        assert not hw.bridge.safe                 # zero torque, drives stay enabled
        r = rearm()                              # beyond: recovery; already back: running
        assert r.success, r.message
        assert hw.sup.mode.value in ('recovery', 'running'), hw.sup.mode
        # the arm comes back inside (gravity, the controller's inward torque): running
        assert spin_until(executor, lambda: hw.sup.mode.value == 'running', timeout=20.0)
        assert float(hw.last.q[0]) <= q - 0.05          # inside the tightened limit
    finally:
        for n in (hw, ctl, ref, probe):
            executor.remove_node(n)
            n.close() if hasattr(n, 'close') else None
            n.destroy_node()

