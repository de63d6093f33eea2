"""Real-time helpers for the time-critical threads (rclpy-free, Linux first).

Every setter returns ``None`` on success or a one-line warning when the OS refuses (no
privilege, no such CPU, not Linux); none raises for a refusal, so a node can log the warning,
put it in /diagnostics and run on at normal priority (as ros2_control's controller_manager
does when it cannot get SCHED_FIFO).

* :func:`set_thread_priority` - SCHED_FIFO (or SCHED_RR) for the *calling thread*
  (``os.sched_setscheduler(0, ...)``: on Linux pid 0 is the calling task, i.e. the thread).
* :func:`set_thread_affinity` - CPU affinity of the calling thread.
* :func:`lock_memory` - ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through ctypes.
* :class:`GcPolicy` - garbage collection out of the loop: ``gc.freeze()`` after start-up,
  then either a young-generation collection between ticks (``'between'``) or the collector
  disabled (``'disabled'``; the heap stays bounded because the loop allocates no cycles:
  preallocated messages) or left alone (``'default'``).
* :class:`TickThread` - a periodic thread on absolute deadlines (``time.monotonic_ns``):
  deadline ``k`` is ``t0 + k * period``; it sleeps to the deadline minus ``margin_ns`` and
  spins the rest, calls ``tick(k, deadline_ns)``, counts overruns (a tick that ends after the
  next deadline); after an overrun the newest passed deadline runs at once and the older
  ones are skipped (counted; ``k`` jumps), never a burst of catch-up ticks.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import os
import sys
import threading
import time

MCL_CURRENT = 1
MCL_FUTURE = 2

POLICIES = ('fifo', 'rr', 'other')


def set_thread_priority(priority: int, policy: str = 'fifo') -> str | None:
    """Give the calling thread a real-time ``policy`` at ``priority`` (1..99).

    Parameters
    ----------
    priority : int
        0 with ``policy='other'`` restores normal scheduling.
    policy : {'fifo', 'rr', 'other'}

    Returns
    -------
    str or None
        A warning when the OS refuses (EPERM without CAP_SYS_NICE / RLIMIT_RTPRIO, ...).
    """
    if policy not in POLICIES:
        return f'rt: unknown scheduling policy {policy!r} (one of {", ".join(POLICIES)})'
    if not hasattr(os, 'sched_setscheduler'):
        return f'rt: SCHED_{policy.upper()} is not available on {sys.platform}'
    pol = {'fifo': getattr(os, 'SCHED_FIFO', None), 'rr': getattr(os, 'SCHED_RR', None),
           'other': getattr(os, 'SCHED_OTHER', None)}[policy]
    if policy != 'other':
        lo, hi = os.sched_get_priority_min(pol), os.sched_get_priority_max(pol)
        if not lo <= priority <= hi:
            return f'rt: priority {priority} outside [{lo}, {hi}] of SCHED_{policy.upper()}'
    else:
        priority = 0
    try:
        os.sched_setscheduler(0, pol, os.sched_param(priority))
    except OSError as exc:
        return (f'rt: SCHED_{policy.upper()} priority {priority} refused '
                f'({exc.strerror or exc}); running at normal priority')
    return None


#: SCHED_FIFO priority of Fast DDS's background threads in every real-time node: its event
#: thread (``dds.ev.*``: heartbeats, NACK-response timers, discovery resends) and the flow
#: controller's thread (``dds.asyn.*``: a writer's repairs, the samples a reliable reader
#: asked for again). Below every thread of the loop (the PSO server's, 29-30, is the lowest),
#: still above normal-priority load. At the node's own priority minus one, beside the
#: receive threads, a plotter's slow reliable reader (its NACKs every heartbeat for what its
#: full socket dropped) kept the controller's repair thread on the CPU for 69 ms of 151 and
#: its receive thread of the same FIFO priority waited 136 ms in the run queue: no state
#: reached the law, and the plant's watchdog tripped.
BACKGROUND_PRIORITY = 10
#: name prefixes of the background threads (Fast DDS 2.14's event and repair threads, and
#: :mod:`ulel_session.hotlog`'s)
BACKGROUND_THREADS = ('dds.ev.', 'dds.asyn.', 'ulel.log', 'ulel.record')
#: the GIL's switch interval in a real-time process (s): the longest a thread of the
#: process that holds the GIL (Python's default 5 ms is more than a period) keeps the loop's
#: thread waiting for it
SWITCH_INTERVAL = 0.0005


def current_fifo_priority() -> int:
    """The calling thread's SCHED_FIFO priority (0 under any other policy, or not Linux)."""
    try:
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            return os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        pass
    return 0


