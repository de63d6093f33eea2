"""A thread that takes an e-stop the moment it reaches the plant side's reader.

The plant side takes its /estop readers itself right before it commits each sample's torque
(:meth:`~ulel_session.authority.EstopReaders.take_pending`), and the executor dispatches
them too; between two ticks a stop waited for whichever came first: the next tick (up to a
period) or the executor (behind every other callback of the process, and the GIL). Where
the torque is applied at a SYNC, as the bridge's drives do, that wait was the stop's
latency: a stop that reached the bridge just after a SYNC was obeyed a period later.

:class:`EstopWaiter` is one thread in an rcl wait set on those readers (the rcl
subscriptions the executor also serves; a wait set only waits, the take is the reader's
own and locked): when a sample arrives it takes the readers at once, so a stop latches
(:meth:`EstopReaders.take_pending` -> ``on_stop``: the bridge's immediate stop goes to the
drives from this thread) within the wake-up of a blocked thread, whatever the tick and the
executor are doing. The wait releases the GIL; the thread runs at the node's real-time
priority (inherited from the thread that starts it, or given), named ``ulel.estop``.
"""
from __future__ import annotations

import contextlib
import threading

from . import rt

#: longest single wait (s): the thread checks its stop flag at least this often
WAIT_S = 0.1


class EstopWaiter:
    """Wake on the e-stop readers' data and take them (see the module docstring).

    Parameters
    ----------
    estop : EstopReaders
        Started (its readers exist).
    context : rclpy.context.Context
        The readers' context.
    names : sequence of str, optional
        The GID readers to wait on and take (default: ``estop.TICK_READERS``, the
        best-effort volatile reader, which matches every writer QoS).
    priority : int, optional
        SCHED_FIFO priority of the thread (None: as inherited).

    Attributes
    ----------
    wakeups, taken : int
        Wake-ups with data, and messages taken by this thread.
    error : str or None
        Why the thread stopped early (the tick's and the executor's takes go on).
    warning : str or None
        The OS's refusal of ``priority`` (the thread then waits at its inherited one).
    """

    def __init__(self, estop, context, names=None, priority: int | None = None):
        self.estop = estop
        self.context = context
        self.names = tuple(names if names is not None else estop.TICK_READERS)
        self.priority = priority
        self.wakeups = 0
        self.taken = 0
        self.error: str | None = None
        self.warning: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._guard = None

    def readers(self) -> list:
        from .gid_reader import GidReader
        return [r for n in self.names
                if isinstance(r := self.estop.readers.get(n), GidReader) and not r.removed]

    def start(self) -> 'EstopWaiter':
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        if self._thread is not None or not self.readers():
            return self
        with self.context.handle:
            self._guard = _rclpy.GuardCondition(self.context.handle)
        self._thread = threading.Thread(target=self._run, name='ulel.estop', daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop and join the thread (before the readers or the context go)."""
        self._stop.set()
        if self._guard is not None:
            try:
                self._guard.trigger_guard_condition()
            except Exception:                 # the context is gone: the timeout ends it
                pass
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._guard is not None:
            with contextlib.suppress(Exception):
                self._guard.destroy_when_not_in_use()
            self._guard = None

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self):
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        rt.name_thread('ulel.estop')
        if self.priority:
            self.warning = rt.set_thread_priority(self.priority)
        try:
            readers = self.readers()
            with self.context.handle:
                ws = _rclpy.WaitSet(len(readers), 1, 0, 0, 0, 0, self.context.handle)
            timeout_ns = int(WAIT_S * 1e9)
            while not self._stop.is_set():
                readers = self.readers()
                if not readers:
                    return
                with contextlib.ExitStack() as stack:
                    ws.clear_entities()
                    for r in readers:
                        stack.enter_context(r.handle)
                        ws.add_subscription(r.handle)
                    stack.enter_context(self._guard)
                    ws.add_guard_condition(self._guard)
                    ws.wait(timeout_ns)
                    ready = ws.get_ready_entities('subscription')
                if self._stop.is_set():
                    return
                if ready:
                    self.wakeups += 1
                    self.taken += self.estop.take_pending(self.names, how='waiter')
        except Exception as exc:              # a context shut down under the wait, ...
            if not self._stop.is_set():
                self.error = f'{type(exc).__name__}: {exc}'
