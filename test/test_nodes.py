"""Each node alone: parameters, what it publishes for what it is fed, refused input."""
from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import Peer, profile_cli, spin_until

from ulel_session import batch
from ulel_session import config as C
from ulel_session import factory
from ulel_session import graph as G

DT = 0.004


def _nodes():
    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator
    return {G.PLANT: PlantSim, G.REFERENCE_GENERATOR: ReferenceGenerator,
            G.CONTROLLER: StSmcController, G.PSO_SERVER: PsoGainServer}


def make(name, ctx, executor, controller='classic', sets=None, extra_files=(), **kw):
    files, cli = profile_cli('paper', 'none', controller, sets, extra_files)
    node = _nodes()[name](context=ctx, cli_args=cli, **kw)
    executor.add_node(node)
    return node


# ------------------------------------------------------------------------ wire format

def test_layout_labels_and_round_trip():
    enc = G.CONTROLLER_STATE_LAYOUT.encoder()
    ctrl = batch.make_controller(factory.load_config([C.config_dir() / 'ulel.yaml']))
    q, qd = np.array([0.3, 0.4]), np.array([0.01, -0.02])
    ref = np.array([[0.35, 0.5], [0.1, 0.0], [0.0, -0.1]])
    out = ctrl.step(q, qd, ref)
    msg = G.encode_controller_state(enc, 7, DT, q, qd, ref, out)
    d0, d1 = msg.layout.dim
    assert d0.label.startswith('quantity: step,t,q,q_dot,q_d,q_d_dot,q_d_ddot,e,e_dot,S,')
    assert (d0.size, d0.stride, d1.label, d1.size, d1.stride) == (16, 32, 'joint: shoulder,elbow',
                                                                  2, 2)
    st = G.decode_controller_state(msg, DT)
    assert st.k == 7
    np.testing.assert_array_equal(st.u, out.u)
    np.testing.assert_array_equal(st.gains, out.gains)
    np.testing.assert_array_equal(st.ref, ref)
    np.testing.assert_array_equal(st.z_prev, out.z_prev)
    assert st.a[1, 0] == 7 * DT
    lab = G.DISTURBANCE_LAYOUTS['torque'].labels[0]
    assert lab == 'quantity: step,t,d[N m]'
    assert G.DISTURBANCE_LAYOUTS['acceleration'].labels[0] == 'quantity: step,t,d[rad/s^2]'


@pytest.mark.parametrize('mutate, reason', [
    (lambda m: m.layout.dim.pop(), 'layout'),
    (lambda m: setattr(m.layout.dim[0], 'label', 'quantity: step,t,x'), 'layout'),
    (lambda m: setattr(m, 'data', list(m.data)[:-2]), 'length'),
    (lambda m: setattr(m, 'data', [float('nan')] + list(m.data)[1:]), 'non_finite'),
    (lambda m: setattr(m, 'data', [1.5, 1.5] + list(m.data)[2:]), 'step'),
    (lambda m: setattr(m, 'data', [2.0, 3.0] + list(m.data)[2:]), 'step'),
    (lambda m: setattr(m, 'data', list(m.data)[:2] + [0.5, 0.5] + list(m.data)[4:]), 'time'),
])
def test_decoders_refuse_with_reason(mutate, reason):
    enc = G.TORQUE_LAYOUT.encoder()
    msg = copy.deepcopy(G.encode_torque(enc, 3, DT, [1.0, 2.0]))
    mutate(msg)
    with pytest.raises(G.MessageError) as ei:
        G.decode_torque(msg, DT)
    assert ei.value.reason == reason


def test_joint_state_stamp_is_step_times_dt():
    enc = G.JointStateEncoder(DT)
    m = enc.msg(25001, (0.1, 0.2), (0.0, 0.0), (0.0, 0.0))
    assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == 25001 * 4_000_000
    assert G.decode_joint_state(m, G.dt_ns(DT))[0] == 25001
    m.header.stamp.nanosec += 1
    with pytest.raises(G.MessageError, match='stamp'):
        G.decode_joint_state(m, G.dt_ns(DT))
    m = enc.msg(1, (0.1, 0.2), (0.0, 0.0), (0.0, 0.0))
    m.name = ['elbow', 'shoulder']
    with pytest.raises(G.MessageError, match='names'):
        G.decode_joint_state(m, G.dt_ns(DT))


