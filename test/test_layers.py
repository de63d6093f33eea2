"""The layering of the packages (README, Design: "Layers that run one way"), checked on the
source with ``ast``: every import of every module, module-level and inside functions.

Layers, lowest first; a module may import its own layer and the ones below, never above:

0. pure cores: no ROS at all (no rclpy, no message package), no session application code.
1. config/schema, factories and the ROS wire contract (names, QoS, layouts, codecs, the bag
   library): ROS message types and ``rclpy.qos``/``rclpy.serialization`` only, no Node.
2. the node base and the nodes (rclpy Node, executors, parameters).
3. applications: batch, bag tools, analysis CLI, report, session prep, launch, demo.

Besides, no import cycle between modules (function-level imports included). A module that is
in no layer fails the test: a new module must be placed (in :data:`LAYERS`) when it is added.
"""
from __future__ import annotations

import ast
import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ('ulel_sim', 'ulel_control', 'ulel_pso', 'ulel_session', 'ulel_ident')

#: layer -> module name patterns (fnmatch); the first matching layer, lowest first, wins
LAYERS = {
    0: ['ulel_sim', 'ulel_sim.model', 'ulel_sim.wearer', 'ulel_sim.integrate',
        'ulel_sim.scenarios', 'ulel_sim.supervisor', 'ulel_sim.plant_record',
        'ulel_sim.hardware', 'ulel_sim.hardware.*',
        'ulel_control', 'ulel_control.st_smc', 'ulel_control.predictor', 'ulel_control.gains',
        'ulel_control.safety',
        'ulel_pso', 'ulel_pso.cost', 'ulel_pso.pso',
        'ulel_session', 'ulel_session.analysis', 'ulel_session.law_figures',
        'ulel_session.trace', 'ulel_session.outcome', 'ulel_session.rt', 'ulel_session.hotlog',
        'ulel_session.authority_core', 'ulel_session.provenance', 'ulel_session.stats',
        'ulel_session.foxglove_client',
        'ulel_ident', 'ulel_ident.*'],
    1: ['ulel_session.config', 'ulel_session.factory', 'ulel_session.wire',
        'ulel_session.nominal',
        'ulel_session.bag', 'ulel_session.bag.*', 'ulel_session.bag_trace'],
    2: ['ulel_session.node_base', 'ulel_session.graph', 'ulel_session.params',
        'ulel_session.authority', 'ulel_session.estop_waiter', 'ulel_session.rosenv',
        'ulel_session.gid_reader',
        'ulel_session.rcl_take', 'ulel_session.paced',
        'ulel_sim.plant_base', 'ulel_sim.plant_node', 'ulel_sim.hardware_node',
        'ulel_sim.bridge_lockstep', 'ulel_sim.bridge_lifecycle',
        'ulel_sim.reference_node', 'ulel_control.controller_node',
        'ulel_pso.gain_server_node', 'ulel_session.recorder_node', 'ulel_session.live_node',
        'ulel_session.container', 'ulel_session.operator_console', 'ulel_session.polling'],
    3: ['ulel_session.batch', 'ulel_session.batch_bag', 'ulel_session.bag_cli',
        'ulel_session.analyze_cli', 'ulel_session.compare', 'ulel_session.report',
        'ulel_session.report_figures',
        'ulel_session.plan', 'ulel_session.session_flow', 'ulel_session.launch',
        'ulel_session.launch_io', 'ulel_session.launch_nice', 'ulel_session.launch_cli',
        'ulel_session.demo',
        'ulel_session.warmup', 'ulel_session.cli', 'ulel_session.procs',
        'ulel_session.plot_layouts', 'ulel_session.foreign', 'ulel_session.identify_cli',
        'ulel_session.rig_cli'],
}
LAYER_NAMES = {0: 'pure core', 1: 'config/wire contract', 2: 'node', 3: 'application'}

#: rclpy modules the wire-contract layer may use (types, QoS, CDR): nothing that makes a Node
WIRE_RCLPY = ('rclpy.qos', 'rclpy.serialization', 'rclpy.duration', 'rclpy.time',
              'rclpy.type_support')
ROS_PREFIXES = ('rclpy', 'rosidl', 'rmw', 'rcl_interfaces', 'builtin_interfaces', 'rpyutils')


def is_ros(name: str) -> bool:
    """A ROS module: rclpy, the rosidl runtime, or a message/service package."""
    top = name.split('.')[0]
    return (top in ROS_PREFIXES or top.startswith('rosidl_') or top.endswith('_msgs')
            or top.endswith('_srvs') or top.endswith('_interfaces'))


