"""The whole graph in one process under lockstep equals ``ulel-batch``, float for float.

All four nodes and a collector (standing in for the recorder, under its name: the nodes are
started with
``expect_recorder: true``, so their writers wait for its subscriptions) share one Context
and one SingleThreadedExecutor; the series the collector receives are compared with
:func:`ulel_session.batch.run` on the same parameter files with exact equality.
"""
from __future__ import annotations

import numpy as np
import pytest
from conftest import collect_graph_session, profile_cli, spin_until

from ulel_session import batch
from ulel_session import factory
from ulel_session import graph as G

DURATION = 2.0


def run_graph(ctx, executor, controller, scenario='paper', subject='none', seed=3,
              initial_gains='good'):
    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator

    sets = {'session.duration': DURATION, 'session.seed': seed,
            'controller.initial_gains': initial_gains, 'expect_recorder': True,
            'exit_on_done': True}
    files, cli = profile_cli(scenario, subject, controller, sets)
    classes = [PlantSim, ReferenceGenerator, StSmcController]
    if controller == 'adaptive':
        classes.append(PsoGainServer)
    n_steps = int(round(DURATION / 0.004))
    # the PSO answers from its search thread: its last /gains may still be on the way to
    # the collector when every node has finished
    n_gains = n_steps if controller == 'adaptive' else 0
    msgs, nodes = collect_graph_session(
        ctx, executor, classes, cli,
        lambda raw: (len(raw[G.SESSION_DONE]) == 1 and len(raw[G.TORQUE_COMMAND]) >= n_steps
                     and len(raw[G.GAINS]) >= n_gains and len(raw[G.PSO_STATUS]) >= n_gains))
    cfg = factory.load_config(files, {k: v for k, v in sets.items() if '.' in k})
    return cfg, msgs, nodes


@pytest.mark.parametrize('controller, initial', [('classic', 'good'), ('adaptive', 'good'),
                                                 ('adaptive', 'bad'), ('shtessel', 'good')])
def test_lockstep_graph_equals_batch(ros_context, executor, controller, initial):
    cfg, msgs, nodes = run_graph(ros_context, executor, controller, initial_gains=initial)
    tr, _ = batch.run(cfg)
    n = len(tr.t)
    dt = cfg['session']['dt']
    assert msgs[G.SESSION_DONE][0].data == n

    u = [G.decode_torque(m, dt) for m in msgs[G.TORQUE_COMMAND]]
    assert [k for k, _ in u] == list(range(n))
    np.testing.assert_array_equal(np.array([x for _, x in u]), tr.u)

    cs = [G.decode_controller_state(m, dt) for m in msgs[G.CONTROLLER_STATE]]
    assert [s.k for s in cs] == list(range(n))
    for name, want in (('q', tr.q), ('qd', tr.qd), ('e', tr.e), ('e_dot', tr.e_dot),
                       ('s', tr.s), ('z', tr.z), ('u', tr.u), ('gains', tr.gains)):
        np.testing.assert_array_equal(np.array([getattr(s, name) for s in cs]), want,
                                      err_msg=name)
    np.testing.assert_array_equal(np.array([s.ref for s in cs]), tr.ref)

    js = [G.decode_joint_state(m, G.dt_ns(dt)) for m in msgs[G.JOINT_STATES]]
    assert [k for k, *_ in js] == list(range(n))
    np.testing.assert_array_equal(np.array([list(e) for *_, e in js[1:]]), tr.u_applied[:-1])
    assert len(msgs[G.CLOCK]) == n

    d = [G.decode_disturbance(m, dt) for m in msgs[G.DISTURBANCE]]
    np.testing.assert_array_equal(np.array([x for _, x, _ in d]), tr.d)

    if controller == 'adaptive':
        g = [G.decode_gains(m) for m in msgs[G.GAINS]]
        assert [k for k, _ in g] == list(range(1, n + 1))
        np.testing.assert_array_equal(np.array([x for _, x in g])[:-1], tr.gains[1:])
        st = [G.decode_pso_status(m) for m in msgs[G.PSO_STATUS]]
        np.testing.assert_array_equal(np.array([s['J'] for _, s in st]), tr.cost)
        np.testing.assert_array_equal(np.array([s['increment'] for _, s in st]), tr.increment)
        assert len(set(map(tuple, tr.gains))) > 1          # the gains did adapt
    for node in nodes:
        assert node.counters.get('rejected') == 0, (node.get_name(), node.counters.c)


