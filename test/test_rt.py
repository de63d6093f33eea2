"""ulel_session.rt: priorities, affinity, mlockall, gc policy and the tick thread (no ROS)."""
from __future__ import annotations

import errno
import gc
import os
import threading
from pathlib import Path

import pytest

from ulel_session import rt


def _eperm(*args, **kwargs):
    raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))


def test_priority_refused_returns_a_warning(monkeypatch):
    monkeypatch.setattr(os, 'sched_setscheduler', _eperm)
    w = rt.set_thread_priority(50)
    assert w is not None and 'SCHED_FIFO priority 50 refused' in w
    assert 'Operation not permitted' in w


def test_priority_out_of_range_and_bad_policy_are_warnings():
    assert 'outside' in rt.set_thread_priority(1000)
    assert 'unknown scheduling policy' in rt.set_thread_priority(10, 'deadline')


def test_priority_applies_to_the_calling_thread_only():
    """A thread raises itself to SCHED_FIFO; the main thread keeps its policy."""
    main_policy = os.sched_getscheduler(0)
    seen = {}

    def body():
        seen['warning'] = rt.set_thread_priority(10)
        seen['policy'] = os.sched_getscheduler(0)
        seen['prio'] = os.sched_getparam(0).sched_priority

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert os.sched_getscheduler(0) == main_policy
    if seen['warning'] is None:          # root here; a refusal is the other (tested) path
        assert seen['policy'] == os.SCHED_FIFO and seen['prio'] == 10
    else:
        assert seen['policy'] != os.SCHED_FIFO


def test_affinity_refused_and_applied(monkeypatch):
    assert rt.set_thread_affinity([]) is None
    allowed = sorted(os.sched_getaffinity(0))
    seen = {}

    def body():
        seen['w'] = rt.set_thread_affinity([allowed[0]])
        seen['cpus'] = os.sched_getaffinity(0)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen['w'] is None and seen['cpus'] == {allowed[0]}
    assert sorted(os.sched_getaffinity(0)) == allowed            # the caller untouched
    assert 'refused' in rt.set_thread_affinity([100000])
    monkeypatch.setattr(os, 'sched_setaffinity', _eperm)
    assert 'refused' in rt.set_thread_affinity([allowed[0]])


class FakeLibc:
    def __init__(self, rc, err=0):
        self.rc, self.err, self.calls = rc, err, []

    def mlockall(self, flags):
        self.calls.append(flags)
        import ctypes
        ctypes.set_errno(self.err)
        return self.rc


def test_mlockall_flags_and_refusal():
    ok = FakeLibc(0)
    assert rt.lock_memory(ok) is None
    assert ok.calls == [rt.MCL_CURRENT | rt.MCL_FUTURE]
    w = rt.lock_memory(FakeLibc(-1, errno.ENOMEM))
    assert w is not None and 'mlockall refused' in w


def test_gc_policy_between_and_restore():
    was = gc.isenabled()
    p = rt.GcPolicy('between')
    try:
        p.after_startup()
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        p.between_ticks()
        assert p.collections == 1
    finally:
        p.restore()
    assert gc.isenabled() and gc.get_freeze_count() == 0
    if not was:
        gc.disable()
    d = rt.GcPolicy('default')
    d.after_startup()
    d.between_ticks()
    assert gc.isenabled() and d.collections == 0
    with pytest.raises(ValueError, match='gc mode'):
        rt.GcPolicy('sometimes')


class FakeClock:
    """A monotonic clock that advances only when slept on or when a tick 'works'."""

    def __init__(self, t=0):
        self.t = t
        self.sleeps = []

    def __call__(self):
        self.t += 1          # every reading costs 1 ns (the spin terminates)
        return self.t

    def sleep(self, s):
        self.sleeps.append(s)
        self.t += int(round(s * 1e9))


