"""Range of motion: the soft zone in the law (batch and node alike), hard limits at the plant.

The paper's reference stays within [0.21, 0.84] rad, far inside the default limits; to make
a reference that *leaves* the range of motion we narrow the range instead (``limits`` of the
config): shoulder q_max 0.55 and elbow q_min 0.45 rad, which the paper reference crosses at
about 3.3 s and 2.4 s. Also used by test_fuzz.py and test_faults.py (``started_plant``...).
"""
from __future__ import annotations

import numpy as np
import pytest
from conftest import profile_cli, spin_until

from ulel_control.safety import JointLimits, outside_hard_limits, soft_zone_torque
from ulel_session import batch
from ulel_session import config as C
from ulel_session import factory
from ulel_session import graph as G

DT = 0.004
NARROW = {'limits.q_min': [0.0, 0.45], 'limits.q_max': [0.55, 1.2]}


def narrow_cfg(controller='classic', duration=4.0, **extra):
    sets = {'session.duration': duration, **NARROW, **extra}
    return batch.session_config('paper', controller, 'none', sets=sets)


# ------------------------------------------------------------------------ helpers (shared)

def make_node(cls_name, ctx, executor, controller='classic', sets=None):
    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator
    cls = {G.PLANT: PlantSim, G.CONTROLLER: StSmcController, G.PSO_SERVER: PsoGainServer,
           G.REFERENCE_GENERATOR: ReferenceGenerator}[cls_name]
    _, cli = profile_cli('paper', 'none', controller, sets)
    node = cls(context=ctx, cli_args=cli)
    executor.add_node(node)
    return node


def started_plant(ctx, executor, sets=None, q0=(0.5, 0.5)):
    """A lockstep plant_sim started by hand (no DDS peers): fed through its callbacks."""
    from std_msgs.msg import String
    plant = make_node(G.PLANT, ctx, executor, sets=sets)
    plant.ready = True
    for name in plant.participants:
        plant._on_ready_msg(String(data=name))
    ref0 = np.array([list(q0), [0.0, 0.0], [0.0, 0.0]])    # the initial state, as in a session
    plant._on_reference(G.encode_reference(G.REFERENCE_LAYOUT.encoder(), 0, DT, ref0))
    assert plant.started and plant.plant.q.tolist() == list(q0)
    return plant


def feed_plant(plant, u, d=(0.0, 0.0)):
    """One lockstep sample through the callbacks; returns the applied torque."""
    k = plant.k
    plant._on_torque(G.encode_torque(G.TORQUE_LAYOUT.encoder(), k, DT, u))
    plant._on_disturbance(G.encode_disturbance(G.DISTURBANCE_LAYOUTS['acceleration'].encoder(),
                                               k, DT, d))
    assert plant.k == k + 1
    return np.array(plant.effort)


def rearm(plant):
    from std_srvs.srv import Trigger
    return plant._on_rearm(Trigger.Request(), Trigger.Response())


# ------------------------------------------------------------------------ the core

def test_soft_zone_removes_only_the_outward_push():
    cfg = narrow_cfg()
    p = factory.nominal_params(cfg).as_array()
    lim = factory.joint_limits(cfg)
    g = soft_zone_torque(p, [0.5, 0.5], [0.0, 0.0], JointLimits((-1, -1), (1, 1), 0.1))[0]
    # inside both zones: untouched, whatever the torque
    u, lm = soft_zone_torque(p, [0.3, 0.8], [30.0, -15.0], lim)
    assert u.tolist() == [30.0, -15.0] and not lm.any()
    # shoulder near q_max pushing up: cut to the gravity hold; pushing down: untouched
    u, lm = soft_zone_torque(p, [0.5, 0.8], [30.0, 0.0], lim)
    assert lm.tolist() == [True, False] and u[0] < 30.0
    u2, lm2 = soft_zone_torque(p, [0.5, 0.8], [-30.0, 0.0], lim)
    assert not lm2.any() and u2[0] == -30.0
    # elbow near q_min pushing down: raised to the gravity hold
    u, lm = soft_zone_torque(p, [0.3, 0.5], [0.0, -15.0], lim)
    assert lm.tolist() == [False, True] and u[1] > -15.0
    assert np.isfinite(g).all()
    assert outside_hard_limits([0.56, 0.8], lim).tolist() == [True, False]
    assert outside_hard_limits([0.3, float('nan')], lim).tolist() == [False, True]


