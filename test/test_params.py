"""One parameter mechanism: every declared parameter of every node comes
from the schema (:data:`~ulel_session.config.SCHEMA` sections and
:data:`~ulel_session.config.NODE_OPTIONS`), ranges refuse through a real parameter client,
the session plan (``ulel-batch`` and the launcher) check node options, and a wrongly typed override makes the
node's console script exit 2 with one line naming the parameter."""
from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import spin_until
from ulel_session import config as C

#: parameters rclpy declares on every node by itself
from ulel_session import factory
RCLPY_OWN = {'use_sim_time', 'start_type_description_service'}


def _schema_names(node_name: str, sections) -> set[str]:
    names = {f'{sec}.{key}' for sec in sections for key in C.SCHEMA[sec]}
    return names | set(C.NODE_OPTIONS[node_name])


def _nodes(ctx, tmp_path):
    from rclpy.parameter import Parameter

    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    from ulel_session.live_node import LiveView
    from ulel_session.recorder_node import SessionRecorder
    from ulel_sim.hardware_node import HardwareBridge
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator
    rt = [Parameter('session.realtime', value=True)]
    adaptive = [Parameter('controller.mode', value='adaptive')]
    yield PlantSim(context=ctx), C.NODE_SECTIONS['plant_sim']
    yield HardwareBridge(context=ctx, parameter_overrides=rt + [
        Parameter('virtual_drives', value=True)]), C.NODE_SECTIONS['plant_sim']
    yield ReferenceGenerator(context=ctx), C.NODE_SECTIONS['reference_generator']
    yield StSmcController(context=ctx), C.NODE_SECTIONS['st_smc_controller']
    yield PsoGainServer(context=ctx, parameter_overrides=adaptive), \
        C.NODE_SECTIONS['pso_gain_server']
    yield SessionRecorder(context=ctx, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path / 'bag'))]), ()
    yield LiveView(context=ctx, parameter_overrides=[Parameter('port', value=0)]), ()


def test_every_declared_parameter_of_every_node_is_in_the_schema(ros_context, tmp_path):
    seen = set()
    for node, sections in _nodes(ros_context, tmp_path):
        try:
            name = node.get_name()
            declared = set(node._parameters) - RCLPY_OWN
            outside = declared - _schema_names(name, sections)
            assert not outside, f'{name} declares parameters outside the schema: {outside}'
            # and every option the schema gives the node is declared (no dead entries)
            missing = set(C.NODE_OPTIONS[name]) - declared
            assert not missing, f'{name}: schema options never declared: {missing}'
            for p in C.NODE_OPTIONS[name]:
                d = node.describe_parameter(p)
                assert d.description and d.read_only == (
                    C.NODE_OPTIONS[name][p].read_only
                    or C.RUNTIME_RULES.get(p, ('',))[0] == 'fixed'), p
            seen.add(name)
        finally:
            if hasattr(node, 'close'):
                node.close()
            node.destroy_node()
    assert seen == set(C.NODE_OPTIONS)


def test_bridge_and_drive_defaults_are_the_dataclass_defaults():
    from ulel_sim.hardware.bridge import BridgeConfig
    from ulel_sim.hardware.units import DEFAULT_JOINTS
    opts = C.NODE_OPTIONS['hardware_bridge']
    d = BridgeConfig()
    for f in dataclasses.fields(d):
        if f'bridge.{f.name}' in opts:
            want = getattr(d, f.name)
            assert opts[f'bridge.{f.name}'].default == ('' if want is None else want), f.name
    for j in DEFAULT_JOINTS:
        assert opts[f'drives.{j.name}.node_id'].default == j.node_id
        for f in dataclasses.fields(j.units):
            if f.name != 'where':
                assert opts[f'drives.{j.name}.{f.name}'].default == getattr(j.units, f.name)
    # each Setting's default lies in its own range and choices
    for node, o in C.NODE_OPTIONS.items():
        for name, s in o.items():
            C.check_option(name, s.default, node)
    # no option shadows a session setting
    flat = {f'{sec}.{k}' for sec, keys in C.SCHEMA.items() for k in keys}
    assert not flat & C.option_names()