def test_tick_thread_absolute_deadlines_and_overruns():
    """Deadlines are t0 + k T whatever the tick costs; an overrun of 2.5 periods is counted,
    the deadlines passed over are skipped, and the next tick runs at the newest one."""
    clk = FakeClock()
    period = 1_000_000
    calls = []

    def tick(k, deadline):
        calls.append((k, deadline, clk.t))
        if k == 3:
            clk.t += int(2.5 * period)       # this tick works 2.5 periods
        if len(calls) == 8:
            th.stop(timeout=None)

    th = rt.TickThread(period, tick, margin_ns=10_000, start_ns=5_000_000, clock=clk,
                       sleep=clk.sleep)
    th.run()                                 # in this thread: deterministic
    assert th.error is None
    ks = [c[0] for c in calls]
    assert ks == [0, 1, 2, 3, 5, 6, 7, 8]    # deadline 4 passed during tick 3: skipped
    for k, deadline, at in calls:
        assert deadline == 5_000_000 + k * period
        assert at >= deadline                # never early
    assert th.stats.overruns == 1 and th.stats.skipped == 1
    # after the overrun, tick 5 runs at once (late by half a period), the rest on time
    late5 = calls[4][2] - calls[4][1]
    assert 0.4 * period < late5 < 0.6 * period
    assert all(c[2] - c[1] < 100 for c in calls[5:])
    # it slept to the deadline minus the margin, then spun
    assert all(s > 0 for s in clk.sleeps)


def test_tick_thread_real_thread_stops_and_keeps_errors(monkeypatch):
    monkeypatch.setattr(os, 'sched_setscheduler', _eperm)
    seen = threading.Event()
    ticks = []

    def tick(k, deadline):
        ticks.append(k)
        if len(ticks) == 3:          # the third tick (k may have skipped under load)
            raise RuntimeError('boom')
        seen.set()

    th = rt.TickThread(1_000_000, tick, priority=50)
    th.start()
    th.join(10)
    assert not th.is_alive()
    assert len(ticks) == 3 and ticks[0] == 0 and ticks == sorted(set(ticks))
    assert isinstance(th.error, RuntimeError)
    assert th.warnings and 'refused' in th.warnings[0]
    with pytest.raises(ValueError, match='period_ns'):
        rt.TickThread(0, tick)


class FakeParams:
    """``NodeConfig.local`` stand-in: the given values, else the defaults."""

    def __init__(self, **values):
        self.values = values

    def local(self, name):
        from ulel_session.config import NODE_OPTIONS
        return self.values.get(name, NODE_OPTIONS['st_smc_controller'][name].default)


def test_rt_options_parse_apply_and_gate_the_gc(monkeypatch):
    assert rt.parse_cpus('0,2-3, 5') == (0, 2, 3, 5) and rt.parse_cpus('') == ()
    with pytest.raises(ValueError, match='rt.cpus'):
        rt.parse_cpus('one')
    with pytest.raises(ValueError, match='gc mode'):
        rt.RtOptions(FakeParams(**{'rt.gc': 'never'}))
    monkeypatch.setattr(os, 'sched_setscheduler', _eperm)
    o = rt.RtOptions(FakeParams(**{'rt.lock_memory': False}))
    o.after_startup()                       # not applied yet (a test process): no gc change
    assert gc.isenabled() and not o.gc.frozen
    try:
        warnings = o.apply()
        assert len(warnings) == 1 and 'SCHED_FIFO priority 45 refused' in warnings[0]
        assert o.diagnostic_values()['rt'] == 'normal scheduling'
        o.after_startup()
        assert o.gc.frozen and not gc.isenabled()
        o.between_ticks()
        assert o.gc.collections == 1
    finally:
        o.gc.restore()
    assert gc.isenabled()


