"""The command delay across the graph: the plant side declares it, the controller checks the
delay it predicts over against it (nodes started one by one), and session.sh refuses a
mismatch from a parameter file unless ``controller.delay_samples`` is given with --set."""
from __future__ import annotations

import pytest

from conftest import spin_until
from ulel_session import graph as G


def _nodes(ctx, plant_delay, ctrl_params):
    from rclpy.parameter import Parameter

    from ulel_control.controller_node import StSmcController
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator
    plant = PlantSim(context=ctx, parameter_overrides=[
        Parameter('plant.command_delay_samples', value=plant_delay),
        Parameter('session.duration', value=0.2)])
    ref = ReferenceGenerator(context=ctx)
    ctl = StSmcController(context=ctx, parameter_overrides=[
        Parameter(k, value=v) for k, v in ctrl_params.items()])
    return plant, ref, ctl


def _probe(ctx, got):
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    node = Node('delay_probe', context=ctx)

    def on(msg):
        for st in msg.status:
            got[st.name] = (st.level[0] if isinstance(st.level, bytes) else st.level,
                            {kv.key: kv.value for kv in st.values})
    node.create_subscription(DiagnosticArray, G.DIAGNOSTICS, on, G.DIAGNOSTICS_QOS)
    return node


@pytest.mark.parametrize('plant_delay, ctrl_params, error', [
    (1, {}, False),           # a hand-started controller (-1) takes the declared delay
    (2, {}, False),
    (1, {'controller.delay_samples': 0}, True),     # an explicit one is reported
    (1, {'controller.delay_samples': 1}, False),
    (2, {'controller.delay_samples': 1}, True),
    (0, {}, False),
])
def test_controller_reports_a_delay_the_plant_side_does_not_declare(
        ros_context, executor, plant_delay, ctrl_params, error):
    got = {}
    plant, ref, ctl = _nodes(ros_context, plant_delay, ctrl_params)
    probe = _probe(ros_context, got)
    for n in (plant, ref, ctl, probe):
        executor.add_node(n)
    explicit = 'controller.delay_samples' in ctrl_params
    # before the declaration: its own config's plant section (0) or the explicit value
    assert ctl.ctrl.delay_samples == ctrl_params.get('controller.delay_samples', 0)
    assumed = ctrl_params['controller.delay_samples'] if explicit else plant_delay
    # the plant side's declaration arrives on the latched /session/ready
    assert spin_until(executor, lambda: ctl.plant_delay is not None, timeout=30.0)
    assert ctl.plant_delay == (G.PLANT, plant_delay)
    assert ctl.ctrl.assumed_delay == assumed
    assert spin_until(executor, lambda: G.CONTROLLER in got and got[G.CONTROLLER][1].get(
        'plant_delay_samples') == str(plant_delay), timeout=30.0)
    level, values = got[G.CONTROLLER]
    assert values['delay_samples'] == str(assumed)
    if error:
        assert level == 2
        why = values['delay_mismatch']
        assert f'controller.delay_samples = {assumed}' in why
        assert f'{G.PLANT} declares {plant_delay} samples' in why
        # the session runs: the controller measures the plant's delay from its torque echo
        # and predicts over it, still ERROR (the configured delay was wrong)
        assert spin_until(executor, lambda: got[G.CONTROLLER][1].get(
            'measured_delay_samples') == str(plant_delay), timeout=30.0)
        level, values = got[G.CONTROLLER]
        assert level == 2 and f'torque echo fits {plant_delay} samples' in \
            values['delay_mismatch']
    else:
        assert 'delay_mismatch' not in values
        assert level < 2
    # the plant side says what it declares in its own diagnostics too
    assert spin_until(executor, lambda: G.PLANT in got, timeout=30.0)
    assert got[G.PLANT][1]['command_delay_samples'] == str(plant_delay)


def test_ready_declarations_parse_beside_needs():
    msg = G.ready_msg('x', ('a', 'b'), {G.READY_DELAY: 2})
    assert msg.data == 'x needs=a,b command_delay=2'
    assert G.parse_ready(msg.data) == ('x', ('a', 'b'))
    assert G.ready_field(msg.data, G.READY_DELAY) == '2'
    assert G.ready_field('plant_sim', G.READY_DELAY) is None
    assert G.parse_ready('y command_delay=1') == ('y', ())


# ------------------------------------------------------------------- session.sh (launch)

def _with_profile_file(monkeypatch, tmp_path, text):
    """An extra parameter file after the profiles (what a lab's own profile would be)."""
    from ulel_session import config as C
    extra = tmp_path / 'lab.yaml'
    extra.write_text(text)
    orig = C.profile_files
    monkeypatch.setattr(C, 'profile_files', lambda *a: orig(*a) + [extra])


def test_session_sh_refuses_a_file_delay_that_differs_from_the_plant_side(
        monkeypatch, tmp_path, capsys):
    """session.sh's own code (``launch_cli.main``, what scripts/session.sh executes)."""
    from ulel_session import launch_cli, plan
    _with_profile_file(monkeypatch, tmp_path,
                       '/**:\n  ros__parameters:\n    controller:\n      delay_samples: 0\n')
    out = tmp_path / 's'
    rc = launch_cli.main(['--controller', 'classic', '--duration', '0.1', '--out', str(out),
                          '--quiet', '--set', 'plant.command_delay_samples=1'])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1, err
    assert 'controller.delay_samples: 0 differs from the delay of the plant side, 1' in err[0]
    assert not (out / 'pids').exists()
    # the bridge's SYNC is a delay of one: the same file is refused there without --set
    with pytest.raises(plan.UsageError, match='plant side, 1 .the bridge'):
        plan.plan(['--controller', 'classic'], bridge='virtual')