def module_files(root: Path = ROOT, packages=PACKAGES) -> dict[str, Path]:
    """``{dotted module name: file}`` of every module of ``packages`` under ``root``."""
    out = {}
    for pkg in packages:
        for f in sorted((root / pkg).rglob('*.py')):
            parts = f.relative_to(root).with_suffix('').parts
            if parts[-1] == '__init__':
                parts = parts[:-1]
            out['.'.join(parts)] = f
    return out


def _type_checking_lines(tree) -> set[int]:
    """Lines of imports under ``if TYPE_CHECKING:`` (never executed)."""
    skip = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.If) and 'TYPE_CHECKING' in ast.unparse(n.test):
            for m in n.body:
                for x in ast.walk(m):
                    skip.add(getattr(x, 'lineno', -1))
    return skip


def imports_of(name: str, source: str, is_package: bool, internal) -> list[tuple[str, int]]:
    """``[(imported module, line)]`` of one module's source, every import statement anywhere
    (functions, methods, try blocks). Internal names resolve to the longest module of
    ``internal`` they name (``from .bag import BagError`` -> ``ulel_session.bag``); external
    ones stay as written (``from rclpy.qos import X`` -> ``rclpy.qos``; ``from rclpy import
    node`` -> ``rclpy.node``)."""
    tree = ast.parse(source)
    skip = _type_checking_lines(tree)
    found = []
    tops = {m.split('.')[0] for m in internal}
    for n in ast.walk(tree):
        if not isinstance(n, (ast.Import, ast.ImportFrom)) or n.lineno in skip:
            continue
        if isinstance(n, ast.Import):
            found += [(a.name, n.lineno) for a in n.names]
        elif isinstance(n, ast.ImportFrom):
            base = n.module or ''
            if n.level:
                pkg = name.split('.') if is_package else name.split('.')[:-1]
                pkg = pkg[:len(pkg) - (n.level - 1)]
                base = '.'.join(pkg + ([base] if base else []))
            for a in n.names:
                sub = f'{base}.{a.name}'
                if sub in internal or base == 'rclpy':
                    found.append((sub, n.lineno))
                else:
                    found.append((base, n.lineno))
    out = []
    for target, line in found:
        if target.split('.')[0] in tops:
            while target not in internal and '.' in target:
                target = target.rsplit('.', 1)[0]
        if (target, line) not in out:
            out.append((target, line))
    return out


def import_graph(root: Path = ROOT, packages=PACKAGES):
    """``{module: [(imported module, line, implicit)]}``; ``implicit`` marks the parent
    packages an import of ``a.b.c`` runs (``a``, ``a.b``) for importers outside them."""
    files = module_files(root, packages)
    graph = {}
    for name, f in files.items():
        edges = []
        for target, line in imports_of(name, f.read_text(), f.name == '__init__.py', files):
            if target == name:
                continue
            edges.append((target, line, False))
            if target in files:
                parts = target.split('.')
                for i in range(1, len(parts)):
                    parent = '.'.join(parts[:i])
                    if not (name == parent or name.startswith(parent + '.')):
                        edges.append((parent, line, True))
        graph[name] = edges
    return graph


def layer_of(name: str, layers=LAYERS):
    for layer in sorted(layers):
        if any(fnmatch.fnmatchcase(name, p) for p in layers[layer]):
            return layer
    return None


def layer_violations(graph, layers=LAYERS) -> list[str]:
    """One line per import against the layering (and per module in no layer)."""
    bad = []
    for mod, edges in sorted(graph.items()):
        lm = layer_of(mod, layers)
        if lm is None:
            bad.append(f'{mod}: in no layer (add it to LAYERS in test/test_layers.py)')
            continue
        for target, line, _implicit in edges:
            if target in graph:
                lt = layer_of(target, layers)
                if lt is not None and lt > lm:
                    bad.append(f'{mod}:{line} ({LAYER_NAMES[lm]}, layer {lm}) imports '
                               f'{target} ({LAYER_NAMES[lt]}, layer {lt})')
            elif is_ros(target):
                if lm == 0:
                    bad.append(f'{mod}:{line} (pure core, layer 0) imports ROS module {target}')
                elif lm == 1 and target.split('.')[0] == 'rclpy' and not any(
                        target == w or target.startswith(w + '.') for w in WIRE_RCLPY):
                    bad.append(f'{mod}:{line} (config/wire contract, layer 1) imports '
                               f'{target}: no Node below layer 2')
    return bad


