"""A reader that dies inside message processing, or freezes, beside a real-time session.

The failure this guards against: with Fast DDS 2.14's shared-memory transport, a reader
killed while its listener thread is inside ``MessageReceiver::processCDRMsg`` leaves its
port "processing"; the writers that send to it run into the port-recovery defect
(eProsima/Fast-DDS#6485) and stall, so the controller goes silent and the plant's
watchdog trips. The kill is deterministic (:class:`ulel_session.foreign.GdbKill`: gdb breaks
there, in a ``dds.shm.*`` thread where there is one, and kills from the stop).

Victims: two foreign readers of /controller_state, /torque_command and /joint_states
(rmw's own LOCALHOST transports, reliable and best effort, depth 10, as a plotting tool
opens them), one killed inside processing and one frozen for 5 s (SIGSTOP, then SIGCONT);
the PSO server killed inside processing; the recorder killed inside processing. Asserted:
the kill happened inside processing while the session ran; the controller answered the
states within the watchdog's window (the plant's state-to-command latency max), lengthened
by at most :data:`VM_STALL_MAX` where the machine held the plant or the controller; the plant's
watchdog never tripped and it never applied its safe state (unless the plant's own tick
overslept past a held command: a machine too loaded for real time, not a reader's doing).

Run with ``ULEL_TRANSPORT=shm scripts/test.sh test/test_transport_faults.py`` for the
transport before (shared memory + UDP). When the defect comes, the controller stalls for
seconds and the watchdog trips (latency max 2.03 s, 4 trips, when this test was written). It
does not come at every kill: three runs on 2026-12-21 passed, the reader killed in a
``dds.shm`` thread, latency max 7 ms. What else it needs is not pinned down.
"""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from ulel_session import config as C
from ulel_session import foreign as F
from ulel_session import graph as G
from ulel_session.procs import Children

DURATION = 10.0          # s of real time
DT = 0.004               # s, the paper profile's sample period
KILL_AFTER = 1.5         # s after the plant's first step (the victim must be receiving)
FREEZE_S = 5.0
# s: the longest the VM here has held every process at once (189 ms measured; a CPU
# steal burst), far below the 2.2 s of a writer stalled by a dead shared-memory reader
VM_STALL_MAX = 0.25

pytestmark = pytest.mark.skipif(F.gdb_missing() is not None, reason=str(F.gdb_missing()))


