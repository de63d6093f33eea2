"""One way of doing each thing, held by checks of the source and by the nodes themselves:

* node options come from their Setting in ``config.NODE_OPTIONS`` only: every
  ``params.local(...)`` call passes the option's name and nothing else (no default, range or
  description that could drift from the schema), and every name it passes is declared there;
* the e-stop readers of every node are made by ``authority.EstopReaders`` (nobody builds
  /estop readers of their own or reaches into its private members);
* live parameter checks go through ``NodeConfig.add_check`` (no node adds an on-set callback
  of its own), and a refusal of a node's own check reaches the caller naming the reason;
* the polling nodes (recorder, live view) run on ``polling.PollingNode`` and
  ``rosenv.run_node``: no import of another node module, no literal topic name, no
  swallowed import error, no ``getattr`` fallback.
Each source check has a twin showing it fails on a file that breaks the rule.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest
from conftest import profile_cli

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ('ulel_sim', 'ulel_control', 'ulel_pso', 'ulel_session', 'ulel_ident')


def _sources():
    for pkg in PACKAGES:
        yield from sorted((ROOT / pkg).rglob('*.py'))


def _tree(f):
    return ast.parse(Path(f).read_text(), str(f))


def _rel(f):
    try:
        return str(Path(f).relative_to(ROOT))
    except ValueError:
        return str(f)


# ------------------------------------------------------------------ node options

def local_calls_with_extras(files) -> list[str]:
    """``file:line`` of every ``X.local(...)`` call with anything but one positional name."""
    out = []
    for f in files:
        for node in ast.walk(_tree(f)):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr == 'local'
                    and (len(node.args) != 1 or node.keywords)):
                out.append(f'{_rel(f)}:{node.lineno}')
    return out


def local_names(files) -> set[str]:
    """The literal option names passed to ``X.local('name')`` (f-strings left out)."""
    out = set()
    for f in files:
        for node in ast.walk(_tree(f)):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr == 'local' and len(node.args) == 1
                    and isinstance(node.args[0], ast.Constant)):
                out.add(node.args[0].value)
    return out


def test_node_options_are_declared_from_the_schema_only():
    from ulel_session import config as C
    assert local_calls_with_extras(_sources()) == []
    declared = {n for opts in C.NODE_OPTIONS.values() for n in opts}
    names = local_names(_sources())
    assert {'expect_recorder', 'watchdog_periods', 'start_timeout'} <= names
    assert names - declared == set()


def test_the_option_check_can_fail(tmp_path):
    bad = tmp_path / 'bad.py'
    bad.write_text("x = p.local('diagnostics_period', 0.5, 'wall period', 0.01, 60.0)\n"
                   "y = p.local('exit_on_done')\n")
    assert local_calls_with_extras([bad]) == [f'{bad}:1']


def test_node_config_local_takes_the_name_only():
    import inspect

    from ulel_session.params import NodeConfig
    assert list(inspect.signature(NodeConfig.local).parameters) == ['self', 'name']


# ------------------------------------------------------------------ e-stop readers

def estop_reader_breaches(files) -> list[str]:
    """``file:line`` outside authority.py of a reader made on /estop (an ``ESTOP`` name or
    the literal ``'/estop'`` among a call's arguments of ``create_subscription``,
    ``GidReader`` or ``create_gid_subscription``), or of a private member of an
    ``estop`` object used (``x.estop._on_msg``)."""
    makers = {'create_subscription', 'GidReader', 'create_gid_subscription'}
    out = []
    for f in files:
        if Path(f).name == 'authority.py':
            continue
        for node in ast.walk(_tree(f)):
            if isinstance(node, ast.Call):
                fn = node.func
                name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, 'id', '')
                if name in makers and any(
                        (isinstance(a, ast.Attribute) and a.attr == 'ESTOP')
                        or (isinstance(a, ast.Name) and a.id == 'ESTOP')
                        or (isinstance(a, ast.Constant) and a.value == '/estop')
                        for a in node.args):
                    out.append(f'{_rel(f)}:{node.lineno}')
            if (isinstance(node, ast.Attribute) and node.attr.startswith('_')
                    and isinstance(node.value, ast.Attribute) and node.value.attr == 'estop'):
                out.append(f'{_rel(f)}:{node.lineno}')
    return sorted(set(out))


def test_every_node_makes_its_estop_readers_one_way():
    assert estop_reader_breaches(_sources()) == []


def test_the_estop_check_can_fail(tmp_path):
    bad = tmp_path / 'bad.py'
    bad.write_text('r = GidReader(self, Bool, G.ESTOP, self.estop._on_msg, qos)\n')
    assert estop_reader_breaches([bad]) == [f'{bad}:1']


def test_the_plant_estop_readers_are_all_gid_readers(ros_context, executor):
    """The plant side's three /estop readers (one per writer QoS) are GID readers, so a
    stop latched before the executor ran is polled and attributed to its writer; the
    controller's transient-local one is a plain subscription."""
    from ulel_control.controller_node import StSmcController
    from ulel_session.gid_reader import GidReader
    from ulel_sim.plant_node import PlantSim
    _, cli = profile_cli('paper', 'none', 'classic')
    plant, ctl = PlantSim(context=ros_context, cli_args=cli), \
        StSmcController(context=ros_context, cli_args=cli)
    try:
        assert len(plant.estop.readers) == 3
        assert all(isinstance(r, GidReader) for r in plant.estop.readers.values())
        kinds = {n: isinstance(r, GidReader) for n, r in ctl.estop.readers.items()}
        assert kinds == {'reliable_transient_local': False, 'reliable_volatile': True,
                         'best_effort_volatile': True}
    finally:
        plant.destroy_node()
        ctl.destroy_node()


