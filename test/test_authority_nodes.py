"""Command authority on running nodes, probed from outside the way an operator, a careless
script or a hostile local process would: e-stop to the controller from every sender
QoS, two e-stop sources, rogue /gains and /reference writers, and every loosening parameter
through a real rclpy parameter client (SetParameters service)."""
from __future__ import annotations

import errno
import os
import time

import numpy as np
import pytest
from conftest import Peer, profile_cli, spin_until

from ulel_session import config as C
from ulel_session import factory
from ulel_session import graph as G

DT = 0.004
REF = np.array([[0.52, 0.6], [0.1, 0.2], [0.0, -0.1]])


def _make(cls_name, ctx, executor, controller='classic', sets=None):
    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    from ulel_sim.plant_node import PlantSim
    cls = {G.CONTROLLER: StSmcController, G.PSO_SERVER: PsoGainServer, G.PLANT: PlantSim}
    _, cli = profile_cli('paper', 'none', controller, sets)
    node = cls[cls_name](context=ctx, cli_args=cli)
    executor.add_node(node)
    return node


def _qos(rel, dur):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability={'reliable': ReliabilityPolicy.RELIABLE,
                                   'best_effort': ReliabilityPolicy.BEST_EFFORT}[rel],
                      durability={'tl': DurabilityPolicy.TRANSIENT_LOCAL,
                                  'volatile': DurabilityPolicy.VOLATILE}[dur])


class Feeder:
    """The controller's inputs from one test node; records its outputs."""

    def __init__(self, ctx, executor, ctl, adaptive=False):
        self.peer = Peer(ctx)
        executor.add_node(self.peer.node)
        self.u = self.peer.listen(G.TORQUE_COMMAND, as_nodes=(G.PLANT,))
        self.cs = self.peer.listen(G.CONTROLLER_STATE, as_nodes=(G.PSO_SERVER,))
        topics = [G.JOINT_STATES, G.REFERENCE] + ([G.GAINS] if adaptive else [])
        for t in topics:
            self.peer.publisher(t)
        self.js, self.ref = G.JointStateEncoder(DT), G.REFERENCE_LAYOUT.encoder()
        self.ex = executor
        assert spin_until(executor, lambda: ctl.ready and all(self.peer.matched(t)
                                                              for t in topics))

    def step(self, k, q=(0.5, 0.6)):
        n, m = len(self.u), len(self.cs)
        self.peer.pubs[G.REFERENCE].publish(G.encode_reference(self.ref, k, DT, REF))
        self.peer.pubs[G.JOINT_STATES].publish(self.js.msg(k, q, (0.0, 0.0), (0.0, 0.0)))
        assert spin_until(self.ex, lambda: len(self.u) == n + 1 and len(self.cs) == m + 1)
        return G.decode_torque(self.u[-1], DT)[1]


def _call(executor, client, req):
    assert client.wait_for_service(timeout_sec=10.0)
    fut = client.call_async(req)
    assert spin_until(executor, fut.done)
    return fut.result()


def _rearm(executor, node, who):
    from std_srvs.srv import Trigger
    return _call(executor, node.create_client(Trigger, f'/{who}/rearm'), Trigger.Request())


# ------------------------------------------------------------------ e-stop

SENDERS = {'transient_local': ('reliable', 'tl'), 'topic_pub_default': ('reliable', 'volatile'),
           'best_effort': ('best_effort', 'volatile')}


@pytest.mark.parametrize('sender', list(SENDERS))
def test_controller_estop_from_every_sender_qos(ros_context, executor, sender):
    """The next state after the stop is answered with zero torque, whatever the QoS."""
    import rclpy
    from std_msgs.msg import Bool
    ctl = _make(G.CONTROLLER, ros_context, executor)
    f = Feeder(ros_context, executor, ctl)
    assert np.any(f.step(0) != 0.0)
    s = rclpy.create_node('stopper', context=ros_context)
    executor.add_node(s)
    pub = s.create_publisher(Bool, G.ESTOP, _qos(*SENDERS[sender]))
    assert spin_until(executor, lambda: pub.get_subscription_count() >= 1)
    pub.publish(Bool(data=True))
    assert spin_until(executor, lambda: ctl.estopped)
    np.testing.assert_array_equal(f.step(1), [0.0, 0.0])
    assert ctl.counters.get('estops') == 1
    assert not _rearm(executor, f.peer.node, G.CONTROLLER).success   # still asserted
    np.testing.assert_array_equal(f.step(2), [0.0, 0.0])
    pub.publish(Bool(data=False))
    assert spin_until(executor, lambda: not ctl.estop.book.asserted)
    assert _rearm(executor, f.peer.node, G.CONTROLLER).success
    assert np.any(f.step(3) != 0.0)


