"""The session plan (ulel_session/plan.py) and the run's state machine
(ulel_session/session_flow.py): pure, no node started."""
from __future__ import annotations

import pytest

from ulel_session import batch
from ulel_session import config as C
from ulel_session.plan import UsageError, plan, ros_value
from ulel_session.session_flow import (EXIT_POLICY, TRANSITIONS, Event, Flow, Phase, Role,
                                       Verdict, When)

ARGS = ['--controller', 'adaptive', '--duration', '2', '--seed', '3',
        '--set', 'pso.particles=12']


# ------------------------------------------------------------------------ the plan

def test_the_plan_holds_the_same_config_as_ulel_batch():
    p = plan(ARGS)
    cfg = batch.session_config('paper', 'adaptive', 'none', 2.0, 3, None,
                               C.parse_set(['pso.particles=12']))
    assert p.cfg == cfg
    assert p.steps == 500 and p.dt == 0.004 and not p.realtime
    assert p.overrides['pso.particles'] == 12 and p.overrides['session.seed'] == 3
    assert p.info['controller'] == 'adaptive' and p.info['operator'] is None


def test_the_plan_lists_nodes_processes_and_outputs(tmp_path):
    p = plan(ARGS, out=tmp_path, live_port=9000)
    assert p.nodes == ['session_recorder', 'live_view', 'reference_generator',
                       'st_smc_controller', 'pso_gain_server', 'plant_sim']
    assert p.groups[-2:] == [['st_smc_controller', 'pso_gain_server'],
                             ['plant_sim', 'reference_generator']]
    assert list(p.commands) == [g[0] for g in p.groups]
    assert p.path('bag') == tmp_path / 'bag'
    rt = plan(ARGS + ['--realtime'], out=tmp_path, record=False)
    assert all(len(g) == 1 for g in rt.groups) and 'session_recorder' not in rt.nodes
    assert 'session.realtime:=true' in rt.commands['plant_sim']
    assert plan(ARGS, bridge='virtual').plant == 'hardware_bridge'


@pytest.mark.parametrize('args, kw, why', [
    (['--duration', '-1'], {}, '--duration: must be a positive number'),
    (['--duration', 'x'], {}, "--duration: invalid float value: 'x'"),
    (['--set', 'pso.swarm=3'], {}, "unknown key 'swarm'"),
    ([], {'bridge': 'can0'}, "--bridge: only 'virtual'"),
    ([], {'max_miss_rate': 2.0}, '--max-miss-rate'),
    ([], {'live_port': 0}, '--live: a port'),
    (['--controller', 'classic'], {'node_params': {'pso_gain_server': {'rt.priority': 3}}},
     'pso_gain_server is not started'),
])
def test_a_bad_setting_is_one_line_naming_it(args, kw, why):
    with pytest.raises(UsageError) as exc:
        plan(args, **kw)
    text = str(exc.value)
    assert text.startswith('session.sh: error: ') and why in text and '\n' not in text


def test_ros_value_is_what_the_ros_command_line_reads_back():
    import yaml
    # strings YAML would read as a number, a bool, null or a mapping stay strings
    # (rt.cpus '1' reached a node as the integer 1, which refused it)
    for v in (True, 0.1, 3, 'refuse_only', [1, 2.5], 'a,b', '1', '0,2-3', '1.5', 'true',
              'null', '', "it's", 'a: b', '[1]'):
        back = yaml.safe_load(ros_value(v))
        assert back == v and type(back) is type(v), (v, ros_value(v))
    assert ros_value([1, 2]) == '[1.0,2.0]'        # a double array stays one


# ------------------------------------------------------------------------ the run

def test_every_exit_has_exactly_one_rule():
    assert set(EXIT_POLICY) == {(r, w, c) for r in Role for w in When for c in (True, False)}


