"""Plant-side supervisor and input gate (no rclpy): one state machine for plant_sim and
hardware_bridge.

:class:`PlantSupervisor` owns every decision the last line makes for sample ``k``: the mode
(an explicit state machine, :data:`TRANSITIONS`), the watchdog, the e-stop latch (through an
:class:`ulel_session.authority.EstopBook`, per source), the joint-limit latch, the re-arm
rules, the recovery mode and the torque to apply. :class:`InputGate` is the one intake of
/torque_command, /disturbance and /reference: decode, plausibility, staleness, single writer
(:class:`ulel_session.authority.WriterLock`), every refusal counted by reason.

Modes (:class:`Mode`) and what the plant applies in each
---------------------------------------------------------
==============  ==============================================================  ============
mode            entered by                                                      torque
==============  ==============================================================  ============
waiting         construction                                                    (none)
running         start; re-arm inside the limits; commands back; recovery done   command
watchdog_safe   command lost (``watchdog_periods`` samples without one)         safe
estopped        any e-stop source (latched)                                     safe
limit_tripped   a position beyond a hard joint limit (latched)                  safe
faulted         a refused writer (policy ``go_safe``), a drive fault, a         safe
                non-finite state (latched)
recovery        re-arm while beyond a limit (``recovery: true``)                inward only
done / failed   end of session / a fatal error (terminal)                       (none)
==============  ==============================================================  ============

*Safe* torque: zero, or ``-safe_damping * q_dot`` (clipped). Latched modes leave only by
:meth:`PlantSupervisor.rearm`: every e-stop source released (authority's book), the state
finite and plausible; inside the limits -> running, beyond one -> recovery (or refused when
``recovery`` is off).

**Recovery** (after a limit trip with zero torque the elbow rests below q_min
and a plain re-arm would be refused forever): the command passes, except that on a joint
beyond its limit a component pointing further out is replaced by the safe torque's inward
part (zero, or damping that brakes an outward motion). The controller (whose soft zone
already pushes back) brings the joint inside; once every joint is inside the mode is
running. A new trip cannot happen in recovery; an e-stop or fault still latches.

**Watchdog** (real time only: in lockstep the plant waits for each command): with ``a`` samples since the newest valid
command's own step: ``a = 0`` applies it; ``1 <= a <= watchdog_hold_periods`` holds it (a
late sample, counted ``watchdog_holds``); up to ``watchdog_periods`` the torque ramps
linearly from the held command to the safe torque; at ``a >= watchdog_periods`` (or no
command at all) the controller is lost: mode watchdog_safe (``watchdog_trips``), left as
soon as a command for the current step arrives. **Start-up grace**: during the first
``grace_cycles`` samples no deadline miss is counted and a missing command gives the safe
torque without a trip, so a slow first cycle after bring-up latches nothing.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

import numpy as np

from ulel_control import safety
from ulel_control.safety import JointLimits
from ulel_session.authority_core import EstopBook, WriterLock

TORQUE_COMMAND, DISTURBANCE, REFERENCE = '/torque_command', '/disturbance', '/reference'


class Mode(enum.Enum):
    WAITING = 'waiting'
    RUNNING = 'running'
    WATCHDOG_SAFE = 'watchdog_safe'
    ESTOPPED = 'estopped'
    LIMIT_TRIPPED = 'limit_tripped'
    FAULTED = 'faulted'
    RECOVERY = 'recovery'
    DONE = 'done'
    FAILED = 'failed'


class Event(enum.Enum):
    START = 'start'
    ESTOP = 'estop'
    LIMIT = 'limit'
    LOST = 'lost'              # watchdog: no command for watchdog_periods samples
    BACK = 'back'              # watchdog: a command for the current step again
    FAULT = 'fault'
    REARM = 'rearm'            # re-arm accepted, state inside the limits
    REARM_OUTSIDE = 'rearm_outside'   # re-arm accepted, a joint beyond its limit
    INSIDE = 'inside'          # recovery: every joint inside again
    END = 'end'
    FAIL = 'fail'


M, E = Mode, Event
_ENDS = {E.END: M.DONE, E.FAIL: M.FAILED}
_LATCH = {E.ESTOP: M.ESTOPPED, E.FAULT: M.FAULTED}
_REARM = {E.REARM: M.RUNNING, E.REARM_OUTSIDE: M.RECOVERY}

#: mode -> {event: next mode}; an event missing from a row leaves the mode as it is
#: (e.g. a second e-stop while e-stopped, a limit while e-stopped: the stop stays)
TRANSITIONS: dict[Mode, dict[Event, Mode]] = {
    M.WAITING: {E.START: M.RUNNING, **_ENDS},
    M.RUNNING: {**_LATCH, E.LIMIT: M.LIMIT_TRIPPED, E.LOST: M.WATCHDOG_SAFE, **_ENDS},
    M.WATCHDOG_SAFE: {**_LATCH, E.LIMIT: M.LIMIT_TRIPPED, E.BACK: M.RUNNING, **_ENDS},
    M.ESTOPPED: {**_REARM, **_ENDS},
    M.LIMIT_TRIPPED: {**_LATCH, **_REARM, **_ENDS},
    M.FAULTED: {E.ESTOP: M.ESTOPPED, **_REARM, **_ENDS},
    M.RECOVERY: {**_LATCH, E.INSIDE: M.RUNNING, **_ENDS},
    M.DONE: {},
    M.FAILED: {},
}

#: modes in which the safe torque is applied
SAFE_MODES = frozenset({M.WATCHDOG_SAFE, M.ESTOPPED, M.LIMIT_TRIPPED, M.FAULTED})
#: modes left only by a re-arm
LATCHED_MODES = frozenset({M.ESTOPPED, M.LIMIT_TRIPPED, M.FAULTED})
#: modes in which samples are integrated
ACTIVE_MODES = frozenset({M.RUNNING, M.RECOVERY}) | SAFE_MODES

WRITER_POLICIES = ('go_safe', 'refuse_only')


class Counts:
    """Named counters (the interface of :class:`ulel_session.wire.Counters`)."""

    def __init__(self):
        self.c: dict[str, int] = {}

    def inc(self, key: str, n: int = 1):
        self.c[key] = self.c.get(key, 0) + n

    def get(self, key: str) -> int:
        return self.c.get(key, 0)

    def reject(self, topic: str, reason: str):
        self.inc(f'rejected {topic} {reason}')
        self.inc('rejected')

    def declare(self, *names):
        """Counters shown (as 0) in /diagnostics before their first event."""
        for n in names:
            self.c.setdefault(n, 0)


@dataclass(frozen=True)
class SupervisorConfig:
    """What the supervisor needs of the config (see :meth:`from_cfg`).

    Attributes
    ----------
    torque_limit : tuple of float, shape (2,)
        Last-line limit (N m), only used to count clipped commands and clip the safe torque.
    limits : JointLimits
    safe_damping : float
        N m s/rad; 0: the safe torque is zero.
    realtime : bool
        Watchdog, grace and deadline misses only in real time.
    watchdog_hold_periods, watchdog_periods : int
        Hold a late command for up to ``hold`` samples, ramp to the safe torque until
        ``watchdog_periods``, then the controller is lost.
    grace_cycles : int
        Samples after the start without deadline misses or watchdog trips.
    recovery : bool
        Re-arm beyond a limit enters recovery (False: refused).
    writer_policy : {'go_safe', 'refuse_only'}
        What a refused writer does besides being refused and counted.
    """

    torque_limit: tuple = (40.0, 20.0)
    limits: JointLimits = field(default_factory=JointLimits)
    safe_damping: float = 0.0
    realtime: bool = False
    watchdog_hold_periods: int = 3
    watchdog_periods: int = 12
    grace_cycles: int = 25
    recovery: bool = True
    writer_policy: str = 'go_safe'

    def __post_init__(self):
        tl = tuple(float(x) for x in self.torque_limit)
        object.__setattr__(self, 'torque_limit', tl)
        if len(tl) != 2 or not all(math.isfinite(x) and x > 0 for x in tl):
            raise ValueError(f'plant.torque_limit: two positive finite values, got {tl}')
        if not (math.isfinite(self.safe_damping) and self.safe_damping >= 0):
            raise ValueError(f'safe_damping: must be >= 0, got {self.safe_damping!r}')
        if not 0 <= self.watchdog_hold_periods < self.watchdog_periods:
            raise ValueError(f'watchdog_hold_periods: must be >= 0 and below watchdog_periods '
                             f'({self.watchdog_periods}), got {self.watchdog_hold_periods}')
        if self.grace_cycles < 0:
            raise ValueError(f'grace_cycles: must be >= 0, got {self.grace_cycles}')
        if self.writer_policy not in WRITER_POLICIES:
            raise ValueError(f'writer_policy: one of {WRITER_POLICIES}, got '
                             f'{self.writer_policy!r}')


class PlantSupervisor:
    """The plant-side state machine (see the module docstring).

    Parameters
    ----------
    config : SupervisorConfig
    counters : object with ``inc``/``get``, optional
        Where events are counted (a node passes its ``Counters``).
    estop : EstopBook-like, optional
        Has ``book`` or is a book; ``may_release()`` and ``rearm()`` (authority's
        ``EstopBook`` or ``EstopReaders``).
    log : callable(level: str, text: str), optional

    Attributes
    ----------
    mode : Mode
    reason : str
        Reason of the last entry into a safe mode ('' if none).
    latest : tuple or None
        ``(k, u)`` the newest valid command (real time).
    """

    def __init__(self, config: SupervisorConfig, counters=None, estop=None, log=None):
        self.cfg = config
        self.counters = counters if counters is not None else Counts()
        self.estop = estop if estop is not None else EstopBook()
        self.log = log or (lambda level, text: None)
        self.mode = Mode.WAITING
        self.reason = ''
        self.history: list[tuple[Mode, Event, Mode]] = []
        self.latest = None
        self.samples = 0                 # samples chosen since the start
        self.counters.declare('steps', 'safe_steps', 'safe_steps_estop', 'watchdog_trips',
                              'watchdog_holds', 'watchdog_ramps', 'deadline_misses',
                              'limit_trips', 'estops', 'faults', 'torque_clipped',
                              'recovery_limited', 'rearms')

    # ---------------------------------------------------------------- state machine

    def fire(self, event: Event, reason: str = '') -> bool:
        """Apply ``event``; True when it changed the mode (see :data:`TRANSITIONS`)."""
        nxt = TRANSITIONS[self.mode].get(event)
        if nxt is None or nxt is self.mode:
            return False
        self.history.append((self.mode, event, nxt))
        prev, self.mode = self.mode, nxt
        if nxt in SAFE_MODES:
            self.reason = reason or event.value
        self.log('error' if nxt in LATCHED_MODES or nxt is M.FAILED else 'info',
                 f'supervisor: {prev.value} -> {nxt.value} ({event.value}'
                 f'{": " + reason if reason else ""})')
        return True

    @property
    def started(self) -> bool:
        return self.mode is not M.WAITING

    @property
    def ended(self) -> bool:
        return self.mode in (M.DONE, M.FAILED)

    @property
    def safe(self) -> bool:
        return self.mode in SAFE_MODES

    def start(self):
        """The session starts; an e-stop latched before it holds from sample 0."""
        self.fire(E.START)
        if self._book().latched:
            self.fire(E.ESTOP, 'e-stop latched before the start')

    def end(self):
        self.fire(E.END)

    def fail(self, reason: str):
        self.fire(E.FAIL, reason)

    def _book(self):
        return getattr(self.estop, 'book', self.estop)

    def on_estop(self, source: str, detail: str = ''):
        """A stop newly latched by the e-stop book (any source)."""
        self.counters.inc('estops')
        self.fire(E.ESTOP, detail or f'/estop from {source}')

    def stop(self, source: str, detail: str = ''):
        """Latch a stop in the book (pulse source) and in the mode."""
        self._book().stop(source, detail)
        self.on_estop(source, detail)

    def fault(self, reason: str):
        """A latched fault (refused writer with ``go_safe``, drive fault, bad state)."""
        self.counters.inc('faults')
        self.fire(E.FAULT, reason)

    def refused_writer(self, topic: str, why: str) -> bool:
        """A writer refused on ``topic``: goes safe with policy ``go_safe``; returns
        whether it did."""
        # before the start nothing is applied yet: the refusal is only counted
        if self.cfg.writer_policy == 'go_safe' and self.mode in (M.RUNNING, M.WATCHDOG_SAFE,
                                                                   M.LIMIT_TRIPPED,
                                                                   M.RECOVERY):
            self.fault(f'{topic}: {why}')
            return True
        return False

    # ---------------------------------------------------------------- re-arm

    def may_rearm(self, q, qd) -> tuple[bool, str]:
        """Would :meth:`rearm` succeed? ``(ok, why)``, no side effect."""
        if self.ended:
            return False, f'refused: session {self.mode.value}'
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        ok, why = self.estop.may_release()
        if not ok:
            return False, why
        if not (np.isfinite(q).all() and np.isfinite(qd).all()):
            return False, 'refused: state not finite'
        bad = safety.state_out_of_range(q, qd)
        if bad is not None:
            return False, f'refused: state implausible ({bad})'
        outside = safety.outside_hard_limits(q, self.cfg.limits).any()
        if outside and self.mode in LATCHED_MODES and not self.cfg.recovery:
            return False, (f'refused: position {q.tolist()} outside the joint limits '
                           f'[{list(self.cfg.limits.q_min)}, {list(self.cfg.limits.q_max)}]')
        return True, ''

    def rearm(self, q, qd) -> tuple[bool, str]:
        """``~/rearm``: ``(success, message)``; see the module docstring for the rules."""
        ok, why = self.may_rearm(q, qd)
        if not ok:
            return ok, why
        outside = safety.outside_hard_limits(q, self.cfg.limits).any()
        self.estop.rearm()
        if self.mode not in LATCHED_MODES:
            return True, f're-armed (was {self.mode.value})'
        self.counters.inc('rearms')
        if outside:
            self.fire(E.REARM_OUTSIDE)
            return True, (f're-armed into recovery: position {list(q)} outside the joint '
                          f'limits; only torque back inside is applied until it is inside')
        self.fire(E.REARM)
        return True, 're-armed'

    # ---------------------------------------------------------------- live limits

    def reconfigure(self, **changes) -> SupervisorConfig:
        """Apply accepted live changes (``torque_limit``, ``limits``, ``safe_damping``,
        watchdog fields, ``writer_policy``, ``recovery``); ValueError naming the field when
        the new config is invalid (nothing changes then)."""
        unknown = set(changes) - {f for f in SupervisorConfig.__dataclass_fields__}
        if unknown:
            raise ValueError(f'reconfigure: unknown field(s) {sorted(unknown)}')
        self.cfg = replace(self.cfg, **changes)
        return self.cfg

    # ---------------------------------------------------------------- commands

    def command(self, k: int, u) -> None:
        """A valid command for sample ``k`` (newest wins)."""
        if self.latest is None or k >= self.latest[0]:
            self.latest = (k, np.array(u, dtype=float))

    def safe_torque(self, qd) -> np.ndarray:
        return safety.safe_torque(qd, self.cfg.safe_damping, self.cfg.torque_limit)

    def _check_limits(self, q) -> None:
        if self.mode in (M.RUNNING, M.WATCHDOG_SAFE) and \
                safety.outside_hard_limits(q, self.cfg.limits).any():
            self.counters.inc('limit_trips')
            self.fire(E.LIMIT, f'position {np.asarray(q).tolist()} beyond '
                               f'[{list(self.cfg.limits.q_min)}, {list(self.cfg.limits.q_max)}]')

    def _recovery_torque(self, u, q, qd):
        lim = self.cfg.limits
        safe = self.safe_torque(qd)
        u = np.array(u, dtype=float)
        below = np.asarray(q) < np.asarray(lim.q_min)
        above = np.asarray(q) > np.asarray(lim.q_max)
        out_low = below & (u < 0)
        out_high = above & (u > 0)
        if out_low.any() or out_high.any():
            self.counters.inc('recovery_limited')
            u = np.where(out_low, np.maximum(safe, 0.0), u)
            u = np.where(out_high, np.minimum(safe, 0.0), u)
        if not (below.any() or above.any()):
            self.fire(E.INSIDE)
        return u

    def choose(self, k: int, q, qd) -> np.ndarray:
        """The torque (N m, shape (2,)) to apply over sample ``k`` from state ``(q, qd)``.

        Lockstep: the command of step ``k`` (the caller gave it with :meth:`command`).
        Real time: the watchdog policy on the newest command. Counted: ``steps``,
        ``safe_steps`` (and ``safe_steps_estop``), holds, ramps, deadline misses, clips.
        """
        if self.mode not in ACTIVE_MODES:
            raise RuntimeError(f'choose: supervisor is {self.mode.value}')
        c = self.counters
        self._check_limits(q)
        self.samples += 1
        c.inc('steps')
        lc = self.latest
        age = (k - lc[0]) if lc is not None else None
        rt = self.cfg.realtime
        armed = self.samples > self.cfg.grace_cycles
        if rt and armed and age != 0:
            c.inc('deadline_misses')
        if self.mode is M.WATCHDOG_SAFE and age == 0:
            self.fire(E.BACK)
        if self.mode in SAFE_MODES:
            return self._safe(qd)
        if not rt:
            if lc is None or age != 0:
                raise RuntimeError(f'choose: lockstep sample {k} without its command')
            u = lc[1]
        else:
            u = self._watchdog(age, lc, qd, armed)
            if u is None:
                return self._safe(qd)
        lim = np.asarray(self.cfg.torque_limit)
        if np.any(np.abs(u) > lim):
            c.inc('torque_clipped')
            u = np.clip(u, -lim, lim)        # the live limit (the plant clips again)
        if self.mode is M.RECOVERY:
            u = self._recovery_torque(u, q, qd)
        return u

    def _safe(self, qd):
        self.counters.inc('safe_steps')
        if self.mode is M.ESTOPPED:
            self.counters.inc('safe_steps_estop')
        return self.safe_torque(qd)

    def _watchdog(self, age, lc, qd, armed):
        """Real-time command of a running sample, or None when the controller is lost."""
        hold, loss = self.cfg.watchdog_hold_periods, self.cfg.watchdog_periods
        if age is None or age >= loss:
            if not armed:
                return self.safe_torque(qd)      # start-up grace: no trip, no latch
            self.counters.inc('watchdog_trips')
            self.fire(E.LOST, f'no /torque_command for {loss} samples'
                      if age is not None else 'no /torque_command yet')
            return None
        u = lc[1]
        if age <= hold:
            if age > 0:
                self.counters.inc('watchdog_holds')
            return u
        self.counters.inc('watchdog_ramps')
        w = (loss - age) / (loss - hold)
        return w * u + (1.0 - w) * self.safe_torque(qd)

    # ---------------------------------------------------------------- diagnostics

    def diagnostic_values(self) -> dict:
        """Contract 1 keys owned by the supervisor."""
        c = self.counters
        v = {'plant_mode': self.mode.value, 'safe_reason': self.reason}
        for key in ('steps', 'safe_steps', 'safe_steps_estop', 'watchdog_trips',
                    'watchdog_holds', 'deadline_misses'):
            v[key] = c.get(key)
        return v

    def diagnostic_level(self) -> int:
        """0 OK, 1 WARN (degraded: holds, misses, refused input), 2 ERROR (a safe mode
        other than an e-stop was entered, or a fault, or a refused writer)."""
        c = self.counters
        if self.mode is M.FAILED or c.get('faults') or c.get('limit_trips') \
                or c.get('watchdog_trips') or self.mode in (M.FAULTED, M.LIMIT_TRIPPED):
            return 2
        steps = max(c.get('steps'), 1)
        if c.get('deadline_misses') > 0.01 * steps or c.get('watchdog_holds') > 0.01 * steps:
            return 2 if c.get('deadline_misses') > 0.05 * steps else 1
        if c.get('deadline_misses') or c.get('watchdog_holds') or c.get('rejected') \
                or c.get('estops'):
            return 1                     # an e-stop is the operator's: WARN, not ERROR
        return 0


# ====================================================================== input gate


class Refused(ValueError):
    """A message refused by the gate; ``reason`` is the counter key."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f'{reason}: {detail}')
        self.reason = reason


