"""``st_smc_controller``: the super-twisting law of Eq. 4 as a node (classic, adaptive, Shtessel).

For each /joint_states(k) it computes the law on /reference(k) with the gains of step k and
publishes /controller_state(k) (everything the PSO and the recorder need) and
/torque_command(k). The controller object is :func:`ulel_session.factory.make_controller` of
the node's config, the one ``ulel-batch`` uses.

Lockstep: the state, the reference and (adaptive, k > 0) /gains(k) are matched by step;
whichever arrives first is buffered and step k is answered when all three are in. The gains
of step 0 are the configured initial gains.

Real time: each state is answered at once, with the reference of its step (the reference
generator runs ahead; an older one within ``reference_stale_periods`` is used and counted
otherwise) and the newest valid gains the controller holds; it never waits for the PSO.

Every /gains is checked before use (:meth:`GainBounds.violation` and
:meth:`~GainBounds.rate_violation` against the gains in use): a refused vector is counted by
reason and the gains in use are held; nothing is clipped silently.

Command authority (:mod:`ulel_session.authority`): /gains is accepted only from the PSO's
writer, locked by publisher GID when the start barrier holds; a message of any other writer
is refused (``rejected /gains unknown_writer``), the gains in use are kept and /diagnostics
is ERROR. /reference is refused (``second_writer``) while more than one writer is matched. The e-stop
is heard from every sender QoS (three /estop readers) and the ``~/estop`` Trigger service,
per source: while any source asserts, or until ``~/rearm`` succeeds, zero torque is
commanded and the integral reset. ``~/rearm`` is refused while a present /estop writer still
asserts or the last measured position is outside the ``limits`` section's hard limits. An
incompatible QoS on /estop, /joint_states, /gains or /torque_command is an ERROR (on /estop
also a stop).

Parameters at run time: the limits only tighten (:data:`~ulel_session.config.RUNTIME_RULES`);
new gain bounds must contain the gains in use; ``controller.classic_gains`` must be feasible
and is reached at the gains' rate limit (one :meth:`GainBounds.project` step per sample:
bumpless, the integral keeps its value, clipped when ``controller.z_max`` is lowered);
``controller.lambda`` obeys ``lambda * dt <= LAMBDA_DT_MAX``. Real time: the executor thread
runs at SCHED_FIFO ``rt.priority`` (:class:`~ulel_session.rt.RtOptions`; a refusal is a
warning and a diagnostics entry).

Range of motion: the soft zone is in the law itself (:class:`SuperTwistingController` with
``limits``, as in ``ulel-batch``). Inputs are also refused as ``out_of_range`` when
implausible (:func:`ulel_control.safety.state_out_of_range`, ``reference_out_of_range``), and
a non-finite command is never published (zero instead, counted ``command_non_finite``).
"""
from __future__ import annotations

import copy
import time

import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from ulel_session import authority as A
from ulel_session import factory
from ulel_session import graph as G
from ulel_session.paced import PacedPublisher
from ulel_session.rosenv import run_node

from . import safety


