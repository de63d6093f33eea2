"""The bridge's immediate stop: an e-stop or a latched fault reaches the drives between two
SYNCs (expedited SDO download of the safe controlword), and the virtual drives end the
torque where it was cut (the sample under way is integrated again with that joint's torque
zero from that moment on)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from ulel_sim.hardware.cia402 import State, decode_statusword
from ulel_sim.integrate import Plant
from ulel_sim.model import ModelParams

from test_bridge_virtual import BUS, rig, run_until, tick  # noqa: F401  (fixture: bus)
from test_bridge_virtual import bus  # noqa: F401

DT = 0.004
OE = State.OPERATION_ENABLED


def wait_for(pred, timeout=5.0):
    """Wait for a frame's delivery (the threaded virtual bus), not for a duration."""
    deadline = time.monotonic() + timeout
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.0005)
    return pred()


# ------------------------------------------------------------------ the bridge and drives


def test_an_immediate_stop_reaches_the_drives_before_the_next_sync():
    with rig() as (br, vd, clock):
        run_until(br, clock, 10)
        k = vd.sync_count
        br.enter_safe_state('/estop', immediate=True)
        assert wait_for(lambda: all(vd.state(j) is not OE for j in ('shoulder', 'elbow')))
        assert vd.sync_count == k                        # no SYNC since: the SDO did it
        assert vd.state('shoulder') is State.QUICK_STOP_ACTIVE
        assert [(s, i) for s, i, _ in vd.torque_off] == [(k, 0), (k, 1)]
        assert br.counters['immediate_stops'] == 2
        r = tick(br, clock, [5.0, 2.0])                  # and the SYNC's RPDO says it too
        assert r.safe and r.controlwords == (0x02, 0x02) and r.raw_target == (0, 0)
        assert np.all(vd.records[-1].applied == 0.0)
        # a confirmed SDO transfer after it is not answered by the stop's answers
        sw = br._rd(br.joints[0], 0x6041)
        assert decode_statusword(sw) is vd.state('shoulder') is State.SWITCH_ON_DISABLED


@pytest.mark.parametrize('how', ['check', 'config'])
def test_without_immediate_the_stop_waits_for_the_sync(how):
    cfg = {} if how == 'check' else {'immediate_stop': False}
    with rig(**cfg) as (br, vd, clock):
        run_until(br, clock, 10)
        br.enter_safe_state('lost heartbeat', immediate=(how == 'config'))
        time.sleep(0.02)                                 # time for a frame to arrive
        assert all(vd.state(j) is OE for j in ('shoulder', 'elbow'))
        assert br.counters['immediate_stops'] == 0 and not vd.torque_off
        tick(br, clock, [5.0, 2.0])
        assert [s for s, _, _ in vd.torque_off] == [vd.sync_count - 1] * 2   # at the SYNC


class Wall:
    """The drives' wall clock, set by the test."""

    t = 100.0

    def __call__(self):
        return self.t


@pytest.mark.parametrize('frac', [0.25, 0.75])
def test_a_cut_between_syncs_ends_the_torque_of_the_sample_under_way(frac):
    with rig() as (br, vd, clock):
        vd.wall = wall = Wall()
        run_until(br, clock, 10, u=(8.0, 6.0))
        t_sync, q0, qd0, applied, dist, kind, _ = vd._period
        assert t_sync == wall.t and applied[1] != 0.0
        full = vd.plant.qd.copy()                        # integrated at the SYNC
        zero = Plant(ModelParams(), dt=DT, substeps=8, q0=q0, qd0=qd0)
        zero.step(np.array([applied[0], 0.0]), dist, kind)   # no elbow torque all along
        wall.t += frac * DT
        vd.drive('elbow').node.sdo.download(0x6040, 0, (0x02).to_bytes(2, 'little'))
        assert vd.torque_off[-1] == (vd.sync_count, 1, wall.t)
        want = Plant(ModelParams(), dt=DT, substeps=8, q0=q0, qd0=qd0)
        want.resample_split(q0, qd0, applied, [applied[0], 0.0], frac, dist, kind)
        np.testing.assert_allclose(vd.plant.qd, want.qd, rtol=0, atol=1e-12)   # frac from t
        lo, hi = sorted((zero.qd[1], full[1]))
        assert lo < vd.plant.qd[1] < hi                  # between: cut part way
        r = tick(br, clock, [8.0, 6.0])                  # its torque actual: zero
        assert r.effort[1] == 0.0 and r.effort[0] != 0.0


