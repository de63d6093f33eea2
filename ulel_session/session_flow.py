"""The run of a launched session as a state machine (no rclpy), on the model of the plant's
supervisor (:mod:`ulel_sim.supervisor`): :class:`Phase` and :class:`Event` enums, one
transition table (:data:`TRANSITIONS`), one :meth:`Flow.fire`; and one exit-policy table
(:data:`EXIT_POLICY`) that says what a node's exit means in each part of the run.

Phases (entered by -> left by)
------------------------------
==============  ==========================================  =================================
phase           entered by                                  left by
==============  ==========================================  =================================
prepared        the plan (every setting checked)            warm-up, spawn, a stop signal
warm            the numba kernels compiled once             spawn, a stop signal
spawned         every node process started                  the plant's first step, its end
running         the plant's first step                      /session/done, the plant's exit
ended           /session/done (or the plant's exit)         the plant's clean exit, a stuck
                                                            plant (stopped, degraded)
draining        the plant gone: the others end by           every process stopped
                themselves, the recorder drains
stopped         every process exited                        the recording analyzed
analyzed        ``ulel-analyze`` read the bag (terminal)
failed          a node's exit that the policy calls a       (terminal)
                failure, an unreadable recording
interrupted     SIGINT / SIGTERM to the launcher            (terminal)
==============  ==========================================  =================================

Exit policy: a node's exit is judged by its role (the plant side, the recorder, the live view,
the PSO server, or a node the control cannot do without), by when it came (before
/session/done, after it, or in the launcher's own stop) and by its code (clean: 0 while the
session runs, 0/130/143 when the launcher stopped it). The verdict differs between lockstep
(every node is part of each step: a lost one fails the session) and real time (the control
goes on without the PSO server, which holds the last gains, and without the recorder).
"""
from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field

from .plan import LIVE, PSO, RECORDER

#: Exit codes of a node stopped by the launcher (or finished) that are not a failure.
STOPPED_OK = (0, 130, 143)


class Phase(enum.Enum):
    PREPARED = 'prepared'
    WARM = 'warm'
    SPAWNED = 'spawned'
    RUNNING = 'running'
    ENDED = 'ended'
    DRAINING = 'draining'
    STOPPED = 'stopped'
    ANALYZED = 'analyzed'
    FAILED = 'failed'
    INTERRUPTED = 'interrupted'


class Event(enum.Enum):
    WARMED = 'warmed'
    SPAWNED = 'spawned'
    PLANT_STARTED = 'plant_started'
    DONE = 'done'                  # /session/done, or the plant's exit
    PLANT_EXITED = 'plant_exited'  # the plant's clean exit after the end
    STUCK = 'stuck'                # the plant still running long after the end
    STOPPED = 'stopped'            # every process exited
    ANALYZED = 'analyzed'
    FAIL = 'fail'
    INTERRUPT = 'interrupt'


P, E = Phase, Event
_ANY = {E.FAIL: P.FAILED, E.INTERRUPT: P.INTERRUPTED}

#: phase -> {event: next phase}; an event missing from a row leaves the phase as it is
#: (e.g. /session/done heard again once ended)
TRANSITIONS: dict[Phase, dict[Event, Phase]] = {
    P.PREPARED: {E.WARMED: P.WARM, E.SPAWNED: P.SPAWNED, **_ANY},
    P.WARM: {E.SPAWNED: P.SPAWNED, **_ANY},
    P.SPAWNED: {E.PLANT_STARTED: P.RUNNING, E.DONE: P.ENDED, **_ANY},
    P.RUNNING: {E.DONE: P.ENDED, **_ANY},
    P.ENDED: {E.PLANT_EXITED: P.DRAINING, E.STUCK: P.DRAINING, **_ANY},
    P.DRAINING: {E.STOPPED: P.STOPPED, **_ANY},
    P.STOPPED: {E.ANALYZED: P.ANALYZED, **_ANY},
    P.ANALYZED: {},
    P.FAILED: {E.INTERRUPT: P.INTERRUPTED},
    P.INTERRUPTED: {},
}

#: phases in which the launcher waits for the plant to end the session
WATCH_PHASES = frozenset({P.SPAWNED, P.RUNNING, P.ENDED})


class Role(enum.Enum):
    PLANT = 'plant'            # plant_sim or hardware_bridge (and a node of its process)
    RECORDER = 'recorder'
    LIVE = 'live'
    PSO = 'pso'
    CORE = 'core'              # the controller, the reference generator


class When(enum.Enum):
    RUNNING = 'running'        # before /session/done
    ENDED = 'ended'            # after /session/done
    STOPPED = 'stopped'        # in (or after) the launcher's own stop


class Verdict(enum.Enum):
    OK = 'ok'                  # ended by itself, or stopped
    WARN = 'warn'              # said; the session goes on, its verdict unchanged
    DEGRADED = 'degraded'      # the session goes on and is reported degraded (exit 1)
    FAILED = 'failed'          # the session fails (exit 1), the rest is stopped