def test_other_threads_get_the_priority_and_the_caller_keeps_its_own(monkeypatch):
    """Every other thread of the process (the middleware's) is set, the calling one not;
    a refusal is a warning; RtOptions tries them only when its own priority was granted."""
    calls = []
    monkeypatch.setattr(os, 'sched_setscheduler',
                        lambda tid, pol, param: calls.append((tid, pol, param.sched_priority)))
    stop = threading.Event()
    named = threading.Event()

    def as_fastdds_repair_thread():
        import ctypes                   # the kernel's thread name, as Fast DDS sets it
        ctypes.CDLL(None).prctl(15, b'dds.asyn.0.0', 0, 0, 0)     # PR_SET_NAME
        named.set()
        stop.wait()
    extra = threading.Thread(target=stop.wait, daemon=True)
    repair = threading.Thread(target=as_fastdds_repair_thread, daemon=True)
    extra.start()
    repair.start()
    assert named.wait(5.0)
    try:
        assert rt.set_other_threads_priority(44) is None
        tids = {int(t) for t in os.listdir('/proc/self/task')}
        me = threading.get_native_id()
        assert {c[0] for c in calls} == tids - {me}
        assert extra.native_id in {c[0] for c in calls}
        assert all(c[1] == os.SCHED_FIFO for c in calls)
        prio = {c[0]: c[2] for c in calls}
        # the receive threads just below the node, the repair/event threads far below
        assert prio[extra.native_id] == 44
        assert prio[repair.native_id] == rt.BACKGROUND_PRIORITY < 29
        for tid, p in prio.items():         # the test process may hold Fast DDS threads too
            try:
                name = Path(f'/proc/self/task/{tid}/comm').read_text().strip()
            except OSError:
                continue
            want = rt.BACKGROUND_PRIORITY if name.startswith(rt.BACKGROUND_THREADS) else 44
            assert p == want, (name, p)
        monkeypatch.setattr(os, 'sched_setscheduler', _eperm)
        w = rt.set_other_threads_priority(44)
        assert w is not None and 'middleware threads' in w
    finally:
        stop.set()
        extra.join()
        repair.join()
    calls.clear()
    monkeypatch.setattr(os, 'sched_setscheduler',
                        lambda tid, pol, param: calls.append((tid, pol, param.sched_priority)))
    o = rt.RtOptions(FakeParams(**{'rt.lock_memory': False, 'rt.gc': 'default'}))
    assert o.apply() == []
    assert 'middleware threads SCHED_FIFO 44' in o.applied and 'SCHED_FIFO 45' in o.applied
    assert (0, os.SCHED_FIFO, 45) in calls          # the caller, then the others at 44


def test_lockstep_applies_the_priority_alone_and_a_container_keeps_the_highest(monkeypatch):
    """``apply_lockstep``: SCHED_FIFO for the calling thread and the middleware's just below,
    never the affinity, mlockall or the gc policy; in a container (a second node's options
    in the same thread) the thread keeps the higher priority; ``rt.lockstep`` false: nothing."""
    calls, locks, pins = [], [], []
    fifo = {'prio': 0}

    def setsched(tid, pol, param):
        calls.append((tid, pol, param.sched_priority))
        if tid == 0:
            fifo['prio'] = param.sched_priority
    monkeypatch.setattr(os, 'sched_setscheduler', setsched)
    monkeypatch.setattr(rt, 'current_fifo_priority', lambda: fifo['prio'])
    monkeypatch.setattr(rt, 'lock_memory', lambda *a: locks.append(a))
    monkeypatch.setattr(rt, 'set_thread_affinity', lambda cpus: pins.append(cpus))
    opts = dict(**{'rt.cpus': '0', 'rt.lock_memory': True, 'rt.lockstep': True})
    ctl = rt.RtOptions(FakeParams(**opts, **{'rt.priority': 45}))
    assert ctl.apply_lockstep() == []
    assert calls[0] == (0, os.SCHED_FIFO, 45)
    assert {p for tid, _, p in calls[1:] if tid != 0} <= {44, rt.BACKGROUND_PRIORITY}
    assert locks == [] and pins == [] and not ctl.active       # no gc policy either
    assert ctl.prioritised                   # the node's own threads follow (PSO search)
    assert 'SCHED_FIFO 45' in ctl.diagnostic_values()['rt']
    calls.clear()
    pso = rt.RtOptions(FakeParams(**opts, **{'rt.priority': 30}))
    pso.apply_lockstep()                                       # same thread: keeps 45
    assert calls[0] == (0, os.SCHED_FIFO, 45) and fifo['prio'] == 45
    calls.clear()
    higher = rt.RtOptions(FakeParams(**opts, **{'rt.priority': 50}))
    higher.apply_lockstep()
    assert calls[0] == (0, os.SCHED_FIFO, 50)
    calls.clear()
    off = rt.RtOptions(FakeParams(**{'rt.cpus': '0', 'rt.priority': 45}))   # the default
    assert not off.in_lockstep
    assert off.apply_lockstep() == [] and calls == [] and not off.prioritised
    assert off.diagnostic_values()['rt'] == 'normal scheduling'
    # real time: everything, as before
    full = rt.RtOptions(FakeParams(**opts, **{'rt.priority': 45}))
    full.apply()
    assert locks and pins == [(0,)] and full.active and full.prioritised
