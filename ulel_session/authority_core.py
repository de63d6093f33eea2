"""Command authority, the pure part (no rclpy): the e-stop book and the single-writer lock.

* :class:`EstopBook` - the e-stop tracked per *source*. A source is a writer of ``/estop``
  (its publisher GID in hex), the ``~/estop`` service (``'service:~/estop'``) or an
  incompatible-QoS event (``'qos_incompatible:<topic>'``). Any ``true`` latches the stop;
  ``false`` releases only the writer that sent it. :meth:`EstopBook.may_release` says
  whether a re-arm may succeed: never while a present source still asserts. *Pulse*
  sources (the service, QoS events, a writer that has left the graph) have no "release"
  message of their own: a successful re-arm clears them.
* :class:`WriterLock` - the single-writer rule of a command topic: lock onto one writer
  GID (the first one heard, or an expected one found in the graph); a message from any other
  writer is refused with a reason and counted per writer.

The rclpy helpers that feed them are :mod:`ulel_session.authority` (which re-exports these
names). Layer 0 (README, Design): imported by :mod:`ulel_sim.supervisor`.
"""
from __future__ import annotations

import collections
import time

#: the topics whose QoS mismatch is an ERROR (and, for /estop, a stop)
SAFETY_TOPICS = ('/estop', '/torque_command', '/joint_states', '/gains')

SERVICE_SOURCE = 'service:~/estop'
UNIDENTIFIED = 'writer:?'          # a message taken without its GID (a pulse source)


def gid_hex(data) -> str:
    """A GID (bytes or a sequence of ints, 16 bytes with Fast DDS) as lowercase hex."""
    return bytes(int(b) & 0xFF for b in data).hex()


def qos_source(topic: str) -> str:
    """The e-stop source name of an incompatible-QoS event on ``topic``."""
    return f'qos_incompatible:{topic}'


# ====================================================================== pure part


class EstopSource:
    """What the book knows of one source.

    Attributes
    ----------
    name : str
    asserting : bool
        Its newest word is "stop".
    pulse : bool
        A source with no release message of its own (service, QoS event, a writer gone from
        the graph): cleared by a successful re-arm.
    stops : int
        Stops it sent (every ``true``).
    changed_ns : int
        ``time.monotonic_ns()`` of its last change.
    detail : str
    """

    __slots__ = ('name', 'asserting', 'pulse', 'stops', 'changed_ns', 'detail')

    def __init__(self, name: str, pulse: bool):
        self.name = name
        self.asserting = False
        self.pulse = pulse
        self.stops = 0
        self.changed_ns = 0
        self.detail = ''

    def as_dict(self) -> dict:
        return {'asserting': self.asserting, 'pulse': self.pulse, 'stops': self.stops,
                'detail': self.detail}


class EstopBook:
    """The e-stop of a node, per source (see the module docstring).

    ``latched`` goes true on any stop and false only by :meth:`rearm`;
    :attr:`asserted` is whether some source asserts now.
    """

    def __init__(self):
        self.sources: dict[str, EstopSource] = {}
        self.latched = False
        self.stops = 0
        self.rearms = 0
        self.last_stop_source = ''

    def _src(self, source: str, pulse: bool) -> EstopSource:
        s = self.sources.get(source)
        if s is None:
            s = self.sources[source] = EstopSource(source, pulse)
        return s

    def update(self, source: str, stop: bool, detail: str = '', pulse: bool = False) -> bool:
        """Source ``source`` says ``stop`` (True) or releases (False).

        Returns
        -------
        bool
            True when this latched a stop that was not latched before.
        """
        s = self._src(source, pulse)
        s.changed_ns = time.monotonic_ns()
        s.detail = detail
        if not stop:
            if not s.pulse:
                s.asserting = False
            return False
        s.asserting = True
        s.stops += 1
        self.stops += 1
        self.last_stop_source = source
        new = not self.latched
        self.latched = True
        return new

    def stop(self, source: str, detail: str = '') -> bool:
        """A pulse stop (service call, QoS event): asserted until a re-arm clears it."""
        return self.update(source, True, detail, pulse=True)

    def gone(self, source: str):
        """Writer ``source`` left the graph: its word can no longer change, so it becomes a
        pulse (a re-arm may clear it)."""
        s = self.sources.get(source)
        if s is not None:
            s.pulse = True

    @property
    def asserted(self) -> bool:
        return any(s.asserting for s in self.sources.values())

    def asserting(self, pulses: bool = True) -> list[str]:
        """Names of the sources that assert (``pulses=False``: only the ones a re-arm
        cannot clear)."""
        return sorted(n for n, s in self.sources.items()
                      if s.asserting and (pulses or not s.pulse))

    def may_release(self) -> tuple[bool, str]:
        """``(ok, reason)``: may a re-arm release the stop? Refused while a present writer
        still asserts (its own ``false`` releases it)."""
        held = self.asserting(pulses=False)
        if held:
            return False, f'refused: /estop still asserted by {", ".join(held)}'
        return True, ''

    def rearm(self) -> tuple[bool, str]:
        """Release the latch if :meth:`may_release`; clears the pulse sources."""
        ok, why = self.may_release()
        if not ok:
            return ok, why
        for s in self.sources.values():
            if s.pulse:
                s.asserting = False
        was = self.latched
        self.latched = False
        if was:
            self.rearms += 1
        return True, 're-armed' if was else 're-armed (no stop was latched)'

    def state(self) -> dict[str, dict]:
        """``{source: {...}}`` for diagnostics and tests."""
        return {n: s.as_dict() for n, s in sorted(self.sources.items())}

    def diagnostic_values(self, prefix: str = 'estop') -> dict:
        return {f'{prefix}.latched': self.latched, f'{prefix}.asserted_by':
                ','.join(self.asserting()), f'{prefix}.stops': self.stops,
                f'{prefix}.last_source': self.last_stop_source}