# ------------------------------------------------------------------------ parameters

EXTRA = """
/**:
  ros__parameters:
    session:
      duration: 3          # an integer where the schema has a float
    subject:
      mass_kg: 80
    controller:
      lambda: 6
pso_gain_server:
  ros__parameters:
    pso:
      particles: 12
plant_sim:
  ros__parameters:
    plant:
      torque_limit: [30, 15]   # integers in a list of floats
"""


@pytest.mark.parametrize('name', [G.PLANT, G.REFERENCE_GENERATOR, G.CONTROLLER, G.PSO_SERVER])
def test_params_files_give_the_config_of_load_config(name, ros_context, executor, tmp_path):
    extra = tmp_path / 'extra.yaml'
    extra.write_text(EXTRA)
    files, cli = profile_cli('paper', 'subject_1', 'adaptive', extra_files=[extra])
    node = _nodes()[name](context=ros_context, cli_args=cli)
    executor.add_node(node)
    want = factory.load_config(files)
    for sec in C.NODE_SECTIONS[name]:
        assert node.cfg[sec] == want[sec], sec
    assert node.cfg['session']['duration'] == 3.0
    if 'subject' in C.NODE_SECTIONS[name]:
        assert node.cfg['subject']['present'] is True
    if name == G.PLANT:
        assert node.cfg['plant']['q0'] == [] and node.cfg['plant']['torque_limit'] == [30.0, 15.0]
    if name == G.PSO_SERVER:
        assert node.cfg['pso']['particles'] == 12


def test_later_params_file_overrides_earlier(ros_context, executor, tmp_path):
    a, b, c = tmp_path / 'a.yaml', tmp_path / 'b.yaml', tmp_path / 'c.yaml'
    # the same keys as config/ulel.yaml uses: pso under the node, controller under /**
    a.write_text('pso_gain_server:\n  ros__parameters:\n    pso:\n      particles: 12\n'
                 '      iterations: 7\n')
    b.write_text('pso_gain_server:\n  ros__parameters:\n    pso:\n      particles: 14\n')
    c.write_text('/**:\n  ros__parameters:\n    controller:\n      lambda: 6.5\n')
    files, cli = profile_cli('paper', 'none', 'adaptive', extra_files=[a, b, c])
    node = _nodes()[G.PSO_SERVER](context=ros_context, cli_args=cli)
    executor.add_node(node)
    want = factory.load_config(files)
    for sec in C.NODE_SECTIONS[G.PSO_SERVER]:
        assert node.cfg[sec] == want[sec], sec
    assert node.cfg['pso']['particles'] == 14 and node.cfg['pso']['iterations'] == 7
    assert node.cfg['controller']['lambda'] == 6.5
    d = node.describe_parameter('pso.particles')
    assert d.integer_range and d.description
    d = node.describe_parameter('controller.lambda')
    assert d.floating_point_range and d.floating_point_range[0].step == 0.0
    assert node.describe_parameter('controller.mode').read_only


def test_node_key_beats_wildcard_in_a_later_file(ros_context, executor, tmp_path):
    a = tmp_path / 'a.yaml'
    a.write_text('/**:\n  ros__parameters:\n    pso:\n      particles: 14\n')
    files, cli = profile_cli('paper', 'none', 'adaptive', extra_files=[a])
    node = _nodes()[G.PSO_SERVER](context=ros_context, cli_args=cli)
    executor.add_node(node)
    # config/ulel.yaml sets pso.particles under pso_gain_server: that key wins for the node
    assert node.cfg['pso']['particles'] == 10
    assert factory.load_config(files)['pso']['particles'] == 10


