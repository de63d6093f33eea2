"""What the bridge does when its cycle comes late: a gap, a burst of gaps, a loss (pure).

A CiA 402 drive in cyclic synchronous torque mode holds its last target until the next
RPDO, so through a late cycle the arm got the torque of the last command; nothing the bridge
does after the cycle changes that. What it decides is what comes next:

**gap** (one cycle later than ``gap_periods``, up to ``overrun_periods``): ride through.
    The drives held the last target (a real drive does), the cycle after the gap measures
    the state afresh and sends the controller's command for it. Zero torque at this point
    would be a torque step on the arm (gravity) for a hold that is already over; the
    command watchdog (plant side, by steps) and the controller's own staleness checks still
    see the loop. Counted (``gaps``, ``gap_max``), never a change of mode.
**burst** (the stale time summed over the last ``burst_window`` cycles exceeds
    ``burst_late_periods``): limp, not latched. The loop does not hold its rate: the drives
    applied stale torques for a large share of the recent time, and the controller, whose
    law assumes one period between a state and its command, is no longer the loop it was
    tuned for. Zero torque with the drives kept in Operation enabled (the supervisor's
    command-loss response) until ``recover_cycles`` consecutive cycles came on time, then
    the controller's command again. Counted (``limp_entries``, ``limp_cycles``).
**loss** (one gap longer than ``overrun_periods``): latched safe state (zero torque, quick
    stop; ``~/rearm``). The default (20 periods, 80 ms) is the drives' consumer heartbeat
    timeout (100 ms) less the bridge's heartbeat period (20 ms): beyond it a drive may have
    faulted by itself (0x1016, EMCY 0x8130), i.e. the drives have lost their master, and
    the session needs an operator to bring them back.

Lateness is counted on the bridge's clock (a manual or step clock in the tests and in
lockstep, where every cycle is on time), so every case is tested with deterministic timing.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass

OK, GAP, LIMP, LOSS = 'ok', 'gap', 'limp', 'loss'


@dataclass
class GapVerdict:
    """What one cycle's timing means (``kind``: ok, gap, limp (entered or held), loss)."""

    kind: str
    late: float               # s beyond one period (0 for an on-time cycle)
    text: str = ''


class GapPolicy:
    """The bridge's gap, burst and loss policy (see the module docstring).

    Parameters
    ----------
    period : float
        The cycle period (s).
    gap_periods, overrun_periods : float
        A cycle later than ``gap_periods`` periods is a gap; later than ``overrun_periods``,
        a loss.
    burst_late_periods : float
        Stale time (in periods, summed over the gaps of the window) beyond which the
        window is a burst.
    burst_window : int
        Cycles of the window.
    recover_cycles : int
        Consecutive on-time cycles that end a limp.
    grace_cycles : int
        First cycles after the start that are never judged (bring-up).
    """

    def __init__(self, period: float, gap_periods: float = 1.5, overrun_periods: float = 20.0,
                 burst_late_periods: float = 25.0, burst_window: int = 250,
                 recover_cycles: int = 25, grace_cycles: int = 25):
        self.period = float(period)
        self.gap_periods = float(gap_periods)
        self.overrun_periods = float(overrun_periods)
        self.burst_late = float(burst_late_periods) * self.period
        self.burst_window = int(burst_window)
        self.recover_cycles = int(recover_cycles)
        self.grace_cycles = int(grace_cycles)
        self.recent: collections.deque = collections.deque()    # (cycle, late s) of gaps
        self.recent_late = 0.0
        self.limp = False
        self.on_time = 0                 # consecutive on-time cycles (limp: to recover)
        self.counters = {'gaps': 0, 'limp_entries': 0, 'limp_cycles': 0}
        self.gap_max = 0.0               # s, the longest cycle seen

    def observe(self, cycle: int, dt: float | None) -> GapVerdict:
        """Judge cycle ``cycle``, ``dt`` s after the previous one (None: the first)."""
        while self.recent and self.recent[0][0] <= cycle - self.burst_window:
            self.recent_late -= self.recent.popleft()[1]
        if dt is None or cycle < self.grace_cycles:
            return self._held(GapVerdict(OK, 0.0))
        self.gap_max = max(self.gap_max, dt)
        if dt > self.overrun_periods * self.period:
            return GapVerdict(LOSS, dt - self.period,
                              f'SYNC deadline missed: {dt * 1e3:.1f} ms since the last cycle '
                              f'(loss limit {self.overrun_periods * self.period * 1e3:.1f} ms)')
        if dt <= self.gap_periods * self.period:
            self.on_time += 1
            if self.limp and self.on_time >= self.recover_cycles:
                self.limp = False
                return GapVerdict(OK, 0.0, f'limp ended after {self.on_time} cycles on time')
            return self._held(GapVerdict(OK, 0.0))
        late = dt - self.period
        self.counters['gaps'] += 1
        self.on_time = 0
        self.recent.append((cycle, late))
        self.recent_late += late
        if not self.limp and self.recent_late > self.burst_late:
            self.limp = True
            self.counters['limp_entries'] += 1
            self.counters['limp_cycles'] += 1
            return GapVerdict(LIMP, late, (
                f'burst of late cycles: {self.recent_late * 1e3:.1f} ms stale in the last '
                f'{self.burst_window} cycles (limit {self.burst_late * 1e3:.1f} ms): zero '
                f'torque until {self.recover_cycles} cycles come on time'))
        return self._held(GapVerdict(GAP, late, f'late cycle: {dt * 1e3:.1f} ms'))

    def _held(self, v: GapVerdict) -> GapVerdict:
        if self.limp:
            self.counters['limp_cycles'] += 1
            return GapVerdict(LIMP, v.late, v.text)
        return v
