"""The one launcher of the node graph: ``scripts/session.sh`` (its command line:
:mod:`ulel_session.launch_cli`), ``demo.sh``, the benches, the tests.

A session is a plan (data), a run (a state machine) and an outcome (one exit-policy table):

- :func:`ulel_session.plan.plan` checks every setting (the same function as ``ulel-batch``'s)
  and says what runs: the nodes, their processes and ``-p`` parameters, the domain, the
  outputs below ``DIR``;
- :class:`Session` runs a :class:`~ulel_session.plan.Plan`: it starts each node as its own
  process (the console scripts of the venv, ``--ros-args --params-file ... -p ...``) with
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ``ROS_DOMAIN_ID`` of its own
  (:func:`~ulel_session.rosenv.reserve_domain_id` unless given), logs in
  ``DIR/logs/<node>.log`` and PIDs in ``DIR/pids``; listens to ``/diagnostics`` and
  ``/session/done`` itself; follows the run's phases (:mod:`ulel_session.session_flow`:
  prepared, spawned, running, ended, draining, stopped, analyzed) until the plant ends the
  session; stops what is left by PID (SIGINT, then SIGTERM, then SIGKILL), in the order
  controller / PSO / reference / live view, then the plant, then the recorder once it has
  drained, so that the plant's reaction to a fault is in the bag; also on a failure and on
  Ctrl-C. Then it reads the recording (``ulel-analyze`` -> ``DIR/summary.json``) and judges
  the run (:mod:`ulel_session.outcome`), writing ``DIR/outcome.json``.

Exit codes (:attr:`Result.exit_code`, the code of ``session.sh``):

- 0: the session ran to its end and is a good run (a degraded one prints a warning line);
- 1: a node failed (named, with the tail of its log), or in real time a node the control
  can do without (the PSO server, the recorder) was lost: the session ran to its end
  degraded and says so (:data:`~ulel_session.session_flow.EXIT_POLICY`);
- 2: a bad argument or setting; nothing was started;
- 3: the session ran to its end but is not a good run: the plant was in its safe state for a
  reason other than an e-stop, or (real time) deadline misses exceed ``--max-miss-rate``;
  the reason is one line;
- 130 / 143: interrupted by SIGINT / SIGTERM; every node was stopped.

Lower level: :class:`~ulel_session.procs.Children` (start with SIGINT/SIGTERM blocked until
the child can take them, own process group, stop by PID in order) serves the benches too.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import sys
import time
from pathlib import Path

from . import rosenv
from .launch_io import Listener, Result
from .launch_nice import OffPathNice
from .outcome import assess, latched_at_end, session_quality
from .plan import (BRIDGE, CONTROLLER, LIVE, LIVE_PORT, PLANT, PROG, PSO,  # noqa: F401
                   RECORDER, REFERENCE, Plan, UsageError, bin_dir, node_params_of,
                   parse_param, plan)
from .procs import Children
from .session_flow import STOPPED_OK, WATCH_PHASES, Event, Flow, Phase, Verdict, When  # noqa: F401

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_OUTCOME = 0, 1, 2, 3

#: the keyword arguments of :func:`session` that make its plan (the rest: its run)
PLAN_KEYS = ('record', 'bridge', 'live_port', 'info', 'max_miss_rate', 'domain_id',
             'node_params', 'compose', 'prog', 'bins')


def session(out, prep_args=(), **kw) -> 'Session':
    """A :class:`Session` of ``plan(prep_args, out=out, **plan options)``; the other keyword
    arguments go to :class:`Session`. Raises :class:`UsageError` on a bad setting."""
    plan_kw = {k: kw.pop(k) for k in PLAN_KEYS if k in kw}
    return Session(plan(list(prep_args), out=out, **plan_kw), **kw)


class Session:
    """One run of a :class:`~ulel_session.plan.Plan`; see the module docstring.

    Parameters
    ----------
    plan : Plan
        What runs (:func:`ulel_session.plan.plan`, with an ``out`` directory).
    listen : callable
        ``listen(node)`` gets the launcher's rclpy node before any child starts (extra
        subscriptions of a bench or a test; spun while the session runs).
    poll : callable
        ``poll(session)`` is called every 0.1 s while the plant runs (a bench samples CPU
        times there, a fault bench kills a node).
    rlimits : dict
        ``{node: {resource.RLIMIT_*: limit}}`` set on that child after its start.
    quiet : bool
        No progress and no closing line on stderr.
    handle_signals : bool
        Take SIGINT/SIGTERM as "stop the session" (exit 130/143) instead of raising
        KeyboardInterrupt (the CLI does; in-process callers keep their own handling).
    warm : bool
        Compile the numba kernels once before the nodes start (they load the cache).
    analyze : bool
        Read the recording after the run (``summary.json``) and judge it.
    """

    #: s the plant may take past its end + the recorder's drain before it is called stuck;
    #: s a node that ended by itself waits for a late /session/done to be heard
    end_grace = 5.0
    #: s the recorder may take to drain once the others are gone
    drain_timeout = 30.0
    #: real time: s of the plant's reaction to a failed node that is still recorded
    fault_tail_s = 0.5

    def __init__(self, plan: Plan, *, listen=None, poll=None, rlimits=None, quiet=True,
                 handle_signals=False, warm=True, analyze=True):
        if plan.out is None:
            raise UsageError(f'{plan.prog}: error: --out: a session needs a directory')
        self.plan = plan
        self.listen, self.poll = listen, poll
        self.rlimits = rlimits or {}
        self.quiet, self.handle_signals = quiet, handle_signals
        self.warm, self.analyze = warm, analyze
        self.children: Children | None = None
        self.nice = OffPathNice(plan.realtime, self.say)
        self.listener: Listener | None = None
        self.domain_id = plan.domain_id
        self.flow = Flow(plan.realtime, plan.plant)
        self._stop = None
        self._live_said = False
        self.t_spawn = float('nan')

    @property
    def out(self) -> Path:
        return self.plan.out

    @property
    def plant(self) -> str:
        return self.plan.plant

    @property
    def prog(self) -> str:
        return self.plan.prog

    @property
    def phases(self) -> dict[str, float]:
        """When each phase of the run was entered, s after this launcher was made
        (outcome.json ``phases_s``), and ``exit NODE`` when each process's exit was seen."""
        out = dict(self.flow.entered)
        if self.children is not None:
            for n, t in sorted(self.children.exited_at.items(), key=lambda x: x[1]):
                out.setdefault(f'exit {n}', t - self.flow.t0)
        return out

    def say(self, msg: str):
        print(f'{self.prog}: {msg}', file=sys.stderr, flush=True)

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
        """Write the session's files, warm the kernels, start every node (raises
        UsageError when a node is not installed or the directory cannot be made)."""
        if self.handle_signals:
            self._stop = rosenv.StopSignals()
        plan = self.plan
        cmds = plan.commands
        for name, argv in cmds.items():
            if not Path(argv[0]).exists():
                flag = '--live: ' if name == LIVE else ''
                raise UsageError(f'{self.prog}: error: {flag}the {name} node is not installed '
                                 f'({argv[0]})')
        try:
            plan.path('logs').mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f'{self.prog}: error: --out: cannot create {self.out} ({exc})')
        if plan.record:
            import yaml
            plan.path('recorder_params.yaml').write_text(yaml.safe_dump(plan.recorder_params()))
        if self.domain_id is None:
            env_id = os.environ.get('ROS_DOMAIN_ID')
            self.domain_id = int(env_id) if env_id else rosenv.reserve_domain_id()
        if self.warm:
            # compile/load the numba kernels once, before several processes want them
            from .warmup import warm
            try:
                with open(plan.path('logs') / 'warmup.log', 'w') as f:
                    f.write(f'warm-up {warm():.2f} s\n')
            except Exception as exc:
                raise RuntimeError(f'warm-up failed ({exc})') from exc
            self.flow.fire(Event.WARMED)
        if self._interrupted():
            return
        self.listener = Listener(self.domain_id, self.listen)
        self.children = Children(plan.path('logs'), rosenv.ros_env(self.domain_id),
                                 plan.path('pids'))
        self.t_spawn = time.monotonic()
        aliases = plan.aliases()
        for name, argv in cmds.items():
            if self._interrupted():
                return
            self.children.spawn(name, argv, self.rlimits.get(name), aliases=aliases[name])
        self.flow.fire(Event.SPAWNED)
        if not self.quiet:
            mode = 'real time' if plan.realtime else 'lockstep'
            self.say(f'{plan.controller} on {plan.info["scenario"]} ({plan.info["subject"]}), '
                     f'{mode}, domain {self.domain_id}, out {self.out}')

    def _spin(self, dt=0.1):
        if self.listener is not None:
            self.listener.spin(dt)
        else:
            time.sleep(dt)

    def _spin_quick(self):
        if self.listener is not None:
            self.listener.spin(0.0)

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
            print(f'\r{self.prog}: {self.plan.controller} step {k}/{n} ({100 * k // n}%), '
                  f'{el:.0f}s elapsed, ~{el * (n - k) / k:.0f}s left   ', end='',
                  file=sys.stderr, flush=True)
        return now

    # -------------------------------------------------------------- the phases

    def _watch_plant(self):
        """The plant's reports: its first step (running), /session/done (ended), still
        running long after it (stuck: stopped, the run degraded)."""
        flow, pv = self.flow, self.listener.values.get(self.plant, {})
        if flow.phase is Phase.SPAWNED and pv.get('started') == 'True':
            flow.fire(Event.PLANT_STARTED)
            self.nice.session_runs(self.children)     # off-path nodes yield (lockstep)
            # the plant's first step: its wall_s counts from there (the report may come
            # late; its clock is this machine's monotonic one too)
            try:
                since = max(0.0, float(pv.get('wall_s', 0.0)))
            except ValueError:
                since = 0.0
            flow.entered['running'] = max(flow.entered['running'] - since,
                                          flow.entered.get('spawned', 0.0))
        elif flow.phase is Phase.RUNNING:
            self.nice.recorder_keeps_up(self.children, self.listener.values)
        if self.listener.done_steps is not None:
            flow.fire(Event.DONE)
            self.nice.recorder_drains(self.children)
            # the plant exits within its ack wait; one that keeps running long after (seen
            # once, at 100 % CPU) is stopped and the run degraded
            late = time.monotonic() - flow.t0 - flow.entered['ended']
            if late > self.end_grace + self.drain_timeout:
                self.say(f'warning: {self.plant} still running {late:.0f} s after it ended '
                         f'the session; stopping it (log: {self._log(self.plant)})')
                flow.degraded.append(self.plant)
                flow.fire(Event.STUCK)

    def _log(self, name) -> Path:
        return self.children.log_dir / f'{name}.log'

    def _node_exited(self, name: str, rc, when: When | None = None):
        """Judge one node's exit (:data:`~ulel_session.session_flow.EXIT_POLICY`), say it."""
        ch, lst = self.children, self.listener
        if when is None and rc == 0 and lst.done_steps is None:
            # a node that ended by itself with 0 saw /session/done; on a loaded machine the
            # launcher's own listener may hear it a little later
            deadline = time.monotonic() + self.end_grace
            while lst.done_steps is None and ch.alive(self.plant) \
                    and time.monotonic() < deadline:
                self._spin(0.05)
            if lst.done_steps is not None or (not ch.alive(self.plant)
                                              and ch.poll(self.plant) == 0):
                self.flow.fire(Event.DONE)
        when = self.flow.when() if when is None else when
        verdict, rule = self.flow.judge_exit(name, rc, when)
        if verdict in (Verdict.WARN, Verdict.DEGRADED):
            self.say(f'warning: {name} exited with code {rc}'
                     + rule.says.format(log=self._log(name)))
        elif verdict is Verdict.FAILED:
            at = {When.RUNNING: ' before the session ended',
                  When.ENDED: ' after the session ended'}.get(when, '')
            self.say(f'error: {name} exited with code {rc}{at} (log: {self._log(name)})')
            if when is not When.STOPPED:
                print(ch.tail(name), file=sys.stderr)

    def wait(self) -> Result:
        """Follow the run until the plant ends the session (or a node fails / a stop
        signal); stop the rest in order; read the recording; judge the run."""
        ch, flow, plan = self.children, self.flow, self.plan
        if ch is None or self._interrupted():
            return self._interrupted_result()
        seen, last = set(), 0.0
        while flow.phase in WATCH_PHASES and ch.alive(self.plant):
            self._spin(0.1)
            if self._interrupted():
                return self._interrupted_result()
            self._watch_plant()
            for name in list(ch.procs):
                if flow.phase not in WATCH_PHASES:
                    break
                if ch.same_process(name, self.plant) or name in seen or ch.alive(name):
                    continue
                seen.add(name)
                self._node_exited(name, ch.poll(name))
            last = self._progress(last)
            self._live_url()
            if self.poll is not None:
                self.poll(self)
        flow.fire(Event.DONE)              # the plant's exit ends the session too
        if not self.quiet and last:
            print(file=sys.stderr)
        if flow.phase is Phase.FAILED and plan.realtime and ch.alive(self.plant):
            self._spin(self.fault_tail_s)    # the plant's reaction to the fault is recorded
        wall = time.monotonic() - self.t_spawn
        if flow.phase is Phase.ENDED:      # the plant exited: a clean exit lets the rest end
            self._node_exited(self.plant, ch.poll(self.plant))
            flow.fire(Event.PLANT_EXITED)
        if flow.phase is Phase.DRAINING:
            # after /session/done every node ends by itself (exit_on_done), the recorder
            # once it has drained; what is still running after that is stopped
            ch.wait_for([n for n in ch.procs if n not in (self.plant, RECORDER)],
                        self.end_grace, self._spin_quick, self._interrupted)
            if plan.record and ch.alive(RECORDER) and not ch.wait_for(
                    [RECORDER], self.drain_timeout, self._spin_quick, self._interrupted):
                if self._interrupted():
                    return self._interrupted_result()
                self.say(f'{RECORDER} still draining after {self.drain_timeout:g} s; '
                         f'stopping it')
        self._stop_all()
        flow.fire(Event.STOPPED)
        if self._interrupted():
            return self._interrupted_result()
        for name in ch.procs:
            if name in seen or ch.same_process(name, self.plant) or name in flow.failed:
                continue
            self._node_exited(name, ch.poll(name), When.STOPPED)
        self._spin(0.05)
        res = Result(EXIT_OK, failed=flow.failed, degraded=flow.degraded, wall_s=wall,
                     diagnostics={k: dict(v) for k, v in self.listener.values.items()},
                     rc={n: ch.poll(n) for n in ch.procs})
        if flow.failed:
            res.exit_code, res.reason = EXIT_FAILED, f'session failed: {" ".join(flow.failed)}'
            self.say(res.reason)
            return self._finish(res)
        if plan.record and self.analyze:
            res.summary = self._analyze(flow.degraded)
            if res.summary is not None:
                flow.fire(Event.ANALYZED)
            elif not flow.degraded:
                flow.fire(Event.FAIL)
                res.exit_code = EXIT_FAILED
                res.reason = f'ulel-analyze could not read {plan.path("bag")}'
                self.say(f'error: {res.reason}')
                return self._finish(res)
        self._judge(res)
        return self._finish(res)

    def _live_url(self):
        if self.plan.live_port is None or self._live_said:
            return
        log = self._log(LIVE)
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
        path = self.plan.path('summary.json')
        with contextlib.redirect_stdout(io.StringIO()), \
                contextlib.redirect_stderr(io.StringIO()) as err:
            try:
                rc = analyze_cli.main([str(self.plan.path('bag')), '--json', str(path)])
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
        fails, warns = assess(q, realtime=self.plan.realtime, max_miss_rate=self.plan.max_miss_rate,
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
        res.phases = self.phases
        try:
            self.plan.path('outcome.json').write_text(json.dumps(res.as_json(), indent=1))
        except OSError:
            pass
        return res

    def report(self, res: Result, summary: bool = True):
        """Print a result as ``session.sh`` does: summary on stdout, verdict on stderr."""
        if summary and res.summary is not None:
            print(self.plan.path('summary.json').read_text(), end='')
        if res.warnings:
            self.say('warning: DEGRADED run: ' + '; '.join(res.warnings))
        if res.exit_code == EXIT_FAILED and res.degraded:
            self.say(res.reason)
        elif res.exit_code == EXIT_OUTCOME:
            self.say('error: ' + res.reason)
        elif res.exit_code == EXIT_OK and not self.quiet:
            p = self.plan.path
            where = f'recording in {p("bag")}, summary in {p("summary.json")}' \
                if self.plan.record else f'logs in {p("logs")}'
            self.say(f'done; {where}')

    def _interrupted_result(self) -> Result:
        sig = self._interrupted() or signal.SIGINT
        self.flow.fire(Event.INTERRUPT)
        self.say('interrupted, stopping the nodes')
        self._stop_all()
        res = Result(128 + sig, reason='interrupted')
        if self.children is not None:
            res.rc = {n: self.children.poll(n) for n in self.children.procs}
        return self._finish(res)
