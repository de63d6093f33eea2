"""Fuzz every input topic of every node, in process, straight into the subscription callbacks.

Hypothesis generates mutated messages (random lengths, NaN/Inf, huge values, wrong labels
and dims, wrong joint names, non-integer or backwards steps and stamps, wrong t rows,
random text) interleaved with valid traffic that keeps each node stepping. Asserted, per
message: no exception escapes the callback; a message that is malformed by construction
is counted as rejected (and not as an input); over the run: every published
/torque_command is finite and within the controller's limit, every torque the plant
applies is finite and within the plant's limit, every gain vector the law applied is
feasible, every published /gains is finite. :data:`COUNTS` holds the messages per topic.

The recorder is not fuzzed (it stores bytes; not a safety path).
"""
from __future__ import annotations

import copy

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from std_msgs.msg import Bool, String

from test_safety import DT, make_node, started_plant

from ulel_session import factory
from ulel_session import graph as G

N_PER_TOPIC = 1000
COUNTS: dict = {}

SETTINGS = settings(max_examples=N_PER_TOPIC + 50, deadline=None, database=None,
                    derandomize=True, phases=(Phase.generate,),   # the nodes have state
                    suppress_health_check=list(HealthCheck))

MUST_REJECT = {'length', 'nonfinite', 'labels', 'dims', 'step', 'time', 'names', 'stamp'}

weird_float = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                        st.sampled_from([float('nan'), float('inf'), -float('inf'), 1e308,
                                         -1e308, 1e300, 5e-324]))
huge = st.one_of(st.floats(-1e308, 1e308), st.sampled_from([1e6, -1e6, 1e300, -1e300]))


@st.composite
def array_msg(draw, layout, k_valid, base_values):
    """(kind, msg): a Float64MultiArray of ``layout`` with one mutation ``kind``."""
    kinds = ['length', 'nonfinite', 'labels', 'dims', 'step', 'huge', 'backwards', 'valid']
    if layout.has_t:
        kinds.append('time')
    kind = draw(st.sampled_from(kinds))
    back = draw(st.integers(0, 10**6)) % max(1, k_valid)
    k = k_valid if kind != 'backwards' else back
    enc = layout.encoder()
    a = enc.head(k, DT if layout.has_t else None)
    a[1 + layout.has_t:] = base_values
    msg = copy.deepcopy(enc.msg())
    data = list(msg.data)
    if kind == 'length':
        n = draw(st.integers(0, 3 * layout.size).filter(lambda n: n != layout.size))
        data = draw(st.lists(huge, min_size=n, max_size=n))
    elif kind == 'nonfinite':
        i = draw(st.integers(0, layout.size - 1))
        data[i] = draw(st.sampled_from([float('nan'), float('inf'), -float('inf')]))
    elif kind == 'labels':
        j = draw(st.integers(0, 1))
        lab = draw(st.text(max_size=40).filter(lambda s: s != layout.labels[j]))
        msg.layout.dim[j].label = lab
    elif kind == 'dims':
        n = draw(st.sampled_from([0, 1, 3, 4]))
        dims = list(msg.layout.dim)
        msg.layout.dim = (dims + copy.deepcopy(dims))[:n] if n <= 4 else dims
    elif kind == 'step':
        s0, s1 = draw(st.sampled_from([
            (k + 0.5, k + 0.5), (-1.0, -1.0), (float(k), float(k + 1)), (2.0**60, 2.0**60),
            (float(k), -float(k) - 1.0)]))
        data[0], data[1] = s0, s1
    elif kind == 'time':
        r = layout.row['t']
        t = draw(huge)
        data[2 * r] = data[2 * r + 1] = t if t != k * DT else t + 1.0
    elif kind == 'huge':
        for i in range(2 + 2 * layout.has_t, layout.size):
            if draw(st.booleans()):
                data[i] = draw(huge)
    msg.data = data
    return kind, msg