def test_controller_two_estop_sources_and_service(ros_context, executor):
    import rclpy
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger
    ctl = _make(G.CONTROLLER, ros_context, executor)
    f = Feeder(ros_context, executor, ctl)
    a, b = (rclpy.create_node(n, context=ros_context) for n in ('button_a', 'script_b'))
    executor.add_node(a)
    executor.add_node(b)
    pa = a.create_publisher(Bool, G.ESTOP, _qos('reliable', 'tl'))
    pb = b.create_publisher(Bool, G.ESTOP, _qos('reliable', 'volatile'))
    assert spin_until(executor, lambda: pa.get_subscription_count() >= 3
                      and pb.get_subscription_count() >= 2)
    pa.publish(Bool(data=True))
    assert spin_until(executor, lambda: ctl.estopped)
    pb.publish(Bool(data=False))
    assert spin_until(executor, lambda: ctl.estop.heard >= 2)
    res = _rearm(executor, f.peer.node, G.CONTROLLER)
    assert not res.success and 'still asserted' in res.message
    np.testing.assert_array_equal(f.step(0), [0.0, 0.0])
    pa.publish(Bool(data=False))
    assert spin_until(executor, lambda: not ctl.estop.book.asserted)
    assert _rearm(executor, f.peer.node, G.CONTROLLER).success
    assert np.any(f.step(1) != 0.0)
    # the operator's ~/estop service stops it too; re-arm clears it
    res = _call(executor, f.peer.node.create_client(Trigger, f'/{G.CONTROLLER}/estop'),
                Trigger.Request())
    assert res.success and ctl.estopped
    np.testing.assert_array_equal(f.step(2), [0.0, 0.0])
    assert _rearm(executor, f.peer.node, G.CONTROLLER).success


# ------------------------------------------------------------------ rogue writers

def test_rogue_gains_writer_is_refused(ros_context, executor):
    """A second writer of /gains inside the feasible set and the rate limit (the attack of
    the issue): refused by GID, counted, ERROR; the owner's gains apply."""
    import rclpy
    from std_msgs.msg import Float64MultiArray
    ctl = _make(G.CONTROLLER, ros_context, executor, 'adaptive')
    f = Feeder(ros_context, executor, ctl, adaptive=True)
    owner_gid = ctl.locked[G.GAINS].lock.locked
    assert owner_gid is not None
    rogue = rclpy.create_node('rogue', context=ros_context)
    executor.add_node(rogue)
    rg = rogue.create_publisher(Float64MultiArray, G.GAINS, G.qos_for(G.GAINS))
    assert spin_until(executor, lambda: rg.get_subscription_count())
    g_enc = G.GAINS_LAYOUT.encoder()
    g0 = factory.initial_gains(ctl.cfg)
    f.step(0)
    bold = g0 + np.array([0.19, 0.19, 0.19, 0.19])          # feasible, within the rate
    assert ctl.bounds.violation(bold) is None
    assert ctl.bounds.rate_violation(g0, bold) is None
    rg.publish(G.encode_gains(g_enc, 1, bold))
    assert spin_until(executor, lambda: ctl.counters.get(f'rejected {G.GAINS} unknown_writer')
                      == 1)
    assert ctl.state is None and 1 not in ctl.gains_in
    own = g0 + 0.01
    f.peer.pubs[G.GAINS].publish(G.encode_gains(g_enc, 1, own))
    f.step(1)
    st = G.decode_controller_state(f.cs[-1], DT)
    np.testing.assert_array_equal(st.gains, own)               # the owner's gains
    assert ctl.diagnostic_level() == 2
    v = ctl.diagnostic_values()
    assert 'rejected /gains unknown_writer' in v and 'unknown_writer' in v['authority_errors']
    assert v['writer_lock /gains'] == owner_gid


# ------------------------------------------------------------------ parameters

@pytest.mark.parametrize('delay, step, ok', [(0, 0.3, False), (2, 0.55, True),
                                              (2, 0.65, False)])