def _set(node_name, client_node, executor, params):
    from rclpy.parameter_client import AsyncParameterClient
    cli = AsyncParameterClient(client_node, node_name)
    assert spin_until(executor, lambda: cli.services_are_ready(), 10.0)
    fut = cli.set_parameters(params)
    assert spin_until(executor, fut.done, 10.0)
    return fut.result().results


@pytest.mark.parametrize('name,value,why', [
    ('safe_damping', -1.0, 'safe_damping'),                     # below its range
    ('watchdog_hold_periods', 20000, 'watchdog_hold_periods'),  # above its range
    ('watchdog_periods', 0, 'watchdog_periods'),
    ('diagnostics_period', 0.5, 'read-only'),                   # read-only at run time
    ('rt.priority', 10, 'read-only'),
])
def test_a_parameter_client_is_refused_out_of_range_option_values(executor, ros_context, name,
                                                                  value, why):
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from ulel_sim.plant_node import PlantSim
    plant = PlantSim(context=ros_context)
    cli = Node('param_probe', context=ros_context)
    executor.add_node(plant)
    executor.add_node(cli)
    before = plant.get_parameter(name).value
    (res,) = _set('plant_sim', cli, executor, [Parameter(name, value=value)])
    assert not res.successful and why in res.reason, res.reason
    assert plant.get_parameter(name).value == before
    # an in-range change in the safer direction is taken (and reaches the supervisor)
    if name == 'safe_damping':
        (res,) = _set('plant_sim', cli, executor, [Parameter(name, value=2.0)])
        assert res.successful, res.reason
        assert plant.get_parameter(name).value == 2.0
        assert plant.sup.cfg.safe_damping == 2.0          # through sup.reconfigure
    if name == 'watchdog_hold_periods':
        (res,) = _set('plant_sim', cli, executor, [Parameter(name, value=1)])
        assert res.successful, res.reason
        assert plant.sup.cfg.watchdog_hold_periods == 1
        (res,) = _set('plant_sim', cli, executor, [Parameter(name, value=2)])
        assert not res.successful and 'only be lowered' in res.reason, res.reason


def test_recorder_refuses_a_bad_choice_and_range(executor, ros_context, tmp_path):
    from rclpy.parameter import Parameter

    from ulel_session.recorder_node import SessionRecorder
    with pytest.raises(Exception, match='compression'):
        SessionRecorder(context=ros_context, parameter_overrides=[
            Parameter('output_dir', value=str(tmp_path / 'b')),
            Parameter('compression', value='gzip')])
    rec = SessionRecorder(context=ros_context, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path / 'c'))])
    try:
        res = rec.set_parameters([Parameter('drain_timeout_s', value=-1.0)])[0]
        assert not res.successful and 'drain_timeout_s' in res.reason
    finally:
        rec.close()
        rec.destroy_node()


@pytest.mark.parametrize('sets,key', [
    (['bridge.response_timeout=abc'], 'bridge.response_timeout'),
    (['drives.elbow.direction=5'], 'drives.elbow.direction'),
    (['bridge.torque_mode=velocity'], 'bridge.torque_mode'),
    (['rt.gc=never'], 'rt.gc'),
    (['bridge.no_such_key=1'], 'bridge.no_such_key'),
])
def test_the_plan_refuses_a_bad_node_option(sets, key):
    from ulel_session.plan import UsageError, plan
    argv = ['--controller', 'classic']
    for s in sets:
        argv += ['--set', s]
    with pytest.raises(UsageError) as exc:
        plan(argv)
    assert len(str(exc.value).splitlines()) == 1 and key in str(exc.value), exc.value


