"""HotLog: the control path's logging is throttled per call site there and emitted elsewhere."""
from __future__ import annotations

import os
import threading
import time

from ulel_session import rt
from ulel_session.hotlog import THREAD_NAME, HotLog


class FakeLogger:
    """Records (level, text, emitting thread id); ``block`` holds every call until set."""

    def __init__(self, block: threading.Event | None = None):
        self.calls = []
        self.block = block

    def _rec(self, level, text):
        if self.block is not None:
            self.block.wait(10.0)
        self.calls.append((level, text, threading.get_ident()))

    def info(self, text):
        self._rec('info', text)

    def warning(self, text):
        self._rec('warning', text)

    def error(self, text):
        self._rec('error', text)


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _site_a(h, text):
    return h.warning(text)


def _site_b(h, text):
    return h.warning(text)


def test_throttled_per_call_site_and_said_how_many_were_left_out():
    log, clock = FakeLogger(), Clock()
    h = HotLog(log, throttle=1.0, clock=clock)
    assert _site_a(h, 'a0') and _site_b(h, 'b0')       # two sites: each speaks once
    for i in range(5):
        clock.t += 0.1
        assert not _site_a(h, f'a{i + 1}')            # within 1 s of its last: suppressed
    clock.t += 0.6                                     # 1.1 s after a0
    assert _site_a(h, 'a6')
    assert h.flush(5.0)
    texts = [t for _, t, _ in log.calls]
    assert texts[:2] == ['a0', 'b0']
    assert texts[2].startswith('a6 (+5 like it in the last 1.1 s)'), texts[2]
    assert h.suppressed == 5
    h.close()


def test_the_logger_is_called_only_from_the_background_thread():
    log = FakeLogger()
    h = HotLog(log, throttle=0.0)
    me = threading.get_ident()
    for level in ('info', 'warning', 'error'):
        h.log(level, level)
    assert h.flush(5.0)
    assert [c[0] for c in log.calls] == ['info', 'warning', 'error']
    assert all(tid != me for _, _, tid in log.calls)
    h.close()


def test_a_blocked_logger_never_blocks_the_caller_and_the_queue_is_bounded():
    gate = threading.Event()
    log = FakeLogger(block=gate)
    h = HotLog(log, throttle=0.0, capacity=4)
    t0 = time.monotonic()
    sent = [h.error(f'e{i}') for i in range(10)]
    assert time.monotonic() - t0 < 5.0                 # not the 10 s the logger holds
    # one is with the logger (or still queued), at most 4 wait: the rest are dropped
    assert sum(sent) in (4, 5) and h.dropped == 10 - sum(sent)
    gate.set()
    assert h.flush(5.0)
    assert len(log.calls) == sum(sent)
    h.close()
    assert not h.error('after close')                  # dropped, counted
    assert h.dropped == 10 - sum(sent) + 1


def test_the_thread_runs_at_background_priority_when_made_by_a_real_time_thread():
    """Made from a SCHED_FIFO thread it inherits that priority; it lowers itself to the
    background's (a GIL holder that can be starved only by the loop itself). Where the OS
    refuses SCHED_FIFO, the thread keeps normal scheduling."""
    seen = {}
    log = FakeLogger()

    def maker():
        refused = rt.set_thread_priority(50)
        h = HotLog(log, throttle=0.0)
        h.warm()
        assert h.flush(10.0)
        t = h._thread
        tid = t.native_id
        with open(f'/proc/self/task/{tid}/comm') as f:
            seen['name'] = f.read().strip()
        seen['policy'] = os.sched_getscheduler(tid)
        seen['prio'] = os.sched_getparam(tid).sched_priority
        seen['refused'] = refused
        h.close()

    th = threading.Thread(target=maker)
    th.start()
    th.join(20.0)
    assert seen['name'] == THREAD_NAME
    if seen['refused'] is None:
        assert seen['policy'] == os.SCHED_FIFO and seen['prio'] == rt.BACKGROUND_PRIORITY
    else:
        assert seen['policy'] == os.SCHED_OTHER
    assert THREAD_NAME.startswith(rt.BACKGROUND_THREADS)