def test_the_gains_rate_limit_grows_with_the_delay_the_controller_assumes(
        ros_context, executor, delay, step, ok):
    """The owner's /gains may change each gain by ``rate_limit (1 + delay_rate_scale d)``
    per sample (0.2, 0.6 at d = 2 by default); a larger step is refused as ``rate`` and the
    gains in use are held; /diagnostics gives the limit in force."""
    ctl = _make(G.CONTROLLER, ros_context, executor, 'adaptive',
                {'controller.delay_samples': delay})
    f = Feeder(ros_context, executor, ctl, adaptive=True)
    g_enc = G.GAINS_LAYOUT.encoder()
    g0 = factory.initial_gains(ctl.cfg)
    f.step(0)
    new = g0 + np.array([step, step, 0.0, 0.0])       # K1 up: stays feasible
    assert ctl.bounds.violation(new) is None
    f.peer.pubs[G.GAINS].publish(G.encode_gains(g_enc, 1, new))
    f.step(1)
    st = G.decode_controller_state(f.cs[-1], DT)
    np.testing.assert_array_equal(st.gains, new if ok else g0)
    assert ctl.counters.get(f'rejected {G.GAINS} rate') == (0 if ok else 1)
    want = 0.2 * (1 + delay)
    assert ctl.diagnostic_values()['gain_rate_limit'] == ','.join([f'{want:.6g}'] * 4)


def _param_client(node, target):
    from rclpy.parameter_client import AsyncParameterClient
    cli = AsyncParameterClient(node, target)
    assert cli.wait_for_services(timeout_sec=10.0)
    return cli


def _set(executor, cli, name, value):
    from rclpy.parameter import Parameter
    fut = cli.set_parameters([Parameter(name, value=value)])
    assert spin_until(executor, fut.done)
    return fut.result().results[0]


CONTROLLER_LOOSENING = [
    ('controller.torque_limit', [1000.0, 1000.0], 'may only be lowered'),
    ('controller.z_max', 1e5, 'may only be lowered'),
    ('gains.k1_max', [1e4, 1e4], 'may only be lowered'),
    ('gains.k2_max', [1e4, 1e4], 'may only be lowered'),
    ('gains.rate_limit', [1.0, 1.0, 1.0, 1.0], 'may only be lowered'),
    ('gains.k1_min', [0.1, 0.1], 'may only be raised'),
    ('gains.delta', [0.5, 0.5], 'may only be raised'),
    ('gains.margin', 0.0, 'may only be raised'),
    ('limits.q_min', [-3.14, -3.14], 'may only be raised'),
    ('limits.q_max', [3.14, 3.14], 'may only be lowered'),
    ('limits.soft_zone', 0.0, 'may only be raised'),
    ('controller.lambda', 1000.0, 'lambda * dt = 4'),
    ('controller.classic_gains', [1e4, 1e4, 1e4, 1e4], 'outside the feasible set'),
    ('controller.classic_gains', [0.0, 0.0, 0.0, 0.0], 'outside the feasible set'),
    ('controller.mode', 'adaptive', 'read-only'),
]


def test_every_loosening_controller_parameter_is_refused(ros_context, executor):
    ctl = _make(G.CONTROLLER, ros_context, executor)
    f = Feeder(ros_context, executor, ctl)
    f.step(0)
    cli = _param_client(f.peer.node, G.CONTROLLER)
    before = {k: v for k, v in ((n, ctl.params.values()[n]) for n, *_ in CONTROLLER_LOOSENING)}
    for name, value, why in CONTROLLER_LOOSENING:
        res = _set(executor, cli, name, value)
        assert not res.successful, name
        assert name in res.reason and why in res.reason, (name, res.reason)
    assert {n: ctl.params.values()[n] for n in before} == before      # nothing changed
    np.testing.assert_array_equal(ctl.ctrl.torque_limit, [40.0, 20.0])
    # tightening is accepted and applied at once
    assert _set(executor, cli, 'controller.torque_limit', [30.0, 15.0]).successful
    np.testing.assert_array_equal(ctl.ctrl.torque_limit, [30.0, 15.0])
    assert _set(executor, cli, 'limits.soft_zone', 0.15).successful
    assert ctl.ctrl.limits.soft_zone == 0.15
    # lambda: the bound is lambda dt <= 0.5 (125 1/s at 250 Hz)
    assert _set(executor, cli, 'controller.lambda', 125.0).successful
    assert not _set(executor, cli, 'controller.lambda', 125.5).successful