def test_bad_value_is_refused_with_its_reason(ros_context, executor):
    from rclpy.parameter import Parameter
    node = make(G.PSO_SERVER, ros_context, executor, 'adaptive')
    res = node.set_parameters([Parameter('pso.particles', value=0)])[0]
    assert not res.successful and 'pso.particles' in res.reason
    res = node.set_parameters([Parameter('pso.w_min', value=2.0)])[0]   # w_min > w_max
    assert not res.successful and 'pso.w_min' in res.reason, res.reason
    res = node.set_parameters([Parameter('gains.k1_max', value=[1.0, 1.0])])[0]
    assert not res.successful and 'gains.k1_max' in res.reason, res.reason
    res = node.set_parameters([Parameter('gains.delta', value=[1.0])])[0]
    assert not res.successful and 'gains.delta' in res.reason, res.reason
    res = node.set_parameters([Parameter('controller.mode', value='classic')])[0]
    assert not res.successful and 'controller.mode' in res.reason
    assert node.cfg['pso']['particles'] == 10
    res = node.set_parameters([Parameter('controller.lambda', value=6.5)])[0]
    assert res.successful
    assert node.cfg['controller']['lambda'] == 6.5 and node.pso.lam == 6.5
    res = node.set_parameters([Parameter('controller.lambda', value=7)])[0]   # int for float
    assert res.successful and node.cfg['controller']['lambda'] == 7.0