@pytest.mark.parametrize('compose', [False, True])
def test_lockstep_separate_processes_equal_batch(tmp_path, compose):
    """The four nodes in processes of their own (one each, or ``compose``: the controller
    with the PSO server and the plant with the reference generator, two ``ulel_container``
    processes), started by the launcher (:func:`ulel_session.launch.session`); its own node
    is the recorder here."""
    import os

    from rclpy.serialization import deserialize_message

    from ulel_session.launch import session

    sets = {'session.duration': DURATION, 'session.seed': 5}
    files, _ = profile_cli('paper', 'none', 'adaptive', sets)
    raw = {t: [] for t in G.DATA_TOPICS + (G.SESSION_DONE,)}

    def listen(node):          # a reader node named as the recorder (the barrier's count)
        import rclpy
        rec = rclpy.create_node('session_recorder', context=node.context)
        node.executor.add_node(rec)
        for topic, store in raw.items():
            rec.create_subscription(G.message_class(topic), topic, store.append,
                                    G.qos_for(topic), raw=True)
    s = session(tmp_path / 's', ['--controller', 'adaptive', '--duration', str(DURATION),
                                 '--seed', '5'], record=False, listen=listen,
                node_params={'*': {'expect_recorder': True}},   # the writers wait for it
                domain_id=int(os.environ['ROS_DOMAIN_ID']), compose=compose)
    cfg = factory.load_config(files, sets)
    tr, _ = batch.run(cfg)
    n = len(tr.t)
    try:
        s.start()
        res = s.wait()
        logs = {name: (tmp_path / 's' / 'logs' / f'{name}.log').read_text()
                for name in s.children.procs}
        assert res.rc == {name: 0 for name in (G.REFERENCE_GENERATOR, G.CONTROLLER,
                                               G.PSO_SERVER, G.PLANT)}, logs
        pids = s.children.pids()
        assert (pids[G.CONTROLLER] == pids[G.PSO_SERVER]) is compose
        assert (pids[G.PLANT] == pids[G.REFERENCE_GENERATOR]) is compose
        assert len(set(pids.values())) == (2 if compose else 4)
        assert spin_until(s.listener.executor, lambda: len(raw[G.TORQUE_COMMAND]) >= n
                          and len(raw[G.CONTROLLER_STATE]) >= n and len(raw[G.GAINS]) >= n)
    finally:
        s.close()
    dt = cfg['session']['dt']
    msgs = {t: [deserialize_message(b, G.message_class(t)) for b in v] for t, v in raw.items()}
    u = np.array([G.decode_torque(m, dt)[1] for m in msgs[G.TORQUE_COMMAND]])
    np.testing.assert_array_equal(u, tr.u)
    cs = [G.decode_controller_state(m, dt) for m in msgs[G.CONTROLLER_STATE]]
    np.testing.assert_array_equal(np.array([s.gains for s in cs]), tr.gains)
    np.testing.assert_array_equal(np.array([s.z for s in cs]), tr.z)
    g = np.array([G.decode_gains(m)[1] for m in msgs[G.GAINS]])
    np.testing.assert_array_equal(g[:-1], tr.gains[1:])
    assert msgs[G.SESSION_DONE][0].data == n


def test_lockstep_stall_ends_the_session_with_a_reason(ros_context, executor):
    """The gain server disappears mid-session: the plant says what it waits for, exits 3."""
    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator
    _, cli = profile_cli('paper', 'none', 'adaptive', {'session.duration': 60.0,
                                                       'lockstep_timeout': 0.5,
                                                       'exit_on_done': True})
    nodes = [cls(context=ros_context, cli_args=cli)
             for cls in (PlantSim, ReferenceGenerator, StSmcController, PsoGainServer)]
    for n in nodes:
        executor.add_node(n)
    plant, _, ctl, pso = nodes
    assert 'st_smc_controller' in plant.diagnostic_values()['waiting_for']
    assert spin_until(executor, lambda: plant.k >= 50, timeout=60.0)
    assert plant.diagnostic_values()['waiting_for'] == ''   # merged readers: no stale list
    executor.remove_node(pso)
    pso.destroy_node()
    assert spin_until(executor, plant.finished.done, timeout=30.0)
    assert plant.exit_code == 3
    assert 'torque_command' in plant.status_message and str(plant.k) in plant.status_message
    assert spin_until(executor, ctl.finished.done)        # /session/done reached it
    assert plant.k < plant.n_steps
