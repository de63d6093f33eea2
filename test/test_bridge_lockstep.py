"""The CANopen path on the session's step: bridge + virtual drives in lockstep equal the batch
plant with one sample of command delay, up to the drives' integer scaling.

Core part (no ROS): the bridge on a step clock and the drives with ``lockstep=True`` against
:class:`ulel_sim.integrate.Plant` with ``command_delay=1`` under the same command sequence.
Node part: ``hardware_bridge`` in lockstep in one process with the reference generator and
the controller against ``ulel-batch --set plant.command_delay_samples=1``.

Tolerance of the closed loop, and why: the drives report position in encoder counts
(2 pi / (4096 * gear) rad: 9.6 urad shoulder, 15 urad elbow), velocity in motor rpm
(2 pi / 60 / gear rad/s: 0.65 mrad/s shoulder, 1.05 mrad/s elbow) and take torque in per
mille of the rated motor torque (21 mN m shoulder, 6.6 mN m elbow at the joint). The
controller sees the rounded state and its torque is rounded once more, so each step differs
from the batch loop by at most half of each LSB. The closed loop is stable, so these
differences stay of the order of the rounding: q within :data:`Q_TOL` (0.1 mrad, about ten
counts; seen: 47 urad) from 1 s on and within :data:`Q_TOL_START` (1 mrad; seen: 0.33 mrad
at the elbow) in the first second, where the loop pulls onto the reference from rest and a
rounding moves that transient; the commands within :data:`U_TOL` (1 N m; seen 0.44 N m
shoulder, 0.29 elbow, at the start; the batch loop without the delay and its predictor
commands 2.4 N m away); the RMS position error from 1 s on within :data:`RMS_TOL` of the
batch figure. The controller predicts over the bridge's delay (``controller.delay_samples``
1, as the launcher resolves it for the bridge) on both sides.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import collect_graph_session, profile_cli

from ulel_sim.hardware.rig import virtual_rig
from ulel_sim.hardware.units import DEFAULT_UNITS
from ulel_sim.integrate import Plant
from ulel_sim.model import ModelParams

DT = 0.004
UNITS = (DEFAULT_UNITS['shoulder'], DEFAULT_UNITS['elbow'])
#: closed loop: |q_bridge - q_batch| bounds (rad) from 1 s on, and in the first second
Q_TOL, Q_TOL_START = 1e-4, 1e-3
#: closed loop: |u_bridge - u_batch| bound, N m
U_TOL = 1.0
#: closed loop: |RMS e bridge - RMS e batch| bound from 1 s on, rad
RMS_TOL = 3e-5
SETTLED = 250                            # steps: 1 s


class StepClock:
    """The bridge's clock in lockstep: the step's time."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def on_grid(u, units):
    """``u`` (N m) rounded to the per-mille grid the drive applies."""
    return units.permille_to_torque(units.torque_to_permille(u))


def lockstep_rig(plant, **cfg):
    clock = StepClock()
    base = dict(response_timeout=0.5, heartbeat_period_ms=10, heartbeat_timeout=0.1,
                drive_consumer_timeout_ms=100, master_heartbeat_ms=20)
    base.update(cfg)
    return clock, virtual_rig(plant, bus='loopback', sample='at_sync', heartbeat_clock='sync',
                              drives_kw={'lockstep': True}, clock=clock, **base)


def test_lockstep_drives_equal_the_delayed_plant_to_rounding():
    """Same commands (on the per-mille grid), same disturbance: the drives' plant is the
    batch plant with command_delay 1 bit for bit, and the bridge reports it to half a count /
    half a velocity LSB; the applied torque (effort) is the delayed command."""
    n = 400
    q0 = (0.4, 0.9)
    ref = Plant(ModelParams(), dt=DT, q0=q0, command_delay=1)
    rng = np.random.default_rng(7)
    u = np.array([[on_grid(x, un) for x, un in zip(row, UNITS)]
                  for row in rng.uniform(-8.0, 8.0, (n, 2))])
    d = rng.uniform(-2.0, 2.0, (n, 2))
    clock, ctx = lockstep_rig(Plant(ModelParams(), dt=DT, q0=q0))
    with ctx as (br, vd):
        r = br.tick(np.zeros(2))                     # SYNC 0: state 0
        states = [r]
        for k in range(n):
            assert np.all(np.abs(r.q - ref.q) <= [0.5 * np.pi * 2 / (4096 * un.gear_ratio)
                                                  + 1e-12 for un in UNITS]), k
            assert np.all(np.abs(r.qd - ref.qd) <= [0.5 * un.velocity_to_rad_s(1) + 1e-12
                                                    for un in UNITS]), k
            applied = ref.step(u[k], d[k])
            vd.disturbance = d[k].copy()
            clock.t = (k + 1) * DT
            r = br.tick(u[k])
            states.append(r)
            assert r.fresh and not r.safe, (k, r.reason)
            np.testing.assert_array_equal(vd.plant.q, ref.q, err_msg=f'q, step {k}')
            np.testing.assert_array_equal(vd.plant.qd, ref.qd, err_msg=f'qd, step {k}')
            np.testing.assert_allclose(r.effort, applied, rtol=0, atol=1e-12)
        assert vd.plant.k == n and vd.sync_count == n + 1
        assert br.counters['overruns'] == 0 and br.counters['heartbeat_lost'] == 0
    assert np.abs(states[-1].q).max() > 0.0