@dataclass(frozen=True)
class Rule:
    """What one exit means: the verdict in lockstep, in real time, and what the launcher
    says after ``NAME exited with code RC`` (``{log}``: the node's log) when it goes on."""
    lockstep: Verdict
    realtime: Verdict
    says: str = ''


V = Verdict
_OK = Rule(V.OK, V.OK)
_FAIL = Rule(V.FAILED, V.FAILED)
_LIVE = Rule(V.WARN, V.WARN, ' (log: {log}); the session goes on')
_PSO = Rule(V.FAILED, V.DEGRADED, '; the controller holds its last gains, the session goes on')
_REC = Rule(V.FAILED, V.DEGRADED, ' (log: {log}); the control goes on, the rest of the '
            'session is not recorded')
_WENT_ON = Rule(V.FAILED, V.DEGRADED, ' (log: {log}); the control went on')

#: (role, when, clean exit) -> rule: the one place that says what an exit means
EXIT_POLICY: dict[tuple[Role, When, bool], Rule] = {
    **{(r, w, True): _OK for r in Role for w in When},
    # clean before the end: the recorder may end by itself; a PSO server or a core node
    # never does (the launcher first waits a moment for a late /session/done)
    (Role.PSO, When.RUNNING, True): _PSO,
    (Role.CORE, When.RUNNING, True): _FAIL,
    (Role.PLANT, When.RUNNING, False): _FAIL,
    (Role.PLANT, When.ENDED, False): _FAIL,
    (Role.PLANT, When.STOPPED, False): _OK,        # stopped by the launcher after a fault
    (Role.RECORDER, When.RUNNING, False): _REC,
    (Role.RECORDER, When.ENDED, False): _REC,
    (Role.RECORDER, When.STOPPED, False): _WENT_ON,
    (Role.LIVE, When.RUNNING, False): _LIVE,
    (Role.LIVE, When.ENDED, False): _LIVE,
    (Role.LIVE, When.STOPPED, False): _OK,         # a viewer: never the session's verdict
    (Role.PSO, When.RUNNING, False): _PSO,
    (Role.PSO, When.ENDED, False): _PSO,
    (Role.PSO, When.STOPPED, False): _WENT_ON,
    (Role.CORE, When.RUNNING, False): _FAIL,
    (Role.CORE, When.ENDED, False): _FAIL,
    (Role.CORE, When.STOPPED, False): _FAIL,
}

_ROLES = {RECORDER: Role.RECORDER, LIVE: Role.LIVE, PSO: Role.PSO}


@dataclass
class Flow:
    """The state of one session's run: its phase, when each phase was entered, and the
    nodes that failed it or left it degraded.

    Parameters
    ----------
    realtime : bool
        Which column of :data:`EXIT_POLICY` applies.
    plant : str
        The plant side's node name (``plant_sim`` or ``hardware_bridge``).
    """
    realtime: bool
    plant: str
    phase: Phase = Phase.PREPARED
    failed: list = field(default_factory=list)
    degraded: list = field(default_factory=list)
    #: when each phase was entered, s since the flow was made (outcome.json ``phases_s``)
    entered: dict = field(default_factory=dict)
    t0: float = field(default_factory=time.monotonic)

    def __post_init__(self):
        self.entered.setdefault(self.phase.value, 0.0)

    def fire(self, event: Event) -> Phase:
        """Take ``event``: the next phase from :data:`TRANSITIONS` (none: unchanged)."""
        nxt = TRANSITIONS[self.phase].get(event)
        if nxt is not None and nxt is not self.phase:
            self.phase = nxt
            self.entered.setdefault(nxt.value, time.monotonic() - self.t0)
        return self.phase

    def role(self, name: str) -> Role:
        return Role.PLANT if name == self.plant else _ROLES.get(name, Role.CORE)

    def when(self) -> When:
        if self.phase in (P.SPAWNED, P.RUNNING, P.PREPARED, P.WARM):
            return When.RUNNING
        return When.ENDED if self.phase is P.ENDED else When.STOPPED

    def judge_exit(self, name: str, rc: int, when: When | None = None) -> tuple[Verdict, Rule]:
        """The verdict on ``name``'s exit with code ``rc`` now (or ``when``); a degraded or
        failed node is noted, a failure fires :attr:`Event.FAIL`."""
        when = self.when() if when is None else when
        clean = rc == 0 if when is not When.STOPPED else rc in STOPPED_OK
        rule = EXIT_POLICY[(self.role(name), when, clean)]
        verdict = rule.realtime if self.realtime else rule.lockstep
        if verdict is V.DEGRADED and name not in self.degraded:
            self.degraded.append(name)
        elif verdict is V.FAILED:
            if name not in self.failed:
                self.failed.append(name)
            self.fire(E.FAIL)
        return verdict, rule
