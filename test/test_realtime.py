"""Real time, in one process: the plant ticks on its wall timer; nobody waits for the PSO.

No wall-clock figure is asserted (the machine is shared); what is asserted is structural:
every state the controller received was answered, with the gains it held at that moment,
also when the gain server never answers; and the counters and timing figures the issue asks
for are in /diagnostics.
"""
from __future__ import annotations

import numpy as np
from conftest import Peer, profile_cli, spin_until

from ulel_session import factory
from ulel_session import graph as G

DURATION = 1.5


def _start(ctx, executor, controller, with_pso=True, extra=None):
    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator
    sets = {'session.duration': DURATION, 'session.realtime': True,
            'diagnostics_period': 0.2, 'exit_on_done': True, **(extra or {})}
    files, cli = profile_cli('paper', 'none', controller, sets)
    peer = Peer(ctx, realtime=True)
    executor.add_node(peer.node)
    rx = {t: peer.listen(t, qos=G.LOCKSTEP_QOS) for t in (G.TORQUE_COMMAND, G.CONTROLLER_STATE,
                                                         G.GAINS)}
    diags = peer.listen(G.DIAGNOSTICS)
    classes = [PlantSim, ReferenceGenerator, StSmcController]
    if with_pso:
        classes.append(PsoGainServer)
    nodes = {}
    for cls in classes:
        n = cls(context=ctx, cli_args=cli)
        executor.add_node(n)
        nodes[n.get_name()] = n
    return nodes, peer, rx, diags, factory.load_config(files, {k: v for k, v in sets.items()
                                                          if '.' in k})


def test_realtime_controller_answers_every_state_and_diagnostics(ros_context, executor):
    nodes, peer, rx, diags, cfg = _start(ros_context, executor, 'adaptive')
    plant, ctl, pso = nodes[G.PLANT], nodes[G.CONTROLLER], nodes[G.PSO_SERVER]
    assert spin_until(executor, plant.finished.done, timeout=60.0), plant.status_message
    assert plant.exit_code == 0 and plant.k == int(round(DURATION / cfg['session']['dt']))
    assert spin_until(executor, lambda: ctl.finished.done() and pso.finished.done())
    # every state received was answered at once (nothing buffered waiting for gains)
    assert ctl.counters.get(f'out {G.TORQUE_COMMAND}') == ctl.counters.get(f'in {G.JOINT_STATES}')
    assert ctl.state is None
    assert pso.counters.get(f'out {G.GAINS}') > 0
    # the gains moved (the PSO's answers were taken) and stayed feasible
    cs = [G.decode_controller_state(m, cfg['session']['dt']) for m in rx[G.CONTROLLER_STATE]]
    gains = np.array([s.gains for s in cs])
    assert len(cs) > 0 and len(set(map(tuple, gains))) > 1
    bounds = factory.gain_bounds(cfg)
    assert all(bounds.violation(g) is None for g in gains)
    # diagnostics: the counters and figures of the issue
    assert spin_until(executor, lambda: {G.PLANT, G.CONTROLLER, G.PSO_SERVER} <= {
        name for m in diags for name in G.diagnostics_values(m)})
    last = {}
    for m in diags:
        last.update(G.diagnostics_values(m))
    p = last[G.PLANT]
    for key in ('deadline_misses', 'late_commands', 'watchdog_trips', 'rejected',
                'period_jitter_s.p99', 'latency_s.p99', 'latency_s.count'):
        assert key in p, key
    assert int(p['latency_s.count']) > 0
    for key in ('gains_held', 'gains_late', 'state_period_s.p99', 'rejected'):
        assert key in last[G.CONTROLLER], key
    assert 'compute_time_s.p99' in last[G.PSO_SERVER]


def test_realtime_controller_never_waits_for_a_silent_pso(ros_context, executor):
    """A gain server that never answers: the session runs, the gains stay the initial ones.

    What it proves: the controller answers every state it gets (``out`` == ``in``) with the
    initial gains, without waiting for /gains. The states it gets are a share of the plant's
    samples (real-time streams are best effort, this process is one of several on a loaded
    machine), so the bound on that share is loose on purpose: more than half of the plant's
    steps. A controller that waited for gains would answer the first state or none (it
    blocks from step 0), far below it; the exact count is the load's, not the law's."""
    nodes, peer, rx, diags, cfg = _start(ros_context, executor, 'adaptive', with_pso=False)
    plant, ctl = nodes[G.PLANT], nodes[G.CONTROLLER]
    # a mute stand-in: it is there (barrier), reads the states, never publishes gains
    peer.listen(G.CONTROLLER_STATE, as_nodes=(G.PSO_SERVER,))
    peer.publisher(G.GAINS)
    peer.publisher(G.SESSION_READY).publish(G.ready_msg(G.PSO_SERVER))
    assert spin_until(executor, plant.finished.done, timeout=60.0), plant.status_message
    assert plant.exit_code == 0
    n = plant.k
    assert ctl.counters.get(f'in {G.JOINT_STATES}') > 0.5 * n
    assert ctl.counters.get(f'out {G.TORQUE_COMMAND}') == ctl.counters.get(f'in {G.JOINT_STATES}')
    cs = [G.decode_controller_state(m, cfg['session']['dt']) for m in rx[G.CONTROLLER_STATE]]
    g0 = factory.initial_gains(cfg)
    assert cs and all(np.array_equal(s.gains, g0) for s in cs)