@st.composite
def joint_state_msg(draw, k_valid, q=(0.5, 0.5)):
    kinds = ['names', 'length', 'nonfinite', 'stamp', 'huge', 'backwards', 'valid']
    kind = draw(st.sampled_from(kinds))
    back = draw(st.integers(0, 10**6)) % max(1, k_valid)
    k = k_valid if kind != 'backwards' else back
    m = copy.deepcopy(G.JointStateEncoder(DT).msg(k, q, (0.0, 0.0), (0.0, 0.0)))
    if kind == 'names':
        m.name = draw(st.lists(st.text(max_size=10), max_size=4).filter(
            lambda n: n != list(G.JOINTS)))
    elif kind == 'length':
        n = draw(st.sampled_from([0, 1, 3, 5]))
        which = draw(st.sampled_from(['position', 'velocity', 'effort']))
        if which == 'effort' and n == 0:
            n = 1
        setattr(m, which, draw(st.lists(huge, min_size=n, max_size=n)))
    elif kind == 'nonfinite':
        which = draw(st.sampled_from(['position', 'velocity', 'effort']))
        v = list(getattr(m, which))
        v[draw(st.integers(0, 1))] = draw(st.sampled_from([float('nan'), float('inf')]))
        setattr(m, which, v)
    elif kind == 'stamp':
        m.header.stamp.nanosec = (m.header.stamp.nanosec + draw(st.integers(1, 3_999_999))) \
            % 1_000_000_000
        if (m.header.stamp.sec * 10**9 + m.header.stamp.nanosec) % 4_000_000 == 0:
            m.header.stamp.nanosec = (m.header.stamp.nanosec + 1) % 1_000_000_000
    elif kind == 'huge':
        m.position = [draw(huge), draw(huge)]
        m.velocity = [draw(huge), draw(huge)]
    return kind, m


def _rejected(node):
    return node.counters.get('rejected')


def _inputs(node):
    return sum(v for key, v in node.counters.c.items() if key.startswith('in '))


def deliver(node, topic, callback, kind, msg):
    """Call the callback; check the verdict of a must-reject message."""
    r0, i0 = _rejected(node), _inputs(node)
    callback(msg)                           # an exception here fails the test
    COUNTS[(node.get_name(), topic)] = COUNTS.get((node.get_name(), topic), 0) + 1
    if kind in MUST_REJECT:
        assert _rejected(node) == r0 + 1, (topic, kind, msg)
        assert _inputs(node) == i0, (topic, kind)


# ------------------------------------------------------------------------ plant

def fuzz_plant_side(node, valid_sample, applied, lim):
    """The one fuzz suite of the plant side (plant_sim and hardware_bridge alike): every
    input topic, ready/estop traffic, valid samples interleaved; returns the applied
    torques (finite and within ``lim``, asserted)."""
    name = node.get_name()
    for topic, layout, cb in ((G.TORQUE_COMMAND, G.TORQUE_LAYOUT, node._on_torque),
                              (G.DISTURBANCE, G.DISTURBANCE_LAYOUTS['acceleration'],
                               node._on_disturbance),
                              (G.REFERENCE, G.REFERENCE_LAYOUT, node._on_reference)):
        @SETTINGS
        @given(st.data())
        def run(data):
            base = {G.TORQUE_COMMAND: [1.0, 1.0], G.DISTURBANCE: [0.1, 0.1],
                    G.REFERENCE: [[0.5, 0.5], [0.0, 0.0], [0.0, 0.0]]}[topic]
            kind, msg = data.draw(array_msg(layout, node.k, np.array(base).reshape(-1, 2)))
            deliver(node, topic, cb, kind, msg)
            if data.draw(st.integers(0, 2)) == 0:
                valid_sample()
        run()

    @SETTINGS
    @given(st.text(max_size=60), st.booleans())
    def run_ready(text, estop):
        node._on_ready_msg(String(data=text))
        COUNTS[(name, G.SESSION_READY)] = COUNTS.get((name, G.SESSION_READY), 0) + 1
        node._on_estop(Bool(data=estop))
        COUNTS[(name, G.ESTOP)] = COUNTS.get((name, G.ESTOP), 0) + 1
        if not estop and node.estopped:
            node._on_rearm(None, type('R', (), {})())
        valid_sample()
    run_ready()
    a = np.array(applied())
    assert len(a) > 500
    assert np.isfinite(a).all() and np.all(np.abs(a) <= lim + 1e-9)
    return a


def fuzz_plant(ctx, executor, n=N_PER_TOPIC):
    plant = started_plant(ctx, executor, q0=(0.6, 0.9))
    lim = plant.torque_limit
    applied = []
    step = plant.plant.step

    def rec(u, d, kind):
        out = step(u, d, kind)
        applied.append(out.copy())
        return out
    plant.plant.step = rec
    u_enc, d_enc = G.TORQUE_LAYOUT.encoder(), G.DISTURBANCE_LAYOUTS['acceleration'].encoder()
    rng = np.random.default_rng(1)

    def valid_sample():
        k = plant.k
        plant._on_torque(G.encode_torque(u_enc, k, DT, rng.uniform(-1.5, 1.5, 2) * lim))
        plant._on_disturbance(G.encode_disturbance(d_enc, k, DT, rng.normal(0, 1, 2)))

    a = fuzz_plant_side(plant, valid_sample, lambda: applied, lim)
    assert np.isfinite(plant.plant.q).all() and np.isfinite(plant.plant.qd).all()
    return plant, a


