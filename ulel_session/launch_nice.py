"""Lockstep priorities of a session's processes, the launcher's policy: :class:`OffPathNice`.

Lockstep only (in real time the loop runs at SCHED_FIFO and the recorder at its own
``rt.priority``): once the session runs, the nodes off the critical path of a step yield
(:data:`OffPathNice.LOCKSTEP_NICE`); the recorder goes back to nice 0 when a writer had to
wait for it, and for its drain after /session/done.
"""
from __future__ import annotations

from .plan import RECORDER, REFERENCE


class OffPathNice:
    """The nice values of the off-path nodes of one session.

    Parameters
    ----------
    realtime : bool
        A real-time session: nothing is reniced.
    say : callable
        ``say(text)``: one line for the launcher's user.
    """

    #: lockstep nice values of the nodes off the critical path of a step, set once the
    #: session runs (not during bring-up, where a niced process starts last and holds the
    #: barrier): the recorder (it takes what the others wrote; reliable keep-all holds it
    #: for it) and the reference generator (it runs ``reference_lead`` steps ahead). On
    #: 2 cores, at nice 0 they preempt the plant -> controller -> PSO chain on every
    #: message (40 s adaptive recorded: 3.0x -> 3.3x real time at nice 19). Never in real
    #: time: there the loop runs at SCHED_FIFO anyway, and a niced recorder under load
    #: would drop samples.
    LOCKSTEP_NICE = {RECORDER: 19, REFERENCE: 10}

    def __init__(self, realtime: bool, say):
        self.realtime = bool(realtime)
        self.say = say
        self.recorder_boosted = False        # the niced recorder is back at nice 0
        self.recorder_fell_behind = False    # ... because a writer waited for it

    def session_runs(self, children):
        """The plant's first step: the off-path nodes yield (a container's node is left:
        its process is on the path)."""
        if self.realtime:
            return
        for name, nice in self.LOCKSTEP_NICE.items():
            if any(children.same_process(name, n) for n in children.procs if n != name):
                continue
            children.renice(name, nice)

    def recorder_keeps_up(self, children, diagnostics: dict):
        """Once a writer had to wait for a reader (``publish_blocked`` in its /diagnostics:
        a full keep-all history, the session paced by its slowest reader), the niced
        recorder is behind (beside busy processes nice 19 gets ~1 % of a core); it runs at
        nice 0 from then on, so it keeps up instead of pacing the session."""
        if self.recorder_boosted or self.realtime or RECORDER not in children.procs:
            return
        blocked = 0
        for v in diagnostics.values():
            try:
                blocked += int(float(v.get('publish_blocked', 0) or 0))
            except ValueError:
                pass
        if blocked:
            self.recorder_boosted = self.recorder_fell_behind = True
            if children.renice(RECORDER, 0):
                self.say(f'{RECORDER} fell behind (a writer waited for it): nice 0 from now on')

    def recorder_drains(self, children):
        """/session/done: the critical path is gone, so the recorder drains what it is
        behind at nice 0 (niced 19 beside two busy processes it was still draining a 100 s
        session's backlog when the launcher's drain timeout stopped it: 3,578 samples
        lost)."""
        if self.realtime or RECORDER not in children.procs or self.recorder_boosted:
            return
        self.recorder_boosted = True
        children.renice(RECORDER, 0)
