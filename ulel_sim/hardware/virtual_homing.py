"""CiA 402 homing (mode 6) of one virtual drive, against a simulated hard stop and index.

The virtual drive (:mod:`.virtual_drive`) runs one :class:`HomingSim` per joint. In homing
mode and *Operation enabled*, a rising edge of controlword bit 4 starts the method of
0x6098 with the speeds of 0x6099 and the home offset 0x607C:

* ``-1`` / ``-2`` (Maxon's "current threshold, positive / negative speed, and index"):
  move at the switch-search speed until the joint stands against its hard stop (the motor
  current rises past 0x2080), then back off at the zero-search speed to the first encoder
  index pulse; there the position counter is set to the home offset (latched on the
  pulse, as drives do: to one count whatever the speed);
* ``-3`` / ``-4``: the same without the index: the reference is the stop itself;
* ``37``: the current position is the reference.

The joint moves kinematically while homing (a drive's own position/velocity loop is stiff
against this arm at these speeds); the drive holds the position it stopped at until it
leaves homing mode or Operation enabled. The truth it simulates (where the hard stop and
the reference are, what the counter shows before homing) is the rig's
:class:`~ulel_sim.hardware.rigfile.VirtualJoint`.
"""
from __future__ import annotations

import math

HOMING_METHODS = {-1: (+1, True), -2: (-1, True), -3: (+1, False), -4: (-1, False),
                  37: (0, False)}


class HomingSim:
    """Homing of one simulated joint.

    Parameters
    ----------
    hard_stop : float
        Joint angle of the mechanical stop the search runs into (rad).
    reference_angle : float
        Joint angle of an index pulse (the reference); the others are one motor turn
        (``turn`` rad at the joint) apart.
    turn : float
        Joint angle of one motor turn, ``2 pi / gear_ratio`` (rad).
    direction : int
        +1 / -1: the joint direction of a positive motor turn (``DriveUnits.direction``).
    """

    def __init__(self, hard_stop: float, reference_angle: float, turn: float,
                 direction: int = 1):
        self.hard_stop = float(hard_stop)
        self.reference_angle = float(reference_angle)
        self.turn = float(turn)
        self.direction = int(direction)
        self.phase = 'idle'             # idle, search, zero, done, error
        self.q = 0.0                    # rad, held while homing
        self.v = 0.0                    # rad/s of the current phase
        self.method = 37
        self.zero = 0.0
        self.found: float | None = None     # joint angle of the reference found

    @property
    def active(self) -> bool:
        return self.phase in ('search', 'zero', 'done')

    @property
    def attained(self) -> bool:
        return self.phase == 'done'

    def start(self, q_now: float, method: int, v_search: float, v_zero: float) -> None:
        """Begin ``method`` from joint angle ``q_now``; speeds in rad/s (magnitudes)."""
        self.q, self.found = float(q_now), None
        if method not in HOMING_METHODS or not (v_search > 0 and v_zero > 0):
            self.phase = 'error'
            return
        self.method = method
        d, _ = HOMING_METHODS[method]
        if d == 0:
            self.found, self.phase, self.v = self.q, 'done', 0.0
            return
        self.v = d * self.direction * v_search
        self.zero = -d * self.direction * v_zero
        self.phase = 'search'

    def stop(self) -> None:
        """The drive left homing mode or Operation enabled: the motion ends."""
        if self.phase in ('search', 'zero'):
            self.phase = 'idle'
        self.v = 0.0

    def step(self, dt: float) -> float | None:
        """Advance one period of ``dt`` s; returns the joint angle of the reference when it
        was found during this period (the counter is latched there), else None."""
        if self.phase == 'search':
            q = self.q + self.v * dt
            toward_low = self.v < 0
            if (toward_low and q <= self.hard_stop) or (not toward_low and q >= self.hard_stop):
                self.q = self.hard_stop          # against the stop: the current rises
                if HOMING_METHODS[self.method][1]:
                    self.phase, self.v = 'zero', self.zero
                else:
                    self.phase, self.v, self.found = 'done', 0.0, self.q
                    return self.found
            else:
                self.q = q
            return None
        if self.phase == 'zero':
            q0, q1 = self.q, self.q + self.v * dt
            # index pulses at reference_angle + m * turn: the first one crossed
            m = (q1 - self.reference_angle) / self.turn
            m = math.floor(m) if self.v > 0 else math.ceil(m)
            qi = self.reference_angle + m * self.turn
            if min(q0, q1) < qi <= max(q0, q1) or (self.v < 0 and min(q0, q1) <= qi < max(q0, q1)):
                self.q, self.v, self.phase, self.found = q1, 0.0, 'done', qi
                return qi
            self.q = q1
        return None