def cycles(graph) -> list[list[str]]:
    """The import cycles between modules (implicit parent-package edges left out): one
    cycle ``[a, b, ..., a]`` per strongly connected component of more than one module."""
    succ = {m: sorted({t for t, _, imp in e if t in graph and not imp})
            for m, e in graph.items()}
    index, low, stack, on, comps = {}, {}, [], set(), []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in succ[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(set(comp))

    for v in sorted(succ):
        if v not in index:
            strong(v)
    out = []
    for comp in comps:                      # one concrete cycle through the component
        start = min(comp)
        seen = {start}
        prev = {start: None}
        frontier = [start]
        found = None
        while frontier and found is None:   # BFS back to start inside the component
            nxt = []
            for v in frontier:
                for w in succ[v]:
                    if w == start:
                        found = v
                        break
                    if w in comp and w not in seen:
                        seen.add(w)
                        prev[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        path = []
        v = found
        while v is not None:
            path.append(v)
            v = prev[v]
        out.append(path[::-1] + [start])
    return out


# ------------------------------------------------------------------------------- tests

def test_every_module_is_in_a_layer_and_imports_only_downwards():
    bad = layer_violations(import_graph())
    assert not bad, 'imports against the layering:\n' + '\n'.join(bad)


def test_no_import_cycle():
    found = cycles(import_graph())
    assert not found, 'import cycles:\n' + '\n'.join(' -> '.join(c) for c in found)


def test_the_graph_sees_every_module_and_function_level_imports():
    g = import_graph()
    assert {'ulel_session.wire', 'ulel_session.node_base', 'ulel_session.factory',
            'ulel_sim.supervisor', 'ulel_control.controller_node'} <= set(g)
    # warmup imports batch inside a function only: the walker must see it
    assert 'ulel_session.batch' in {t for t, _, _ in g['ulel_session.warmup']}
    # parent packages run by an import are edges too (ulel_session.bag.cdr runs bag/__init__)
    rec = {(t, imp) for t, _, imp in g['ulel_session.recorder_node']}
    assert ('ulel_session.bag.cdr', False) in rec and ('ulel_session.bag', False) in rec
    plant = {(t, imp) for t, _, imp in g['ulel_sim.plant_base']}
    assert ('ulel_session.config', False) in plant and ('ulel_session', True) in plant


SYNTHETIC = {
    'pkg/__init__.py': '',
    'pkg/core.py': 'import math\n\ndef f():\n    from . import app   # a function-level back-import\n',
    'pkg/wire.py': 'from rclpy.qos import QoSProfile\n',
    'pkg/base.py': 'from rclpy.node import Node\nfrom . import wire\n',
    'pkg/leaky.py': 'from .wire import QoSProfile\nimport rclpy\n',
    'pkg/app.py': 'from pkg import core, base\n',
    'pkg/ros_core.py': 'def g():\n    from std_msgs.msg import Bool\n',
    'pkg/stray.py': '',
}
SYN_LAYERS = {0: ['pkg', 'pkg.core', 'pkg.ros_core'], 1: ['pkg.wire', 'pkg.leaky'],
              2: ['pkg.base'], 3: ['pkg.app']}


@pytest.fixture
def synthetic(tmp_path):
    for rel, text in SYNTHETIC.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    return import_graph(tmp_path, ('pkg',))


def test_checker_fails_on_a_back_import_ros_in_a_core_and_a_node_in_the_contract(synthetic):
    bad = layer_violations(synthetic, SYN_LAYERS)
    text = '\n'.join(bad)
    assert 'pkg.core:4 (pure core, layer 0) imports pkg.app (application, layer 3)' in text
    assert 'pkg.ros_core:2 (pure core, layer 0) imports ROS module std_msgs.msg' in text
    assert 'pkg.leaky:2 (config/wire contract, layer 1) imports rclpy' in text
    assert 'pkg.stray: in no layer' in text
    # the allowed ones are not reported: wire -> rclpy.qos, base -> rclpy.node, app -> core
    assert not any(b.startswith(('pkg.wire', 'pkg.base', 'pkg.app')) for b in bad)
    assert len(bad) == 4


def test_checker_reports_the_cycle(synthetic):
    assert cycles(synthetic) == [['pkg.app', 'pkg.core', 'pkg.app']]
    acyclic = {'a': [('b', 1, False)], 'b': [('c', 1, False)], 'c': []}
    assert cycles(acyclic) == []
    three = {'a': [('b', 1, False)], 'b': [('c', 1, False)], 'c': [('a', 1, False)]}
    assert cycles(three) == [['a', 'b', 'c', 'a']]
    # a package __init__ and its submodule are no cycle through the implicit parent edge
    implicit = {'p': [('p.m', 1, False)], 'p.m': [('p', 1, True)]}
    assert cycles(implicit) == []