def test_classic_gains_by_parameter_ramp_at_the_rate_limit(ros_context, executor):
    ctl = _make(G.CONTROLLER, ros_context, executor)
    f = Feeder(ros_context, executor, ctl)
    f.step(0)
    z0 = ctl.ctrl.z.copy()
    cli = _param_client(f.peer.node, G.CONTROLLER)
    target = [6.5, 4.5, 6.0, 4.0]
    assert factory.gain_bounds(ctl.cfg).violation(target) is None
    assert _set(executor, cli, 'controller.classic_gains', target).successful
    np.testing.assert_array_equal(ctl.ctrl.z, z0)                # no reset: bumpless
    seen = []
    for k in range(1, 5):
        f.step(k)
        seen.append(G.decode_controller_state(f.cs[-1], DT).gains)
    steps = np.abs(np.diff(np.vstack([[6.0, 4.0, 6.0, 4.0]] + seen), axis=0))
    assert np.all(steps <= 0.2 + 1e-12)                          # the rate limit
    np.testing.assert_allclose(seen[0][:2], [6.2, 4.2], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(seen[-1], target)              # reached after 3 samples
    assert ctl.gain_target is None


def test_plant_loosening_parameters_refused(ros_context, executor):
    """The plant's limits through the same rule (plant.torque_limit := 1000 of the issue)."""
    plant = _make(G.PLANT, ros_context, executor)
    peer = Peer(ros_context, 'operator')
    executor.add_node(peer.node)
    cli = _param_client(peer.node, G.PLANT)
    for name, value in (('plant.torque_limit', [1000.0, 1000.0]),
                        ('limits.q_min', [-3.14, -3.14]), ('limits.q_max', [3.14, 3.14]),
                        ('limits.soft_zone', 0.0), ('watchdog_periods', 1000)):
        res = _set(executor, cli, name, value)
        assert not res.successful and name in res.reason, (name, res.reason)
    assert plant.cfg['plant']['torque_limit'] == [40.0, 20.0]
    assert _set(executor, cli, 'plant.torque_limit', [30.0, 20.0]).successful
    assert plant.cfg['plant']['torque_limit'] == [30.0, 20.0]


# ------------------------------------------------------------------ real-time priority

def test_realtime_priority_refused_is_a_warning_and_in_diagnostics(ros_context, executor,
                                                                    monkeypatch):
    def eperm(*a, **k):
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))
    monkeypatch.setattr(os, 'sched_setscheduler', eperm)
    ctl = _make(G.CONTROLLER, ros_context, executor,
                sets={'session.realtime': True, 'rt.lock_memory': False})
    warnings = ctl.apply_realtime()
    assert len(warnings) == 1 and 'SCHED_FIFO priority 45 refused' in warnings[0]
    v = ctl.diagnostic_values()
    assert 'refused' in v['rt_warnings'] and v['rt'] == 'normal scheduling'
    assert ctl.diagnostic_level() >= 1


def test_realtime_diagnostics_wait_for_the_slack_after_the_answer(ros_context, executor):
    """On the control path in real time, the diagnostics timer only asks; the hot path
    publishes right after its answer (``in_slack``), and after two diagnostics periods
    without an answer (not started, ended) the timer publishes itself. In lockstep the
    timer publishes at once."""
    ctl = _make(G.CONTROLLER, ros_context, executor,
                sets={'session.realtime': True, 'rt.lock_memory': False})
    sent = []
    real = ctl._diag_pub.publish
    ctl._diag_pub.publish = lambda msg: (sent.append(msg), real(msg))
    assert ctl.diag_in_slack and ctl.realtime
    ctl._diag_timer_cb()
    assert sent == [] and ctl._diag_due > 0
    ctl.in_slack()
    assert len(sent) == 1 and ctl._diag_due == 0
    ctl.in_slack()                           # nothing asked: nothing sent
    assert len(sent) == 1
    ctl._diag_timer_cb()
    ctl.in_slack(0.4 * ctl.dt)               # under half a period left: it waits
    assert len(sent) == 1 and ctl._diag_due > 0
    ctl.in_slack(0.6 * ctl.dt)
    assert len(sent) == 2 and ctl._diag_due == 0
    ctl._diag_timer_cb()
    ctl._diag_due = time.monotonic() - 2.5 * ctl.diag_period   # asked long ago, no answer
    ctl._diag_timer_cb()
    assert len(sent) == 3
    lock = _make(G.CONTROLLER, ros_context, executor)
    n = []
    lock._diag_pub.publish = lambda msg: n.append(msg)
    lock._diag_timer_cb()
    assert len(n) == 1