def test_limits_section_is_checked():
    with pytest.raises(C.ConfigError, match='limits'):
        narrow_cfg(**{'limits.q_max': [0.05, 1.2]})       # range narrower than 2 soft zones
    with pytest.raises(C.ConfigError, match='limits'):
        narrow_cfg(**{'limits.q_min': [0.0]})
    cfg = batch.session_config('paper', 'classic', 'none')
    lim = factory.joint_limits(cfg)
    assert lim.q_min == (-0.35, 0.0) and lim.q_max == (2.1, 2.1) and lim.soft_zone == 0.1


@pytest.mark.parametrize('controller', ['classic', 'adaptive'])
def test_soft_zone_changes_nothing_inside_the_range(controller):
    """Default limits, paper reference: the trace equals a controller with no soft zone."""
    cfg = batch.session_config('paper', controller, 'none', duration=3.0)
    tr, _ = batch.run(cfg)
    s = batch.build(cfg)
    s.controller.set_limits(None)
    orig = batch.build
    try:
        batch.build = lambda c: s
        tr0, _ = batch.run(cfg)
    finally:
        batch.build = orig
    np.testing.assert_array_equal(tr.u, tr0.u)
    np.testing.assert_array_equal(tr.q, tr0.q)


def _run_without_soft_zone(cfg):
    s = batch.build(cfg)
    s.controller.set_limits(None)
    orig = batch.build
    try:
        batch.build = lambda c: s
        return batch.run(cfg)[0]
    finally:
        batch.build = orig


@pytest.mark.parametrize('controller', ['classic', 'adaptive', 'shtessel'])
def test_batch_reference_beyond_the_range_never_passes_a_hard_limit(controller):
    cfg = narrow_cfg(controller)
    lim = factory.joint_limits(cfg)
    tr, _ = batch.run(cfg)
    # the reference does leave the range (else this test proves nothing) ...
    assert tr.ref[:, 0, 0].max() > lim.q_max[0] + 0.05
    assert tr.ref[:, 0, 1].min() < lim.q_min[1] - 0.05
    # ... and without the soft zone the law follows it out of the range
    free = _run_without_soft_zone(cfg)
    assert outside_hard_limits(free.q, lim).any()
    # with it, no joint ever passes a hard limit
    assert not np.any(tr.q > np.array(lim.q_max)) and not np.any(tr.q < np.array(lim.q_min))
    assert np.all(np.abs(tr.u_applied) <= np.array(cfg['controller']['torque_limit']))


