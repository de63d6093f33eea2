"""``plant_sim``: the ULEL + wearer plant as a node; it owns the session's time.

Lockstep (``session.realtime: false``)
    Starts when the start barrier holds (see :mod:`ulel_session.graph`): its own endpoints
    are matched, every participant said ready on /session/ready, and (``plant.q0`` empty)
    /reference(0) gave the initial state. Then, for ``k = 0 .. n-1``: publish
    /joint_states(k) and /clock(t_k); when /torque_command(k) *and* /disturbance(k) are both
    in (callbacks, in any order), integrate t_k -> t_k+1 with the same
    :class:`~ulel_sim.integrate.Plant` as ``ulel-batch`` and publish step k+1. No timers,
    sleeps or wall-clock waits in that path. After ``n = duration / dt`` steps it publishes
    the latched /session/done (``n``), flushes its writers and exits 0. A step that waits
    longer than ``lockstep_timeout`` (wall) ends the session with exit code 3 and a message
    naming what is missing; a barrier not met after ``start_timeout`` exits 2.

Real time (``session.realtime: true``)
    A wall timer at ``1 / dt`` (250 Hz): each tick integrates the last sample with the
    supervisor's torque (the newest valid command, held / ramped / safe by the watchdog
    policy of :mod:`ulel_sim.supervisor`) and publishes the next state. Counted and shown in /diagnostics: period jitter, state-to-command
    latency (by step), deadline misses (no command for the sample at its tick), late
    commands, watchdog trips, clipped torques.

Always: the safety of the plant side (e-stop from any writer QoS and ``~/estop``, per
source; ``~/rearm``; joint-limit latch and recovery; single writer per input; watchdog
hold/ramp/loss; input plausibility) is :mod:`ulel_sim.plant_base` and
:mod:`ulel_sim.supervisor`, shared with hardware_bridge. This module is the simulated
backend: it integrates the supervisor's torque with :class:`Plant` (through
:meth:`Plant.limit_torque`: non-finite -> 0, clip) and publishes the state.
"""
from __future__ import annotations

import time

import numpy as np
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from ulel_session import graph as G
from ulel_session.rosenv import run_node

from .plant_base import PlantNodeBase


class PlantSim(PlantNodeBase):
    """The plant node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__(G.PLANT, **kwargs)
        self.lockstep_timeout = self.params.local('lockstep_timeout')
        self.plant = self.make_plant() if self.cfg['plant']['q0'] else None
        self.warm_up()
        self.js_enc = G.JointStateEncoder(self.dt, raw=True)
        # readers of /joint_states: controller and reference generator
        self.plant_endpoints(self.data_publisher(JointState, G.JOINT_STATES, 2))
        self.clock_pub = None if self.realtime else self.data_publisher(Clock, G.CLOCK, 0)
        self.effort = (0.0, 0.0)         # torque applied over the previous sample
        self.last_progress = (0, time.monotonic())

    # ------------------------------------------------------------------ backend

    def needs_initial_state(self):
        return self.plant is None

    def set_initial_state(self, q0):
        self.plant = self.make_plant(q0)

    def state(self):
        return (self.plant.q, self.plant.qd) if self.plant is not None else (
            np.zeros(2), np.zeros(2))

    def begin(self):
        self.status_message = f'running ({self.mode_name})'
        self.last_progress = (0, time.monotonic())

    def publish_state(self):
        q, qd = self.plant.measure()
        k = self.k
        self.js_pub.publish(self.js_enc.msg(k, q, qd, self.effort))
        if self.clock_pub is not None:
            self.clock_pub.publish(G.clock_cdr(k, self.period_ns))
        self.counters.inc('out ' + G.JOINT_STATES)
        if self.realtime:
            self.stamp_published(k)

    def _apply(self, d, kind):
        """One sample with the supervisor's torque and the plant's last-line filter."""
        u = self.choose(self.plant.q, self.plant.qd)
        applied = self.plant.step(u, d, kind)
        self.effort = (float(applied[0]), float(applied[1]))
        self.k += 1
        return applied

    def safe_torque(self) -> np.ndarray:
        """Torque of the safe state: zero, or ``-safe_damping * q_dot``."""
        return self.sup.safe_torque(self.plant.qd)

    def lockstep_advance(self):
        """Lockstep: integrate while the command and disturbance of the step are in."""
        while self.started and not self.ended:
            got = self.take_step_inputs()
            if got is None:
                return
            d, kind = got[1]
            self._apply(d, kind)
            self.last_progress = (self.k, None)
            if self.k >= self.n_steps:
                self._end()
                return
            self.publish_state()

    def rt_tick(self, now):
        if self.tick_count:
            d, kind = self.disturbance_of(self.k)
            self._apply(d, kind)
            if self.k >= self.n_steps:
                self._end()
                return
        self.tick_count += 1
        self.publish_state()

    def check_stall(self, now):
        if self.realtime or self.ended:
            return
        self.lockstep_stall(now)

    def backend_reconfigure(self, cfg, names):
        if 'plant.torque_limit' in names and self.plant is not None:
            self.plant.torque_limit = np.asarray(self.sup.cfg.torque_limit, dtype=float)


#: how ``main()`` (and a container, :mod:`ulel_session.container`) builds this node
NODE_FACTORY = G.realtime_factory(PlantSim)


def main(args=None):
    return run_node(NODE_FACTORY, args, G.PLANT)


if __name__ == '__main__':
    import sys
    sys.exit(main())