def started_bridge(ctx, executor):
    """hardware_bridge on virtual drives started by hand (no peers), ticked by the test."""
    from rclpy.clock import ClockType
    from rclpy.parameter import Parameter

    from ulel_sim.hardware_node import HardwareBridge
    over = {'session.realtime': True, 'session.duration': 1e4, 'virtual_drives': True,
            'bridge.response_timeout': 0.05, 'bridge.heartbeat_timeout': 5.0,
            'bridge.drive_consumer_timeout_ms': 0, 'bridge.overrun_periods': 1000.0,
            'plant.q0': [0.6, 0.9], 'autostart': True}
    hw = HardwareBridge(context=ctx, parameter_overrides=[Parameter(k, value=v)
                                                         for k, v in over.items()])
    executor.add_node(hw)
    hw.ready = True
    for name in hw.participants:
        hw._on_ready_msg(String(data=name))
    assert hw.started and hw.bridge is not None and hw.bridge.started, hw.status_message
    # the tick's timer has a steady clock of its own (one timers manager for it alone)
    assert hw.tick_timer.clock.clock_type == ClockType.STEADY_TIME
    assert hw.tick_timer.clock is not hw.get_clock()
    hw.tick_timer.cancel()                  # the test ticks
    return hw


def fuzz_bridge(ctx, executor):
    hw = started_bridge(ctx, executor)
    lim = hw.torque_limit
    u_enc, d_enc = G.TORQUE_LAYOUT.encoder(), G.DISTURBANCE_LAYOUTS['acceleration'].encoder()
    rng = np.random.default_rng(2)

    def valid_sample():
        k = hw.k
        hw._on_torque(G.encode_torque(u_enc, k, DT, rng.uniform(-1.5, 1.5, 2) * lim))
        hw._on_disturbance(G.encode_disturbance(d_enc, k + 1, DT, rng.normal(0, 1, 2)))
        hw._tick()

    try:
        a = fuzz_plant_side(hw, valid_sample, lambda: [r.applied for r in hw.drives.records],
                            lim)
        assert np.isfinite(hw.last.q).all() and np.isfinite(hw.last.qd).all()
        assert hw.drives.sync_count > 500 and getattr(hw.drives, 'non_finite', 0) == 0
        return hw, a
    finally:
        hw.close()


# ------------------------------------------------------------------------ controller

def fuzz_controller(ctx, executor, n=N_PER_TOPIC):
    ctl = make_node(G.CONTROLLER, ctx, executor, 'adaptive')
    bounds = factory.gain_bounds(ctl.cfg)
    lim = np.asarray(ctl.cfg['controller']['torque_limit'])
    torques, gains = [], []
    pu, pc = ctl.u_pub.publish, ctl.cs_pub.publish
    ctl.u_pub.publish = lambda m: (torques.append(np.array(G.decode_torque(m, DT)[1])), pu(m))
    ctl.cs_pub.publish = lambda m: (gains.append(np.array(G.decode_controller_state(
        m, DT).gains)), pc(m))
    js, r_enc, g_enc = G.JointStateEncoder(DT), G.REFERENCE_LAYOUT.encoder(), \
        G.GAINS_LAYOUT.encoder()
    rng = np.random.default_rng(2)
    ref = np.array([[0.52, 0.6], [0.1, 0.2], [0.0, -0.1]])

    def valid_step():
        k = ctl.next_k
        if ctl.state is not None and ctl.state[0] >= k:
            k = ctl.state[0]
        q = rng.uniform(-0.3, 2.2, 2)           # also inside/beyond the soft zones
        ctl._on_reference(G.encode_reference(r_enc, k, DT, ref))
        if k > 0 and k not in ctl.gains_in:     # a fuzzed /gains(k) already in is used
            ctl._on_gains(G.encode_gains(g_enc, k, ctl.ctrl.gains))
        ctl._on_joint_states(js.msg(k, q, rng.normal(0, 1, 2), (0.0, 0.0)))

    for topic, cb in ((G.JOINT_STATES, ctl._on_joint_states), (G.REFERENCE, ctl._on_reference),
                      (G.GAINS, ctl._on_gains)):
        @SETTINGS
        @given(st.data())
        def run(data):
            k = ctl.next_k
            if topic == G.JOINT_STATES:
                kind, msg = data.draw(joint_state_msg(k))
            elif topic == G.REFERENCE:
                kind, msg = data.draw(array_msg(G.REFERENCE_LAYOUT, k, ref))
            else:
                kind, msg = data.draw(array_msg(G.GAINS_LAYOUT, k,
                                                np.asarray(ctl.ctrl.gains).reshape(2, 2)))
            deliver(ctl, topic, cb, kind, msg)
            if data.draw(st.integers(0, 2)) == 0:
                valid_step()
        run()

    @SETTINGS
    @given(st.booleans(), st.integers(0, 3))
    def run_estop(b, steps):                 # /estop is a Bool: toggles between valid steps
        ctl._on_estop(Bool(data=b))
        COUNTS[(G.CONTROLLER, G.ESTOP)] = COUNTS.get((G.CONTROLLER, G.ESTOP), 0) + 1
        for _ in range(steps):
            valid_step()
    run_estop()
    u = np.array(torques)
    assert len(u) > 500
    assert np.isfinite(u).all() and np.all(np.abs(u) <= lim)
    assert all(bounds.violation(g) is None for g in gains)
    return ctl, u


