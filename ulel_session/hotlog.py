"""Logging from the control path without paying for it there.

rclpy's logger finds its caller with :func:`inspect.getframeinfo` and :func:`os.path.realpath`
on every call, also for a call that its throttle then suppresses: 0.5-1 ms of the GIL per
call on this machine, and the first call after the imports walks every module of
``sys.modules`` (38 ms measured; one first ``/gains refused`` warning silenced a real-time
controller for 60 ms, long enough to trip the plant's watchdog). A data callback or a tick
calls :class:`HotLog` instead: the throttle is decided there by the call site (a dict lookup
and a clock read), and the text goes to a queue that one background thread (kernel name
``ulel.log``) hands to rclpy's logger. In a real-time process that thread runs at
:data:`~ulel_session.rt.BACKGROUND_PRIORITY`, above normal load (a thread holding the GIL
must get the CPU to hand it back) and below every thread of the loop, and the executor's
switch interval is short (:func:`~ulel_session.rt.RtOptions.apply`), so the hand-off costs
the loop a fraction of a millisecond at most. :meth:`HotLog.warm` fills the caches of
:mod:`inspect` before the session starts.
"""
from __future__ import annotations

import collections
import inspect
import sys
import threading
import time

from . import rt

#: kernel name of the background thread (:data:`ulel_session.rt.BACKGROUND_THREADS`)
THREAD_NAME = 'ulel.log'
LEVELS = ('info', 'warning', 'error')


class HotLog:
    """Throttled, deferred logging for the control path.

    Parameters
    ----------
    logger : object
        Has ``info``, ``warning`` and ``error`` taking one string (rclpy's node logger);
        called only from the background thread.
    throttle : float
        Default seconds between two messages of one call site (0: every message).
    capacity : int
        Messages queued at most; beyond it the newest are dropped and counted.
    clock : callable
        Seconds, monotonic (tests).

    Attributes
    ----------
    dropped : int
        Messages lost because the queue was full.
    suppressed : int
        Messages the throttle left out (each emitted message says how many of its site).
    """

    def __init__(self, logger, throttle: float = 1.0, capacity: int = 256,
                 clock=time.monotonic):
        self.logger = logger
        self.throttle = float(throttle)
        self.clock = clock
        self.dropped = 0
        self.suppressed = 0
        self._queue: collections.deque = collections.deque()
        self._capacity = int(capacity)
        self._sites: dict = {}              # call site -> [time of last emission, suppressed]
        self._wake = threading.Condition(threading.Lock())
        self._thread: threading.Thread | None = None
        self._closed = False
        self._pending = 0                   # queued or being emitted (flush waits for 0)

    # ------------------------------------------------------------------ the hot side

    def info(self, text: str, throttle: float | None = None) -> bool:
        return self._put('info', text, throttle, sys._getframe(1))

    def warning(self, text: str, throttle: float | None = None) -> bool:
        return self._put('warning', text, throttle, sys._getframe(1))

    def error(self, text: str, throttle: float | None = None) -> bool:
        return self._put('error', text, throttle, sys._getframe(1))

    def log(self, level: str, text: str, throttle: float | None = None) -> bool:
        """``level`` in :data:`LEVELS`; the call site is the caller of :meth:`log`."""
        if level not in LEVELS:
            raise ValueError(f'hotlog: unknown level {level!r} (one of {", ".join(LEVELS)})')
        return self._put(level, text, throttle, sys._getframe(1))

    def _put(self, level, text, throttle, frame) -> bool:
        """Queue ``text`` unless its site spoke less than ``throttle`` s ago; True if queued."""
        site = (frame.f_code, frame.f_lineno)
        now = self.clock()
        gap = self.throttle if throttle is None else float(throttle)
        st = self._sites.get(site)
        if st is not None and now - st[0] < gap:
            st[1] += 1
            self.suppressed += 1
            return False
        more = st[1] if st is not None else 0
        self._sites[site] = [now, 0]
        if more:
            text = f'{text} (+{more} like it in the last {now - st[0]:.1f} s)'
        with self._wake:
            if self._closed or len(self._queue) >= self._capacity:
                self.dropped += 1
                return False
            self._queue.append((level, text))
            self._pending += 1
            self._wake.notify()
        self._ensure_thread()
        return True

    # ------------------------------------------------------------------ the background side

    def warm(self) -> None:
        """Start the thread and fill :mod:`inspect`'s module cache there (call once the
        node's imports are done, before the session starts)."""
        with self._wake:
            if self._closed:
                return
            self._queue.append(('warm', ''))
            self._pending += 1
            self._wake.notify()
        self._ensure_thread()

    def _ensure_thread(self):
        if self._thread is None:
            with self._wake:
                if self._thread is None and not self._closed:
                    self._thread = threading.Thread(target=self._run, name=THREAD_NAME,
                                                    daemon=True)
                    self._thread.start()

    def _run(self):
        rt.background_thread(THREAD_NAME)
        while True:
            with self._wake:
                while not self._queue and not self._closed:
                    self._wake.wait()
                if not self._queue:
                    return
                level, text = self._queue.popleft()
            try:
                self._emit(level, text)
            except Exception:               # a logger that fails must not end the thread
                pass
            finally:
                with self._wake:
                    self._pending -= 1
                    self._wake.notify_all()

    def _emit(self, level, text):
        # one call site per severity: rclpy refuses a severity change at one site
        if level == 'warm':
            inspect.getframeinfo(sys._getframe())      # walks sys.modules once, here
        elif level == 'info':
            self.logger.info(text)
        elif level == 'warning':
            self.logger.warning(text)
        else:
            self.logger.error(text)

    def flush(self, timeout: float = 2.0) -> bool:
        """Wait until every queued message was handed to the logger; False on timeout."""
        end = time.monotonic() + timeout
        with self._wake:
            while self._pending and self._thread is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._wake.wait(left)
        return True

    def close(self, timeout: float = 2.0) -> None:
        """Emit what is queued, then end the thread (later messages are dropped)."""
        self.flush(timeout)
        with self._wake:
            self._closed = True
            self._wake.notify_all()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
