"""``reference_generator``: the scenario's reference and disturbance, step by step.

/reference(k) and /disturbance(k) are :func:`ulel_session.factory.reference_at` and
:func:`~ulel_session.factory.disturbance_at` of the session's scenario for the integer step
``k`` (``t_k = k dt``), the values ``ulel-batch`` uses. The disturbance's unit is in its
layout label (``d[rad/s^2]`` or ``d[N m]``), which tells the plant how to apply it.

Neither depends on the state, so this node runs ``reference_lead`` steps ahead of the plant:
when its writers are matched (start barrier) it publishes steps ``0 .. lead``, and on each
/joint_states(k) it publishes up to step ``k + lead``: one step per state, a steady stream.
It is then never on the critical path of a step, in lockstep (bounded queues: keep-all, at
most ``lead + 1`` messages ahead) and in real time (the controller holds the reference of
the step it answers). In lockstep its one step per state goes out while the controller
computes, in the plant's slack. (Refilling in bursts of ``lead / 2`` steps, as it once did
in lockstep to save its readers' wake-ups, held the plant's executor, which this node shares
in a session's container, for about 12 ms every 51 steps, over the arrival of the next
command: a sixth of a lockstep bridge session's wall time.)

Real time: the lead holds only while this node keeps up with the plant, so its executor runs
at SCHED_FIFO ``rt.priority`` (40: below the controller, above the PSO server), the
middleware's threads just below, like the other nodes of the loop. At normal priority a few
busy processes beside the session (six foreign readers of the state streams, each a Python
process) starved it past its 0.4 s lead: the controller, which answers a state only with its
step's reference, went silent for 440 ms and the plant's watchdog tripped.
"""
from __future__ import annotations

import time

from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ulel_session import factory
from ulel_session import graph as G
from ulel_session.rosenv import run_node


class ReferenceGenerator(G.GraphNode):
    """The reference/disturbance node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__(G.REFERENCE_GENERATOR, **kwargs)
        self.lead = self.params.local('reference_lead')
        self.scenario = factory.scenario(self.cfg)
        self.kind = self.scenario.disturbance_kind
        self.ref_enc = G.REFERENCE_LAYOUT.encoder(raw=True)
        self.dist_enc = G.DISTURBANCE_LAYOUTS[self.kind].encoder(raw=True)
        # readers: /reference -> controller and plant (initial state); /disturbance -> plant
        self.ref_pub = self.data_publisher(Float64MultiArray, G.REFERENCE, 2)
        self.dist_pub = self.data_publisher(Float64MultiArray, G.DISTURBANCE, 1)
        self.data_subscription(JointState, G.JOINT_STATES, self._on_joint_states)
        self.listen_for_done()
        self.next_step = 0       # next step to publish
        self.last_seen = -1

    def publish_through(self, k: int):
        """Publish every step not yet published up to ``k`` (bounded by the session)."""
        k = min(k, self.n_steps - 1)
        dt, sc = self.dt, self.scenario
        while self.next_step <= k:
            j = self.next_step
            self.ref_pub.publish(G.encode_reference(self.ref_enc, j, dt,
                                                    factory.reference_at(sc, j, dt)))
            self.dist_pub.publish(G.encode_disturbance(self.dist_enc, j, dt,
                                                       factory.disturbance_at(sc, j, dt)))
            self.next_step = j + 1
            self.counters.inc('out ' + G.REFERENCE)
            self.counters.inc('out ' + G.DISTURBANCE)

    def on_ready(self):
        self.status_message = 'running'
        self.publish_through(self.lead)
        if self.realtime:
            self.rt.after_startup()          # gc frozen once everything is built

    def _on_joint_states(self, msg):
        t0 = time.perf_counter()
        got = self.decode(G.JOINT_STATES, G.decode_joint_state, msg, self.period_ns)
        if got is None:
            return
        k = got[0]
        self.counters.inc('in ' + G.JOINT_STATES)
        if k > self.last_seen:
            self.last_seen = k
        # one step per state: a burst would hold the executor it shares with the plant
        self.publish_through(self.last_seen + self.lead)
        self.busy.add(time.perf_counter() - t0)
        if self.realtime:
            self.rt.between_ticks()          # young collection in the slack (rt.gc)

    def diagnostic_values(self):
        v = super().diagnostic_values()
        v['scenario'] = self.scenario.name
        v['disturbance_unit'] = G.DISTURBANCE_UNITS[self.kind]
        v['published_through'] = self.next_step - 1
        v['plant_step'] = self.last_seen
        return v

    def on_config_change(self, cfg, names):
        if any(n.startswith('scenario.') for n in names):
            self.scenario = factory.scenario(cfg)
            if self.scenario.disturbance_kind != self.kind:
                self.kind = self.scenario.disturbance_kind
                self.dist_enc = G.DISTURBANCE_LAYOUTS[self.kind].encoder(raw=True)
            self.get_logger().info(f'scenario now {self.scenario.name} (from step '
                                   f'{self.next_step})')


#: how ``main()`` (and a container, :mod:`ulel_session.container`) builds this node
NODE_FACTORY = G.realtime_factory(ReferenceGenerator)


def main(args=None):
    return run_node(NODE_FACTORY, args, G.REFERENCE_GENERATOR)


if __name__ == '__main__':
    import sys
    sys.exit(main())