# ------------------------------------------------------------------------ the two others

def fuzz_reference_generator(ctx, executor, n=N_PER_TOPIC):
    rg = make_node(G.REFERENCE_GENERATOR, ctx, executor, sets={'session.duration': 2.0})

    @SETTINGS
    @given(st.data())
    def run(data):
        kind, msg = data.draw(joint_state_msg(data.draw(st.integers(0, 600))))
        deliver(rg, G.JOINT_STATES, rg._on_joint_states, kind, msg)
    run()
    assert rg.next_step <= rg.n_steps
    return rg


def fuzz_pso(ctx, executor, n=N_PER_TOPIC):
    pso = make_node(G.PSO_SERVER, ctx, executor, 'adaptive')
    ctrl = __import__('ulel_session.batch', fromlist=['x']).make_controller(pso.cfg)
    q, qd = np.array([0.5, 0.6]), np.array([0.05, -0.1])
    ref = np.array([[0.52, 0.6], [0.1, 0.2], [0.0, -0.1]])
    out = ctrl.step(q, qd, ref)
    enc = G.CONTROLLER_STATE_LAYOUT.encoder()
    base = np.array(G.decode_controller_state(G.encode_controller_state(
        enc, 0, DT, q, qd, ref, out), DT).a[2:])
    published, refused = [], []
    bounds = factory.gain_bounds(pso.cfg)
    pg = pso.gains_pub.publish

    def check(m):
        # what the controller does with it: decode (finite, layout), then the feasible set
        try:
            theta = np.array(G.decode_gains(m)[1])
        except G.MessageError as exc:
            refused.append(exc.reason)
        else:
            (published if bounds.violation(theta) is None else refused).append(theta)
        pg(m)
    pso.gains_pub.publish = check

    @SETTINGS
    @given(st.data())
    def run(data):
        kind, msg = data.draw(array_msg(G.CONTROLLER_STATE_LAYOUT, pso.next_k, base))
        deliver(pso, G.CONTROLLER_STATE, pso._on_state, kind, msg)
    run()
    g = np.array(published)
    # implausible (finite, huge) states are refused by the server itself, and it never
    # publishes gains the controller would have to refuse
    # (valid states still get through: about one draw in eight is valid)
    assert len(g) > 20 and np.isfinite(g).all()
    assert not refused, refused[:3]
    assert pso.counters.get(f'rejected {G.CONTROLLER_STATE} out_of_range') > 0
    pso.fuzz_refused_gains = len(refused)
    return pso, g


# ------------------------------------------------------------------------ tests

def _check_counts(node_name):
    # /estop is a Bool (two values): toggled, not counted against the 1,000
    got = {t: c for (n, t), c in COUNTS.items() if n == node_name and t != G.ESTOP}
    assert got and all(c >= N_PER_TOPIC for c in got.values()), got


def test_fuzz_plant(ros_context, executor):
    plant, _ = fuzz_plant(ros_context, executor)
    _check_counts(G.PLANT)
    assert plant.counters.get('torque_clipped') > 0


def test_fuzz_hardware_bridge(ros_context, executor):
    """The plant side's fuzz suite against hardware_bridge on virtual drives: the same
    checks as plant_sim (1e300 and 1e5 disturbances included: refused as out_of_range)."""
    hw, _ = fuzz_bridge(ros_context, executor)
    _check_counts('hardware_bridge')
    assert hw.counters.get(f'rejected {G.DISTURBANCE} out_of_range') > 0
    assert hw.counters.get(f'rejected {G.REFERENCE} out_of_range') > 0


def test_fuzz_controller(ros_context, executor):
    ctl, _ = fuzz_controller(ros_context, executor)
    _check_counts(G.CONTROLLER)
    assert ctl.counters.get(f'rejected {G.JOINT_STATES} out_of_range') > 0
    assert ctl.counters.get(f'rejected {G.GAINS} infeasible') > 0


def test_fuzz_reference_generator(ros_context, executor):
    fuzz_reference_generator(ros_context, executor)
    _check_counts(G.REFERENCE_GENERATOR)


def test_fuzz_pso_gain_server(ros_context, executor):
    fuzz_pso(ros_context, executor)
    _check_counts(G.PSO_SERVER)
