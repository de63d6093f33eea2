"""Chaos beside a real-time adaptive session: everything but the plant side and the
controller is killed, frozen and restarted at random (seeded) moments.

    .venv/bin/python bench/bench_chaos.py [--duration 600] [--events 100] [--seed 0]
        [--readers 4] [--writers 2] [--no-gdb]

One real-time adaptive session through the launcher (recorded, with ``live_view``), and
beside it foreign readers of /controller_state, /torque_command and /joint_states (reliable,
best effort, both; depth 10) and foreign writers of topics of their own (reliable, best
effort), all with rmw's own LOCALHOST transports (:mod:`ulel_session.foreign`). At least
``--events`` events at seeded random moments, each on a random target:

- ``kill`` (SIGKILL; a foreign process, the PSO server or live_view is started again 0.5 s
  later: a *restart*; the PSO server and live_view with the command line and environment the
  launcher gave them, read from /proc);
- ``kill_inside`` (foreign readers, the PSO server: killed by gdb while a Fast DDS reception
  thread is inside ``processCDRMsg``, :class:`ulel_session.foreign.GdbKill`; then restarted);
- ``freeze`` (SIGSTOP for 0.5-5 s, then SIGCONT), on any target, the recorder included.

The recorder is never restarted (a second recorder cannot continue the session's bag); it
is frozen, and killed inside processing once at 90 % of the session. Prints the plant's
watchdog trips, safe samples, deadline misses and latency max, the launcher's verdict, what
the recording holds against the plant's steps per topic, and the event log (time, plant
step, target, event, outcome). A plain rclpy real-time ping-pong runs first (the hour's
baseline). Figures only; every process is stopped by PID.
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

from ulel_session import foreign as F  # noqa: E402
from ulel_session.rosenv import ensure_ros_env, reserve_domain_id  # noqa: E402

PSO, RECORDER, LIVE = 'pso_gain_server', 'session_recorder', 'live_view'
READER_QOS = ('reliable', 'best_effort', 'both')
WRITER_QOS = ('reliable', 'best_effort')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def proc_argv_env(pid: int):
    """The command line and environment of process ``pid`` (to start it again)."""
    argv = Path(f'/proc/{pid}/cmdline').read_bytes().split(b'\0')[:-1]
    env = dict(kv.split(b'=', 1) for kv in Path(f'/proc/{pid}/environ').read_bytes()
               .split(b'\0') if b'=' in kv)
    return ([a.decode() for a in argv],
            {k.decode(): v.decode() for k, v in env.items()})


def plant_record_summary(path: Path) -> dict:
    """What the plant side's own record holds (``ulel_sim.plant_record``): its samples,
    whether it was closed cleanly, torn; or the error reading it."""
    from ulel_sim.plant_record import COL, read_plant_record
    try:
        rec, head = read_plant_record(path)
    except (OSError, ValueError) as exc:
        return {'error': f'{path.name}: {exc}'}
    ks = rec[:, COL['k']].astype(int)
    return {'n': len(ks), 'ks': ks, 'complete': head.get('complete'),
            'truncated': head.get('truncated')}


def precord_text(pr: dict, steps: int) -> str:
    """One line: every sample 0..steps-1 once, or what is missing."""
    if 'error' in pr:
        return pr['error']
    import numpy as np
    ks = pr['ks']
    missing = np.setdiff1d(np.arange(steps), ks)
    dup = len(ks) - len(np.unique(ks))
    every = not len(missing) and not dup
    return (f'{pr["n"]} records of {steps} samples: '
            + ('every sample once' if every else
               f'{len(missing)} missing (first {missing[:5].tolist()}), {dup} twice')
            + f'; closed cleanly {pr["complete"]}, torn {pr["truncated"]}')


class Chaos:
    """The session's ``poll``: runs the event plan once the plant's first step is seen."""

    def __init__(self, d: Path, domain: int, args, plan):
        from ulel_session.procs import Children
        self.d, self.args, self.plan = d, args, list(plan)
        self.foreign = Children(d, F.foreign_env(domain))
        self.restarted = Children(d, dict(os.environ))   # env given per spawn (below)
        self.t0 = None
        self.log: list[tuple] = []
        self.pending: list[tuple] = []       # (due, action, name)
        self.retries: dict = {}              # (kind, name, kills so far) -> tries
        self.fired = 0                       # kills inside processing started
        self.gdb: dict[str, tuple] = {}      # name -> (GdbKill, t armed)
        self.saved: dict[str, tuple] = {}    # node -> (argv, env)
        self.gen = 0

    # -- the foreign pool
    def start_foreign(self):
        for i in range(self.args.readers):
            self._spawn_reader(f'reader{i}_{READER_QOS[i % 3]}')
        for i in range(self.args.writers):
            self._spawn_writer(f'writer{i}_{WRITER_QOS[i % 2]}')

    def _spawn_reader(self, name):
        qos = name.split('_', 1)[1]
        self.foreign.spawn(name, F.command('reader', '--qos', qos), block_signals=False)

    def _spawn_writer(self, name):
        qos = name.split('_', 1)[1]
        self.foreign.spawn(name, F.command('writer', '--qos', qos, '--topic',
                                           f'/foreign/{name}'), block_signals=False)

    def targets(self):
        return [n for n in self.foreign.procs] + [PSO, LIVE, RECORDER]

    def pid(self, session, name):
        if name in self.foreign.procs:
            p = self.foreign.procs[name]
            return p.pid if p.poll() is None else None
        if name in self.restarted.procs:
            p = self.restarted.procs[name]
            return p.pid if p.poll() is None else None
        ch = session.children
        if ch is None or not ch.alive(name):
            return None
        return ch.pids().get(name)

    def restart(self, session, name):
        for ch in (self.foreign, self.restarted):   # never two of one name: end the old one
            old = ch.procs.get(name)
            if old is not None and old.poll() is None:
                old.kill()
                old.wait()
        if name in self.foreign.procs:
            if name.startswith('reader'):
                self._spawn_reader(name)
            else:
                self._spawn_writer(name)
            return 'restarted'
        if name in self.saved:
            argv, env = self.saved[name]
            self.restarted.env = env
            self.restarted.spawn(name, argv)
            return 'restarted'
        return 'not restarted'

    def note(self, session, target, event, outcome=''):
        pv = session.listener.values.get(session.plant, {})
        self.log.append((time.monotonic() - self.t0, int(float(pv.get('step', 0) or 0)),
                         target, event, outcome))

    def __call__(self, session):
        pv = session.listener.values.get(session.plant, {})
        if self.t0 is None:
            if pv.get('started') != 'True':
                return
            self.t0 = time.monotonic()
            for n in (PSO, LIVE):            # how to start them again
                pid = self.pid(session, n)
                if pid:
                    self.saved[n] = proc_argv_env(pid)
        t = time.monotonic() - self.t0
        for item in [p for p in self.pending if p[0] <= t]:
            self.pending.remove(item)
            _, action, name = item
            pid = self.pid(session, name)
            if action == 'cont' and pid:
                os.kill(pid, signal.SIGCONT)
                self.note(session, name, 'SIGCONT')
            elif action == 'restart':
                self.note(session, name, 'start', self.restart(session, name))
        for name, (g, armed_at) in list(self.gdb.items()):
            if g.attached and not g.armed:
                g.arm()
            if g.done():
                del self.gdb[name]
                th = g.thread()
                self.note(session, name, 'killed inside' if th else 'gdb ended',
                          th or g.log_tail()[-120:].replace('\n', ' '))
                if name != RECORDER:
                    self.pending.append((t + 0.5, 'restart', name))
                if not th:                   # no kill: try again on the restarted reader
                    self._retry(session, t + 0.5, 'kill_inside', name, 'gdb ended')
            elif t - armed_at > 30.0:
                g.wait(0.1)                  # never attached/hit in 30 s: let it go
        while self.plan and self.plan[0][0] <= t:
            _, kind, name = self.plan.pop(0)
            self.fire(session, t, kind, name)

    #: a kill inside processing that finds its target not ready (restarting, Fast DDS not
    #: loaded, still under an earlier gdb) is tried again this much later, this many times
    RETRY_S, RETRIES = 0.5, 10

    def _retry(self, session, t, kind, name, why) -> bool:
        tries = self.retries.get((kind, name, self.fired), 0)
        if kind != 'kill_inside' or tries >= self.RETRIES:
            return False
        self.retries[(kind, name, self.fired)] = tries + 1
        self.plan.append((t + self.RETRY_S, kind, name))
        self.plan.sort()
        return True

    def fire(self, session, t, kind, name):
        pid = self.pid(session, name)
        if pid is None or name in self.gdb:
            if not self._retry(session, t, kind, name, 'not running'):
                self.note(session, name, kind, 'skipped (not running)')
            return
        if kind == 'kill':
            os.kill(pid, signal.SIGKILL)
            self.note(session, name, 'SIGKILL')
            if name != RECORDER:
                self.pending.append((t + 0.5, 'restart', name))
        elif kind == 'kill_inside':
            if not F.fastdds_loaded(pid):
                if not self._retry(session, t, kind, name, 'Fast DDS not loaded yet'):
                    self.note(session, name, kind, 'skipped (Fast DDS not loaded yet)')
                return
            self.fired += 1
            g = F.GdbKill(pid, self.d / 'gdb', nice=getattr(self.args, 'gdb_nice', 19))
            (self.d / 'gdb').mkdir(exist_ok=True)
            g.start()
            self.gdb[name] = (g, t)
            self.note(session, name, 'gdb attach')
        elif kind == 'freeze':
            os.kill(pid, signal.SIGSTOP)
            hold = getattr(self.args, 'freeze_s', None) or \
                random.Random(hash((name, t))).uniform(0.5, 5.0)
            self.pending.append((t + hold, 'cont', name))
            self.note(session, name, 'SIGSTOP', f'{hold:.1f} s')

    def close(self):
        for name, (g, _) in self.gdb.items():
            g.wait(0.1)
        for _, action, name in self.pending:          # nothing left stopped
            for ch in (self.foreign, self.restarted):
                if action == 'cont' and name in ch.procs and ch.procs[name].poll() is None:
                    os.kill(ch.procs[name].pid, signal.SIGCONT)
        self.foreign.stop(list(self.foreign.procs))
        self.restarted.stop(list(self.restarted.procs))


def make_plan(args, targets, rng):
    """``[(t, kind, target)]`` sorted: ``args.events`` events uniform over the session
    (from 3 s to 5 s before its end), plus the recorder's kill at 90 %."""
    lo, hi = 3.0, max(3.5, args.duration - 5.0)
    kinds = ['kill', 'freeze'] + (['kill_inside'] if not args.no_gdb else [])
    plan = []
    for _ in range(args.events):
        name = rng.choice(targets)
        kind = rng.choice(kinds)
        if name == RECORDER:
            kind = 'freeze'
        if kind == 'kill_inside' and not (name.startswith('reader') or name == PSO):
            kind = 'kill'
        plan.append((rng.uniform(lo, hi), kind, name))
    plan.append((0.9 * args.duration, 'kill_inside' if not args.no_gdb else 'kill', RECORDER))
    return sorted(plan)