class StSmcController(A.CommandAuthority, G.GraphNode):
    """The controller node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__(G.CONTROLLER, **kwargs)
        self.diag_in_slack = True        # after the command went out (GraphNode.in_slack)
        self.reference_stale_periods = self.params.local('reference_stale_periods')
        self.mode = self.cfg['controller']['mode']
        self.adaptive = self.mode == 'adaptive'
        self.ctrl = factory.make_controller(self.cfg)
        self.bounds = factory.gain_bounds(self.cfg)
        self._warm_up()

        self.init_authority()
        self.cs_enc = G.CONTROLLER_STATE_LAYOUT.encoder(raw=True)
        self.u_enc = G.TORQUE_LAYOUT.encoder(raw=True)
        self.cs_pub = self.data_publisher(Float64MultiArray, G.CONTROLLER_STATE,
                                          1 if self.adaptive else 0)
        # the command writer with an incompatible-QoS handler (an ERROR)
        self.u_pub = self.create_publisher(
            Float64MultiArray, G.TORQUE_COMMAND, G.qos_for(G.TORQUE_COMMAND, self.realtime),
            event_callbacks=A.qos_event_callbacks(G.TORQUE_COMMAND, self.on_qos_error,
                                                  publisher=True),
            publisher_class=PacedPublisher)
        self.pace(self.u_pub)
        self._data_pubs.append(self.u_pub)
        self.require_readers(self.u_pub, 1)
        self.require_writers(self.create_subscription(
            JointState, G.JOINT_STATES, self._on_joint_states,
            G.sub_qos(G.JOINT_STATES, self.realtime),
            event_callbacks=A.qos_event_callbacks(G.JOINT_STATES, self.on_qos_error),
            raw=True), 1)                   # CDR bytes: the wire decoder's fast path
        # the command inputs, each locked onto its owner's writer
        self.locked_reader(Float64MultiArray, G.REFERENCE, self._on_reference,
                           G.REFERENCE_GENERATOR, G.sub_qos(G.REFERENCE, self.realtime),
                           drain=True, plain=True)     # one matched writer (see LockedReader)
        if self.adaptive:
            self.locked_reader(Float64MultiArray, G.GAINS, self._on_gains, G.PSO_SERVER,
                               G.sub_qos(G.GAINS, self.realtime))
            self.set_needs((G.PSO_SERVER,))
        self.estop = A.EstopReaders(self, on_stop=self._on_stop,
                                    on_qos_error=self.on_qos_error)
        self.create_service(Trigger, '~/rearm', self._on_rearm)
        # the delay the plant side declares (latched /session/ready), against the assumed one
        self.plant_delay: tuple[str, int] | None = None
        #: -1 (started on its own): take the delay the plant side declares, before the start
        self.follows_plant_side = int(self.cfg['controller']['delay_samples']) < 0
        self.create_subscription(String, G.SESSION_READY, self._on_ready_decl, G.READY_QOS)
        self.listen_for_done()
        self.gain_target = None      # classic_gains set at run time, reached at the rate limit
        self.params.add_check(self._check_params)

        self.counters.declare('gains_late', 'reference_late', 'reference_missing',
                              'saturated_samples', 'estops', 'soft_zone_samples',
                              'command_non_finite')
        self.limits = factory.joint_limits(self.cfg)
        self.last_q = None
        self.next_k = 0              # next step to answer
        self.state = None            # lockstep: (k, q, qd) waiting for its reference/gains
        self.refs: dict[int, np.ndarray] = {}
        self.gains_in: dict[int, np.ndarray] = {}
        self.period = G.RingStats()
        self.last_state_time = None
        self.zero2 = np.zeros(2)

    def _warm_up(self):
        """Load (or compile) the law once on a throwaway controller."""
        c = factory.make_controller(copy.deepcopy(self.cfg))
        c.step(np.zeros(2), np.zeros(2), np.zeros((3, 2)))

    # ------------------------------------------------------------------ authority

    def on_ready(self):
        """The barrier holds: lock each command input onto its owner's writer."""
        self.lock_writers()
        if self.realtime:
            self.rt.after_startup()

    @property
    def estopped(self) -> bool:
        return self.estop.latched

    # ------------------------------------------------------------------ inputs

    def _on_ready_decl(self, msg):
        """A plant side's /session/ready: the command delay it applies. With
        ``controller.delay_samples`` -1 the law takes it (as the echo detector does when it
        finds another delay; the declaration may come just after the first state); otherwise
        an ERROR in /diagnostics, naming both, when it is not the delay this law predicts
        over."""
        got = self.declared_delay(msg)
        if got is None:
            return
        self.plant_delay = got
        name, declared = got
        if self.follows_plant_side and declared != self.ctrl.assumed_delay:
            self.ctrl.assume_delay(declared)
            self.get_logger().info(
                f'command delay: {name} declares {declared} samples; the law predicts over '
                f'them (controller.delay_samples -1: the plant side\'s delay)')
        why = self.delay_mismatch()
        if why is not None:
            self.get_logger().error(why)

    def delay_mismatch(self) -> str | None:
        """The mismatch of the assumed, the declared and the measured command delay, or
        None (the measured one: from the plant's torque echo, ``controller.follow_delay``)."""
        assumed, now = self.ctrl.assumed_delay, self.ctrl.delay_samples
        declared = self.plant_delay is not None and self.plant_delay[1] != assumed
        if now == assumed and not declared:
            return None
        why = f'command delay mismatch: controller.delay_samples = {assumed}'
        if declared:
            why += f', but {self.plant_delay[0]} declares {self.plant_delay[1]} samples'
        if now != assumed:
            why += (f'{";" if declared else ", but"} the plant\'s torque echo fits {now} '
                    f'samples: the law predicts over {now}')
        return why

    def _on_joint_states(self, msg):
        t0 = time.perf_counter()
        got = self.decode(G.JOINT_STATES, G.decode_joint_state, msg, self.period_ns)
        if got is None:
            return
        k, q, qd, eff = got
        why = safety.state_out_of_range(q, qd)
        if why is not None:
            self.reject(G.JOINT_STATES, G.MessageError('out_of_range', why))
            return
        self.counters.inc('in ' + G.JOINT_STATES)
        if self.last_state_time is not None:
            self.period.add(t0 - self.last_state_time)
        self.last_state_time = t0
        if k < self.next_k:
            self.counters.reject(G.JOINT_STATES, 'stale')
            return
        # the plant's echo of the torque it applied over the previous sample: what the
        # delay detector measures the actual command delay from
        eff = (float(eff[0]), float(eff[1])) if eff is not None and len(eff) == 2 else None
        if self.realtime:
            self._answer_now(k, q, qd, eff)
            self.busy.add(time.perf_counter() - t0)
            self.in_slack()
            return
        else:
            if self.state is not None:
                self.counters.reject(G.JOINT_STATES, 'overrun')   # unanswered state replaced
            self.state = (k, q, qd, eff)
            self._try_step()
        self.busy.add(time.perf_counter() - t0)

    def _on_reference(self, msg):
        got = self.take_reference(msg)
        if got is None:
            return
        k, ref = got
        if k < self.next_k:
            self.counters.reject(G.REFERENCE, 'stale')
            return
        self.refs[k] = ref
        if self.state is not None:
            self._try_step()

    def _on_gains(self, msg):
        t0 = time.perf_counter()
        got = self.decode(G.GAINS, G.decode_gains, msg)
        if got is None:
            return
        k, theta = got
        self.counters.inc('in ' + G.GAINS)
        if self.realtime:
            if k < self.next_k:
                self.counters.inc('gains_late')
            self._accept_gains(theta)
            return
        if k < self.next_k or k == 0:
            self.counters.reject(G.GAINS, 'stale')
            return
        self.gains_in[k] = theta
        if self.state is not None:
            self._try_step()
        self.busy.add(time.perf_counter() - t0)

    def rate_delay(self) -> int:
        """The delay the gains' rate limit is taken at (:meth:`GainBounds.rate`): the
        larger of the assumed and the measured one. The gain server's swarm predicts over
        the assumed (configured or declared) delay, and its steps must never be refused."""
        return max(self.ctrl.assumed_delay, self.ctrl.delay_samples)

    def _accept_gains(self, theta) -> bool:
        """Take ``theta`` if feasible and within the rate limit of the gains in use."""
        self.gain_target = None          # the PSO's gains replace a parameter target
        why = self.bounds.violation(theta)
        reason = 'infeasible'
        if why is None:
            why = self.bounds.rate_violation(self.ctrl.gains, theta, self.rate_delay())
            reason = 'rate'
        if why is not None:
            self.counters.reject(G.GAINS, reason)
            self.counters.inc('gains_held')
            self.hot.warning(f'/gains refused ({why}); holding the gains in use')
            return False
        self.ctrl.set_gains(theta)
        return True

    # ------------------------------------------------------------------ the law

    def _try_step(self):
        """Lockstep: answer the buffered state when its reference (and gains) are in."""
        k, q, qd, eff = self.state
        ref = self.refs.get(k)
        if ref is None:
            return
        if self.adaptive and k > 0:
            theta = self.gains_in.pop(k, None)
            if theta is None:
                return
            self._accept_gains(theta)
        del self.refs[k]
        self.state = None
        self._compute(k, q, qd, ref, eff)

    def _answer_now(self, k, q, qd, eff=None):
        """Real time: the reference of step k (or a recent one) and the gains held."""
        ref = self.refs.pop(k, None)
        if ref is None:
            older = [j for j in self.refs if j < k]
            j = max(older) if older else None
            if j is None or k - j > self.reference_stale_periods:
                self.counters.inc('reference_missing')
                self.next_k = k + 1
                return
            ref = self.refs[j]
            self.counters.inc('reference_late')
        for j in [j for j in self.refs if j < k]:
            del self.refs[j]
        self._compute(k, q, qd, ref, eff)

    def _compute(self, k, q, qd, ref, eff=None):
        if self.gain_target is not None:     # classic_gains changed: one rate-limited step
            g = self.bounds.project(self.gain_target, previous=self.ctrl.gains,
                                    delay=self.rate_delay())
            self.ctrl.set_gains(g)
            if np.array_equal(g, self.gain_target):
                self.gain_target = None
        assumed = self.ctrl.delay_samples
        out = self.ctrl.step(q, qd, ref, eff)
        if self.ctrl.delay_samples != assumed:
            self.get_logger().error(
                f'command delay: the plant\'s torque echo fits {self.ctrl.delay_samples} '
                f'samples, not {assumed}: the law predicts over {self.ctrl.delay_samples} '
                f'from step {k}')
        sent = out.u
        self.last_q = (float(q[0]), float(q[1]))
        u = out.u
        if out.soft_limited is not None and out.soft_limited.any():
            self.counters.inc('soft_zone_samples')
        if not (np.isfinite(u[0]) and np.isfinite(u[1])):    # last check before the wire
            self.counters.inc('command_non_finite')
            self.hot.error(f'non-finite torque at step {k}: commanding zero')
            u = self.zero2
        if self.estopped:
            self.ctrl.reset()
            u = self.zero2
            self.counters.inc('estop_samples')
        if u is not sent:                    # the predictor counts what acts on the plant
            self.ctrl.replace_command(u)
        dt = self.dt
        if self.adaptive:        # the PSO is on the critical path: its input first
            self.cs_pub.publish(G.encode_controller_state(self.cs_enc, k, dt, q, qd, ref, out))
            self.u_pub.publish(G.encode_torque(self.u_enc, k, dt, u))
        else:
            self.u_pub.publish(G.encode_torque(self.u_enc, k, dt, u))
            self.cs_pub.publish(G.encode_controller_state(self.cs_enc, k, dt, q, qd, ref, out))
        self.counters.inc('out ' + G.TORQUE_COMMAND)
        if out.saturated.any():
            self.counters.inc('saturated_samples')
        self.next_k = k + 1
        if self.realtime:
            self.rt.between_ticks()       # in the slack after the command went out
        if self.exit_on_done and self.done_steps is not None and self.next_k >= self.done_steps:
            self.finish(0, 'session done')

    # ------------------------------------------------------------------ safety, end

    def _on_estop(self, msg):
        """An /estop message handed in directly (tests): source ``'direct'``."""
        self.estop.receive(bool(msg.data))

    def _on_stop(self, source, detail):
        self.counters.inc('estops')
        self.get_logger().error(f'e-stop ({detail}): commanding zero torque from step '
                                f'{self.next_k}')

    def _on_rearm(self, request, response):
        ok, why = self.estop.may_release()
        if ok and self.last_q is not None and safety.outside_hard_limits(
                self.last_q, self.limits).any():
            ok, why = False, (f'refused: last measured position {self.last_q} is outside '
                              'the joint limits')
        if ok:
            ok, why = self.estop.rearm()
        response.success, response.message = ok, why
        return response

    # ------------------------------------------------------------------ parameters

    def _check_params(self, trial, names):
        """Run-time checks against the live state (NodeConfig.add_check)."""
        new_bounds = factory.gain_bounds(trial)
        gains = self.ctrl.gains
        if any(n.startswith('gains.') for n in names) and self.bounds.violation(gains) is None:
            why = new_bounds.violation(gains)
            if why is not None:
                n = next(n for n in names if n.startswith('gains.'))
                return f'{n}: the gains in use would leave the new bounds ({why})'
        if 'controller.classic_gains' in names and self.mode == 'classic':
            why = new_bounds.violation(trial['controller']['classic_gains'])
            if why is not None:
                return (f'controller.classic_gains: outside the feasible set ({why}); '
                        'the same check as /gains')
        return None

    def on_done(self, steps):
        if self.exit_on_done and (self.realtime or self.next_k >= steps):
            self.finish(0, 'session done')

    def diagnostic_values(self):
        v = super().diagnostic_values()
        v['controller_mode'] = self.mode
        v['step'] = self.next_k - 1
        v['gains'] = G.vector_value(self.ctrl.gains)
        v['delay_samples'] = self.ctrl.assumed_delay
        v['measured_delay_samples'] = self.ctrl.delay_samples
        v['gain_rate_limit'] = G.vector_value(self.bounds.rate(self.rate_delay()))
        if self.ctrl.detector is not None:
            v['delay_switches'] = self.ctrl.detector.switches
        v['plant_delay_samples'] = '' if self.plant_delay is None else self.plant_delay[1]
        why = self.delay_mismatch()
        if why is not None:
            v['delay_mismatch'] = why
        v['estopped'] = self.estopped
        v.update(self.estop.diagnostic_values())
        v.update(self.authority_values())
        for key, val in self.period.summary(self.recent()).items():
            v[f'state_period_s.{key}'] = val
        return v

    def diagnostic_level(self) -> int:
        if self.authority_errors or self.delay_mismatch() is not None:
            return 2
        return super().diagnostic_level()

    def on_config_change(self, cfg, names):
        c = cfg['controller']
        self.bounds = factory.gain_bounds(cfg)
        self.limits = factory.joint_limits(cfg)
        self.ctrl.reconfigure(lam=float(c['lambda']), torque_limit=c['torque_limit'],
                              z_max=float(c['z_max']), shtessel=factory.shtessel_params(cfg),
                              limits=self.limits)
        if self.mode == 'classic' and 'controller.classic_gains' in names:
            self.gain_target = np.asarray(c['classic_gains'], dtype=float)


#: how ``main()`` (and a container, :mod:`ulel_session.container`) builds this node
NODE_FACTORY = G.realtime_factory(StSmcController)


def main(args=None):
    return run_node(NODE_FACTORY, args, G.CONTROLLER)


if __name__ == '__main__':
    import sys
    sys.exit(main())