class InputGate:
    """The one intake of the plant's inputs: decode, plausibility, staleness, writer.

    Parameters
    ----------
    decoders : dict
        ``{topic: decode(msg) -> (k, value)}``; a decoder raises an exception with a
        ``reason`` attribute for a malformed message (:class:`ulel_session.wire.
        MessageError`). /disturbance's value is ``(d, kind)``, /reference's ``(3, 2)``.
    counters : object with ``inc``/``reject``
    locks : dict, optional
        ``{topic: WriterLock}`` (default: one per decoded topic, locked on the first
        writer heard).

    Notes
    -----
    Refusal reasons: the decoder's (``layout``, ``length``, ``non_finite``, ``step``,
    ``time``, ...), ``future``, ``out_of_range`` (|d| > ``safety.DISTURBANCE_ABS_MAX``; a reference beyond
    ``safety.reference_out_of_range``), ``stale`` (a step already integrated), and the
    writer lock's ``unknown_writer`` / ``second_writer`` / ``no_lock``.
    """

    WRITER_REASONS = ('unknown_writer', 'second_writer', 'no_lock')

    def __init__(self, decoders: dict, counters, locks: dict | None = None):
        self.decoders = dict(decoders)
        self.counters = counters
        self.locks = locks if locks is not None else {t: WriterLock(t) for t in decoders}
        self.last_refusal = ''

    def take(self, topic: str, msg, k_now: int | None = None, gid: str | None = None,
             n_writers: int | None = None, k_max: int | None = None):
        """``(k, value)`` of an accepted message (counted ``in <topic>``); raises
        :class:`Refused` (counted ``rejected <topic> <reason>``) otherwise.

        ``k_now``: the next sample to integrate (older steps are ``stale``); None: no
        staleness check. ``k_max``: newer steps are ``future`` (real time: a command
        for a state not yet published). ``gid``/``n_writers``: the writer (see ``WriterLock.check``);
        both None for an in-process call.
        """
        try:
            lock = self.locks.get(topic)
            if lock is not None and (gid is not None or n_writers is not None):
                why = lock.check(gid, n_writers)
                if why is not None:
                    raise Refused(why, lock.describe(gid))
            try:
                k, value = self.decoders[topic](msg)
            except (ValueError, TypeError, AttributeError) as exc:
                raise Refused(getattr(exc, 'reason', type(exc).__name__), str(exc)) from None
            why = self.implausible(topic, value)
            if why is not None:
                raise Refused('out_of_range', why)
            if k_now is not None and k < k_now:
                raise Refused('stale', f'step {k} < {k_now}')
            if k_max is not None and k > k_max:
                raise Refused('future', f'step {k} > {k_max}')
        except Refused as exc:
            self.counters.reject(topic, exc.reason)
            self.last_refusal = f'{topic}: {exc}'
            raise
        self.counters.inc('in ' + topic)
        return k, value

    @staticmethod
    def implausible(topic: str, value) -> str | None:
        """Why a decoded value is implausible, or None."""
        if topic == DISTURBANCE:
            d = np.asarray(value[0])
            if np.any(np.abs(d) > safety.DISTURBANCE_ABS_MAX):
                return f'|d| > {safety.DISTURBANCE_ABS_MAX:g}'
        elif topic == REFERENCE:
            return safety.reference_out_of_range(value)
        return None