def test_bad_value_in_a_params_file_names_the_parameter(ros_context, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    controller:\n      mode: fancy\n')
    _, cli = profile_cli('paper', 'none', 'classic', extra_files=[bad])
    with pytest.raises(Exception, match='controller.mode'):
        _nodes()[G.CONTROLLER](context=ros_context, cli_args=cli)


# ------------------------------------------------------------------------ reference generator

def test_reference_generator_publishes_batch_values_ahead(ros_context, executor):
    rg = make(G.REFERENCE_GENERATOR, ros_context, executor, sets={'reference_lead': 6,
                                                                 'session.duration': 1.0})
    peer = Peer(ros_context)
    executor.add_node(peer.node)
    refs = peer.listen(G.REFERENCE, as_nodes=(G.CONTROLLER, G.PLANT))
    dists = peer.listen(G.DISTURBANCE, as_nodes=(G.PLANT,))
    js = peer.publisher(G.JOINT_STATES)
    assert spin_until(executor, lambda: rg.ready and len(refs) == 7 and len(dists) == 7)
    sc = factory.scenario(rg.cfg)
    for j, m in enumerate(refs):
        k, ref = G.decode_reference(m, DT)
        assert k == j
        np.testing.assert_array_equal(ref, batch.reference_at(sc, k, DT))
        k, d, kind = G.decode_disturbance(dists[j], DT)
        assert k == j and kind == 'acceleration'
        np.testing.assert_array_equal(d, batch.disturbance_at(sc, k, DT))
    enc = G.JointStateEncoder(DT)
    assert spin_until(executor, lambda: peer.matched(G.JOINT_STATES))
    js.publish(enc.msg(3, (0.1, 0.1), (0.0, 0.0), (0.0, 0.0)))
    bad = enc.msg(4, (float('nan'), 0.1), (0.0, 0.0), (0.0, 0.0))
    js.publish(bad)
    assert spin_until(executor, lambda: rg.counters.get('rejected') == 1)
    assert rg.counters.get(f'rejected {G.JOINT_STATES} non_finite') == 1
    # state 3: through 3 + 6, one message per step (the bad state 4 published nothing)
    assert spin_until(executor, lambda: len(refs) == 10 and len(dists) == 10)
    assert [G.decode_reference(m, DT)[0] for m in refs] == list(range(10))
    js.publish(enc.msg(4, (0.1, 0.1), (0.0, 0.0), (0.0, 0.0)))
    assert spin_until(executor, lambda: len(refs) == 11)   # one more step: through 4 + 6
    assert G.decode_reference(refs[-1], DT)[0] == 10
    assert not spin_until(executor, lambda: len(refs) > 11, timeout=0.3)


# ------------------------------------------------------------------------ controller

def _controller_peer(ctx, executor, adaptive=False):
    peer = Peer(ctx)
    executor.add_node(peer.node)
    out = {'u': peer.listen(G.TORQUE_COMMAND, as_nodes=(G.PLANT,)),
           'cs': peer.listen(G.CONTROLLER_STATE, as_nodes=(G.PSO_SERVER,))}
    peer.publisher(G.JOINT_STATES)
    peer.publisher(G.REFERENCE)
    if adaptive:
        peer.publisher(G.GAINS)
    return peer, out


def test_controller_classic_answers_each_state_with_its_reference(ros_context, executor):
    ctl = make(G.CONTROLLER, ros_context, executor, 'classic')
    peer, out = _controller_peer(ros_context, executor)
    assert spin_until(executor, lambda: ctl.ready and peer.matched(G.JOINT_STATES)
                      and peer.matched(G.REFERENCE))
    twin = batch.make_controller(ctl.cfg)
    js, ref_enc = G.JointStateEncoder(DT), G.REFERENCE_LAYOUT.encoder()
    states = [((0.5, 0.6), (0.0, 0.1)), ((0.51, 0.59), (0.2, -0.1)), ((0.52, 0.6), (0.1, 0.0))]
    refs = [np.array([[0.52, 0.6], [0.1, 0.2], [0.0, -0.1]]) + 0.01 * i for i in range(3)]
    for k, ((q, qd), ref) in enumerate(zip(states, refs)):
        # alternate which input comes first: the controller buffers either
        if k % 2:
            peer.pubs[G.REFERENCE].publish(G.encode_reference(ref_enc, k, DT, ref))
            peer.pubs[G.JOINT_STATES].publish(js.msg(k, q, qd, (0.0, 0.0)))
        else:
            peer.pubs[G.JOINT_STATES].publish(js.msg(k, q, qd, (0.0, 0.0)))
            peer.pubs[G.REFERENCE].publish(G.encode_reference(ref_enc, k, DT, ref))
        assert spin_until(executor, lambda: len(out['u']) == k + 1 and len(out['cs']) == k + 1)
        want = twin.step(np.array(q), np.array(qd), ref)
        kk, u = G.decode_torque(out['u'][k], DT)
        assert kk == k
        np.testing.assert_array_equal(u, want.u)
        st = G.decode_controller_state(out['cs'][k], DT)
        np.testing.assert_array_equal(st.s, want.s)
        np.testing.assert_array_equal(st.z, want.z)
        np.testing.assert_array_equal(st.gains, [6.0, 4.0, 6.0, 4.0])
    # malformed input: counted by reason, nothing published, the node keeps going
    bad = js.msg(3, (0.5, 0.6), (0.0, 0.0), (0.0, 0.0))
    bad.name = ['shoulder']
    peer.pubs[G.JOINT_STATES].publish(bad)
    bad_ref = G.encode_reference(ref_enc, 3, DT, refs[0])
    bad_ref.layout.dim[0].label = 'quantity: step,t,q_d,q_d_dot'
    peer.pubs[G.REFERENCE].publish(bad_ref)
    assert spin_until(executor, lambda: ctl.counters.get('rejected') == 2)
    assert ctl.counters.get(f'rejected {G.JOINT_STATES} names') == 1
    assert ctl.counters.get(f'rejected {G.REFERENCE} layout') == 1
    assert len(out['u']) == 3


def test_controller_adaptive_waits_for_gains_and_refuses_bad_ones(ros_context, executor):
    ctl = make(G.CONTROLLER, ros_context, executor, 'adaptive_paper')
    peer, out = _controller_peer(ros_context, executor, adaptive=True)
    assert spin_until(executor, lambda: ctl.ready and all(
        peer.matched(t) for t in (G.JOINT_STATES, G.REFERENCE, G.GAINS)))
    js, ref_enc, g_enc = (G.JointStateEncoder(DT), G.REFERENCE_LAYOUT.encoder(),
                          G.GAINS_LAYOUT.encoder())
    ref = np.array([[0.52, 0.6], [0.1, 0.2], [0.0, -0.1]])
    g0 = factory.initial_gains(ctl.cfg)

    def feed(k):
        peer.pubs[G.JOINT_STATES].publish(js.msg(k, (0.5, 0.6), (0.0, 0.0), (0.0, 0.0)))
        peer.pubs[G.REFERENCE].publish(G.encode_reference(ref_enc, k, DT, ref))

    def gains_of(i):
        return G.decode_controller_state(out['cs'][i], DT).gains

    feed(0)
    assert spin_until(executor, lambda: len(out['u']) == 1 == len(out['cs']))
    np.testing.assert_array_equal(gains_of(0), g0)
    feed(1)
    assert spin_until(executor, lambda: ctl.counters.get(f'in {G.REFERENCE}') == 2
                      and ctl.counters.get(f'in {G.JOINT_STATES}') == 2)
    assert len(out['u']) == 1 and ctl.state is not None   # step 1 waits for /gains(1)
    bad = g0.copy()
    bad[2] = 0.1                                          # K2_1 below delta (1 + margin)
    peer.pubs[G.GAINS].publish(G.encode_gains(g_enc, 1, bad))
    assert spin_until(executor, lambda: len(out['u']) == 2 == len(out['cs']))
    assert ctl.counters.get(f'rejected {G.GAINS} infeasible') == 1
    assert ctl.counters.get('gains_held') == 1
    np.testing.assert_array_equal(gains_of(1), g0)       # held, not clipped
    feed(2)
    jump = g0 + np.array([0.0, 0.0, 0.0, 0.3])            # beyond the rate limit
    peer.pubs[G.GAINS].publish(G.encode_gains(g_enc, 2, jump))
    assert spin_until(executor, lambda: len(out['u']) == 3 == len(out['cs']))
    assert ctl.counters.get(f'rejected {G.GAINS} rate') == 1
    np.testing.assert_array_equal(gains_of(2), g0)
    feed(3)
    ok = g0 + np.array([0.01, 0.01, 0.01, 0.01])
    peer.pubs[G.GAINS].publish(G.encode_gains(g_enc, 3, ok))
    assert spin_until(executor, lambda: len(out['u']) == 4 == len(out['cs']))
    np.testing.assert_array_equal(gains_of(3), ok)


# ------------------------------------------------------------------------ PSO server

def test_pso_server_answers_each_state_with_the_batch_optimizer(ros_context, executor):
    pso = make(G.PSO_SERVER, ros_context, executor, 'adaptive')
    peer = Peer(ros_context)
    executor.add_node(peer.node)
    gains = peer.listen(G.GAINS, as_nodes=(G.CONTROLLER,))
    status = peer.listen(G.PSO_STATUS)
    pub = peer.publisher(G.CONTROLLER_STATE)
    assert spin_until(executor, lambda: pso.ready and peer.matched(G.CONTROLLER_STATE))
    ctrl = batch.make_controller(pso.cfg)
    twin = batch.make_pso(pso.cfg)
    enc = G.CONTROLLER_STATE_LAYOUT.encoder()
    q, qd = np.array([0.5, 0.6]), np.array([0.05, -0.1])
    ref = np.array([[0.52, 0.6], [0.1, 0.2], [0.0, -0.1]])
    for k in range(3):
        out = ctrl.step(q, qd, ref)
        pub.publish(G.encode_controller_state(enc, k, DT, q, qd, ref, out))
        assert spin_until(executor, lambda: len(gains) == k + 1 and len(status) == k + 1)
        want = twin.update(out.gains, q, qd, ref, out.z_prev, out.u)
        kk, theta = G.decode_gains(gains[k])
        assert kk == k + 1
        np.testing.assert_array_equal(theta, want.gains)
        ks, st = G.decode_pso_status(status[k])
        assert ks == k and st['J'] == want.cost
        np.testing.assert_array_equal(st['increment'], want.increment)
        assert st['evaluations'] == want.evaluations and st['compute_time_s'] > 0
        ctrl.set_gains(want.gains)
    bad = G.encode_controller_state(enc, 3, DT, q, qd, ref, ctrl.step(q, qd, ref))
    bad.data = [float('inf')] * len(bad.data)
    pub.publish(bad)
    assert spin_until(executor, lambda: pso.counters.get('rejected') == 1)
    assert pso.counters.get(f'rejected {G.CONTROLLER_STATE} non_finite') == 1
    assert len(gains) == 3


# ------------------------------------------------------------------------ plant

def _plant_peer(ctx, executor):
    peer = Peer(ctx)
    executor.add_node(peer.node)
    js = peer.listen(G.JOINT_STATES, as_nodes=(G.CONTROLLER, G.REFERENCE_GENERATOR))
    done = peer.listen(G.SESSION_DONE)
    for t in (G.TORQUE_COMMAND, G.DISTURBANCE, G.REFERENCE, G.SESSION_READY, G.ESTOP):
        peer.publisher(t)
    return peer, js, done


def _start_plant(ros_context, executor, sets=None):
    plant = make(G.PLANT, ros_context, executor, sets=sets)
    peer, js, done = _plant_peer(ros_context, executor)
    for name in (G.REFERENCE_GENERATOR, G.CONTROLLER):
        peer.pubs[G.SESSION_READY].publish(G.ready_msg(name))
    assert spin_until(executor, lambda: plant.ready and peer.matched(G.REFERENCE)
                      and peer.matched(G.TORQUE_COMMAND) and peer.matched(G.DISTURBANCE))
    assert not plant.started                       # no initial state yet: waits for ref(0)
    ref0 = np.array([[0.4, 0.7], [0.0, 0.0], [0.0, 0.0]])
    peer.pubs[G.REFERENCE].publish(G.encode_reference(G.REFERENCE_LAYOUT.encoder(), 0, DT,
                                                      ref0))
    assert spin_until(executor, lambda: len(js) == 1)
    cfg = copy.deepcopy(plant.cfg)
    cfg['plant']['q0'] = [0.4, 0.7]
    return plant, peer, js, done, batch.make_plant(cfg)


def test_plant_steps_only_on_command_and_disturbance(ros_context, executor):
    plant, peer, js, done, twin = _start_plant(ros_context, executor,
                                               {'session.duration': 0.012})
    u_enc, d_enc = G.TORQUE_LAYOUT.encoder(), G.DISTURBANCE_LAYOUTS['acceleration'].encoder()
    k, q, qd, eff = G.decode_joint_state(js[0], plant.period_ns)
    assert k == 0 and list(q) == [0.4, 0.7] and list(eff) == [0.0, 0.0]
    cmds = [np.array([1.0, -0.5]), np.array([100.0, 0.0]), np.array([-2.0, 3.0])]
    dists = [np.array([0.1, 0.2]), np.array([0.0, -0.3]), np.array([0.5, 0.0])]
    for k in range(3):
        if k == 1:     # disturbance first, then a malformed command, then the command
            peer.pubs[G.DISTURBANCE].publish(G.encode_disturbance(d_enc, k, DT, dists[k]))
            bad = G.encode_torque(u_enc, k, DT, [float('nan'), 0.0])
            peer.pubs[G.TORQUE_COMMAND].publish(bad)
            assert spin_until(executor, lambda: plant.counters.get('rejected') == 1)
            assert plant.k == 1                        # not stepped on a refused command
            peer.pubs[G.TORQUE_COMMAND].publish(G.encode_torque(u_enc, k, DT, cmds[k]))
        else:
            peer.pubs[G.TORQUE_COMMAND].publish(G.encode_torque(u_enc, k, DT, cmds[k]))
            peer.pubs[G.DISTURBANCE].publish(G.encode_disturbance(d_enc, k, DT, dists[k]))
        applied = twin.step(cmds[k], dists[k], 'acceleration')
        if k == 1:
            assert applied[0] == 40.0                  # the over-limit command was clipped
        if k < 2:
            assert spin_until(executor, lambda: len(js) == k + 2)
            kk, q, qd, eff = G.decode_joint_state(js[k + 1], plant.period_ns)
            assert kk == k + 1
            assert list(q) == twin.q.tolist() and list(qd) == twin.qd.tolist()
            assert list(eff) == applied.tolist()
    assert plant.counters.get('torque_clipped') == 1
    assert plant.counters.get(f'rejected {G.TORQUE_COMMAND} non_finite') == 1
    assert spin_until(executor, lambda: len(done) == 1 and plant.finished.done())
    assert done[0].data == 3 and plant.exit_code == 0 and len(js) == 3


def test_plant_estop_gives_zero_torque_until_rearmed(ros_context, executor):
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger
    plant, peer, js, done, twin = _start_plant(ros_context, executor)
    u_enc, d_enc = G.TORQUE_LAYOUT.encoder(), G.DISTURBANCE_LAYOUTS['acceleration'].encoder()
    peer.pubs[G.ESTOP].publish(Bool(data=True))
    assert spin_until(executor, lambda: plant.estopped)
    peer.pubs[G.TORQUE_COMMAND].publish(G.encode_torque(u_enc, 0, DT, [5.0, 5.0]))
    peer.pubs[G.DISTURBANCE].publish(G.encode_disturbance(d_enc, 0, DT, [0.0, 0.0]))
    assert spin_until(executor, lambda: len(js) == 2)
    assert list(G.decode_joint_state(js[1], plant.period_ns)[3]) == [0.0, 0.0]
    cli = peer.node.create_client(Trigger, '/plant_sim/rearm')
    assert spin_until(executor, cli.service_is_ready)
    fut = cli.call_async(Trigger.Request())
    assert spin_until(executor, fut.done)
    assert not fut.result().success and 'estop' in fut.result().message
    peer.pubs[G.ESTOP].publish(Bool(data=False))
    assert spin_until(executor, lambda: not plant.estop.book.asserted)
    fut = cli.call_async(Trigger.Request())
    assert spin_until(executor, fut.done)
    assert fut.result().success and not plant.estopped
    peer.pubs[G.TORQUE_COMMAND].publish(G.encode_torque(u_enc, 1, DT, [5.0, 5.0]))
    peer.pubs[G.DISTURBANCE].publish(G.encode_disturbance(d_enc, 1, DT, [0.0, 0.0]))
    assert spin_until(executor, lambda: len(js) == 3)
    assert list(G.decode_joint_state(js[2], plant.period_ns)[3]) == [5.0, 5.0]


def test_plant_waits_for_every_participant(ros_context, executor):
    plant = make(G.PLANT, ros_context, executor, sets={'start_timeout': 0.5})
    peer, js, done = _plant_peer(ros_context, executor)
    peer.pubs[G.SESSION_READY].publish(G.ready_msg(G.CONTROLLER, (G.PSO_SERVER,)))
    assert spin_until(executor, plant.finished.done, timeout=20.0)
    assert plant.exit_code == 2 and not plant.started and not js
    assert 'reference_generator' in plant.status_message
    assert 'pso_gain_server' in plant.status_message     # needed by the controller


def test_diagnostics_carry_the_counters(ros_context, executor):
    ctl = make(G.CONTROLLER, ros_context, executor, 'classic',
               sets={'diagnostics_period': 0.05})
    peer = Peer(ros_context)
    executor.add_node(peer.node)
    diags = peer.listen(G.DIAGNOSTICS)
    assert spin_until(executor, lambda: any(G.CONTROLLER in G.diagnostics_values(m)
                                            for m in diags))
    vals = G.diagnostics_values(diags[-1])[G.CONTROLLER]
    for key in ('rejected', 'deadline_misses', 'watchdog_trips', 'gains_held', 'mode',
                'unmatched'):
        assert key in vals, key
    assert ctl.get_name() == G.CONTROLLER