# ------------------------------------------------------------------ live parameter checks

def own_set_callbacks(files) -> list[str]:
    """``file:line`` outside params.py of ``add_on_set_parameters_callback`` (the one
    mechanism is ``NodeConfig.add_check``)."""
    out = []
    for f in files:
        if Path(f).name == 'params.py':
            continue
        for node in ast.walk(_tree(f)):
            if (isinstance(node, ast.Attribute)
                    and node.attr in ('add_on_set_parameters_callback',
                                      'add_pre_set_parameters_callback')):
                out.append(f'{_rel(f)}:{node.lineno}')
    return out


def test_live_parameter_checks_go_through_add_check():
    assert own_set_callbacks(_sources()) == []


def test_the_set_callback_check_can_fail(tmp_path):
    bad = tmp_path / 'bad.py'
    bad.write_text('self.add_on_set_parameters_callback(self._check)\n')
    assert own_set_callbacks([bad]) == [f'{bad}:1']


@pytest.mark.parametrize('who', ['plant', 'controller'])
def test_a_refused_set_names_its_reason_on_both_sides(ros_context, who):
    """The node's own check (after the schema's) refuses, and the caller gets its reason:
    the plant's backend check and the controller's gain-bound check go the same way."""
    from rclpy.parameter import Parameter

    from ulel_control.controller_node import StSmcController
    from ulel_sim.plant_node import PlantSim
    _, cli = profile_cli('paper', 'none', 'classic')
    if who == 'plant':
        node = PlantSim(context=ros_context, cli_args=cli)
        node.backend_check = lambda trial, names: (
            f'plant.torque_limit: {trial["plant"]["torque_limit"]} refused by the backend'
            if 'plant.torque_limit' in names else None)
        name, value, why = 'plant.torque_limit', [30.0, 15.0], 'refused by the backend'
        before = node.cfg['plant']['torque_limit']
    else:
        node = StSmcController(context=ros_context, cli_args=cli)
        name, value, why = ('controller.classic_gains', [0.0, 0.0, 0.0, 0.0],
                            'outside the feasible set')
        before = node.cfg['controller']['classic_gains']
    try:
        res = node.set_parameters([Parameter(name, value=value)])[0]
        assert not res.successful
        assert res.reason.startswith(name) and why in res.reason, res.reason
        sec, key = name.split('.')
        assert node.cfg[sec][key] == before
        if who == 'plant':       # without the backend's refusal the same value is taken
            del node.backend_check
            assert node.set_parameters([Parameter(name, value=value)])[0].successful
            assert node.sup.cfg.torque_limit == (30.0, 15.0)
    finally:
        node.destroy_node()


# ------------------------------------------------------------------ polling nodes

POLLING = ('ulel_session/recorder_node.py', 'ulel_session/live_node.py')
TOPIC_NAMES = ('/joint_states', '/session/done', '/session/ready', '/estop', '/clock',
               '/torque_command', '/reference', '/gains', '/controller_state', '/diagnostics')


def polling_node_breaches(files) -> list[str]:
    """What a polling node module must not do: import another node module
    (``*_node``), hold a literal graph topic name, swallow an exception with ``pass``
    around an import, or read an attribute through ``getattr`` with a fallback."""
    out = []
    for f in files:
        tree = _tree(f)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or '').endswith('_node'):
                out.append(f'{_rel(f)}:{node.lineno}: imports {node.module}')
            if isinstance(node, ast.Constant) and node.value in TOPIC_NAMES:
                out.append(f'{_rel(f)}:{node.lineno}: literal {node.value}')
            if isinstance(node, ast.Try) and any(isinstance(n, (ast.Import, ast.ImportFrom))
                                                 for n in ast.walk(node)) \
                    and any(all(isinstance(s, ast.Pass) for s in h.body)
                            for h in node.handlers):
                out.append(f'{_rel(f)}:{node.lineno}: import error swallowed')
            if (isinstance(node, ast.Call) and getattr(node.func, 'id', '') == 'getattr'
                    and len(node.args) == 3):
                out.append(f'{_rel(f)}:{node.lineno}: getattr fallback')
    return out