def test_realtime_plant_reports_in_the_slack_its_command_leaves(ros_context, executor):
    """The plant side's /diagnostics goes out after the sample's command only while that
    command left at least half a period before the next tick; a command late in its period
    leaves the report pending for the next one (the report must not push the tick)."""
    from test_safety import started_plant
    plant = started_plant(ros_context, executor, sets={'session.realtime': True,
                                                       'rt.lock_memory': False})
    try:
        sent = []
        plant._diag_pub.publish = sent.append
        enc = G.TORQUE_LAYOUT.encoder()
        plant._diag_timer_cb()
        assert plant._diag_due > 0 and sent == []
        plant.last_tick = time.perf_counter() - 0.8 * plant.dt     # 0.2 of a period left
        plant._on_torque(G.encode_torque(enc, plant.k, plant.dt, [1.0, 1.0]))
        assert sent == [] and plant._diag_due > 0
        assert plant.sup.latest[0] == plant.k                        # the command was taken
        plant.last_tick = time.perf_counter() - 0.1 * plant.dt
        plant.k += 1
        plant._on_torque(G.encode_torque(enc, plant.k, plant.dt, [1.0, 1.0]))
        assert len(sent) == 1 and plant._diag_due == 0
    finally:
        plant.close()


@pytest.mark.parametrize('rephase_late', [0.25, 0.0])
def test_a_late_tick_restarts_the_period_from_itself(ros_context, executor, rephase_late):
    """A tick more than ``rt.rephase_late`` of a period late restarts the tick timer's
    period from itself (the next tick a whole period later, not early by the lateness); an
    on-time tick, or ``rt.rephase_late`` 0, leaves the grid alone."""
    from test_safety import started_plant
    plant = started_plant(ros_context, executor, sets={
        'session.realtime': True, 'rt.lock_memory': False, 'rt.rephase_late': rephase_late})
    try:
        resets = []

        class Timer:
            def reset(self):
                resets.append(plant.k)

            def cancel(self):
                pass
        plant.tick_timer = Timer()
        for late, want in ((1.0, 0), (1.1, 0), (1.6, 1), (1.01, 1), (3.0, 2)):
            plant.last_tick = time.perf_counter() - late * plant.dt
            plant._tick()
            assert len(resets) == (want if rephase_late else 0), (late, resets)
        assert plant.counters.get('rephased_ticks') == len(resets)
    finally:
        plant.close()


# ------------------------------------------------------------------ gain server

