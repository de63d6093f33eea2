"""The hardware bridge on the session's step: the CANopen cycle in lockstep.

With ``session.realtime: false`` (virtual drives only) ``hardware_bridge`` runs the bridge
and its virtual drives as ``plant_sim`` runs its plant: no timer, no sleep, no wall clock in
the step. Step ``k``:

* SYNC 0 goes out at the start with zero torque; its answer is /joint_states(0);
* once /torque_command(k) and /disturbance(k) are both in (callbacks, in any order), the
  supervisor's torque for sample ``k`` (watchdog, limits, e-stop: the same code as in real
  time) goes out in the RPDOs and SYNC ``k+1`` follows; the drives integrate sample ``k``
  (the torque that has been acting since SYNC ``k``, i.e. the command of state ``k-1``, and
  the disturbance of sample ``k``) and answer with the state at SYNC ``k+1``, which is
  /joint_states(k+1).

So the command computed from state ``k`` acts over sample ``k+1``: the bridge's delay is one
sample (:data:`SYNC_DELAY_SAMPLES`), and the session is ``ulel-batch`` with
``plant.command_delay_samples=1`` up to the drives' integer scaling (position counts,
velocity units, per-mille torque). The bridge's clock is the step (``k * dt``): its
heartbeat and overrun checks count cycles, the virtual drives clock their heartbeats and
their consumer-heartbeat check by SYNC (:class:`VirtualDrives` ``lockstep=True``), and on
the in-process ``loopback`` bus the TPDOs are in before ``Bridge.tick``'s wait begins.
A step that waits longer than ``lockstep_timeout`` (wall) ends the session with exit 3 and
a message naming what is missing, as ``plant_sim``'s.
"""
from __future__ import annotations

import time

import numpy as np

from ulel_session import config as C
from ulel_session import factory

#: samples between the state a command answers and the first sample it acts on (one SYNC;
#: the one value is factory's, which the controller's delay is resolved from)
SYNC_DELAY_SAMPLES = factory.BRIDGE_DELAY_SAMPLES


class LockstepCycle:
    """Lockstep part of :class:`ulel_sim.hardware_node.HardwareBridge` (a mixin of it: it
    uses the node's ``bridge``, ``drives``, ``sup``, ``cmd``, ``dist`` and ``cycle``)."""

    def lockstep_init(self):
        """Checks and state of a lockstep bridge (call from the node's constructor)."""
        self.sim_time = 0.0                  # the bridge's clock in lockstep: step * dt
        self.last_progress = (0, time.monotonic())
        self.lockstep_timeout = self.params.local('lockstep_timeout')
        if self.realtime:
            return
        if not self.virtual:
            raise C.ConfigError('hardware_bridge: session.realtime false needs '
                                'virtual_drives true (a real CAN bus runs on the wall clock)')
        if self.vd_sample != 'at_sync':
            raise C.ConfigError(f"virtual.sample: lockstep needs 'at_sync' (the drives' SYNC "
                                f"delay), got {self.vd_sample!r}")
        if self.bridge_cfg.interface != 'loopback':
            raise C.ConfigError("virtual.bus: lockstep needs 'loopback' (python-can's virtual "
                                "bus answers on a notifier thread: a wall-clock wait)")

    def bridge_clock(self) -> float:
        """The bridge's clock: the step's time in lockstep."""
        return self.sim_time

    def lockstep_sync0(self):
        """SYNC 0 with zero torque; its answer is state 0 (the base's first publication)."""
        self.sim_time = 0.0
        r = self.cycle(np.zeros(2))
        if r is None:
            return
        self.tick_count = 1
        self.last_progress = (0, None)
        self.publish_answer(r)

    def lockstep_advance(self):
        """One SYNC per step while the command and disturbance of the step are in."""
        while self.started and not self.ended and self.tick_count and not self.finished.done():
            got = self.take_step_inputs()
            if got is None:
                return
            k, dd = self.k, got[1]
            tau = self.choose(self.last.q, self.last.qd)
            self.drives.disturbance = np.asarray(dd[0], dtype=float).copy()
            self.drives.disturbance_kind = dd[1]
            self.sim_time = (k + 1) * self.dt
            r = self.cycle(tau)
            if r is None:                    # CAN errors: the cycle said why
                return
            self.k += 1
            self.tick_count += 1
            self.last_progress = (self.k, None)
            if self.k >= self.n_steps:       # as plant_sim: state n is not published
                self._end()
                return
            self.publish_answer(r)

    def check_stall(self, now):
        if self.realtime or self.ended or not self.started:
            return
        self.lockstep_stall(now)