def name_thread(name: str) -> None:
    """The calling thread's kernel name (15 bytes; what ``top -H`` and
    :func:`set_other_threads_priority` see); nothing where prctl is missing."""
    try:
        _libc().prctl(15, name.encode()[:15], 0, 0, 0)          # PR_SET_NAME
    except (OSError, AttributeError):                          # not Linux: a Python name only
        pass


def background_thread(name: str | None = None) -> str | None:
    """For a helper thread of a real-time process, called first in the thread: its kernel
    name ``name`` (so :func:`set_other_threads_priority` files it under
    :data:`BACKGROUND_THREADS`) and, if it inherited SCHED_FIFO from the real-time thread that
    made it, :data:`BACKGROUND_PRIORITY` instead (above normal load, below the loop). A
    warning when the OS refuses."""
    if name:
        name_thread(name)
    if hasattr(os, 'sched_getscheduler') and os.sched_getscheduler(0) == os.SCHED_FIFO:
        return set_thread_priority(BACKGROUND_PRIORITY)
    return None


def set_other_threads_priority(priority: int,
                               background: int = BACKGROUND_PRIORITY) -> str | None:
    """SCHED_FIFO for every other thread of this process (Linux, ``/proc/self/task``):
    ``priority`` for the middleware's threads that receive the samples (Fast DDS's UDP and
    shared-memory listeners, and any other thread), which would otherwise wait behind any
    normal-priority load before a sample reaches the loop; ``background`` (at most
    ``priority``) for Fast DDS's event and repair threads (:data:`BACKGROUND_THREADS`), so
    that repairs a slow reader asks for never hold up the receiving. Threads made later
    inherit the policy of the thread that makes them. A warning when the OS refuses."""
    if not hasattr(os, 'sched_setscheduler') or not os.path.isdir('/proc/self/task'):
        return f'rt: per-thread SCHED_FIFO is not available on {sys.platform}'
    me = threading.get_native_id()
    try:
        tids = [int(t) for t in os.listdir('/proc/self/task')]
    except OSError as exc:
        return f'rt: cannot list the threads of this process ({exc})'
    background = min(int(background), int(priority))
    for tid in tids:
        if tid == me:
            continue
        try:
            with open(f'/proc/self/task/{tid}/comm') as f:
                name = f.read().strip()
        except OSError:                 # ended meanwhile
            continue
        prio = background if name.startswith(BACKGROUND_THREADS) else priority
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
        except ProcessLookupError:      # ended meanwhile
            continue
        except OSError as exc:
            return (f'rt: SCHED_FIFO {priority} refused for the middleware threads '
                    f'({exc.strerror or exc}); they run at normal priority')
    return None


def set_thread_affinity(cpus) -> str | None:
    """Pin the calling thread to ``cpus`` (iterable of CPU indices; empty: leave it)."""
    cpus = set(int(c) for c in cpus)
    if not cpus:
        return None
    if not hasattr(os, 'sched_setaffinity'):
        return f'rt: CPU affinity is not available on {sys.platform}'
    try:
        os.sched_setaffinity(0, cpus)
    except (OSError, ValueError) as exc:
        return f'rt: CPU affinity {sorted(cpus)} refused ({getattr(exc, "strerror", "") or exc})'
    return None