@pytest.mark.parametrize('name, when, rc, lockstep, realtime', [
    ('pso_gain_server', When.RUNNING, 1, Verdict.FAILED, Verdict.DEGRADED),
    ('pso_gain_server', When.RUNNING, 0, Verdict.FAILED, Verdict.DEGRADED),
    ('session_recorder', When.RUNNING, 0, Verdict.OK, Verdict.OK),
    ('session_recorder', When.RUNNING, -9, Verdict.FAILED, Verdict.DEGRADED),
    ('live_view', When.RUNNING, 1, Verdict.WARN, Verdict.WARN),
    ('live_view', When.STOPPED, -9, Verdict.OK, Verdict.OK),
    ('st_smc_controller', When.RUNNING, 0, Verdict.FAILED, Verdict.FAILED),
    ('st_smc_controller', When.ENDED, 0, Verdict.OK, Verdict.OK),
    ('st_smc_controller', When.STOPPED, 130, Verdict.OK, Verdict.OK),
    ('st_smc_controller', When.STOPPED, -9, Verdict.FAILED, Verdict.FAILED),
    ('plant_sim', When.ENDED, 3, Verdict.FAILED, Verdict.FAILED),
    ('plant_sim', When.RUNNING, 0, Verdict.OK, Verdict.OK),
])
def test_exit_policy(name, when, rc, lockstep, realtime):
    for rt, want in ((False, lockstep), (True, realtime)):
        f = Flow(rt, 'plant_sim')
        f.fire(Event.SPAWNED)
        verdict, _ = f.judge_exit(name, rc, when)
        assert verdict is want, (rt, verdict)
        assert (name in f.failed) is (want is Verdict.FAILED)
        assert (name in f.degraded) is (want is Verdict.DEGRADED)
        assert (f.phase is Phase.FAILED) is (want is Verdict.FAILED)


def test_a_good_run_passes_every_phase_in_order():
    f = Flow(False, 'plant_sim')
    for ev, ph in ((Event.WARMED, Phase.WARM), (Event.SPAWNED, Phase.SPAWNED),
                   (Event.PLANT_STARTED, Phase.RUNNING), (Event.DONE, Phase.ENDED),
                   (Event.DONE, Phase.ENDED), (Event.PLANT_EXITED, Phase.DRAINING),
                   (Event.STOPPED, Phase.STOPPED), (Event.ANALYZED, Phase.ANALYZED)):
        assert f.fire(ev) is ph, ev
    order = ['prepared', 'warm', 'spawned', 'running', 'ended', 'draining', 'stopped',
             'analyzed']
    assert list(f.entered) == order
    assert [f.entered[k] for k in order] == sorted(f.entered.values())


def test_terminal_phases_stay():
    f = Flow(True, 'plant_sim')
    f.fire(Event.SPAWNED)
    f.fire(Event.FAIL)
    for ev in Event:
        if ev is not Event.INTERRUPT:
            assert f.fire(ev) is Phase.FAILED
    assert f.fire(Event.INTERRUPT) is Phase.INTERRUPTED
    assert TRANSITIONS[Phase.INTERRUPTED] == {} and TRANSITIONS[Phase.ANALYZED] == {}


def test_a_set_reaches_a_key_that_a_node_section_of_a_file_sets(tmp_path):
    # config/ulel.yaml sets plant.velocity_noise_std under plant_sim: a global -p does not
    # outrank a node's own section of a parameter file, so the plan passes each setting as
    # the node's own too; read back by rclpy from the plant's very command line
    import rclpy

    from ulel_sim.plant_node import PlantSim
    p = plan(['--scenario', 'excitation', '--set', 'plant.velocity_noise_std=0.01',
              '--set', 'plant.encoder_counts=1638400'], out=tmp_path, compose=False)
    argv = p.commands['plant_sim']
    assert 'plant_sim:plant.velocity_noise_std:=0.01' in argv
    # without them: the file's node section wins over the global -p
    own = {i for i, a in enumerate(argv) if a.startswith('plant_sim:plant.')}
    without = [a for i, a in enumerate(argv) if i not in own and i + 1 not in own]
    for args, want in ((argv, (0.01, 1638400)), (without, (0.0, 0))):
        ctx = rclpy.Context()
        rclpy.init(args=['plant_sim'] + args[args.index('--ros-args'):], context=ctx)
        try:
            node = PlantSim(context=ctx)
            got = (node.cfg['plant']['velocity_noise_std'], node.cfg['plant']['encoder_counts'])
            node.destroy_node()
        finally:
            rclpy.shutdown(context=ctx)
        assert got == want