def bag_counts(bagdir: Path) -> dict:
    from ulel_session import bag as B
    try:
        reader = B.BagReader(bagdir)
    except B.BagTruncatedError:
        reader = B.BagReader(bagdir, allow_truncated=True)
    except Exception as exc:                     # noqa: BLE001 - a figure, not a failure
        return {'error': str(exc)}
    n: dict = {}
    for m in reader.messages():
        n[m.topic] = n.get(m.topic, 0) + 1
    return n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=600.0, help='s of real time')
    ap.add_argument('--events', type=int, default=100)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--readers', type=int, default=4)
    ap.add_argument('--writers', type=int, default=2)
    ap.add_argument('--no-gdb', action='store_true', help='no kills inside processing')
    ap.add_argument('--pingpong', type=float, default=10.0)
    ap.add_argument('--out', help='keep the session and the logs in this directory')
    args = ap.parse_args(argv)
    if args.duration < 10:
        ap.error('--duration: at least 10 s')
    if not args.no_gdb and F.gdb_missing():
        print(f'bench_chaos: {F.gdb_missing()}; running with --no-gdb', file=sys.stderr)
        args.no_gdb = True
    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    import pingpong

    from ulel_session.launch import session as make_session
    rng = random.Random(args.seed)
    print(f'chaos: {args.duration:g} s real time, adaptive, >= {args.events} events (seed '
          f'{args.seed}), transport {os.environ.get("ULEL_TRANSPORT", "udp")}, '
          f'{os.cpu_count()} cores shared (load average {os.getloadavg()[0]:.1f})', flush=True)
    pp = pingpong.run('realtime', args.pingpong, domain) if args.pingpong > 0 else None
    if pp:
        print(f'  baseline, plain rclpy ping-pong 250 Hz: RTT p50 {pp["rtt_p50"] * 1e3:.3f} ms, '
              f'p99 {pp["rtt_p99"] * 1e3:.3f} ms', flush=True)
    import contextlib
    keep = contextlib.nullcontext(args.out) if args.out else \
        tempfile.TemporaryDirectory(prefix='bench_chaos_')
    with keep as d:
        d = Path(d)
        d.mkdir(parents=True, exist_ok=True)
        chaos = Chaos(d, domain, args, [])
        try:
            chaos.start_foreign()
            chaos.plan = make_plan(args, chaos.targets(), rng)
            s = make_session(d / 's', ['--controller', 'adaptive', '--scenario', 'paper',
                                  '--subject', 'none', '--duration', repr(args.duration),
                                  '--realtime'],
                        record=True, live_port=free_port(), domain_id=domain, poll=chaos)
            res = s.run()
        finally:
            chaos.close()
        counts = bag_counts(d / 's' / 'bag')
        precord = plant_record_summary(d / 's' / 'plant_record.bin')
    p = res.diagnostics.get('plant_sim', {})
    steps = int(p.get('steps', 0) or 0)
    misses = int(p.get('deadline_misses', 0) or 0)
    fired = [e for e in chaos.log if e[3] in ('SIGKILL', 'SIGSTOP', 'gdb attach')]
    print(f'  session: exit {res.exit_code} ({res.reason}); nodes {res.rc}')
    print(f'  plant: {steps} samples, watchdog trips {p.get("watchdog_trips")}, safe samples '
          f'{p.get("safe_steps")}, deadline misses {misses} ({100.0 * misses / max(steps, 1):.2f}'
          f' %), latency p99 {float(p.get("latency_s.p99", "nan")) * 1e3:.2f} ms, max '
          f'{float(p.get("latency_s.max", "nan")) * 1e3:.1f} ms at step '
          f'{p.get("latency_s.max_at_step")}')
    print(f'  events fired {len(fired)} (planned {len(chaos.log) and args.events + 1}): '
          + ', '.join(f'{k} {sum(1 for e in chaos.log if e[3] == k)}'
                      for k in ('SIGKILL', 'killed inside', 'SIGSTOP', 'start', 'skipped')))
    print('  recording (messages per topic; the plant ran '
          f'{steps} samples; the recorder was killed at 90 %):')
    for topic in ('/joint_states', '/torque_command', '/controller_state', '/gains',
                  '/reference'):
        n = counts.get(topic)
        print(f'    {topic:<20} {n}' + (f' ({100.0 * n / max(steps, 1):.1f} % of the samples)'
                                        if isinstance(n, int) else ''))
    if 'error' in counts:
        print(f'    bag: {counts["error"]}')
    print(f'  plant record: {precord_text(precord, steps)}')
    print('  event log (s, plant step, target, event, outcome):')
    for t, k, name, ev, out in chaos.log:
        print(f'    {t:7.2f} {k:6d} {name:<24} {ev:<14} {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