def test_swarm_bounded_by_the_time_budget(ros_context, executor):
    pso = _make(G.PSO_SERVER, ros_context, executor, 'adaptive')
    peer = Peer(ros_context, 'operator')
    executor.add_node(peer.node)
    cli = _param_client(peer.node, G.PSO_SERVER)
    assert pso.eval_time > 0 and pso.search_time(pso.cfg) <= pso.budget_s
    # the budget check on a known cost per evaluation: measured, one evaluation takes
    # 0.1-0.2 us, and a whole 1000 x 11 swarm can fit the 2 ms (a machine-speed test)
    pso.eval_time = 1e-6
    assert pso.search_time(pso.cfg) <= pso.budget_s < 1000 * 11 * pso.eval_time
    for name in ('pso.particles', 'pso.iterations'):
        res = _set(executor, cli, name, 1000)
        assert not res.successful and 'exceed the budget' in res.reason, res.reason
        assert name.split('.')[1] in res.reason
    assert pso.cfg['pso']['particles'] == 10 and pso.pso.config.particles == 10
    # what fits is accepted and reaches the optimizer
    fits = max(1, int(pso.budget_s / pso.eval_time / 11) // 2)
    fits = min(fits, 1000)
    assert _set(executor, cli, 'pso.particles', fits).successful
    assert pso.pso.config.particles == fits
    # a range per field, not 0..1e6
    assert not _set(executor, cli, 'pso.c3', 5.0).successful
    assert not _set(executor, cli, 'pso.horizon', 0.0).successful


def test_parameters_and_diagnostics_answer_during_a_search(ros_context, executor):
    """The search runs off the executor: with one update blocked, a SetParameters call and
    /diagnostics still answer; the blocked update then publishes its gains."""
    import threading
    from diagnostic_msgs.msg import DiagnosticArray
    pso = _make(G.PSO_SERVER, ros_context, executor, 'adaptive',
                sets={'diagnostics_period': 0.05})
    peer = Peer(ros_context, 'operator')
    executor.add_node(peer.node)
    gains = peer.listen(G.GAINS, as_nodes=(G.CONTROLLER,))
    diags = []
    peer.node.create_subscription(DiagnosticArray, G.DIAGNOSTICS, diags.append,
                                  G.DIAGNOSTICS_QOS)
    pub = peer.publisher(G.CONTROLLER_STATE)
    assert spin_until(executor, lambda: pso.ready and peer.matched(G.CONTROLLER_STATE))
    release, entered = threading.Event(), threading.Event()
    real = pso.pso.update

    def slow(*a):
        entered.set()
        release.wait(30)
        return real(*a)

    pso.pso.update = slow
    from ulel_session import batch
    ctl = batch.make_controller(pso.cfg)
    q, qd = np.array([0.5, 0.6]), np.zeros(2)
    out = ctl.step(q, qd, REF)
    enc = G.CONTROLLER_STATE_LAYOUT.encoder()
    pub.publish(G.encode_controller_state(enc, 0, DT, q, qd, REF, out))
    try:
        assert spin_until(executor, entered.is_set)
        cli = _param_client(peer.node, G.PSO_SERVER)
        assert _set(executor, cli, 'controller.lambda', 6.0).successful
        n = len(diags)
        assert spin_until(executor, lambda: len(diags) >= n + 2)
        assert gains == [] and pso.worker.pending() == 0
        assert pso.pso.lam == 5.0         # not changed under the running update...
    finally:
        release.set()
    assert spin_until(executor, lambda: len(gains) == 1)
    assert G.decode_gains(gains[0])[0] == 1
    pub.publish(G.encode_controller_state(enc, 1, DT, q, qd, REF, out))
    assert spin_until(executor, lambda: len(gains) == 2)
    assert pso.pso.lam == 6.0             # ...but before the next one


def test_runtime_rules_name_real_keys_and_locals_follow_them(ros_context, executor):
    """Every ruled schema key exists; a node-local ruled option declared changeable (the
    plant side's watchdog and safe damping) moves only in its safer direction."""
    import rclpy
    from ulel_session.params import NodeConfig
    for name, (direction, why) in C.RUNTIME_RULES.items():
        assert direction in ('up', 'down', 'fixed') and why
        if '.' in name:
            sec, key = name.split('.', 1)
            assert key in C.SCHEMA[sec], name
    node = rclpy.create_node('rules_probe', context=ros_context)
    executor.add_node(node)
    changes = []
    p = NodeConfig(node, ('session',), on_change=lambda cfg, names: changes.append(names),
                   options_of='plant_sim')        # the plant's options (config.NODE_OPTIONS)
    assert p.local('watchdog_periods') == 12
    assert p.local('safe_damping') == 0.0
    assert p.local('start_timeout') == 60.0   # no rule: read-only
    peer = Peer(ros_context, 'operator')
    executor.add_node(peer.node)
    cli = _param_client(peer.node, 'rules_probe')
    res = _set(executor, cli, 'watchdog_periods', 13)
    assert not res.successful and 'watchdog_periods: may only be lowered' in res.reason
    assert _set(executor, cli, 'watchdog_periods', 2).successful
    assert _set(executor, cli, 'safe_damping', 2.0).successful
    res = _set(executor, cli, 'safe_damping', 1.0)
    assert not res.successful and 'safe_damping: may only be raised' in res.reason
    assert changes == [['watchdog_periods'], ['safe_damping']]
    assert not _set(executor, cli, 'start_timeout', 1.0).successful
    assert not _set(executor, cli, 'session.dt', 0.001).successful


def test_incompatible_qos_on_a_safety_topic_is_an_error(ros_context, executor):
    """A reader asking /torque_command for transient-local (the controller offers volatile)
    and a best-effort /gains writer against the controller's reliable reader: ERROR."""
    import rclpy
    from std_msgs.msg import Float64MultiArray
    ctl = _make(G.CONTROLLER, ros_context, executor, 'adaptive')
    other = rclpy.create_node('mismatch', context=ros_context)
    executor.add_node(other)
    assert ctl.diagnostic_level() == 0 or not ctl.authority_errors
    other.create_subscription(Float64MultiArray, G.TORQUE_COMMAND, lambda m: None,
                              _qos('reliable', 'tl'))
    other.create_publisher(Float64MultiArray, G.GAINS, _qos('best_effort', 'volatile'))
    assert spin_until(executor, lambda: ctl.counters.get(f'qos_incompatible {G.TORQUE_COMMAND}')
                      and ctl.counters.get(f'qos_incompatible {G.GAINS}'))
    assert ctl.diagnostic_level() == 2
    assert 'incompatible QoS' in ctl.diagnostic_values()['authority_errors']
    assert not ctl.estopped          # a stop only for /estop


def test_rogue_controller_state_does_not_steer_the_search(ros_context, executor):
    import rclpy
    from std_msgs.msg import Float64MultiArray
    from ulel_session import batch
    pso = _make(G.PSO_SERVER, ros_context, executor, 'adaptive')
    peer = Peer(ros_context, 'owner')
    executor.add_node(peer.node)
    gains = peer.listen(G.GAINS, as_nodes=(G.CONTROLLER,))
    pub = peer.publisher(G.CONTROLLER_STATE)
    assert spin_until(executor, lambda: pso.ready and peer.matched(G.CONTROLLER_STATE))
    assert pso.locked[G.CONTROLLER_STATE].lock.locked is not None
    rogue = rclpy.create_node('rogue_state', context=ros_context)
    executor.add_node(rogue)
    rp = rogue.create_publisher(Float64MultiArray, G.CONTROLLER_STATE,
                                G.qos_for(G.CONTROLLER_STATE))
    assert spin_until(executor, lambda: rp.get_subscription_count())
    ctl = batch.make_controller(pso.cfg)
    q, qd = np.array([0.5, 0.6]), np.zeros(2)
    out = ctl.step(q, qd, REF)
    enc = G.CONTROLLER_STATE_LAYOUT.encoder()
    rp.publish(G.encode_controller_state(enc, 0, DT, q, qd, REF, out))
    assert spin_until(executor, lambda: pso.counters.get(
        f'rejected {G.CONTROLLER_STATE} unknown_writer') == 1)
    assert pso.next_k == 0 and pso.diagnostic_level() == 2
    pub.publish(G.encode_controller_state(enc, 0, DT, q, qd, REF, out))
    assert spin_until(executor, lambda: len(gains) == 1)
    assert pso.counters.get(f'in {G.CONTROLLER_STATE}') == 1


def test_second_reference_writer_is_refused_while_it_is_there(ros_context, executor):
    """/reference (a look-ahead stream, a plain reader): while a second writer is matched,
    every /reference is refused (second_writer, ERROR) and the step waits; once it left,
    the owner's are taken again."""
    import rclpy
    from std_msgs.msg import Float64MultiArray
    ctl = _make(G.CONTROLLER, ros_context, executor)
    f = Feeder(ros_context, executor, ctl)
    f.step(0)
    rogue = rclpy.create_node('rogue_ref', context=ros_context)
    executor.add_node(rogue)
    rr = rogue.create_publisher(Float64MultiArray, G.REFERENCE, G.qos_for(G.REFERENCE))
    sub = ctl.locked[G.REFERENCE].sub
    assert spin_until(executor, lambda: rr.get_subscription_count()
                      and sub.get_publisher_count() == 2)
    r_enc = G.REFERENCE_LAYOUT.encoder()
    rr.publish(G.encode_reference(r_enc, 1, DT, REF + 1.0))   # a far-away target
    f.peer.pubs[G.REFERENCE].publish(G.encode_reference(f.ref, 1, DT, REF))
    assert spin_until(executor, lambda: ctl.counters.get(
        f'rejected {G.REFERENCE} second_writer') == 2)
    assert 1 not in ctl.refs and ctl.diagnostic_level() == 2
    rogue.destroy_publisher(rr)
    assert spin_until(executor, lambda: sub.get_publisher_count() == 1)
    f.step(1)
    np.testing.assert_array_equal(G.decode_controller_state(f.cs[-1], DT).ref, REF)
