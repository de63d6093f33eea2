"""The plan of a session (data): :func:`plan` checks every setting and says what will run.

One function below ``ulel-batch`` (which needs only :attr:`Plan.cfg`) and the launcher
(:mod:`ulel_session.launch`, which starts :attr:`Plan.commands`): the same profile files,
the same ``--set`` overrides, the same checks, so a setting refused by one is refused by the
other with the same one-line reason. Nothing is started, written or reserved here.

A :class:`Plan` holds: the checked config (``cfg``), the parameter files and the ``-p``
overrides every node gets, the session info the recorder stores, the nodes in start order
and their processes (containers in lockstep), the extra ``--param`` options per node, the
ROS domain (None: reserved by the launcher at start), and the session's outputs
(``out/logs``, ``out/pids``, ``out/bag``, ``out/summary.json``, ``out/outcome.json``).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import config as C
from . import factory

PROG = 'session.sh'

PLANT, BRIDGE = 'plant_sim', 'hardware_bridge'
RECORDER, LIVE, PSO = 'session_recorder', 'live_view', 'pso_gain_server'
CONTAINER = 'ulel_container'
REFERENCE, CONTROLLER = 'reference_generator', 'st_smc_controller'
LIVE_PORT = 8765
#: the plant side's own record in the session folder (ulel_sim.plant_record.FILE_NAME)
PLANT_RECORD = 'plant_record.bin'


class UsageError(ValueError):
    """A bad argument or setting (one line; exit 2, nothing started)."""


def bin_dir() -> Path:
    """Where the node console scripts are: beside this interpreter (the venv's bin/)."""
    return Path(sys.executable).parent


def ros_value(v) -> str:
    """A value as the ROS command line (``-p name:=value``) parses it: YAML, with floats
    kept as floats (``1.0``, not ``1``) and strings quoted where YAML would split them."""
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return '[' + ','.join(ros_value(float(x) if isinstance(x, int) else x) for x in v) + ']'
    if isinstance(v, str):
        import yaml
        try:
            plain = bool(v) and ',' not in v and yaml.safe_load(v) == v
        except yaml.YAMLError:
            plain = False
        # quoted wherever YAML would read another value or type ('1', 'true', '', 'a: b')
        return v if plain else "'" + v.replace("'", "''") + "'"
    return str(v)


# ------------------------------------------------------------------------ settings

#: ``controller.observer_gain`` of a bridge session unless given: the drives' measurements
#: are quantised (encoder counts, integer motor rpm), and the residual-acceleration observer
#: differentiates the velocity, so at the default 1 their steps reached the torque (lockstep
#: bridge, adaptive, 30 s: TV(u) 0.89x, 0.99x classic; 0.54x, 0.57x with 0.25 at the same
#: RMS e, 0.23-0.27x classic)
BRIDGE_OBSERVER_GAIN = 0.25


def session_config(scenario, controller, subject, duration=None, seed=None,
                   initial_gains=None, sets=None, extra_files=(), bridge=False):
    """Load the config of a session from its profile names and overrides.

    ``controller.delay_samples`` is resolved from the plant side the session runs
    (:func:`~ulel_session.factory.resolve_delay`; ``bridge``: the CANopen bridge's SYNC);
    a bridge session's ``controller.observer_gain`` is :data:`BRIDGE_OBSERVER_GAIN` unless
    it was given (``--set``, or a file's value other than the default).
    """
    files = C.profile_files(scenario, subject, controller) + list(extra_files)
    s = dict(sets or {})
    if duration is not None:
        s['session.duration'] = float(duration)
    if seed is not None:
        s['session.seed'] = int(seed)
    if initial_gains is not None:
        s['controller.initial_gains'] = initial_gains
    cfg = factory.load_config(files, s)
    from .factory import resolve_delay
    resolve_delay(cfg, bridge=bridge, explicit='controller.delay_samples' in s)
    c = cfg['controller']
    if bridge and 'controller.observer_gain' not in s and \
            c['observer_gain'] == C.SCHEMA['controller']['observer_gain'].default:
        c['observer_gain'] = BRIDGE_OBSERVER_GAIN
    return cfg


def check_start(cfg, arg='--initial-gains'):
    """Refuse explicit adaptive start gains outside the feasible set (instead of the silent
    projection the controller would apply), naming the bound."""
    spec = cfg['controller']['initial_gains']
    if cfg['controller']['mode'] != 'adaptive' or spec in ('good', 'bad'):
        return
    theta = np.array([float(x) for x in str(spec).split(',')])
    why = factory.gain_bounds(cfg).violation(theta)
    if why is not None:
        fixed = ','.join(f'{x:.4g}' for x in factory.gain_bounds(cfg).project(theta))
        raise C.ConfigError(f'{arg} {spec}: not a feasible start ({why}; see gains.* in '
                            f'config/ulel.yaml); the controller would silently use {fixed}')


def settings_parser(prog: str = PROG) -> argparse.ArgumentParser:
    """The settings of one session as the launcher's callers give them (``--controller``,
    ``--scenario``, ``--subject``, ``--duration``, ``--seed``, ``--initial-gains``,
    ``--realtime``, ``--set k=v``, ``--config FILE``); a bad flag raises UsageError."""
    ap = argparse.ArgumentParser(prog=prog, add_help=False)

    def error(m):
        raise UsageError(f'{prog}: error: {m}')
    ap.error = error
    ap.add_argument('--scenario', default='paper')
    ap.add_argument('--subject', default='none')
    ap.add_argument('--controller', default='adaptive')
    ap.add_argument('--duration', type=float, default=None)
    ap.add_argument('--seed', type=int, default=None)
    ap.add_argument('--initial-gains', default=None)
    ap.add_argument('--realtime', action='store_true')
    ap.add_argument('--set', action='append', default=[])
    ap.add_argument('--config', action='append', default=[])
    return ap


# ------------------------------------------------------------------------ the plan

@dataclass
class Plan:
    """What :func:`plan` checked and what a session of it runs (see the module docstring)."""
    cfg: dict
    files: list[str]
    overrides: dict                        # {section.key: value}, -p of every node
    info: dict                             # the session info the recorder stores
    nodes: list[str]                       # start order: recorder, live view, ..., plant
    groups: list[list[str]]                # processes in start order (a container: >1)
    node_params: dict = field(default_factory=dict)    # {node or '*': {name: value}}
    out: Path | None = None
    record: bool = True
    bridge: str | None = None
    live_port: int | None = None
    max_miss_rate: float = 0.01
    domain_id: int | None = None
    prog: str = PROG
    bin_dir: Path = field(default_factory=bin_dir)

    @property
    def realtime(self) -> bool:
        return bool(self.cfg['session']['realtime'])

    @property
    def dt(self) -> float:
        return float(self.cfg['session']['dt'])

    @property
    def steps(self) -> int:
        return int(round(self.cfg['session']['duration'] / self.dt))

    @property
    def controller(self) -> str:
        return self.info['controller']

    @property
    def plant(self) -> str:
        return BRIDGE if self.bridge else PLANT

    def path(self, what: str) -> Path:
        """An output of the session: ``logs``, ``pids``, ``bag``, ``summary.json``,
        ``outcome.json``, ``recorder_params.yaml``, ``plant_record.bin`` (below
        :attr:`out`)."""
        return Path(self.out) / what

    def aliases(self) -> dict[str, list[str]]:
        """``{process name: the other nodes it runs}`` (:attr:`groups`)."""
        return {g[0]: g[1:] for g in self.groups}

    @property
    def commands(self) -> dict[str, list[str]]:
        """``{process name: argv}`` in start order: the console script of the node (or the
        container of a group), ``--ros-args`` with the files and overrides, each node's own."""
        common = ['--ros-args']
        for f in self.files:
            common += ['--params-file', str(f)]
        for k, v in self.overrides.items():
            common += ['-p', f'{k}:={ros_value(v)}']
        common += ['-p', 'exit_on_done:=true']
        if self.record:
            common += ['-p', 'expect_recorder:=true']
        cmds = {}
        for group in self.groups:
            name = group[0]
            if len(group) > 1:
                argv = [str(self.bin_dir / CONTAINER), '--nodes', ','.join(group)] + common
            else:
                argv = [str(self.bin_dir / name)] + common
            if name == RECORDER:
                argv += ['--params-file', str(self.path('recorder_params.yaml')),
                         '-p', f'output_dir:={self.path("bag")}', '-p', 'bag_name:=session']
            elif name == LIVE:
                argv += ['-p', f'port:={self.live_port}']
            elif name == BRIDGE:                 # its container's other nodes lack these
                # managed node: configure + activate at its start (refused: it exits 4
                # naming why); the session's end deactivates it (quick stop, torque off)
                argv += ['-p', f'{BRIDGE}:virtual_drives:=true',
                         '-p', f'{BRIDGE}:autostart:=true']
            # every node of the process, then each node's own (node:name:=value)
            for k, v in self.node_params.get('*', {}).items():
                argv += ['-p', f'{k}:={ros_value(v)}']
            for node in group:
                if node == self.plant and self.out is not None:
                    # its own account of what it applied, whatever the recorder does
                    argv += ['-p', f'{node}:record_file:={self.path(PLANT_RECORD)}']
                for k, v in self.node_params.get(node, {}).items():
                    argv += ['-p', f'{node}:{k}:={ros_value(v)}']
                # the settings again as this node's own: a parameter file's node section
                # (config/ulel.yaml's plant_sim: plant.velocity_noise_std, ...) outranks a
                # global -p, so a --set of such a key would not reach the node otherwise
                secs = C.NODE_SECTIONS.get(node, ())
                for k, v in self.overrides.items():
                    if k.split('.', 1)[0] in secs:
                        argv += ['-p', f'{node}:{k}:={ros_value(v)}']
            cmds[name] = argv
        return cmds

    def recorder_params(self) -> dict:
        """The recorder's parameter file: the session info as JSON."""
        return {RECORDER: {'ros__parameters': {'session_info': json.dumps(self.info)}}}


def node_names(controller: str, plant: str, record: bool, live: bool) -> list[str]:
    """The nodes in start order (recorder and live view first, the plant last)."""
    names = [RECORDER] if record else []
    if live:
        names.append(LIVE)
    names += [REFERENCE, CONTROLLER]
    if controller == 'adaptive':
        names.append(PSO)
    return names + [plant]


def process_groups(names: list[str], plant: str, compose: bool) -> list[list[str]]:
    """The node processes in start order, each a list of node names: one node a process,
    or (``compose``) the controller with the PSO server and the plant with the reference
    generator, each pair one container process."""
    if not compose:
        return [[n] for n in names]
    ctl = [n for n in (CONTROLLER, PSO) if n in names]
    pair = [plant, REFERENCE]
    return [[n] for n in names if n not in ctl + pair] + [ctl, pair]


def _check_node_params(node_params: dict, names: list[str], prog: str):
    """Every ``node_params`` node is started by this session, and has the option."""
    for node, opts in node_params.items():
        for name in opts:
            if node == '*':
                if not any(name in C.NODE_OPTIONS.get(n, {}) for n in names):
                    raise UsageError(f'{prog}: error: --param *:{name}: no node of this '
                                     f'session has it')
                continue
            if node not in names:
                raise UsageError(f'{prog}: error: --param {node}:{name}: {node} is not '
                                 f'started in this session (nodes: {", ".join(names)})')
            if name not in C.NODE_OPTIONS.get(node, {}):
                raise UsageError(f'{prog}: error: --param {node}:{name}: not an option of '
                                 f'{node}')


def plan(args, *, out=None, record=True, bridge=None, live_port=None, info=None,
         max_miss_rate=0.01, domain_id=None, node_params=None, compose=True, prog=PROG,
         bins=None) -> Plan:
    """Check a session's settings and plan it; nothing starts, nothing is written.

    Parameters
    ----------
    args : argparse.Namespace or list of str
        The settings (:func:`settings_parser`; a list is parsed with it).
    out : path or None
        The session directory (outputs below it); None for ``ulel-batch``.
    record, bridge, live_port, compose
        The recorder; ``'virtual'``: ``hardware_bridge`` on virtual drives instead of
        ``plant_sim`` (lockstep: one SYNC per step; ``--realtime``: the bus clock); the live
        view's port; lockstep containers.
    info : dict
        Added to the session info (``subject_id``, ``operator``, ``notes``).
    max_miss_rate : float
        Real time: the deadline-miss fraction above which the run is not a good one.
    domain_id : int or None
        The session's ROS domain; None: the launcher takes one at start.
    node_params : dict
        ``{node or '*': {name: value}}`` extra ``-p`` options (checked against the nodes).
    bins : path or None
        Where the node console scripts are (default :func:`bin_dir`).

    Raises
    ------
    UsageError
        With the one-line reason of the first bad setting.
    """
    if isinstance(args, (list, tuple)):
        args = settings_parser(prog).parse_args(list(args))
    if bridge not in (None, 'virtual'):
        raise UsageError(f"{prog}: error: --bridge: only 'virtual' is supported here, "
                         f"got '{bridge}'")
    if not 0.0 <= float(max_miss_rate) <= 1.0:
        raise UsageError(f'{prog}: error: --max-miss-rate: a fraction in [0, 1] (or a '
                         f'percentage like 1%), got {max_miss_rate}')
    if live_port is not None and not 1 <= int(live_port) <= 65535:
        raise UsageError(f'{prog}: error: --live: a port in 1..65535, got {live_port}')
    duration = getattr(args, 'duration', None)
    try:
        sets = C.parse_set(getattr(args, 'set', None) or [])
        if getattr(args, 'realtime', False):
            sets['session.realtime'] = True
        if duration is not None and not (math.isfinite(duration) and duration > 0):
            raise C.ConfigError(f'--duration: must be a positive number, got {duration}')
        files = C.profile_files(args.scenario, args.subject, args.controller) \
            + list(getattr(args, 'config', None) or [])
        cfg = session_config(args.scenario, args.controller, args.subject, duration,
                             getattr(args, 'seed', None), getattr(args, 'initial_gains', None),
                             sets, getattr(args, 'config', None) or (), bridge=bool(bridge))
        check_start(cfg)
    except C.ConfigError as exc:          # one line, whatever the YAML parser said
        raise UsageError(f'{prog}: error: {" ".join(str(exc).split())}') from None
    over = dict(sets)
    over['session.duration'] = cfg['session']['duration']
    over['session.seed'] = cfg['session']['seed']
    over['controller.initial_gains'] = cfg['controller']['initial_gains']
    over['session.realtime'] = cfg['session']['realtime']
    over['controller.delay_samples'] = cfg['controller']['delay_samples']   # resolved
    over['controller.observer_gain'] = cfg['controller']['observer_gain']   # resolved
    sinfo = factory.session_info(cfg, 'graph')
    if bridge:      # the plant side's delay is the bridge's SYNC, not plant_sim's setting
        sinfo['command_delay_samples'] = factory.plant_side_delay(cfg, bridge=True)
    extra = dict(info or {})
    for k in ('subject_id', 'operator', 'notes'):
        sinfo[k] = extra.get(k)
    sinfo.update({k: v for k, v in extra.items() if k not in sinfo})
    plant = BRIDGE if bridge else PLANT
    names = node_names(args.controller, plant, record, live_port is not None)
    node_params = dict(node_params or {})
    _check_node_params(node_params, names, prog)
    compose = compose and not cfg['session']['realtime']
    return Plan(cfg=cfg, files=[str(f) for f in files], overrides=over, info=sinfo,
                nodes=names, groups=process_groups(names, plant, compose),
                node_params=node_params, out=None if out is None else Path(out),
                record=record, bridge=bridge,
                live_port=None if live_port is None else int(live_port),
                max_miss_rate=float(max_miss_rate), domain_id=domain_id, prog=prog,
                bin_dir=Path(bins) if bins is not None else bin_dir())


# ------------------------------------------------------------------------ --param

def parse_param(text: str, prog: str = PROG) -> tuple[str, str, object]:
    """``NODE:NAME=VALUE`` (``--param``) -> ``(node, name, value)``: ``NODE`` a node name
    or ``*`` (every node of the session that has the option), ``NAME`` a node option
    (``config.NODE_OPTIONS``), ``VALUE`` parsed as YAML (as ``ros2 param set`` does) and
    checked against the option's type, range and choices. Raises :class:`UsageError`."""
    import yaml
    where = f'{prog}: error: --param {text!r}: '
    head, eq, raw = text.partition('=')
    node, colon, name = head.partition(':')
    node, name = node.strip(), name.strip()
    if not (eq and colon and node and name):
        raise UsageError(where + 'expected NODE:NAME=VALUE (e.g. plant_sim:writer_policy='
                         'refuse_only, or *:diagnostics_period=1.0)')
    if node != '*' and node not in C.NODE_OPTIONS:
        raise UsageError(where + f'unknown node {node!r} (known: '
                         f'{", ".join(C.NODE_OPTIONS)}, or *)')
    try:
        value = yaml.safe_load(raw) if raw.strip() else ''
    except yaml.YAMLError as exc:
        raise UsageError(where + f'value is not YAML ({str(exc).splitlines()[0]})') from None
    try:
        value = C.check_option(name, value, None if node == '*' else node)
    except C.ConfigError as exc:
        raise UsageError(where + str(exc)) from None
    return node, name, value


def node_params_of(texts) -> dict[str, dict]:
    """``plan(node_params=...)`` of ``--param`` texts (:func:`parse_param` each: a bad one
    raises :class:`UsageError` with its reason); a later value of a name wins."""
    out: dict[str, dict] = {}
    for text in texts:
        node, name, value = parse_param(text)
        out.setdefault(node, {})[name] = value
    return out