def test_lockstep_drives_never_see_a_lost_master_on_a_slow_step():
    """Wall time between two steps (a slow graph) is not a lost heartbeat: the drives'
    consumer check and the bridge's heartbeat check count SYNC time only."""
    import time
    clock, ctx = lockstep_rig(Plant(ModelParams(), dt=DT, q0=(0.3, 0.3)))
    with ctx as (br, vd):
        br.tick(np.zeros(2))
        for k in range(30):
            if k == 10:
                time.sleep(0.3)                      # 3x the drives' consumer timeout
            clock.t = (k + 1) * DT
            r = br.tick(np.zeros(2))
            assert not r.safe, r.reason
        assert not vd.emcy_sent, vd.emcy_sent


def test_lockstep_drives_fault_when_the_bridge_heartbeat_stops_in_sync_time():
    """The consumer check still works, on SYNC time: SYNCs without the master's heartbeat
    (its period set beyond the consumer timeout of the drives) fault them."""
    clock, ctx = lockstep_rig(Plant(ModelParams(), dt=DT, q0=(0.3, 0.3)),
                              master_heartbeat_ms=20, drive_consumer_timeout_ms=60)
    with ctx as (br, vd):
        br.tick(np.zeros(2))
        for k in range(10):
            clock.t = (k + 1) * DT
            br.tick(np.zeros(2))
        assert not vd.emcy_sent
        br.cfg = replace(br.cfg, master_heartbeat_ms=400, drive_consumer_timeout_ms=500)
        for k in range(10, 40):                      # 120 ms of SYNC time, no heartbeat
            clock.t = (k + 1) * DT
            br.tick(np.zeros(2))
        assert (1, 0x8130) in vd.emcy_sent and (2, 0x8130) in vd.emcy_sent


def test_lockstep_needs_at_sync_and_sync_heartbeats():
    with pytest.raises(ValueError, match='virtual_drives.lockstep'):
        from ulel_sim.hardware.virtual_drive import VirtualDrives
        VirtualDrives(Plant(ModelParams(), dt=DT), 'x', sample='after_step',
                      heartbeat_clock='sync', lockstep=True)


# ----------------------------------------------------------------------------- node


def run_bridge_graph(ctx, executor, controller, duration, seed=3, extra=None):
    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    from ulel_session import graph as G
    from ulel_sim.hardware_node import HardwareBridge
    from ulel_sim.reference_node import ReferenceGenerator

    # nodes started one by one: the controller's delay as the launcher resolves it for the
    # bridge (its SYNC: one sample), given explicitly here
    sets = {'session.duration': duration, 'session.seed': seed, 'expect_recorder': True,
            'exit_on_done': True, 'controller.initial_gains': 'good',
            'controller.delay_samples': 1, **(extra or {})}
    files, cli = profile_cli('paper', 'none', controller, sets)
    cli = cli + ['-p', 'hardware_bridge:virtual_drives:=true',
                 '-p', 'hardware_bridge:autostart:=true']
    classes = [HardwareBridge, ReferenceGenerator, StSmcController]
    if controller == 'adaptive':
        classes.append(PsoGainServer)
    n_steps = int(round(duration / DT))
    msgs, nodes = collect_graph_session(
        ctx, executor, classes, cli,
        lambda raw: len(raw[G.SESSION_DONE]) == 1 and len(raw[G.CONTROLLER_STATE]) >= n_steps)
    return files, sets, msgs, nodes


def test_lockstep_bridge_session_equals_batch_with_one_sample_of_delay(ros_context, executor):
    from ulel_session import batch
    from ulel_session import factory
    from ulel_session import graph as G

    duration = 4.0
    files, sets, msgs, nodes = run_bridge_graph(ros_context, executor, 'classic', duration)
    cfg = factory.load_config(files, {**{k: v for k, v in sets.items() if '.' in k},
                                'plant.command_delay_samples': 1})
    tr, _ = batch.run(cfg)
    n = len(tr.t)
    assert msgs[G.SESSION_DONE][0].data == n
    cs = [G.decode_controller_state(m, DT) for m in msgs[G.CONTROLLER_STATE]]
    assert [s.k for s in cs] == list(range(n))
    q = np.array([s.q for s in cs])
    dev = np.abs(q - tr.q)
    assert np.all(dev[:SETTLED].max(axis=0) < Q_TOL_START), dev[:SETTLED].max(axis=0)
    assert np.all(dev[SETTLED:].max(axis=0) < Q_TOL), dev[SETTLED:].max(axis=0)
    assert np.all(dev.max(axis=0) > 0.0)     # the counts are there (not the batch plant)
    e = np.array([s.e for s in cs])[SETTLED:]
    got, want = np.sqrt(np.mean(e ** 2, axis=0)), np.sqrt(np.mean(tr.e[SETTLED:] ** 2, axis=0))
    assert np.all(np.abs(got - want) < RMS_TOL), (got, want)
    u = np.array([s.u for s in cs])
    assert np.all(np.abs(u - tr.u).max(axis=0) < U_TOL), np.abs(u - tr.u).max(axis=0)
    # the batch loop without the delay (and without its predictor) commands further away
    # than the bound: the test can fail
    cfg0 = factory.load_config(files, {**{k: v for k, v in sets.items() if '.' in k},
                                 'controller.delay_samples': 0})
    tr0, _ = batch.run(cfg0)
    assert np.abs(u - tr0.u).max() > 2 * U_TOL
    bridge = nodes[0]
    # no safe state but the session's end (the managed bridge deactivates: quick stop)
    assert bridge.bridge.counters['overruns'] == 0 and bridge.bridge.reasons == ['deactivated']
    assert bridge.lifecycle_state == 'inactive'
    assert bridge.counters.get('stale_measurements') == 0