def test_the_polling_nodes_hold_to_the_node_rules():
    assert polling_node_breaches([ROOT / f for f in POLLING]) == []
    from ulel_session.live_node import LiveView
    from ulel_session.polling import PollingNode
    from ulel_session.recorder_node import SessionRecorder
    assert issubclass(SessionRecorder, PollingNode) and issubclass(LiveView, PollingNode)


def test_the_polling_node_check_can_fail(tmp_path):
    bad = tmp_path / 'bad.py'
    bad.write_text('from .recorder_node import run_node\n'
                   'try:\n    from . import graph\nexcept Exception:\n    pass\n'
                   "fn = getattr(graph, 'qos_for', None)\n"
                   "n = counts.get('/joint_states', 0)\n")
    got = polling_node_breaches([bad])
    assert sorted(g.split(': ', 1)[1] for g in got) == [
        'getattr fallback', 'import error swallowed', 'imports recorder_node',
        'literal /joint_states'], got


# ------------------------------------------------------------------ config and factory

BUILDERS = ('model_params', 'subject', 'plant_params', 'nominal_params', 'scenario',
            'gain_bounds', 'pso_config', 'shtessel_params', 'joint_limits', 'session_info',
            'initial_gains', 'validate', 'load_config')


def test_config_keeps_the_schema_and_the_builders_live_next_to_the_factories():
    from ulel_session import config as C
    from ulel_session import factory
    assert [b for b in BUILDERS if hasattr(C, b)] == []
    assert all(callable(getattr(factory, b)) for b in BUILDERS)


def builder_calls_on_config(files) -> list[str]:
    """``file:line`` of every ``C.<builder>`` (``C``: the config alias) left after the move."""
    out = []
    for f in files:
        for node in ast.walk(_tree(f)):
            if (isinstance(node, ast.Attribute) and node.attr in BUILDERS
                    and isinstance(node.value, ast.Name) and node.value.id == 'C'):
                out.append(f'{_rel(f)}:{node.lineno}')
    return out


def test_nobody_asks_config_for_a_builder():
    files = list(_sources()) + [f for d in ('test', 'bench', 'scripts')
                                for f in sorted((ROOT / d).glob('*.py'))]
    assert builder_calls_on_config(files) == []


def test_the_builder_check_can_fail(tmp_path):
    bad = tmp_path / 'bad.py'
    bad.write_text('lim = C.joint_limits(cfg)\n')
    assert builder_calls_on_config([bad]) == [f'{bad}:1']


def long_modules(files, most: int = 800) -> list[str]:
    """``file: lines`` of every file over ``most`` lines."""
    out = []
    for f in files:
        n = len(Path(f).read_text().splitlines())
        if n > most:
            out.append(f'{_rel(f)}: {n}')
    return out


def test_no_module_over_800_lines():
    files = list(_sources()) + sorted((ROOT / 'bench').glob('*.py')) + sorted(
        (ROOT / 'test').glob('*.py'))
    assert long_modules(files) == []


def test_the_launcher_stays_under_500_lines():
    """The launcher is the session's run alone: its plan, flow, I/O, nice policy and
    command line are modules of their own."""
    assert long_modules([ROOT / 'ulel_session' / 'launch.py'], most=499) == []


def test_the_length_check_can_fail(tmp_path):
    bad = tmp_path / 'long.py'
    bad.write_text('x = 1\n' * 801)
    assert long_modules([bad]) == [f'{bad}: 801']


# ------------------------------------------------------------------ test helpers

#: helpers and fixtures of conftest.py that no test module may define again
SHARED_HELPERS = ('free_port', 'alive', 'spin_until', 'ros_context', 'executor',
                  'collect_graph_session')


def helper_copies(files) -> list[str]:
    """``file:line name`` of a function in ``files`` that is a conftest helper again (the
    name with or without a leading underscore)."""
    out = []
    for f in files:
        if Path(f).name == 'conftest.py':
            continue
        for node in ast.walk(_tree(f)):
            if isinstance(node, ast.FunctionDef) and node.name.lstrip('_') in SHARED_HELPERS:
                out.append(f'{_rel(f)}:{node.lineno} {node.name}')
    return out


def test_the_tests_share_one_set_of_helpers():
    assert helper_copies(sorted((ROOT / 'test').glob('*.py'))) == []


def test_the_helper_check_can_fail(tmp_path):
    bad = tmp_path / 'test_x.py'
    bad.write_text('def _free_port():\n    return 0\n\n\ndef _alive(pid):\n    return True\n')
    assert helper_copies([bad]) == [f'{bad}:1 _free_port', f'{bad}:5 _alive']
