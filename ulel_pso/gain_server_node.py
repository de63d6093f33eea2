"""``pso_gain_server``: the online PSO of Section 3.2 as a node.

On /controller_state(k) it runs :meth:`OnlinePSO.update` (the optimizer of
:func:`ulel_session.batch.make_pso`, same seed, same call as ``ulel-batch``) on the gains,
state, reference, integral and command of step k, and publishes /gains(step = k + 1) (the
gains for the next sample, already projected into the feasible set and the rate limit) and
/pso/status(k): cost J, the swarm's best increment, iterations, evaluations and the compute
time of the search (``time.perf_counter``).

Lockstep: every state is answered, in order (the swarm's random stream is consumed once per
step, as in the batch loop). Real time: the subscription keeps only the newest state, so a
slow search never builds a backlog; the controller holds its gains meanwhile.
"""
from __future__ import annotations

import copy
import time

import numpy as np
from std_msgs.msg import Float64MultiArray

from ulel_control import safety
from ulel_session import batch
from ulel_session import config as C
from ulel_session import graph as G
from ulel_session.rosenv import run_node


class PsoGainServer(G.GraphNode):
    """The gain server node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__(G.PSO_SERVER, **kwargs)
        if self.cfg['controller']['mode'] != 'adaptive':
            self.get_logger().warning(f"controller.mode is {self.cfg['controller']['mode']!r}:"
                                      ' the controller will not use these gains')
        self.pso = batch.make_pso(self.cfg)
        self._warm_up()
        self.g_enc = G.GAINS_LAYOUT.encoder()
        self.s_enc = G.PSO_STATUS_LAYOUT.encoder()
        self.gains_pub = self.data_publisher(Float64MultiArray, G.GAINS, 1)
        self.status_pub = self.data_publisher(Float64MultiArray, G.PSO_STATUS, 0)
        self.data_subscription(Float64MultiArray, G.CONTROLLER_STATE, self._on_state)
        self.listen_for_done()
        self.counters.declare('skipped_states', 'gains_invalid')
        self.next_k = 0
        self.compute = G.RingStats()
        self.period = G.RingStats()
        self.last_state_time = None

    def _warm_up(self):
        """Load (or compile) the swarm once on a throwaway optimizer."""
        cfg = copy.deepcopy(self.cfg)
        pso = batch.make_pso(cfg)
        theta = C.gain_bounds(cfg).project(np.array([5.0, 5.0, 3.0, 3.0]))
        ref = np.array([[0.5, 0.5], [0.0, 0.0], [0.0, 0.0]])
        pso.update(theta, np.zeros(2), np.zeros(2), ref, np.zeros(2), np.zeros(2))

    def _on_state(self, msg):
        t0 = time.perf_counter()
        try:
            st = G.decode_controller_state(msg, self.dt)
        except G.MessageError as exc:
            self.reject(G.CONTROLLER_STATE, exc)
            return
        self.counters.inc('in ' + G.CONTROLLER_STATE)
        k = st.k
        if self.last_state_time is not None:
            self.period.add(t0 - self.last_state_time)
        self.last_state_time = t0
        if k < self.next_k:
            self.counters.reject(G.CONTROLLER_STATE, 'stale')
            return
        if k > self.next_k:
            self.counters.inc('skipped_states', k - self.next_k)
        # the state must be plausible, or the search is meaningless
        why = (safety.state_out_of_range(st.q, st.qd) or safety.reference_out_of_range(st.ref)
               or ('|z| or |u| implausible' if (np.abs(st.z_prev).max() > 1e6
                                                or np.abs(st.u).max() > 1e6) else None))
        if why is not None:
            self.counters.reject(G.CONTROLLER_STATE, 'out_of_range')
            self.get_logger().warn(f'/controller_state({k}) refused: {why}',
                                   throttle_duration_sec=1.0)
            return
        c0 = time.perf_counter()
        res = self.pso.update(st.gains, st.q, st.qd, st.ref, st.z_prev, st.u)
        c1 = time.perf_counter()
        bad = (None if np.all(np.isfinite(res.gains)) else 'non-finite gains') \
            or self.pso.bounds.violation(res.gains)
        if bad is not None:             # never publish gains the controller must refuse
            self.counters.inc('gains_invalid')
            self.get_logger().error(f'step {k}: the swarm gave {bad}; not published',
                                    throttle_duration_sec=1.0)
            return
        self.gains_pub.publish(G.encode_gains(self.g_enc, k + 1, res.gains))
        self.status_pub.publish(G.encode_pso_status(self.s_enc, k, res.cost, res.increment,
                                                    res.iterations, res.evaluations, c1 - c0))
        self.counters.inc('out ' + G.GAINS)
        self.compute.add(c1 - c0)
        self.next_k = k + 1
        self.busy.add(time.perf_counter() - t0)
        if self.exit_on_done and self.done_steps is not None and self.next_k >= self.done_steps:
            self.finish(0, 'session done')

    def on_done(self, steps):
        if self.exit_on_done and (self.realtime or self.next_k >= steps):
            self.finish(0, 'session done')

    def diagnostic_values(self):
        v = super().diagnostic_values()
        v['step'] = self.next_k - 1
        for name, st in (('compute_time_s', self.compute), ('state_period_s', self.period)):
            for key, val in st.summary(self.recent()).items():
                v[f'{name}.{key}'] = val
        return v

    def on_config_change(self, cfg, names):
        c = cfg['controller']
        self.pso.config = C.pso_config(cfg)
        self.pso.hi = np.asarray(self.pso.config.search_box, dtype=float).reshape(4)
        self.pso.lo = -self.pso.hi
        self.pso.vmax = np.asarray(self.pso.config.v_max, dtype=float).reshape(4)
        self.pso.bounds = C.gain_bounds(cfg)
        self.pso.lam = float(c['lambda'])
        self.pso.torque_limit = np.asarray(c['torque_limit'], dtype=float)
        self.pso.z_max = float(c['z_max'])


def main(args=None):
    return run_node(PsoGainServer, args, G.PSO_SERVER)


if __name__ == '__main__':
    import sys
    sys.exit(main())
