"""Plant-side supervisor and input gate: every transition and refusal without ROS, then the
attacks of a sender we did not write against a plant_sim with real rclpy publishers of other QoS."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import spin_until
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool, Float64MultiArray
from test_safety import DT, NARROW, feed_plant, rearm, started_plant

from ulel_control.safety import JointLimits
from ulel_session import graph as G
from ulel_session.authority import EstopBook
from ulel_sim.supervisor import (TRANSITIONS, Counts, Event, InputGate, Mode,
                                 PlantSupervisor, Refused, SupervisorConfig)

IN = np.array([0.5, 0.5])
Z = np.zeros(2)


def sup(**kw):
    book = EstopBook()
    s = PlantSupervisor(SupervisorConfig(**kw), Counts(), book)
    return s, book


# ------------------------------------------------------------------ the table


def test_every_transition_of_the_table():
    for mode, row in TRANSITIONS.items():
        for event in Event:
            s, _ = sup()
            s.mode = mode
            changed = s.fire(event, 'why')
            want = row.get(event, mode)
            assert s.mode is want, (mode, event)
            assert changed == (want is not mode)
    assert TRANSITIONS[Mode.DONE] == {} and TRANSITIONS[Mode.FAILED] == {}


def test_estop_before_start_holds_from_sample_zero():
    s, book = sup()
    book.update('A', True)
    s.start()
    assert s.mode is Mode.ESTOPPED
    s.command(0, [5.0, 5.0])
    assert s.choose(0, IN, Z).tolist() == [0.0, 0.0]
    assert s.counters.get('safe_steps_estop') == 1


def test_two_sources_rearm_needs_both_released():
    s, book = sup()
    s.start()
    book.update('A', True)
    s.on_estop('A')
    book.update('B', False)                       # B "releases": A still asserts
    ok, why = s.rearm(IN, Z)
    assert not ok and 'A' in why and s.mode is Mode.ESTOPPED
    book.update('A', False)
    assert s.rearm(IN, Z) == (True, 're-armed') and s.mode is Mode.RUNNING


@pytest.mark.parametrize('q, qd, word', [
    ((np.nan, 0.5), Z, 'finite'), (IN, (1e3, 0.0), 'implausible')])
def test_rearm_refused_on_a_bad_state(q, qd, word):
    s, _ = sup()
    s.start()
    s.stop('service:~/estop')
    ok, why = s.rearm(q, qd)
    assert not ok and word in why and s.mode is Mode.ESTOPPED


def test_rearm_refused_after_the_end():
    s, _ = sup()
    s.start()
    s.end()
    assert not s.rearm(IN, Z)[0]


def test_limit_trip_recovery_inward_torque_only_then_running():
    lim = JointLimits(q_min=(-0.35, 0.0), q_max=(2.1, 2.1))
    s, _ = sup(limits=lim, safe_damping=2.0)
    s.start()
    below = np.array([0.5, -0.2])                 # the elbow rests below q_min
    s.command(0, [1.0, -3.0])
    assert s.choose(0, below, Z).tolist() == [0.0, 0.0] and s.mode is Mode.LIMIT_TRIPPED
    ok, why = s.rearm(below, Z)
    assert ok and 'recovery' in why and s.mode is Mode.RECOVERY
    s.command(1, [1.0, -3.0])                     # outward on the elbow: cut
    assert s.choose(1, below, np.array([0.0, -0.5])).tolist() == [1.0, 1.0]   # braking
    s.command(2, [1.0, 4.0])                      # inward: passes
    assert s.choose(2, below, Z).tolist() == [1.0, 4.0]
    s.command(3, [1.0, 4.0])
    assert s.choose(3, IN, Z).tolist() == [1.0, 4.0] and s.mode is Mode.RUNNING
    assert s.counters.get('recovery_limited') == 1


def test_recovery_off_refuses_rearm_beyond_limits():
    s, _ = sup(recovery=False)
    s.start()
    s.command(0, Z)
    s.choose(0, np.array([3.0, 0.5]), Z)
    ok, why = s.rearm(np.array([3.0, 0.5]), Z)
    assert not ok and 'outside the joint limits' in why


def test_watchdog_hold_ramp_loss_and_back():
    s, _ = sup(realtime=True, watchdog_hold_periods=2, watchdog_periods=6, grace_cycles=0)
    s.start()
    s.command(0, [6.0, 3.0])
    out = [s.choose(k, IN, Z).tolist() for k in range(8)]
    assert out[:3] == [[6.0, 3.0]] * 3                         # fresh, then held 2
    np.testing.assert_allclose(out[3:6], [[4.5, 2.25], [3.0, 1.5], [1.5, 0.75]], atol=1e-12)
    assert out[6:] == [[0.0, 0.0]] * 2 and s.mode is Mode.WATCHDOG_SAFE
    c = s.counters
    assert (c.get('watchdog_holds'), c.get('watchdog_ramps'), c.get('watchdog_trips'),
            c.get('deadline_misses'), c.get('safe_steps')) == (2, 3, 1, 7, 2)
    s.command(8, [1.0, 1.0])
    assert s.choose(8, IN, Z).tolist() == [1.0, 1.0] and s.mode is Mode.RUNNING
    assert s.diagnostic_level() == 2 and s.diagnostic_values()['plant_mode'] == 'running'


def test_startup_grace_no_trip_no_miss():
    s, _ = sup(realtime=True, grace_cycles=5)
    s.start()
    for k in range(5):                                         # slow bring-up: no command
        assert s.choose(k, IN, Z).tolist() == [0.0, 0.0]
    assert s.mode is Mode.RUNNING and s.counters.get('deadline_misses') == 0
    assert s.counters.get('watchdog_trips') == 0 and s.diagnostic_level() == 0
    s.choose(5, IN, Z)
    assert s.mode is Mode.WATCHDOG_SAFE and s.counters.get('deadline_misses') == 1


def test_lockstep_clip_and_reconfigure():
    s, _ = sup()
    s.start()
    s.command(0, [50.0, -30.0])
    assert s.choose(0, IN, Z).tolist() == [40.0, -20.0]
    s.reconfigure(torque_limit=(10.0, 5.0))
    s.command(1, [50.0, -30.0])
    assert s.choose(1, IN, Z).tolist() == [10.0, -5.0]
    with pytest.raises(ValueError, match='torque_limit'):
        s.reconfigure(torque_limit=(float('inf'), 5.0))
    with pytest.raises(ValueError, match='unknown'):
        s.reconfigure(q_max=3.0)
    assert s.cfg.torque_limit == (10.0, 5.0)


@pytest.mark.parametrize('policy, mode', [('go_safe', Mode.FAULTED),
                                          ('refuse_only', Mode.RUNNING)])
def test_refused_writer_policy(policy, mode):
    s, _ = sup(writer_policy=policy)
    s.start()
    s.refused_writer('/torque_command', 'unknown_writer')
    assert s.mode is mode
    assert s.rearm(IN, Z)[0] and s.mode is Mode.RUNNING


# ------------------------------------------------------------------ the gate


def _gate():
    dec = {G.TORQUE_COMMAND: lambda m: G.decode_torque(m, DT),
           G.DISTURBANCE: lambda m: (lambda k, d, kind: (k, (d, kind)))(
               *G.decode_disturbance(m, DT)),
           G.REFERENCE: lambda m: G.decode_reference(m, DT)}
    c = Counts()
    return InputGate(dec, c), c


def _msg(layout, k, rows):
    enc = layout.encoder()
    enc.head(k, DT)[len(enc.a) - len(rows):] = rows
    return enc.msg()


@pytest.mark.parametrize('topic, make, kw, reason', [
    (G.TORQUE_COMMAND, lambda: Float64MultiArray(), {}, 'layout'),
    (G.TORQUE_COMMAND, lambda: _msg(G.TORQUE_LAYOUT, 3, [[np.nan, 0]]), {}, 'non_finite'),
    (G.TORQUE_COMMAND, lambda: _msg(G.TORQUE_LAYOUT, 3, [[1, 0]]), {'k_now': 4}, 'stale'),
    (G.TORQUE_COMMAND, lambda: _msg(G.TORQUE_LAYOUT, 5, [[1, 0]]), {'k_max': 4}, 'future'),
    (G.DISTURBANCE, lambda: _msg(G.DISTURBANCE_LAYOUTS['torque'], 0, [[1e300, 0]]), {},
     'out_of_range'),
    (G.DISTURBANCE, lambda: _msg(G.DISTURBANCE_LAYOUTS['acceleration'], 0, [[1e5, 0]]), {},
     'out_of_range'),
    (G.REFERENCE, lambda: _msg(G.REFERENCE_LAYOUT, 0, [[9, 0], [0, 0], [0, 0]]), {},
     'out_of_range'),
    (G.TORQUE_COMMAND, lambda: _msg(G.TORQUE_LAYOUT, 0, [[1, 0]]), {'n_writers': 2},
     'second_writer'),
])
def test_gate_refuses_with_reason(topic, make, kw, reason):
    gate, c = _gate()
    with pytest.raises(Refused) as exc:
        gate.take(topic, make(), **kw)
    assert exc.value.reason == reason
    assert c.get(f'rejected {topic} {reason}') == 1 and c.get('rejected') == 1


def test_gate_writer_lock_unknown_writer():
    gate, c = _gate()
    m = _msg(G.TORQUE_LAYOUT, 0, [[1, 2]])
    k, u = gate.take(G.TORQUE_COMMAND, m, gid='aa')
    assert k == 0 and u.tolist() == [1.0, 2.0] and c.get('in ' + G.TORQUE_COMMAND) == 1
    with pytest.raises(Refused, match='unknown_writer'):
        gate.take(G.TORQUE_COMMAND, m, gid='bb')
    assert gate.take(G.TORQUE_COMMAND, m, gid='aa')[0] == 0


# ------------------------------------------------------------------ attacks, real rclpy

QOS = {'volatile': QoSProfile(depth=10),                          # ros2 topic pub default
       'best_effort': QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
       'transient_local': QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)}


@pytest.mark.parametrize('qos', list(QOS))
def test_estop_from_any_qos_zero_torque_next_sample(ros_context, executor, qos):
    plant = started_plant(ros_context, executor)
    for _ in range(5):
        assert feed_plant(plant, [8.0, 3.0]).tolist() == [8.0, 3.0]
    op = plant.create_publisher(Bool, G.ESTOP, QOS[qos])
    assert spin_until(executor, lambda: op.get_subscription_count() >= 1)
    op.publish(Bool(data=True))
    assert spin_until(executor, lambda: plant.estopped)
    assert feed_plant(plant, [8.0, 3.0]).tolist() == [0.0, 0.0]   # the very next sample


def test_two_estop_writers_rearm_refused_while_one_asserts(ros_context, executor):
    plant = started_plant(ros_context, executor)
    a = plant.create_publisher(Bool, G.ESTOP, QOS['transient_local'])
    b = plant.create_publisher(Bool, G.ESTOP, QOS['volatile'])
    assert spin_until(executor, lambda: a.get_subscription_count() >= 1
                      and b.get_subscription_count() >= 2)
    a.publish(Bool(data=True))
    assert spin_until(executor, lambda: plant.estopped)
    b.publish(Bool(data=False))
    assert spin_until(executor, lambda: plant.estop.heard >= 2)
    r = rearm(plant)
    assert not r.success and 'asserted by' in r.message
    assert feed_plant(plant, [8.0, 3.0]).tolist() == [0.0, 0.0]
    a.publish(Bool(data=False))
    assert spin_until(executor, lambda: not plant.estop.book.asserted)
    assert rearm(plant).success and feed_plant(plant, [8.0, 3.0]).tolist() == [8.0, 3.0]


def test_estop_service(ros_context, executor):
    from std_srvs.srv import Trigger
    plant = started_plant(ros_context, executor)
    cli = plant.create_client(Trigger, '/plant_sim/estop')
    assert spin_until(executor, cli.service_is_ready)
    fut = cli.call_async(Trigger.Request())
    assert spin_until(executor, fut.done) and plant.estopped
    assert feed_plant(plant, [8.0, 3.0]).tolist() == [0.0, 0.0]


def test_rogue_torque_writer_refused_and_plant_goes_safe(ros_context, executor):
    """A second node mirroring the controller's layout at 30 N m: none of its samples is
    applied, it is counted, the plant goes to its latched safe state (go_safe)."""
    import rclpy
    plant = started_plant(ros_context, executor)
    ctl = rclpy.create_node('ctl', context=ros_context)
    rogue = rclpy.create_node('rogue', context=ros_context)
    executor.add_node(ctl)
    executor.add_node(rogue)
    qos = G.qos_for(G.TORQUE_COMMAND)
    pc, pr = (n.create_publisher(Float64MultiArray, G.TORQUE_COMMAND, qos) for n in (ctl, rogue))
    dpub = ctl.create_publisher(Float64MultiArray, G.DISTURBANCE, qos)
    assert spin_until(executor, lambda: pc.get_subscription_count() and pr.get_subscription_count()
                      and dpub.get_subscription_count())
    applied = []
    step = plant.plant.step
    plant.plant.step = lambda u, d, kind='acceleration': applied.append(step(u, d, kind)) \
        or applied[-1]
    u_enc, d_enc = G.TORQUE_LAYOUT.encoder(), G.DISTURBANCE_LAYOUTS['acceleration'].encoder()
    k = plant.k
    pc.publish(G.encode_torque(u_enc, k, DT, [2.0, 1.0]))
    dpub.publish(G.encode_disturbance(d_enc, k, DT, [0.0, 0.0]))
    assert spin_until(executor, lambda: plant.k == k + 1)
    for j in range(1, 20):                      # the rogue stamps the next steps at 30 N m
        pr.publish(G.encode_torque(u_enc, k + j, DT, [30.0, 30.0]))
    assert spin_until(executor, lambda: plant.counters.get('writer_refusals') >= 19)
    assert plant.sup.mode is Mode.FAULTED and 'unknown_writer' in plant.sup.reason
    assert plant.diagnostic_level() == 2
    for j in range(1, 4):                       # the controller goes on: safe torque
        pc.publish(G.encode_torque(u_enc, k + j, DT, [2.0, 1.0]))
        dpub.publish(G.encode_disturbance(d_enc, k + j, DT, [0.0, 0.0]))
    assert spin_until(executor, lambda: plant.k == k + 4)
    worst = max(float(np.abs(a).max()) for a in applied)
    assert worst == 2.0, worst                  # no rogue sample applied, ever
    assert [a.tolist() for a in applied[1:]] == [[0.0, 0.0]] * 3


def test_live_limits_applied_through_reconfigure(ros_context, executor):
    from rclpy.parameter import Parameter
    plant = started_plant(ros_context, executor)
    res = plant.set_parameters([Parameter('plant.torque_limit', value=[10.0, 5.0])])
    assert res[0].successful, res[0].reason
    assert plant.sup.cfg.torque_limit == (10.0, 5.0)
    assert feed_plant(plant, [30.0, 30.0]).tolist() == [10.0, 5.0]
    res = plant.set_parameters([Parameter('limits.q_max', value=[0.45, 2.1])])
    assert res[0].successful, res[0].reason
    assert plant.limits.q_max == (0.45, 2.1) or list(plant.limits.q_max) == [0.45, 2.1]
    assert feed_plant(plant, [1.0, 1.0]).tolist() == [0.0, 0.0] and plant.limit_tripped


def test_disturbance_1e300_refused_plant_finite(ros_context, executor):
    plant = started_plant(ros_context, executor, sets=NARROW)
    k = plant.k
    plant._on_torque(G.encode_torque(G.TORQUE_LAYOUT.encoder(), k, DT, [1.0, 1.0]))
    plant._on_disturbance(G.encode_disturbance(G.DISTURBANCE_LAYOUTS['torque'].encoder(), k,
                                               DT, [1e300, 0.0]))
    assert plant.k == k and plant.counters.get(f'rejected {G.DISTURBANCE} out_of_range') == 1
    assert np.isfinite(plant.plant.q).all()


@pytest.mark.parametrize('labels', [('', ''), ('a', 'bc'), ('quantity: step,t,u', 'joint: x'),
                                    ('abcd', 'abcdefgh')])
def test_cdr_fast_path_equals_deserialize(labels):
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import MultiArrayDimension

    from ulel_session.wire import parse_cdr_float64_multi_array as parse_float64_multi_array
    rng = np.random.default_rng(3)
    for n in (0, 1, 6, 33):
        m = Float64MultiArray()
        m.layout.dim = [MultiArrayDimension(label=lab, size=i + 2, stride=7 * i + 1)
                        for i, lab in enumerate(labels)]
        m.layout.data_offset = 5
        m.data = rng.normal(size=n).tolist()
        b = serialize_message(m)
        v, ref = parse_float64_multi_array(b), deserialize_message(b, Float64MultiArray)
        assert [(d.label, d.size, d.stride) for d in v.layout.dim] == \
            [(d.label, d.size, d.stride) for d in ref.layout.dim]
        assert v.layout.data_offset == 5
        np.testing.assert_array_equal(v.data, np.asarray(ref.data))
    with pytest.raises(ValueError):
        parse_float64_multi_array(b'\x00\x00\x00\x00' + bytes(20))


def test_incompatible_qos_on_torque_command_is_an_error(ros_context, executor):
    """A best-effort /torque_command writer cannot reach the lockstep (reliable) reader: the
    plant says so as an ERROR in /diagnostics."""
    plant = started_plant(ros_context, executor)
    pub = plant.create_publisher(Float64MultiArray, G.TORQUE_COMMAND, QOS['best_effort'])
    assert spin_until(executor, lambda: plant.counters.get('qos_errors') >= 1)
    assert plant.diagnostic_level() == 2 and 'incompatible' in plant.qos_error
    plant.destroy_publisher(pub)


def test_rogue_disturbance_writer_refused_and_plant_goes_safe(ros_context, executor):
    import rclpy
    plant = started_plant(ros_context, executor)
    ref = rclpy.create_node('refgen', context=ros_context)
    rogue = rclpy.create_node('rogue_d', context=ros_context)
    for n in (ref, rogue):
        executor.add_node(n)
    qos = G.qos_for(G.DISTURBANCE)
    pd, pr = (n.create_publisher(Float64MultiArray, G.DISTURBANCE, qos) for n in (ref, rogue))
    assert spin_until(executor, lambda: pd.get_subscription_count() and pr.get_subscription_count())
    enc = G.DISTURBANCE_LAYOUTS['torque'].encoder()
    pd.publish(G.encode_disturbance(enc, plant.k, DT, [0.0, 0.0]))
    assert spin_until(executor, lambda: plant.counters.get('in ' + G.DISTURBANCE) == 1)
    pr.publish(G.encode_disturbance(enc, plant.k + 1, DT, [50.0, 50.0]))
    assert spin_until(executor, lambda: plant.sup.mode is Mode.FAULTED)
    assert plant.counters.get(f'rejected {G.DISTURBANCE} unknown_writer') == 1
    assert plant.k + 1 not in plant.dist


def test_realtime_plant_on_a_sched_fifo_tick_thread(ros_context, executor):
    """rt.thread: the 250 Hz tick runs on its own thread (SCHED_FIFO where the OS allows it,
    else a warning in /diagnostics); the session runs to its end with every sample."""
    from rclpy.parameter import Parameter

    from ulel_control.controller_node import StSmcController
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator
    session = [Parameter('session.realtime', value=True),
               Parameter('session.duration', value=1.0)]
    plant = PlantSim(context=ros_context, parameter_overrides=session + [
        Parameter('rt.thread', value=True)])
    nodes = [plant, StSmcController(context=ros_context, parameter_overrides=list(session)),
             ReferenceGenerator(context=ros_context, parameter_overrides=list(session))]
    try:
        for n in nodes:
            executor.add_node(n)
        assert spin_until(executor, lambda: plant.finished.done(), timeout=60.0), \
            plant.status_message
        assert plant.exit_code == 0 and plant.k == 250
        assert plant.tick_thread is not None and plant.tick_thread.stats.ticks >= 250
        v = plant.diagnostic_values()
        assert v['rt.ticks'] >= 250 and 'rt.warnings' in v
        # the loop closed through the tick thread: the plant took the controller's commands.
        # How many samples had their command in time is the machine's (a stall of this VM
        # cost 110 of 250 once); the commands sent and the commands taken are the code's
        sent = nodes[1].counters.get('out ' + G.TORQUE_COMMAND)
        got = plant.counters.get('in ' + G.TORQUE_COMMAND)
        assert sent > 0 and got >= 0.9 * sent, (got, sent)
    finally:
        plant.close()
        assert plant._gc is None                          # gc restored for the process