class WriterLock:
    """Single-writer rule of one topic, keyed by publisher GID (hex str).

    Parameters
    ----------
    topic : str
    expected : str, optional
        Lock onto this GID from the start. Otherwise :meth:`lock` (e.g. from the graph at
        start, :meth:`lock_from_graph`) or the first writer heard (``lock_on_first``).
    lock_on_first : bool
        With no lock yet, take the first message's writer (one of :attr:`allowed` when
        that is set).

    Attributes
    ----------
    locked : str or None
    refused : int
        Messages refused.
    intruders : dict
        ``{gid: refused messages}``.
    """

    def __init__(self, topic: str, expected: str | None = None, lock_on_first: bool = True):
        self.topic = topic
        self.locked = expected
        self.lock_on_first = lock_on_first
        self.allowed: set[str] | None = None
        self.refused = 0
        self.intruders: dict[str, int] = collections.OrderedDict()
        self.last_reason = ''

    def lock(self, gid: str):
        self.locked = gid

    def lock_from_graph(self, writers: dict[str, str], node_name: str | None = None) \
            -> str | None:
        """Lock onto the one writer of ``writers`` (``{gid: node name}``), or the one of
        node ``node_name``. Returns None when locked, else why not (no lock is taken)."""
        cand = [g for g, n in writers.items() if node_name is None or n == node_name]
        if len(cand) != 1:
            who = ', '.join(f'{n}({g[:8]})' for g, n in writers.items()) or 'none'
            return (f'{self.topic}: cannot lock onto one writer'
                    f'{" of " + node_name if node_name else ""}: writers {who}')
        self.locked = cand[0]
        return None

    def check(self, gid: str | None, n_writers: int | None = None) -> str | None:
        """None when the message of writer ``gid`` is accepted, else the refusal reason.

        ``gid`` None (GID not available): accepted only while ``n_writers`` (the reader's
        matched writers) is 1 (``'second_writer'`` otherwise).
        """
        if gid is None:
            if n_writers is not None and n_writers > 1:
                return self._refuse('?', 'second_writer')
            return None
        if self.locked is None:
            if not self.lock_on_first:
                return self._refuse(gid, 'no_lock')
            if self.allowed is not None and gid not in self.allowed:
                return self._refuse(gid, 'unknown_writer')
            self.locked = gid
            return None
        if gid != self.locked:
            return self._refuse(gid, 'unknown_writer')
        return None

    def _refuse(self, gid: str, reason: str) -> str:
        self.refused += 1
        self.intruders[gid] = self.intruders.get(gid, 0) + 1
        self.last_reason = reason
        return reason

    def describe(self, gid: str | None) -> str:
        return (f'{self.topic}: message from writer {gid or "?"} refused '
                f'({self.last_reason}; locked onto {self.locked or "nobody"})')