class Faults:
    """The session's ``poll``: attach gdb to each victim as soon as it has Fast DDS loaded,
    arm it (and freeze the frozen ones) :data:`KILL_AFTER` s after the plant's first step."""

    def __init__(self, workdir: Path, foreign: Children, kill=(), freeze=()):
        self.dir, self.foreign = workdir, foreign
        self.to_kill, self.to_freeze = list(kill), list(freeze)
        self.t0 = None
        self.gdb: dict[str, F.GdbKill] = {}
        self.killed: dict[str, tuple] = {}      # victim -> (thread, plant step at the kill)
        self.frozen: dict[str, float] = {}
        self.thawed: dict[str, int] = {}

    def pid(self, session, name):
        if name in self.foreign.procs:
            return self.foreign.procs[name].pid
        return session.children.pids().get(name) if session.children else None

    def __call__(self, session):
        for name in self.to_kill:
            pid = self.pid(session, name)
            if name not in self.gdb and pid and F.fastdds_loaded(pid):
                # a node is attached at full priority (before the plant starts; it waits)
                g = F.GdbKill(pid, self.dir, nice=19 if name in self.foreign.procs else 0)
                g.start()
                self.gdb[name] = g
        pv = session.listener.values.get(session.plant, {}) if session.listener else {}
        if self.t0 is None:
            if pv.get('started') == 'True':
                self.t0 = time.monotonic()
            return
        t = time.monotonic() - self.t0
        step = int(float(pv.get('step', 0) or 0))
        for name, g in self.gdb.items():
            if t >= KILL_AFTER:
                g.arm()
            if name not in self.killed and g.done():
                self.killed[name] = (g.thread(), step)
        for name in list(self.to_freeze):
            pid = self.pid(session, name)
            if t >= KILL_AFTER and pid and (self.dir / f'{name}.ready').exists():
                os.kill(pid, signal.SIGSTOP)
                self.frozen[name] = time.monotonic()
                self.to_freeze.remove(name)
        for name, at in self.frozen.items():
            if name not in self.thawed and time.monotonic() - at >= FREEZE_S:
                os.kill(self.foreign.procs[name].pid, signal.SIGCONT)
                self.thawed[name] = step

    def close(self):
        for name in self.frozen:                    # never leave a stopped process behind
            if name not in self.thawed and name in self.foreign.procs:
                try:
                    os.kill(self.foreign.procs[name].pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
        for g in self.gdb.values():
            g.wait(timeout=0.1)


def run_session(tmp_path, readers=(), kill=(), freeze=(), record=False):
    from ulel_session.launch import session as make_session
    domain = int(os.environ['ROS_DOMAIN_ID'])
    foreign = Children(tmp_path, F.foreign_env(domain))
    faults = Faults(tmp_path, foreign, kill, freeze)
    try:
        for name in readers:
            foreign.spawn(name, F.command('reader', '--ready', str(tmp_path / f'{name}.ready')),
                          block_signals=False)
        s = make_session(tmp_path / 's', ['--controller', 'adaptive', '--scenario', 'paper',
                                     '--subject', 'none', '--duration', repr(DURATION),
                                     '--realtime'],
                    record=record, domain_id=domain, poll=faults)
        res = s.run()
    finally:
        faults.close()
        foreign.stop(list(foreign.procs))
    return res, faults


def assert_never_silent(res, faults, victims):
    for v in victims:
        assert v in faults.killed, f'{v} was not killed ({faults.gdb[v].log_tail()[-600:]})' \
            if v in faults.gdb else f'{v} never got to be a victim'
        thread, step = faults.killed[v]
        # inside processing, in a Fast DDS reception thread, while the session ran
        assert thread and thread.startswith('dds.'), (v, thread, faults.gdb[v].log_tail())
        assert 0 < step < int(DURATION / DT), (v, step)
    p = res.diagnostics.get(G.PLANT, {})
    where = (f'killed {faults.killed}, thawed at {faults.thawed}; plant: '
             + ', '.join(f'{k} {p.get(k)}' for k in ('steps', 'watchdog_trips', 'safe_steps',
                                                     'deadline_misses', 'late_commands',
                                                     'latency_s.max', 'period_jitter_s.max')))
    assert int(p.get('steps', 0)) == int(round(DURATION / DT)), where
    opts = C.NODE_OPTIONS[G.PLANT]
    loss = opts['watchdog_periods'].default * DT
    c = res.diagnostics.get(G.CONTROLLER, {})
    where += f'; controller state period max {c.get("state_period_s.max")}'
    # how long the machine itself held the plant's tick or the controller's intake of
    # states (a VM stall holds every process at once and lengthens one answer by as much)
    jitter, intake = float(p['period_jitter_s.max']), float(c.get('state_period_s.max', 'inf'))
    stalled = max(jitter, intake - DT)
    # the controller never went silent: every state it got was answered within the
    # watchdog's window, lengthened by the machine's own stall up to VM_STALL_MAX (a
    # writer stalled by a reader on shared memory is silent for 2.2 s, and holds the
    # controller's intake with it: that stall is never excused)
    assert float(p['latency_s.max']) < loss + min(stalled, VM_STALL_MAX), where
    # and the watchdog never tripped, unless the plant's tick or the controller's intake
    # of states was itself held up past the point where a held command runs out (the plant
    # late, or the controller not scheduled: a machine too loaded for real time, other
    # real-time sessions beside it; a writer stalled by a reader fails the latency above)
    hold = opts['watchdog_hold_periods'].default * DT
    if max(jitter, intake) < loss - hold:
        assert int(p['watchdog_trips']) == 0, where
        assert int(p['safe_steps']) == 0, where


def test_foreign_reader_killed_inside_processing_and_one_frozen(tmp_path):
    res, faults = run_session(tmp_path, readers=('r_kill', 'r_freeze'), kill=['r_kill'],
                              freeze=['r_freeze'])
    assert 'r_freeze' in faults.thawed, faults.frozen
    assert_never_silent(res, faults, ['r_kill'])


def test_pso_server_killed_inside_processing(tmp_path):
    res, faults = run_session(tmp_path, kill=[G.PSO_SERVER])
    assert_never_silent(res, faults, [G.PSO_SERVER])


def test_recorder_killed_inside_processing(tmp_path):
    res, faults = run_session(tmp_path, kill=['session_recorder'], record=True)
    assert_never_silent(res, faults, ['session_recorder'])