def test_two_cuts_in_one_sample_each_end_their_own_joints_torque():
    with rig() as (br, vd, clock):
        vd.wall = wall = Wall()
        run_until(br, clock, 10, u=(8.0, 6.0))
        t_sync, q0, qd0, applied, dist, kind, _ = vd._period
        assert np.all(applied != 0.0)
        t0 = wall.t
        for joint, frac in (('elbow', 0.25), ('shoulder', 0.75)):
            wall.t = t0 + frac * DT
            vd.drive(joint).node.sdo.download(0x6040, 0, (0x02).to_bytes(2, 'little'))
        want = Plant(ModelParams(), dt=DT, substeps=8, q0=q0, qd0=qd0)
        want.resample_pieces(q0, qd0, [(applied, 0.25), ([applied[0], 0.0], 0.5),
                                       ([0.0, 0.0], 0.25)], dist, kind)
        np.testing.assert_allclose(np.r_[vd.plant.q, vd.plant.qd], np.r_[want.q, want.qd],
                                   rtol=0, atol=1e-12)


def test_a_cut_at_the_sync_leaves_the_sample_under_way_alone():
    with rig() as (br, vd, clock):
        vd.wall = Wall()
        run_until(br, clock, 10, u=(8.0, 6.0))
        q = vd.plant.q.copy()
        br.enter_safe_state('/estop')                   # not immediate: the next SYNC
        tick(br, clock, [8.0, 6.0])
        assert [s for s, _, _ in vd.torque_off] == [vd.sync_count - 1] * 2
        assert vd.records[-1].applied.tolist() == [0.0, 0.0]
        assert not np.array_equal(vd.plant.q, q)         # the zero-torque sample ran


# ------------------------------------------------------------------ a stop before its latch

def test_stop_at_once_then_a_tick_is_that_stop_not_a_fault():
    """An e-stop word's SDO stop goes out before the safe state is latched (the taker does
    not wait for the node's lock). A tick that runs before the latch sends zero torque and
    the safe controlword, reads the stopped drives as that stop (reason '/estop', no state
    fault), and the latch that follows sends no second SDO stop."""
    with rig() as (br, vd, clock):
        run_until(br, clock, 10)
        k = vd.sync_count
        br.stop_at_once()
        assert wait_for(lambda: all(vd.state(j) is not OE for j in ('shoulder', 'elbow')))
        assert vd.sync_count == k and br.counters['immediate_stops'] == 2
        r = tick(br, clock, [5.0, 2.0])
        assert r.safe and r.reason == '/estop' and r.raw_target == (0, 0)
        assert r.controlwords == (0x02, 0x02)
        assert br.counters['state_faults'] == 0
        assert np.all(vd.records[-1].applied == 0.0)
        br.enter_safe_state('/estop', immediate=True)      # the latch, after the tick
        assert br.counters['immediate_stops'] == 2
        assert br.reason == '/estop' and br.counters['safe_entries'] == 1


def test_a_stop_between_the_rpdo_and_the_sync_is_that_stop_not_a_fault():
    """The SDO stop lands after the tick sent its RPDO (enable, torque) and before its SYNC:
    the drives answer that SYNC stopped, and the bridge reads it as the stop."""
    with rig() as (br, vd, clock):
        run_until(br, clock, 10)
        sync = br.network.sync
        transmit = sync.transmit

        def late_stop(*a, **kw):
            sync.transmit = transmit
            br.stop_at_once()
            assert wait_for(lambda: all(vd.state(j) is not OE for j in ('shoulder', 'elbow')))
            return transmit(*a, **kw)
        sync.transmit = late_stop
        r = tick(br, clock, [5.0, 2.0])
        assert sync.transmit is transmit                   # the stop went in this tick
        assert r.safe and r.reason == '/estop', r.reason
        assert br.counters['state_faults'] == 0
        assert np.all(vd.records[-1].applied == 0.0)       # the RPDO's enable did not undo it
        r = tick(br, clock, [5.0, 2.0])
        assert r.safe and r.raw_target == (0, 0)