def test_the_plan_passes_a_good_node_option_on(tmp_path):
    from ulel_session.plan import plan
    p = plan(['--controller', 'classic', '--set', 'bridge.response_timeout=0.002',
              '--set', 'rt.priority=20'], out=tmp_path)
    argv = p.commands['st_smc_controller']
    assert 'bridge.response_timeout:=0.002' in argv and 'rt.priority:=20' in argv


def test_load_config_checks_options_in_a_params_file_per_node(tmp_path):
    files = C.profile_files('paper', 'none', 'classic')
    good = tmp_path / 'good.yaml'
    good.write_text('hardware_bridge:\n  ros__parameters:\n    bridge:\n      torque_mode: current\n'
                    'st_smc_controller:\n  ros__parameters:\n    rt:\n      priority: 40\n'
                    'pso_gain_server:\n  ros__parameters:\n    rt:\n      priority: 20\n')
    factory.load_config(files + [good])               # per-node values may differ
    for body, key in (('hardware_bridge:\n  ros__parameters:\n    can:\n      bitrate: 5\n',
                       'can.bitrate'),
                      ('plant_sim:\n  ros__parameters:\n    bridge:\n      eds_path: x\n',
                       'bridge.eds_path'),       # not an option of plant_sim
                      ('/**:\n  ros__parameters:\n    watchdog_hold_periods: many\n',
                       'watchdog_hold_periods')):
        bad = tmp_path / 'bad.yaml'
        bad.write_text(body)
        with pytest.raises(C.ConfigError, match=key.replace('.', r'\.')) as exc:
            factory.load_config(files + [bad])
        assert str(bad) in str(exc.value) and '\n' not in str(exc.value)


def _script(name):
    exe = shutil.which(name, path=str(Path(sys.executable).parent))
    assert exe, name
    return exe


@pytest.mark.parametrize('script,args,key', [
    ('st_smc_controller', ['-p', 'controller.lambda:=abc'], 'controller.lambda'),
    ('plant_sim', ['-p', 'watchdog_hold_periods:=abc'], 'watchdog_hold_periods'),
    ('plant_sim', ['-p', 'safe_damping:=-3.0'], 'safe_damping'),
    ('session_recorder', ['-p', 'compression:=gzip'], 'compression'),
])
def test_console_script_refuses_a_wrongly_typed_override(tmp_path, script, args, key):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    extra = ['-p', f'output_dir:={tmp_path / "bag"}'] if script == 'session_recorder' else []
    r = subprocess.run([_script(script), '--ros-args', *args, *extra], env=env,
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(lines) == 1 and key in lines[0] and lines[0].startswith(f'{script}: error:'), \
        lines


def test_console_script_refuses_a_string_in_a_params_file(tmp_path):
    f = tmp_path / 'p.yaml'
    f.write_text('st_smc_controller:\n  ros__parameters:\n    controller:\n      z_max: big\n')
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    r = subprocess.run([_script('st_smc_controller'), '--ros-args', '--params-file', str(f)],
                       env=env, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and 'controller.z_max' in lines[0], r.stderr


def test_runtime_rules_name_schema_keys_or_node_options_and_ranges_are_real():
    flat = {f'{sec}.{k}' for sec, keys in C.SCHEMA.items() for k in keys}
    for name in C.RUNTIME_RULES:
        assert name in flat or name in C.option_names(), name
    # the PSO and Shtessel fields have ranges of their own, not one blanket 0..1e6
    for sec in ('pso', 'shtessel'):
        spans = {(s.lo, s.hi) for s in C.SCHEMA[sec].values() if s.lo is not None}
        assert len(spans) > 2, (sec, spans)
    with pytest.raises(C.ConfigError, match=r'shtessel\.epsilon'):
        factory.load_config(C.profile_files('paper', 'none', 'shtessel'), {'shtessel.epsilon': 50.0})
    # ulel-batch's --set path refuses a bad node option like a bad setting
    with pytest.raises(C.ConfigError, match=r'--set can\.bitrate'):
        factory.load_config(C.profile_files('paper', 'none', 'classic'), {'can.bitrate': 5})