def test_session_sh_follows_the_plant_side_or_an_explicit_setting(monkeypatch, tmp_path):
    from ulel_session import plan

    def delay_of(args, bridge=None):
        p = plan.plan(args, bridge=bridge)
        assert p.info['delay_samples'] == p.overrides['controller.delay_samples']
        return p.overrides['controller.delay_samples']
    assert delay_of(['--controller', 'classic']) == 0
    assert delay_of(['--controller', 'classic', '--set', 'plant.command_delay_samples=2']) == 2
    assert delay_of(['--controller', 'adaptive'], bridge='virtual') == 1
    # the recording names the plant side's delay: the bridge's SYNC (a bridge session is a
    # matched delay 1 in the reports, not a law that assumes 1 on a plant with 0)
    from ulel_session.analysis import delay_tag
    assert plan.plan(['--controller', 'adaptive'], bridge='virtual').info[
        'command_delay_samples'] == 1
    assert delay_tag(plan.plan(['--controller', 'adaptive'], bridge='virtual').info) == \
        'delay 1'
    assert plan.plan(['--controller', 'adaptive']).info['command_delay_samples'] == 0
    # a mismatch experiment is allowed when asked for explicitly
    _with_profile_file(monkeypatch, tmp_path,
                       '/**:\n  ros__parameters:\n    controller:\n      delay_samples: 0\n')
    assert delay_of(['--controller', 'classic', '--set', 'plant.command_delay_samples=1',
                     '--set', 'controller.delay_samples=0']) == 0
    assert delay_of(['--controller', 'classic', '--set', 'plant.command_delay_samples=2',
                     '--set', 'controller.delay_samples=1']) == 1


def test_a_bridge_session_filters_the_drives_quantised_velocity_unless_given():
    """The bridge's measurements are quantised: its sessions' observer gain is the
    launcher's bridge value, plant_sim's the default; an explicit one is kept."""
    from ulel_session import config as C
    from ulel_session import plan

    def gain_of(args, bridge=None):
        p = plan.plan(args, bridge=bridge)
        assert p.cfg['controller']['observer_gain'] == p.overrides['controller.observer_gain']
        return p.overrides['controller.observer_gain']
    default = C.SCHEMA['controller']['observer_gain'].default
    assert plan.BRIDGE_OBSERVER_GAIN < default
    assert gain_of(['--controller', 'adaptive']) == default
    assert gain_of(['--controller', 'adaptive'], bridge='virtual') == plan.BRIDGE_OBSERVER_GAIN
    assert gain_of(['--controller', 'adaptive', '--set', 'controller.observer_gain=1.0'],
                   bridge='virtual') == 1.0
    assert gain_of(['--controller', 'adaptive', '--set', 'controller.observer_gain=0.5']) == 0.5


@pytest.mark.parametrize('plant_delay', [1, 2])
def test_gain_server_started_on_its_own_predicts_over_the_declared_delay(
        ros_context, executor, plant_delay):
    """pso_gain_server with controller.delay_samples -1 (its default) takes the delay the
    plant side declares before the session; an explicit one stays."""
    from rclpy.parameter import Parameter

    from ulel_pso.gain_server_node import PsoGainServer
    plant, ref, ctl = _nodes(ros_context, plant_delay, {})   # the plant side gets ready
    follows = PsoGainServer(context=ros_context, namespace='follows')
    fixed = PsoGainServer(context=ros_context, namespace='fixed', parameter_overrides=[
        Parameter('controller.delay_samples', value=0)])
    try:
        for n in (plant, ref, ctl, follows, fixed):
            executor.add_node(n)
        assert follows.pso.delay_samples == 0 and fixed.pso.delay_samples == 0
        assert spin_until(executor, lambda: follows.plant_delay is not None
                          and fixed.plant_delay is not None, timeout=30.0)
        assert follows.plant_delay == (G.PLANT, plant_delay)
        assert follows.pso.delay_samples == plant_delay
        assert follows.pso.predictor is not None and follows.pso.predictor.delay == plant_delay
        assert fixed.pso.delay_samples == 0 and fixed.pso.predictor is None
        v = follows.diagnostic_values()
        assert v['delay_samples'] == plant_delay and v['plant_delay_samples'] == plant_delay
    finally:
        for n in (plant, ref, ctl, follows, fixed):
            n.close()


def test_a_malformed_delay_declaration_is_refused_and_counted(ros_context):
    """Any node may write /session/ready: a delay that is not 0, 1 or 2 is refused and
    counted, and changes nothing; a good one is taken (controller.delay_samples -1)."""
    from std_msgs.msg import String

    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    nodes = [StSmcController(context=ros_context), PsoGainServer(context=ros_context)]
    try:
        for n in nodes:
            for bad in ('plant_sim command_delay=7', 'plant_sim command_delay=-1',
                        'plant_sim command_delay=one', 'plant_sim command_delay=1.0'):
                n._on_ready_decl(String(data=bad))
            assert n.counters.get(f'rejected {G.SESSION_READY} bad_delay') == 4
            assert n.plant_delay is None
            n._on_ready_decl(String(data='plant_sim needs=x command_delay=2'))
            assert n.plant_delay == (G.PLANT, 2)
        assert nodes[0].ctrl.assumed_delay == nodes[0].ctrl.delay_samples == 2
        assert nodes[1].pso.delay_samples == 2
    finally:
        for n in nodes:
            n.close()
