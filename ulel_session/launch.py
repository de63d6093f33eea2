"""The one launcher of the node graph: ``scripts/session.sh``, ``demo.sh``, the benches, the tests.

:class:`Session` runs one session: it checks every setting first (``session_prep``, the same
checks as ``ulel-batch``), starts each node as its own process (the console scripts of the
venv, ``--ros-args --params-file ... -p ...``) with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
and a ``ROS_DOMAIN_ID`` of its own (:func:`~ulel_session.rosenv.reserve_domain_id` unless
given), logs in ``DIR/logs/<node>.log`` and PIDs in ``DIR/pids``; listens to ``/diagnostics``
and ``/session/done`` itself; waits until the plant ends the session; stops what is left by
PID (SIGINT, then SIGTERM, then SIGKILL), in the order controller / PSO / reference / live
view, then the plant, then the recorder once it has drained (issue 10.7: the plant's
reaction to a fault is in the bag); also on a failure and on Ctrl-C. Then it reads the
recording (``ulel-analyze`` -> ``DIR/summary.json``) and judges the run
(:mod:`ulel_session.outcome`), writing ``DIR/outcome.json``.

Exit codes (:attr:`Result.exit_code`, the code of ``session.sh``):

- 0: the session ran to its end and is a good run (a degraded one prints a warning line);
- 1: a node failed (named, with the tail of its log), or in real time a node the control
  can do without (the PSO server, the recorder) was lost: the session ran to its end
  degraded and says so;
- 2: a bad argument or setting; nothing was started;
- 3: the session ran to its end but is not a good run: the plant was in its safe state for a
  reason other than an e-stop, or (real time) deadline misses exceed ``--max-miss-rate``;
  the reason is one line;
- 130 / 143: interrupted by SIGINT / SIGTERM; every node was stopped.

Lower level: :class:`~ulel_session.procs.Children` (start with SIGINT/SIGTERM blocked until
the child can take them, own process group, stop by PID in order) serves the benches too.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import rosenv
from .outcome import assess, latched_at_end, session_quality
from .procs import Children

PROG = 'session.sh'
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_OUTCOME = 0, 1, 2, 3

PLANT, BRIDGE = 'plant_sim', 'hardware_bridge'
RECORDER, LIVE, PSO = 'session_recorder', 'live_view', 'pso_gain_server'
CONTAINER = 'ulel_container'
REFERENCE, CONTROLLER = 'reference_generator', 'st_smc_controller'
LIVE_PORT = 8765
#: Exit codes of a node stopped by the launcher (or finished) that are not a failure.
STOPPED_OK = (0, 130, 143)


class UsageError(ValueError):
    """A bad argument or setting (one line; exit 2, nothing started)."""


def bin_dir() -> Path:
    """Where the node console scripts are: beside this interpreter (the venv's bin/)."""
    return Path(sys.executable).parent


# ------------------------------------------------------------------------ the plan

@dataclass
class Plan:
    """What ``session_prep`` checked: parameter files, ``-p`` overrides, session info."""
    files: list[str]
    overrides: list[str]
    info: dict

    @property
    def realtime(self) -> bool:
        return bool(self.info.get('realtime'))

    @property
    def dt(self) -> float:
        return float(self.info['dt'])

    @property
    def steps(self) -> int:
        return int(round(self.info['duration'] / self.info['dt']))


def prepare(prep_args) -> Plan:
    """Check a session's settings exactly as ``ulel-batch`` does (``session_prep``).

    Raises :class:`UsageError` with its one-line reason on a bad setting.
    """
    from . import session_prep
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = session_prep.main(list(prep_args))
        except SystemExit as exc:            # argparse
            rc = exc.code
    if rc:
        msg = err.getvalue().strip().splitlines()
        raise UsageError(msg[-1] if msg else f'{PROG}: error: bad settings')
    parts = out.getvalue().split('--\n')
    files = [x for x in parts[0].splitlines() if x]
    overrides = [x for x in parts[1].splitlines() if x]
    return Plan(files, overrides, json.loads(parts[2]))


def _ros_value(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    return str(v)


# ------------------------------------------------------------------------ the session

@dataclass
class Result:
    """How a session ended (see the module docstring for :attr:`exit_code`)."""
    exit_code: int
    reason: str = ''                       # one line when exit_code != 0
    failed: list = field(default_factory=list)
    degraded: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    quality: dict = field(default_factory=dict)
    summary: dict | None = None
    diagnostics: dict = field(default_factory=dict)
    rc: dict = field(default_factory=dict)
    wall_s: float = float('nan')           # spawn of the first node to the plant's exit
    phases: dict = field(default_factory=dict)   # {phase: s since the launcher started}

    def as_json(self) -> dict:
        return {'exit_code': self.exit_code, 'reason': self.reason, 'failed': self.failed,
                'degraded': self.degraded, 'warnings': self.warnings,
                'quality': self.quality, 'exit_codes': self.rc,
                'phases_s': {k: round(v, 3) for k, v in self.phases.items()}}


class _Listener:
    """The launcher's own rclpy node: last /diagnostics values per node, /session/done."""

    def __init__(self, domain_id: int, setup=None):
        rosenv.ensure_ros_env()
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Int64

        from . import wire as G
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('ulel_launch', context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.values: dict[str, dict] = {}
        self.status: dict[str, tuple[int, str]] = {}
        self.done_steps = None
        self.node.create_subscription(DiagnosticArray, G.DIAGNOSTICS, self._on_diag,
                                      G.DIAGNOSTICS_QOS)
        self.node.create_subscription(Int64, G.SESSION_DONE, self._on_done, G.LATCHED_QOS)
        if setup is not None:
            setup(self.node)

    def _on_diag(self, msg):
        for st in msg.status:
            self.values.setdefault(st.name, {}).update({kv.key: kv.value for kv in st.values})
            self.status[st.name] = (st.level[0] if isinstance(st.level, bytes) else st.level,
                                    st.message)

    def _on_done(self, msg):
        self.done_steps = int(msg.data)

    def spin(self, timeout: float):
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            self.executor.spin_once(timeout_sec=max(0.0, min(left, 0.05)))
            if left <= 0:
                return

    def close(self):
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


class Session:
    """One session of the node graph; see the module docstring.

    Parameters
    ----------
    out : path
        Session directory (created): ``logs/``, ``pids``, ``bag/``, ``summary.json``,
        ``outcome.json``.
    prep_args : list of str
        ``session_prep`` arguments: ``--controller``, ``--scenario``, ``--subject``,
        ``--duration``, ``--seed``, ``--initial-gains``, ``--realtime``, ``--set k=v``.
    record : bool
        Start the recorder (``session_recorder``; the data writers wait for it).
    bridge : {None, 'virtual'}
        ``virtual``: ``hardware_bridge`` with virtual CANopen drives instead of
        ``plant_sim`` (lockstep: one SYNC per step; ``--realtime``: the 250 Hz bus clock).
    live_port : int or None
        Start the ``live_view`` node (contract 4) on this port.
    info : dict
        Added to the session info the recorder stores (``subject_id``, ``operator``,
        ``notes``).
    max_miss_rate : float
        Real time: the deadline-miss fraction above which the run is not a good one.
    domain_id : int or None
        ``ROS_DOMAIN_ID`` of the session; None: a free one reserved for this process.
    node_params : dict
        ``{node or '*': {name: value}}`` extra ``-p`` parameters.
    rlimits : dict
        ``{node: {resource.RLIMIT_*: limit}}`` set on that child after its start.
    listen : callable
        ``listen(node)`` gets the launcher's rclpy node before any child starts (extra
        subscriptions of a bench or a test; spun while the session runs).
    poll : callable
        ``poll(session)`` is called every 0.1 s while the plant runs (a bench samples CPU
        times there, a fault bench kills a node).
    quiet : bool
        No progress and no closing line on stderr.
    handle_signals : bool
        Take SIGINT/SIGTERM as "stop the session" (exit 130/143) instead of raising
        KeyboardInterrupt (the CLI does; in-process callers keep their own handling).
    compose : bool
        Lockstep only: run the controller with the PSO server, and the plant with the
        reference generator, as two containers (:mod:`ulel_session.container`; the nodes
        stay separate nodes) instead of one process per node. Never in real time.
    """

    def __init__(self, out, prep_args=(), *, record=True, bridge=None, live_port=None,
                 info=None, max_miss_rate=0.01, domain_id=None, node_params=None,
                 rlimits=None, listen=None, poll=None, quiet=True, handle_signals=False, prog=PROG,
                 drain_timeout=30.0, end_grace=5.0, fault_tail_s=0.5, warm=True, analyze=True,
                 compose=True):
        if bridge not in (None, 'virtual'):
            raise UsageError(f"{prog}: error: --bridge: only 'virtual' is supported here, "
                             f"got '{bridge}'")
        if not 0.0 <= float(max_miss_rate) <= 1.0:
            raise UsageError(f'{prog}: error: --max-miss-rate: a fraction in [0, 1] (or a '
                             f'percentage like 1%), got {max_miss_rate}')
        if live_port is not None and not 1 <= int(live_port) <= 65535:
            raise UsageError(f'{prog}: error: --live: a port in 1..65535, got {live_port}')
        self.prog = prog
        self.out = Path(out)
        self.prep_args = list(prep_args)
        self.record = record
        self.bridge = bridge
        self.live_port = None if live_port is None else int(live_port)
        self.extra_info = dict(info or {})
        self.max_miss_rate = float(max_miss_rate)
        self.domain_id = domain_id
        self.node_params = node_params or {}
        self.rlimits = rlimits or {}
        self.listen = listen
        self.poll = poll
        self.quiet = quiet
        self.handle_signals = handle_signals
        self.drain_timeout = drain_timeout
        self.end_grace = end_grace
        self.fault_tail_s = fault_tail_s
        self.warm = warm
        self.analyze = analyze
        self.compose = compose
        self.plan: Plan | None = None
        self.children: Children | None = None
        self.listener: _Listener | None = None
        self.controller = self._arg('--controller', 'adaptive')
        self.plant = BRIDGE if bridge else PLANT
        self._stop = None
        self._t0 = time.monotonic()
        #: when each phase of the session was reached, s after this launcher was made
        #: (outcome.json ``phases_s``): prepared, warm, spawned, running (the plant's
        #: first step), ended (/session/done), stopped (every node exited), analyzed
        self.phases: dict[str, float] = {}

    def _mark(self, phase: str):
        self.phases.setdefault(phase, time.monotonic() - self._t0)

    # -------------------------------------------------------------- set-up

    def _arg(self, flag, default):
        a = self.prep_args
        return a[a.index(flag) + 1] if flag in a and a.index(flag) + 1 < len(a) else default

    def say(self, msg: str):
        print(f'{self.prog}: {msg}', file=sys.stderr, flush=True)

    def prepare(self) -> Plan:
        """Check the settings (nothing starts on a bad one); the session info."""
        if self.plan is None:
            self.plan = prepare(self.prep_args)
            self._check_node_params()
            info = self.plan.info
            for k in ('subject_id', 'operator', 'notes'):
                info[k] = self.extra_info.get(k)
            info.update({k: v for k, v in self.extra_info.items() if k not in info})
        return self.plan

    def _check_node_params(self):
        """Every ``node_params`` node is started by this session, and has the option."""
        from . import config as C
        names = self.node_names()
        for node, opts in self.node_params.items():
            for name in opts:
                if node == '*':
                    if not any(name in C.NODE_OPTIONS.get(n, {}) for n in names):
                        raise UsageError(f'{self.prog}: error: --param *:{name}: no node of '
                                         f'this session has it')
                    continue
                if node not in names:
                    raise UsageError(f'{self.prog}: error: --param {node}:{name}: {node} is '
                                     f'not started in this session (nodes: '
                                     f'{", ".join(names)})')
                if name not in C.NODE_OPTIONS.get(node, {}):
                    raise UsageError(f'{self.prog}: error: --param {node}:{name}: not an '
                                     f'option of {node}')

    def node_names(self) -> list[str]:
        """The nodes in start order (recorder and live view first, the plant last)."""
        names = [RECORDER] if self.record else []
        if self.live_port is not None:
            names.append(LIVE)
        names += [REFERENCE, CONTROLLER]
        if self.controller == 'adaptive':
            names.append(PSO)
        return names + [self.plant]

    def process_groups(self) -> list[list[str]]:
        """The node processes in start order, each a list of node names: one node a
        process, or (:attr:`compose`, lockstep) the controller with the PSO server and the
        plant with the reference generator, each pair one container process."""
        names = self.node_names()
        if not self.compose or self.prepare().realtime:
            return [[n] for n in names]
        ctl = [n for n in (CONTROLLER, PSO) if n in names]
        plant = [self.plant, REFERENCE]
        return [[n] for n in names if n not in ctl + plant] + [ctl, plant]

    #: lockstep nice values of the nodes off the critical path of a step, set once the
    #: session runs (not during bring-up, where a niced process starts last and holds the
    #: barrier): the recorder (it takes what the others wrote; reliable keep-all holds it
    #: for it) and the reference generator (it runs ``reference_lead`` steps ahead). On
    #: 2 cores, at nice 0 they preempt the plant -> controller -> PSO chain on every
    #: message (40 s adaptive recorded: 3.0x -> 3.3x real time at nice 19). Never in real
    #: time: there the loop runs at SCHED_FIFO anyway, and a niced recorder under load
    #: would drop samples.
    LOCKSTEP_NICE = {RECORDER: 19, 'reference_generator': 10}

    def _renice_off_path(self):
        ch = self.children
        for name, nice in self.LOCKSTEP_NICE.items():
            if any(ch.same_process(name, n) for n in ch.procs if n != name):
                continue                  # a container's node: its process is on the path
            ch.renice(name, nice)

    def commands(self) -> dict[str, list[str]]:
        """``{node: argv}`` this session starts (after :meth:`prepare`)."""
        plan = self.prepare()
        common = ['--ros-args']
        for f in plan.files:
            common += ['--params-file', str(f)]
        for o in plan.overrides:
            common += ['-p', o]
        common += ['-p', 'exit_on_done:=true']
        if self.record:
            common += ['-p', 'expect_recorder:=true']
        cmds = {}
        for group in self.process_groups():
            name = group[0]
            if len(group) > 1:
                argv = [str(bin_dir() / CONTAINER), '--nodes', ','.join(group)] + common
            else:
                argv = [str(bin_dir() / name)] + common
            if name == RECORDER:
                argv += ['--params-file', str(self.out / 'recorder_params.yaml'),
                         '-p', f'output_dir:={self.out / "bag"}', '-p', 'bag_name:=session']
            elif name == LIVE:
                argv += ['-p', f'port:={self.live_port}']
            elif name == BRIDGE:                 # its container's other nodes lack it
                argv += ['-p', f'{BRIDGE}:virtual_drives:=true']
            # every node of the process, then each node's own (node:name:=value)
            for k, v in self.node_params.get('*', {}).items():
                argv += ['-p', f'{k}:={_ros_value(v)}']
            for node in group:
                for k, v in self.node_params.get(node, {}).items():
                    argv += ['-p', f'{node}:{k}:={_ros_value(v)}']
            cmds[name] = argv
        return cmds

    def aliases(self) -> dict[str, list[str]]:
        """``{process name: the other nodes it runs}`` (:meth:`process_groups`)."""
        return {g[0]: g[1:] for g in self.process_groups()}

    # -------------------------------------------------------------- run

    def run(self) -> Result:
        """:meth:`start`, :meth:`wait`; every child is stopped on the way out."""
        try:
            self.start()
            return self.wait()
        finally:
            self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _interrupted(self) -> int:
        return self._stop.signum if self._stop is not None else 0

    def start(self):
        """Check settings, warm the kernels, start every node (raises UsageError)."""
        if self.handle_signals:
            self._stop = rosenv.StopSignals()
        plan = self.prepare()
        self._mark('prepared')
        for name, argv in self.commands().items():
            if not Path(argv[0]).exists():
                flag = '--live: ' if name == LIVE else ''
                raise UsageError(f'{self.prog}: error: {flag}the {name} node is not installed '
                                 f'({argv[0]})')
        try:
            (self.out / 'logs').mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f'{self.prog}: error: --out: cannot create {self.out} ({exc})')
        if self.record:
            import yaml
            (self.out / 'recorder_params.yaml').write_text(yaml.safe_dump(
                {RECORDER: {'ros__parameters': {'session_info': json.dumps(plan.info)}}}))
        if self.domain_id is None:
            env_id = os.environ.get('ROS_DOMAIN_ID')
            self.domain_id = int(env_id) if env_id else rosenv.reserve_domain_id()
        if self.warm:
            # compile/load the numba kernels once, before several processes want them
            from .warmup import warm
            try:
                with open(self.out / 'logs' / 'warmup.log', 'w') as f:
                    f.write(f'warm-up {warm():.2f} s\n')
            except Exception as exc:
                raise RuntimeError(f'warm-up failed ({exc})') from exc
            self._mark('warm')
        if self._interrupted():
            return
        self.listener = _Listener(self.domain_id, self.listen)
        self.children = Children(self.out / 'logs', rosenv.ros_env(self.domain_id),
                                 self.out / 'pids')
        self.t_spawn = time.monotonic()
        aliases = self.aliases()
        for name, argv in self.commands().items():
            if self._interrupted():
                return
            self.children.spawn(name, argv, self.rlimits.get(name), aliases=aliases[name])
        self._mark('spawned')
        if not self.quiet:
            mode = 'real time' if plan.realtime else 'lockstep'
            self.say(f'{self.controller} on {plan.info["scenario"]} ({plan.info["subject"]}), '
                     f'{mode}, domain {self.domain_id}, out {self.out}')

    def _spin(self, dt=0.1):
        if self.listener is not None:
            self.listener.spin(dt)
        else:
            time.sleep(dt)

    def _stop_all(self):
        """Stop what still runs: controller side, the plant, then the recorder (drained)."""
        if self.children is None:
            return
        ch = self.children
        first = [n for n in (CONTROLLER, PSO, REFERENCE, LIVE) if n in ch.procs
                 and not ch.same_process(n, self.plant)]
        ch.stop(first, say=self.say, poll=self._spin_quick)
        ch.stop([self.plant], say=self.say, poll=self._spin_quick)
        if ch.alive(RECORDER):
            ch.wait_for([RECORDER], 0.5, self._spin_quick)     # what is in flight lands
        ch.stop([n for n in ch.procs], say=self.say, poll=self._spin_quick)

    def _spin_quick(self):
        if self.listener is not None:
            self.listener.spin(0.0)

    def close(self):
        """Stop every child still running (in order) and the listener; idempotent."""
        try:
            self._stop_all()
        finally:
            if self.listener is not None:
                self.listener.close()
                self.listener = None

    def _progress(self, last):
        if self.quiet:
            return last
        now = time.monotonic()
        if now - last < 2.0:
            return last
        k = int(float(self.listener.values.get(self.plant, {}).get('step', 0) or 0))
        n = self.plan.steps
        if k > 0:
            el = now - self.t_spawn
            print(f'\r{self.prog}: {self.controller} step {k}/{n} ({100 * k // n}%), '
                  f'{el:.0f}s elapsed, ~{el * (n - k) / k:.0f}s left   ', end='',
                  file=sys.stderr, flush=True)
        return now

    def wait(self) -> Result:
        """Wait until the plant ends the session (or a node fails / a stop signal); stop
        the rest in order; read the recording; judge the run."""
        ch, plan = self.children, self.plan
        if ch is None or self._interrupted():
            return self._interrupted_result()
        failed, degraded, finished = [], [], set()
        last = 0.0
        done_at, stuck = None, False
        reniced = plan.realtime
        while ch.alive(self.plant):
            self._spin(0.1)
            pv = self.listener.values.get(self.plant, {})
            if not reniced and pv.get('started') == 'True':
                reniced = True           # the session runs: off-path nodes yield
                self._renice_off_path()
            if 'running' not in self.phases and pv.get('started') == 'True':
                # the plant's first step: its wall_s counts from there (the report may
                # come late; its clock is this machine's monotonic one too)
                try:
                    since = max(0.0, float(pv.get('wall_s', 0.0)))
                except ValueError:
                    since = 0.0
                self.phases['running'] = time.monotonic() - self._t0 - since
            if self.listener.done_steps is not None:
                self._mark('ended')
                # the plant ended the session: it exits within its ack wait; one that keeps
                # running long after (seen once, at 100 % CPU) is stopped, the run degraded
                done_at = done_at or time.monotonic()
                if time.monotonic() - done_at > self.end_grace + self.drain_timeout:
                    self.say(f'warning: {self.plant} still running '
                             f'{time.monotonic() - done_at:.0f} s after it ended the session;'
                             f' stopping it (log: {ch.log_dir / (self.plant + ".log")})')
                    stuck = True
                    degraded.append(self.plant)
                    break
            if self._interrupted():
                return self._interrupted_result()
            for name in list(ch.procs):
                if ch.same_process(name, self.plant) or name in finished or ch.alive(name):
                    continue
                rc = ch.poll(name)
                finished.add(name)
                done = self.listener.done_steps is not None
                if rc == 0 and not done:
                    # a node that ended by itself with 0 saw /session/done; on a loaded
                    # machine the launcher's own listener may hear it a little later
                    deadline = time.monotonic() + self.end_grace
                    while (self.listener.done_steps is None and ch.alive(self.plant)
                           and time.monotonic() < deadline):
                        self._spin(0.05)
                    done = (self.listener.done_steps is not None
                            or (not ch.alive(self.plant) and ch.poll(self.plant) == 0))
                if rc == 0 and (name == RECORDER or done):
                    continue                       # ended by itself after the session
                if name == LIVE:
                    self.say(f'warning: {LIVE} exited with code {rc} (log: '
                             f'{ch.log_dir / (LIVE + ".log")}); the session goes on')
                    continue
                if plan.realtime and name == PSO:
                    self.say(f'warning: {PSO} exited with code {rc}; the controller holds '
                             f'its last gains, the session goes on')
                    degraded.append(name)
                    continue
                if plan.realtime and name == RECORDER:
                    self.say(f'warning: {RECORDER} exited with code {rc} (log: '
                             f'{ch.log_dir / (RECORDER + ".log")}); the control goes on, '
                             f'the rest of the session is not recorded')
                    degraded.append(name)
                    continue
                self.say(f'error: {name} exited with code {rc} before the session ended '
                         f'(log: {ch.log_dir / (name + ".log")})')
                print(ch.tail(name), file=sys.stderr)
                failed.append(name)
            if failed:
                break
            last = self._progress(last)
            self._live_url()
            if self.poll is not None:
                self.poll(self)
        self._mark('ended')            # (the plant's exit, when /session/done came later)
        if not self.quiet and last:
            print(file=sys.stderr)
        if failed and plan.realtime and ch.alive(self.plant):
            self._spin(self.fault_tail_s)    # the plant's reaction to the fault is recorded
        wall = time.monotonic() - self.t_spawn
        if not failed and not stuck:
            rc = ch.poll(self.plant)
            if rc != 0:
                self.say(f'error: {self.plant} exited with code {rc} (log: '
                         f'{ch.log_dir / (self.plant + ".log")})')
                print(ch.tail(self.plant), file=sys.stderr)
                failed.append(self.plant)
        # after /session/done every node ends by itself (exit_on_done), the recorder once
        # it has drained; what is still running after that is stopped
        if not failed:
            ch.wait_for([n for n in ch.procs if n not in (self.plant, RECORDER)],
                        self.end_grace, self._spin_quick, self._interrupted)
        if self.record and not failed and ch.alive(RECORDER):
            if not ch.wait_for([RECORDER], self.drain_timeout, self._spin_quick,
                               self._interrupted):
                if self._interrupted():
                    return self._interrupted_result()
                self.say(f'{RECORDER} still draining after {self.drain_timeout:g} s; '
                         f'stopping it')
        self._stop_all()
        self._mark('stopped')
        for n, t in sorted(ch.exited_at.items(), key=lambda x: x[1]):
            self.phases.setdefault(f'exit {n}', t - self._t0)
        if self._interrupted():
            return self._interrupted_result()
        for name in ch.procs:
            if name in finished or ch.same_process(name, self.plant) or name in failed:
                continue
            rc = ch.poll(name)
            if rc in STOPPED_OK or name == LIVE:
                continue
            if plan.realtime and name in (RECORDER, PSO):
                self.say(f'warning: {name} exited with code {rc} (log: '
                         f'{ch.log_dir / (name + ".log")}); the control went on')
                degraded.append(name)
                continue
            self.say(f'error: {name} exited with code {rc} (log: '
                     f'{ch.log_dir / (name + ".log")})')
            failed.append(name)
        self._spin(0.05)
        res = Result(EXIT_OK, failed=failed, degraded=degraded, wall_s=wall,
                     diagnostics={k: dict(v) for k, v in self.listener.values.items()},
                     rc={n: ch.poll(n) for n in ch.procs})
        if failed:
            res.exit_code, res.reason = EXIT_FAILED, f'session failed: {" ".join(failed)}'
            self.say(res.reason)
            return self._finish(res)
        res.phases = self.phases
        if self.record and self.analyze:
            res.summary = self._analyze(degraded)
            self._mark('analyzed')
            if res.summary is None and not degraded:
                res.exit_code = EXIT_FAILED
                res.reason = f'ulel-analyze could not read {self.out / "bag"}'
                self.say(f'error: {res.reason}')
                return self._finish(res)
        self._judge(res)
        return self._finish(res)

    def _live_url(self):
        if self.live_port is None or getattr(self, '_live_said', False):
            return
        log = self.children.log_dir / f'{LIVE}.log'
        try:
            text = log.read_text(errors='replace')
        except OSError:
            return
        i = text.find('live view: ws://')
        if i >= 0:
            self._live_said = True
            self.say(text[i:].splitlines()[0])

    def _analyze(self, degraded) -> dict | None:
        from . import analyze_cli
        path = self.out / 'summary.json'
        with contextlib.redirect_stdout(io.StringIO()), \
                contextlib.redirect_stderr(io.StringIO()) as err:
            try:
                rc = analyze_cli.main([str(self.out / 'bag'), '--json', str(path)])
            except SystemExit as exc:
                rc = exc.code
            except Exception as exc:      # a recorder that failed may leave anything
                print(exc, file=sys.stderr)
                rc = 1
        if rc or not path.exists():
            if degraded:
                self.say(f'warning: the recording cannot be read '
                         f'({err.getvalue().strip()[:200]}); figures from /diagnostics only')
            return None
        return json.loads(path.read_text())

    def _judge(self, res: Result):
        plant_values = self.listener.values.get(self.plant)
        if plant_values is None and res.summary:
            plant_values = (res.summary.get('diagnostics') or {}).get(self.plant)
        q = session_quality(res.summary, plant_values, self.plan.dt)
        res.quality = q
        reason = str((plant_values or {}).get('safe_reason', '') or '')
        fails, warns = assess(q, realtime=self.plan.realtime, max_miss_rate=self.max_miss_rate,
                              dt=self.plan.dt, safe_reason=reason, plant=self.plant,
                              latched=latched_at_end(plant_values))
        res.warnings = warns
        if res.degraded:
            res.exit_code = EXIT_FAILED
            res.reason = (f'session ran to its end degraded; failed: '
                          f'{" ".join(res.degraded)}')
        elif fails:
            res.exit_code = EXIT_OUTCOME
            res.reason = 'not a good run: ' + '; '.join(fails)

    def _finish(self, res: Result) -> Result:
        try:
            (self.out / 'outcome.json').write_text(json.dumps(res.as_json(), indent=1))
        except OSError:
            pass
        return res

    def report(self, res: Result, summary: bool = True):
        """Print a result as ``session.sh`` does: summary on stdout, verdict on stderr."""
        if summary and res.summary is not None:
            print((self.out / 'summary.json').read_text(), end='')
        if res.warnings:
            self.say('warning: DEGRADED run: ' + '; '.join(res.warnings))
        if res.exit_code == EXIT_FAILED and res.degraded:
            self.say(res.reason)
        elif res.exit_code == EXIT_OUTCOME:
            self.say('error: ' + res.reason)
        elif res.exit_code == EXIT_OK and not self.quiet:
            where = f'recording in {self.out / "bag"}, summary in {self.out / "summary.json"}' \
                if self.record else f'logs in {self.out / "logs"}'
            self.say(f'done; {where}')

    def _interrupted_result(self) -> Result:
        sig = self._interrupted() or signal.SIGINT
        self.say('interrupted, stopping the nodes')
        self._stop_all()
        res = Result(128 + sig, reason='interrupted')
        if self.children is not None:
            res.rc = {n: self.children.poll(n) for n in self.children.procs}
        return self._finish(res)


# ------------------------------------------------------------------------ command line

def _miss_rate(text: str) -> float:
    t = text.strip()
    try:
        return float(t[:-1]) / 100.0 if t.endswith('%') else float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a fraction or a percentage, got '{text}'")


def parser(prog: str = PROG) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description='One session of the node graph, each '
                                 'node its own process, recorded; prints its summary.')
    ap.error = lambda m: ap.exit(EXIT_USAGE, f'{prog}: error: {m}\n')     # one line
    ap.add_argument('--controller', default='adaptive', help='classic, adaptive or shtessel')
    ap.add_argument('--scenario', default='paper')
    ap.add_argument('--subject', default='none')
    ap.add_argument('--duration', help='simulated seconds')
    ap.add_argument('--seed')
    ap.add_argument('--initial-gains', help='good, bad or K1,K1,K2,K2')
    ap.add_argument('--realtime', action='store_true', help='250 Hz wall clock')
    ap.add_argument('--out', help='session directory (default out/session_<time>_<pid>)')
    ap.add_argument('--no-record', action='store_true', help='no recorder, no summary')
    ap.add_argument('--no-compose', action='store_true',
                    help='lockstep: one process per node (default: the controller with the '
                    'PSO server, the plant with the reference generator, two containers)')
    ap.add_argument('--bridge', help="'virtual': hardware_bridge on virtual drives")
    ap.add_argument('--set', action='append', default=[], metavar='section.key=value')
    ap.add_argument('--param', action='append', default=[], metavar='NODE:NAME=VALUE',
                    help='a node option of one node (or * for all), e.g. '
                    'plant_sim:rt.thread=true')
    ap.add_argument('--quiet', action='store_true', help='no progress, no closing line')
    ap.add_argument('--subject-id', help='stored in the recording (session info)')
    ap.add_argument('--operator', help='stored in the recording (session info)')
    ap.add_argument('--notes', help='stored in the recording (session info)')
    ap.add_argument('--live', nargs='?', type=int, const=LIVE_PORT, metavar='PORT',
                    help=f'start the live view (Foxglove WebSocket, default {LIVE_PORT})')
    ap.add_argument('--max-miss-rate', type=_miss_rate, default=0.01, metavar='R',
                    help='real time: exit 3 above this deadline-miss fraction '
                    '(0.01 or 1%%; default 1%%)')
    return ap


def parse_param(text: str) -> tuple[str, str, object]:
    """``NODE:NAME=VALUE`` (``--param``) -> ``(node, name, value)``: ``NODE`` a node name
    or ``*`` (every node of the session that has the option), ``NAME`` a node option
    (``config.NODE_OPTIONS``), ``VALUE`` parsed as YAML (as ``ros2 param set`` does) and
    checked against the option's type, range and choices. Raises :class:`UsageError`."""
    import yaml

    from . import config as C
    where = f'{PROG}: error: --param {text!r}: '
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
    """``Session(node_params=...)`` of ``--param`` texts (:func:`parse_param` each: a bad
    one raises :class:`UsageError` with its reason); a later value of a name wins."""
    out: dict[str, dict] = {}
    for text in texts:
        node, name, value = parse_param(text)
        out.setdefault(node, {})[name] = value
    return out


def prep_args_of(a) -> list[str]:
    """The ``session_prep`` arguments of parsed command-line flags."""
    out = ['--controller', a.controller, '--scenario', a.scenario, '--subject', a.subject]
    for flag, v in (('--duration', a.duration), ('--seed', a.seed),
                    ('--initial-gains', a.initial_gains)):
        if v is not None:
            out += [flag, v]
    if a.realtime:
        out.append('--realtime')
    for s in a.set:
        out += ['--set', s]
    return out


def default_out() -> Path:
    root = Path(__file__).resolve().parent.parent
    return root / 'out' / f'session_{time.strftime("%Y%m%d_%H%M%S")}_{os.getpid()}'


def main(argv=None) -> int:
    """``session.sh``: parse the flags, run one :class:`Session`, print, exit code."""
    a = parser().parse_args(argv)
    try:
        s = Session(Path(a.out) if a.out else default_out(), prep_args_of(a),
                    node_params=node_params_of(a.param), compose=not a.no_compose,
                    record=not a.no_record, bridge=a.bridge, live_port=a.live,
                    info={'subject_id': a.subject_id, 'operator': a.operator,
                          'notes': a.notes},
                    max_miss_rate=a.max_miss_rate, quiet=a.quiet, handle_signals=True)
        s.out = s.out.absolute()
        res = s.run()
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return EXIT_USAGE
    except RuntimeError as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return EXIT_FAILED
    if res.exit_code >= 128:
        return res.exit_code
    s.report(res)
    return res.exit_code


if __name__ == '__main__':
    sys.exit(main())