@functools.lru_cache(maxsize=1)
def _libc():
    # once: find_library runs ldconfig in a subprocess (a fork in a real-time thread)
    try:
        return ctypes.CDLL('libc.so.6', use_errno=True)
    except OSError:
        return ctypes.CDLL(ctypes.util.find_library('c'), use_errno=True)


def lock_memory(libc=None) -> str | None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page fault in the loop later.

    ``libc`` is for tests (an object with ``mlockall``); default the C library.
    """
    if not sys.platform.startswith('linux'):
        return f'rt: mlockall is not available on {sys.platform}'
    try:
        libc = libc or _libc()
        rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        return f'rt: mlockall unavailable ({exc})'
    if rc != 0:
        err = ctypes.get_errno()
        return (f'rt: mlockall refused ({os.strerror(err) if err else "error"}); '
                'memory may page')
    return None


def unlock_memory(libc=None) -> None:
    """``munlockall()`` (tests; a node keeps its memory locked until it exits)."""
    try:
        (libc or _libc()).munlockall()
    except (OSError, AttributeError):
        pass


class GcPolicy:
    """Garbage collection kept out of the loop.

    Parameters
    ----------
    mode : {'between', 'disabled', 'default'}
        ``'between'``: automatic collection off, :meth:`between_ticks` collects the
        youngest generation (cheap, bounded by what one tick allocated) in the slack after
        a tick. ``'disabled'``: no collection at all after start-up (only for loops that
        allocate no reference cycles). ``'default'``: leave Python's collector alone.
    """

    MODES = ('between', 'disabled', 'default')

    def __init__(self, mode: str = 'between'):
        if mode not in self.MODES:
            raise ValueError(f'gc mode {mode!r}: one of {", ".join(self.MODES)}')
        self.mode = mode
        self.frozen = False
        self.collections = 0

    def after_startup(self) -> str | None:
        """Collect once, move everything alive into the permanent generation
        (``gc.freeze``), then apply the mode."""
        if self.mode == 'default':
            return None
        gc.collect()
        gc.freeze()
        self.frozen = True
        gc.disable()
        return None

    def between_ticks(self):
        """Call in the slack after a tick (``'between'`` mode only does anything)."""
        if self.mode == 'between' and self.frozen:
            gc.collect(0)
            self.collections += 1

    def restore(self):
        """Undo (tests, end of a session): unfreeze and re-enable the collector."""
        if self.frozen:
            gc.unfreeze()
            self.frozen = False
        gc.enable()


class TickStats:
    """Figures of a :class:`TickThread` (nanoseconds)."""

    __slots__ = ('ticks', 'overruns', 'skipped', 'late_max_ns', 'late_total_ns',
                 'busy_max_ns')

    def __init__(self):
        self.ticks = 0
        self.overruns = 0       # ticks that ended after the next deadline
        self.skipped = 0        # deadlines passed over because of overruns
        self.late_max_ns = 0    # worst wake-up after the deadline
        self.late_total_ns = 0
        self.busy_max_ns = 0

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__slots__}


class TickThread(threading.Thread):
    """Call ``tick(k, deadline_ns)`` every ``period_ns`` on absolute deadlines.

    Parameters
    ----------
    period_ns : int
        The period (4 000 000 for 250 Hz).
    tick : callable(int, int)
        Called with the tick index and its deadline (``time.monotonic_ns`` scale).
        An exception stops the thread; it is kept in :attr:`error`.
    priority : int, optional
        SCHED_FIFO priority set by the thread for itself when it starts (None: keep).
    cpus : iterable of int, optional
        Affinity set by the thread for itself.
    margin_ns : int
        Sleep until ``deadline - margin_ns``, then spin (``time.sleep`` overshoots by the
        timer slack, ~50 us at normal priority, near 0 under SCHED_FIFO).
    start_ns : int, optional
        Deadline of tick 0 (default: one period after :meth:`start`).
    after_tick : callable(), optional
        Called after each tick, in the slack (e.g. :meth:`GcPolicy.between_ticks`).
    clock, sleep : callables
        ``time.monotonic_ns`` and ``time.sleep`` (tests).

    Attributes
    ----------
    stats : TickStats
    warnings : list of str
        What the OS refused when the thread set its priority/affinity.
    error : BaseException or None
    """

    def __init__(self, period_ns: int, tick, priority: int | None = None, cpus=(),
                 margin_ns: int = 200_000, start_ns: int | None = None, after_tick=None,
                 name: str = 'ulel-tick', clock=time.monotonic_ns, sleep=time.sleep):
        super().__init__(name=name, daemon=True)
        if period_ns <= 0:
            raise ValueError(f'period_ns: {period_ns} is not positive')
        self.period_ns = int(period_ns)
        self.tick = tick
        self.priority = priority
        self.cpus = tuple(cpus)
        self.margin_ns = max(0, int(margin_ns))
        self.start_ns = start_ns
        self.after_tick = after_tick
        self.clock = clock
        self.sleep = sleep
        self.stats = TickStats()
        self.warnings: list[str] = []
        self.error: BaseException | None = None
        self._halt = threading.Event()
        self.started_rt = threading.Event()      # set once priority/affinity were tried

    def stop(self, timeout: float | None = 2.0):
        """Ask the thread to end after its current tick and join it."""
        self._halt.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout)

    @property
    def stopping(self) -> bool:
        return self._halt.is_set()

    def wait_until(self, deadline_ns: int) -> int:
        """Sleep/spin until ``deadline_ns``; the lateness after it (ns, >= 0)."""
        clock = self.clock
        now = clock()
        rest = deadline_ns - self.margin_ns - now
        if rest > 0:
            self.sleep(rest * 1e-9)
        while True:
            now = clock()
            if now >= deadline_ns or self._halt.is_set():
                return max(0, now - deadline_ns)

    def run(self):
        if self.priority is not None:
            w = set_thread_priority(self.priority)
            if w:
                self.warnings.append(w)
        w = set_thread_affinity(self.cpus)
        if w:
            self.warnings.append(w)
        self.started_rt.set()
        st = self.stats
        period = self.period_ns
        t0 = self.start_ns if self.start_ns is not None else self.clock() + period
        k = 0
        try:
            while not self._halt.is_set():
                deadline = t0 + k * period
                late = self.wait_until(deadline)
                if self._halt.is_set():
                    break
                st.late_total_ns += late
                if late > st.late_max_ns:
                    st.late_max_ns = late
                begin = self.clock()
                self.tick(k, deadline)
                end = self.clock()
                st.ticks += 1
                if end - begin > st.busy_max_ns:
                    st.busy_max_ns = end - begin
                k += 1
                nxt = t0 + k * period
                if end > nxt:                    # overran into the next period
                    st.overruns += 1
                    # run the newest passed deadline at once (late < 1 period), skip older
                    missed = (end - nxt) // period
                    if missed:
                        st.skipped += missed
                        k += missed
                if self.after_tick is not None:
                    self.after_tick()
        except BaseException as exc:     # kept for the owner; the thread ends
            self.error = exc


def parse_cpus(text: str) -> tuple[int, ...]:
    """``'0,2-3'`` -> ``(0, 2, 3)``; ``''`` -> ``()``; ValueError naming ``rt.cpus``."""
    out = []
    for part in str(text).replace(' ', '').split(','):
        if not part:
            continue
        try:
            if '-' in part:
                a, b = (int(x) for x in part.split('-', 1))
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ValueError(f"rt.cpus: {text!r} is not a CPU list like '1' or '0,2-3'") \
                from None
    if any(c < 0 for c in out):
        raise ValueError(f'rt.cpus: {text!r} has a negative CPU index')
    return tuple(sorted(set(out)))


class RtOptions:
    """The real-time options of a node's executor thread, declared through its
    :class:`~ulel_session.params.NodeConfig` (``params.local``), applied by :meth:`apply`
    in the thread that will spin (``main()``, before spinning; never in a constructor, so a
    test process building nodes keeps its own scheduling).

    Options (the ``rt`` group of :data:`~ulel_session.config.NODE_OPTIONS`, defaults per
    node): ``rt.priority`` (SCHED_FIFO priority, 0: off), ``rt.cpus`` (affinity, e.g.
    ``'1'``), ``rt.lock_memory`` (mlockall), ``rt.gc`` (:class:`GcPolicy` mode),
    ``rt.lockstep`` (the priority alone in lockstep, :meth:`apply_lockstep`).
    """

    def __init__(self, params):
        self.priority = int(params.local('rt.priority'))
        self.cpus = parse_cpus(params.local('rt.cpus'))
        self.lock = bool(params.local('rt.lock_memory'))
        mode = params.local('rt.gc')
        self.gc = GcPolicy(mode)       # ValueError names the mode
        self.in_lockstep = bool(params.local('rt.lockstep'))
        self.warnings: list[str] = []
        self.applied: list[str] = []
        self.active = False            # apply() was called: the gc policy follows
        #: apply() or apply_lockstep() ran (a node's other threads of its own follow)
        self.prioritised = False

    def after_startup(self):
        """The gc policy's start (``gc.freeze``), once :meth:`apply` was called."""
        if self.active and not self.gc.frozen:
            self.gc.after_startup()

    def between_ticks(self):
        if self.active:
            self.gc.between_ticks()

    def apply(self) -> list[str]:
        """Priority, affinity, memory lock for the calling thread; the warnings."""
        self.active = True
        return self._apply(full=True)

    def apply_for(self, realtime: bool) -> list[str]:
        """:meth:`apply` in real time, :meth:`apply_lockstep` in lockstep; the warnings."""
        return self.apply() if realtime else self.apply_lockstep()

    def apply_lockstep(self) -> list[str]:
        """Lockstep (``rt.lockstep``): the priority alone, for the calling thread and the
        middleware's threads just below it; no affinity, memory lock or gc policy. A lockstep
        step is a chain of wake-ups across the session's processes on a CPU-bound machine
        (a 2-core session with its recorder keeps both cores busy); at normal priority each
        wake-up can wait behind the recorder or other load for a scheduler slice. A lockstep
        node never spins (it waits for the others), so it cannot hold a CPU. The nodes of
        one container share its executor thread: it keeps the highest of their priorities.
        The warnings."""
        if not self.in_lockstep:
            return []
        return self._apply(full=False, priority=max(self.priority, current_fifo_priority()))

    def _apply(self, full: bool, priority: int | None = None) -> list[str]:
        self.prioritised = True
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL))
        todo = []
        priority = self.priority if priority is None else priority
        if self.priority > 0:
            mw = max(priority - 1, 1)

            def prio():
                w = set_thread_priority(priority)
                if w is None:            # the middleware's threads just below (not when the
                    w2 = set_other_threads_priority(mw)      # OS refused already)
                    if w2:
                        self.warnings.append(w2)
                    else:
                        self.applied.append(f'middleware threads SCHED_FIFO {mw}')
                        self.applied.append(f'middleware background threads SCHED_FIFO '
                                            f'{min(BACKGROUND_PRIORITY, mw)}')
                return w
            todo.append((f'SCHED_FIFO {priority}', prio))
        if self.cpus and full:
            todo.append((f'cpus {",".join(map(str, self.cpus))}',
                         lambda: set_thread_affinity(self.cpus)))
        if self.lock and full:
            todo.append(('mlockall', lock_memory))
        for what, fn in todo:
            w = fn()
            if w:
                self.warnings.append(w)
            else:
                self.applied.append(what)
        return list(self.warnings)

    def diagnostic_values(self) -> dict:
        return {'rt': ', '.join(self.applied) or 'normal scheduling',
                'rt_warnings': ' | '.join(self.warnings)}