def test_after_a_rearm_a_drive_leaving_operation_enabled_is_a_fault_again():
    with rig() as (br, vd, clock):
        run_until(br, clock, 5)
        br.stop_at_once()
        tick(br, clock, [0.0, 0.0])
        ok, why = br.request_rearm()
        assert ok, why
        for _ in range(20):
            r = tick(br, clock, [0.0, 0.0])
            if not r.safe:
                break
        assert not r.safe, br.rearm_status
        vd.drive('elbow').sm.fault(0x5441)                 # a drive's own fault now
        r = tick(br, clock, [0.0, 0.0])
        r = tick(br, clock, [0.0, 0.0]) if not r.safe else r
        assert r.safe and r.reason != '/estop', r.reason


# ------------------------------------------------------------------ the node: no lock waited for

def _stop_word(seq):
    from std_msgs.msg import Bool
    return Bool(data=True), {'publisher_gid': '01' * 16, 'publication_sequence_number': seq,
                             'source_timestamp': 1000 + seq}


def test_an_estop_word_stops_the_drives_while_the_tick_holds_the_plant_lock(
        ros_context, executor):
    """The managed bridge (lockstep, virtual drives, a peer for the rest of the graph). A
    thread that took a stop word sends the drives their SDO stop at once, although the tick
    (here: this test) holds the plant side's lock; the holder of the lock applies the queued
    word when it needs it (as the tick does when it finds the drives stopped), and the
    taker, once it gets the lock, finds it applied: one stop, reason '/estop', no fault."""
    import threading

    from test_operator_console import _lockstep_plant_side
    plant, peer, js = _lockstep_plant_side(ros_context, executor, 'hardware_bridge')
    vd, br = plant.drives, plant.bridge
    assert not br.safe and plant.sup.mode.value == 'running'
    faults = plant.counters.get('faults')
    taker = threading.Thread(target=plant.estop._on_msg, args=_stop_word(1))
    with plant.lock:                                  # the tick, mid-cycle
        taker.start()
        assert wait_for(lambda: all(vd.state(j) is not OE for j in ('shoulder', 'elbow')))
        assert wait_for(lambda: len(plant.estop._queue) == 1)
        assert not plant.estopped and br.counters['immediate_stops'] == 2
        plant.estop.apply_queued()                    # the tick needs the word: it applies it
        assert plant.estopped and br.safe and br.reason == '/estop'
    taker.join(5.0)
    assert not taker.is_alive()
    assert plant.counters.get('estops') == 1 and plant.counters.get('faults') == faults
    assert br.counters['immediate_stops'] == 2 and br.counters['state_faults'] == 0
    assert len(plant.estop._queue) == 0


def test_a_release_word_sends_no_stop(ros_context, executor):
    from std_msgs.msg import Bool

    from test_operator_console import _lockstep_plant_side
    plant, peer, js = _lockstep_plant_side(ros_context, executor, 'hardware_bridge')
    msg, info = _stop_word(1)
    plant.estop._on_msg(Bool(data=False), info)
    assert plant.bridge.counters['immediate_stops'] == 0 and not plant.estopped
    assert all(plant.drives.state(j) is OE for j in ('shoulder', 'elbow'))


def test_an_estop_service_call_stops_the_drives_while_the_tick_holds_the_plant_lock(
        ros_context, executor):
    """``~/estop`` (the operator console's button, ``ros2 service call``) sends the SDO stop
    before it waits for the plant side's lock, as a stop word does."""
    import threading

    from std_srvs.srv import Trigger

    from test_operator_console import _lockstep_plant_side
    plant, peer, js = _lockstep_plant_side(ros_context, executor, 'hardware_bridge')
    vd = plant.drives
    done = []
    caller = threading.Thread(target=lambda: done.append(plant.estop._on_service(
        Trigger.Request(), Trigger.Response())))
    with plant.lock:
        caller.start()
        assert wait_for(lambda: all(vd.state(j) is not OE for j in ('shoulder', 'elbow')))
        assert not plant.estopped
    caller.join(5.0)
    assert done and done[0].success and plant.estopped
    assert plant.bridge.reason == '/estop' and plant.bridge.counters['immediate_stops'] == 2
