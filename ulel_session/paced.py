"""A data writer that a slow reader paces instead of killing: :class:`PacedPublisher`.

Lockstep topics are reliable keep-all. A reliable reader that does not take its samples
(the recorder at nice 19 on a loaded machine, a frozen ``ros2 topic echo``) keeps them in the
writer's history until it acknowledges them; once that history is full (Fast DDS resource
limits, 5000 samples by default), ``write`` blocks for the reliability ``max_blocking_time``
(100 ms) and rclpy's ``publish`` then raises ``RCLError: Failed to publish: cannot publish
data``. Raised in a subscription callback, that is a FATAL of the executor and the end of
the whole process (a container takes its other node with it).

:class:`PacedPublisher` (``Node.create_publisher(..., publisher_class=PacedPublisher)``, see
:meth:`ulel_session.node_base.GraphNode.data_publisher`) catches that error:

* lockstep: the same message is written again until the history has room, i.e. the writer
  waits for its slowest reliable reader (each try already blocked ``max_blocking_time``, so
  the retry does not spin). The session is paced, nothing is lost. A reader that blocks
  one publish longer than the node's ``publish_timeout`` ends the session with a reason
  (the node's :meth:`on_publish_stalled`), never an exception.
* real time: the writers are keep-last (they never block on a reader); a failed publish is
  counted and the sample dropped at once (a tick never waits).

Counted in the node's counters (so in /diagnostics): ``publish_blocked`` (publishes that had
to wait), ``publish_failed`` (dropped), and ``publish_wait_s`` / ``publish_wait_max_s``
(:meth:`PublishBook.values`).
"""
from __future__ import annotations

import time

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.publisher import Publisher

#: what rclpy raises when the middleware refuses a write
PublishError = _rclpy.RCLError
#: a failed write that returned sooner than this was not blocked by a full history (the
#: retry then sleeps a little, so a persistent error cannot spin a core)
_QUICK_FAIL_S = 0.005


class PublishBook:
    """Per-node account of publishes a reader held up (shared by the node's writers).

    Parameters
    ----------
    counters : ulel_session.wire.Counters
        The node's counters (``publish_blocked``, ``publish_failed`` are added).
    timeout : float
        Lockstep: s one publish may wait for room before the session ends.
    realtime : bool
        Real time: never wait, drop and count.
    on_stalled : callable
        ``on_stalled(topic, waited_s, error_text)``: the node ends its session (called
        once; publishes after it are dropped).
    log : callable
        ``log(text)``: a throttled warning.
    ended : callable
        True once the node is ending (publishes are then dropped).
    on_blocked : callable
        Called when a publish starts to wait (the node publishes its /diagnostics).
    """

    def __init__(self, counters, timeout: float, realtime: bool, on_stalled, log,
                 ended=lambda: False, on_blocked=lambda: None):
        self.counters = counters
        self.timeout = float(timeout)
        self.realtime = bool(realtime)
        self.on_stalled = on_stalled
        self.log = log
        self.ended = ended
        self.on_blocked = on_blocked
        self.wait_s = 0.0
        self.wait_max_s = 0.0
        self.stalled = None                # (topic, waited) once a publish gave up
        counters.declare('publish_blocked', 'publish_failed')

    def values(self) -> dict:
        v = {'publish_wait_s': self.wait_s, 'publish_wait_max_s': self.wait_max_s}
        if self.stalled is not None:
            v['publish_stalled'] = f'{self.stalled[0]} after {self.stalled[1]:.1f} s'
        return v

    def blocked(self, pub, msg, exc) -> bool:
        """``pub.publish(msg)`` raised ``exc``: wait for room (lockstep) or drop (real
        time); True once written."""
        topic = pub.topic_name
        if self.realtime or self.stalled is not None or self.ended():
            self.counters.inc('publish_failed')
            self.log(f'{topic}: publish failed, sample dropped ({exc})')
            return False
        self.counters.inc('publish_blocked')
        # said at once (the node's /diagnostics timer cannot run while its executor thread
        # waits here): the launcher then lets a niced recorder catch up
        self.on_blocked()
        t0 = time.monotonic()
        self.log(f'{topic}: a reliable reader holds the full history; waiting for it '
                 f'(the session is paced by its slowest reader)')
        while True:
            t_try = time.monotonic()
            try:
                pub.raw_publish(msg)
            except PublishError as again:
                now = time.monotonic()
                waited = now - t0
                if self.ended():
                    self._account(waited)
                    self.counters.inc('publish_failed')
                    return False
                if waited > self.timeout:
                    self._account(waited)
                    self.counters.inc('publish_failed')
                    self.stalled = (topic, waited)
                    self.on_stalled(topic, waited, str(again).split(',')[0])
                    return False
                if now - t_try < _QUICK_FAIL_S:
                    time.sleep(0.01)
                continue
            self._account(time.monotonic() - t0)
            return True

    def _account(self, waited):
        self.wait_s += waited
        self.wait_max_s = max(self.wait_max_s, waited)


class PacedPublisher(Publisher):
    """An rclpy publisher whose ``publish`` never raises on a full history; see the module
    docstring. :attr:`book` (a :class:`PublishBook`) is set by the node after creation;
    without one it behaves as rclpy's."""

    book: PublishBook | None = None

    def raw_publish(self, msg):
        Publisher.publish(self, msg)

    def publish(self, msg) -> None:
        try:
            Publisher.publish(self, msg)
        except PublishError as exc:
            if self.book is None:
                raise
            self.book.blocked(self, msg, exc)