def test_node_graph_with_narrow_limits_equals_batch_and_stays_inside(ros_context, executor):
    """Lockstep graph in one process, the soft zone active: float-for-float equal to batch,
    never past a hard limit, no plant-side trip."""
    sets = {'session.duration': 4.0, 'exit_on_done': True, **NARROW}
    nodes = [make_node(n, ros_context, executor, 'classic', sets)
             for n in (G.PLANT, G.REFERENCE_GENERATOR, G.CONTROLLER)]
    plant, _, ctl = nodes
    torques = []
    pub = ctl.u_pub.publish
    ctl.u_pub.publish = lambda m: (torques.append(np.array(G.decode_torque(m, DT)[1])), pub(m))
    states = []
    step = plant.plant.step if plant.plant is not None else None
    assert step is None                  # q0 from /reference(0)
    assert spin_until(executor, lambda: plant.plant is not None, timeout=30.0)
    pstep = plant.plant.step

    def rec(u, d, kind):
        out = pstep(u, d, kind)
        states.append(plant.plant.q.copy())
        return out
    plant.plant.step = rec
    assert spin_until(executor, lambda: all(n.finished.done() for n in nodes), timeout=120.0)
    assert [n.exit_code for n in nodes] == [0, 0, 0]
    cfg = narrow_cfg('classic')
    tr, _ = batch.run(cfg)
    np.testing.assert_array_equal(np.array(torques), tr.u)
    q = np.array(states)
    lim = factory.joint_limits(cfg)
    assert len(q) == len(tr.t)
    assert not np.any(q > np.array(lim.q_max)) and not np.any(q < np.array(lim.q_min))
    assert plant.counters.get('limit_trips') == 0
    assert ctl.counters.get('soft_zone_samples') > 0


def test_plant_beyond_a_hard_limit_goes_to_its_safe_state(ros_context, executor):
    """Commands that drive the shoulder out (no soft zone upstream): the plant trips at the
    first sample beyond q_max, applies the safe torque from then on, counts it, shows it in
    /diagnostics, and refuses ~/rearm until the state is back within the limits."""
    plant = started_plant(ros_context, executor, sets=NARROW, q0=(0.5, 0.8))
    lim = plant.limits
    k_out = None
    for i in range(400):
        beyond = outside_hard_limits(plant.plant.q, lim).any()
        applied = feed_plant(plant, [40.0, 0.0])
        if beyond:
            if k_out is None:
                k_out = i
            assert applied.tolist() == [0.0, 0.0], i   # the sample that starts beyond: safe
        elif k_out is not None:
            assert applied.tolist() == [0.0, 0.0]      # latched even if it came back
    assert k_out is not None and k_out < 400
    assert plant.limit_tripped and plant.counters.get('limit_trips') == 1
    assert plant.counters.get('safe_steps') == 400 - k_out
    v = plant.diagnostic_values()
    assert v['limit_trips'] == 1 and v['limit_tripped'] is True
    assert v['plant_mode'] == 'limit_tripped' and 'beyond' in v['safe_reason']
    plant.plant.q[:] = [0.6, 0.8]                      # beyond (placed there)
    plant.plant.qd[:] = 0.0
    r = rearm(plant)                                   # recovery: inward torque only
    assert r.success and 'recovery' in r.message and plant.sup.mode.value == 'recovery'
    assert feed_plant(plant, [40.0, 0.5]).tolist() == [0.0, 0.5]   # outward: cut
    assert plant.sup.mode.value == 'recovery'
    plant.plant.q[:] = [0.4, 0.8]                      # back inside (placed there)
    plant.plant.qd[:] = 0.0
    assert feed_plant(plant, [1.0, 0.5]).tolist() == [1.0, 0.5]
    assert plant.sup.mode.value == 'running' and not plant.limit_tripped


def test_plant_rearm_beyond_limit_refused_without_recovery(ros_context, executor):
    plant = started_plant(ros_context, executor, sets={**NARROW, 'recovery': False},
                          q0=(0.5, 0.8))
    for _ in range(400):
        feed_plant(plant, [40.0, 0.0])
        if plant.limit_tripped:
            break
    plant.plant.q[:] = [0.6, 0.8]
    r = rearm(plant)
    assert not r.success and 'limits' in r.message and plant.limit_tripped


def test_plant_safe_damping(ros_context, executor):
    plant = started_plant(ros_context, executor, sets={'safe_damping': 2.0})
    plant.plant.qd[:] = [0.5, -1.0]
    plant._on_estop(__import__('std_msgs.msg', fromlist=['Bool']).Bool(data=True))
    applied = feed_plant(plant, [10.0, 10.0])
    np.testing.assert_array_equal(applied, [-1.0, 2.0])
