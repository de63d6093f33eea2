"""``pso_gain_server``: the online PSO of Section 3.2 as a node.

On /controller_state(k) it runs :meth:`OnlinePSO.update` (the optimizer of
:func:`ulel_session.factory.make_pso`, same seed, same call as ``ulel-batch``) on the gains,
state, reference, integral and command of step k, and publishes /gains(step = k + 1) (the
gains for the next sample, already projected into the feasible set and the rate limit) and
/pso/status(k): cost J, the swarm's best increment, iterations, evaluations and the compute
time of the search (``time.perf_counter``).

/controller_state is accepted only from the controller's writer (locked by publisher GID
when the start barrier holds, :class:`ulel_session.authority.CommandAuthority`): a rogue
state would steer the search, and so the gains. Lockstep: every state is answered, in order (the swarm's random stream is consumed once per
step, as in the batch loop). Real time: the subscription keeps only the newest state, so a
slow search never builds a backlog; the controller holds its gains meanwhile.

The search runs on its own thread (:class:`SearchWorker`), never on the executor's, so
parameters and /diagnostics always answer. The executor decodes and checks each state and
hands it over; the worker runs the updates one at a time in arrival order (lockstep: a FIFO,
so the results stay bit-identical to the batch loop; real time: a one-slot mailbox, the newest
state replaces one not yet started) and publishes. A parameter change reaches the optimizer
between two updates, never during one.

Time budget: at start the node measures the cost of one cost evaluation (the best of a few
warm-up updates); ``pso.particles`` and ``pso.iterations`` set at run time must keep
``particles * (iterations + 1) * t_eval <= PSO_BUDGET_FRACTION * dt``
(:data:`ulel_session.config.PSO_BUDGET_FRACTION`, half a sample); a real-time session whose
configured swarm does not fit refuses to start. Real time: the search thread and the
executor thread run at SCHED_FIFO ``rt.priority`` (default 30, below the controller's 45),
the middleware's threads just below.
"""
from __future__ import annotations

import collections
import copy
import threading
import time

import numpy as np
from std_msgs.msg import Float64MultiArray, String

from ulel_control import safety
from ulel_session import authority as A
from ulel_session import factory
from ulel_session import config as C
from ulel_session import graph as G
from ulel_session import rt
from ulel_session.rosenv import run_node


class SearchWorker(threading.Thread):
    """Runs ``job(item)`` for each submitted item, in order, on its own thread.

    ``latest_only``: a one-slot mailbox (a new item replaces one not yet started; the
    replaced ones are counted in :attr:`replaced`); else a FIFO.
    """

    def __init__(self, job, latest_only: bool, name: str = 'pso-search', on_start=None):
        super().__init__(name=name, daemon=True)
        self.job = job
        self.latest_only = latest_only
        self.on_start = on_start
        self.items = collections.deque()
        self.cv = threading.Condition()
        self.replaced = 0
        self.error = None
        self.closed = False

    def submit(self, item):
        with self.cv:
            if self.latest_only and self.items:
                self.items.clear()
                self.replaced += 1
            self.items.append(item)
            self.cv.notify()

    def close(self, timeout: float = 2.0):
        with self.cv:
            self.closed = True
            self.cv.notify()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout)

    def pending(self) -> int:
        return len(self.items)

    def run(self):
        if self.on_start is not None:
            self.on_start()
        while True:
            with self.cv:
                while not self.items and not self.closed:
                    self.cv.wait()
                if self.closed:
                    return
                item = self.items.popleft()
            try:
                self.job(item)
            except Exception as exc:     # kept and reported; the worker goes on
                self.error = exc


class PsoGainServer(A.CommandAuthority, G.GraphNode):
    """The gain server node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__(G.PSO_SERVER, **kwargs)
        if self.cfg['controller']['mode'] != 'adaptive':
            self.get_logger().warning(f"controller.mode is {self.cfg['controller']['mode']!r}:"
                                      ' the controller will not use these gains')
        self.pso = factory.make_pso(self.cfg)
        self.eval_time = self._warm_up()
        self.budget_s = C.PSO_BUDGET_FRACTION * self.dt
        need = self.search_time(self.cfg)
        if self.realtime and need > self.budget_s:
            raise C.ConfigError(self._budget_reason(self.cfg))
        self._pending_cfg = None
        self._pso_lock = threading.Lock()
        self._worker_rt = False
        self.params.add_check(self._check_budget)
        self.g_enc = G.GAINS_LAYOUT.encoder(raw=True)
        self.s_enc = G.PSO_STATUS_LAYOUT.encoder(raw=True)
        self.gains_pub = self.data_publisher(Float64MultiArray, G.GAINS, 1)
        self.status_pub = self.data_publisher(Float64MultiArray, G.PSO_STATUS, 0)
        self.init_authority()        # /controller_state only from the controller's writer
        self.locked_reader(Float64MultiArray, G.CONTROLLER_STATE, self._on_state,
                           G.CONTROLLER, G.sub_qos(G.CONTROLLER_STATE, self.realtime))
        # the delay the plant side declares (latched /session/ready): predicted over when
        # controller.delay_samples is -1 (started on its own), as the controller does
        self.follows_plant_side = int(self.cfg['controller']['delay_samples']) < 0
        self.plant_delay: tuple[str, int] | None = None
        self.last_u = collections.deque(maxlen=2)     # the last commands the swarm saw
        self.create_subscription(String, G.SESSION_READY, self._on_ready_decl, G.READY_QOS)
        self.listen_for_done()
        self.counters.declare('skipped_states', 'gains_invalid')
        self.next_k = 0              # next state expected (the executor's)
        self.answered = 0            # states the search answered (the worker's)
        self.worker = SearchWorker(self._search, latest_only=self.realtime)
        self.worker.start()
        self.compute = G.RingStats()
        self.period = G.RingStats()
        self.last_state_time = None

    def _warm_up(self, repeats: int = 5) -> float:
        """Load (or compile) the swarm on a throwaway optimizer; the cost of one evaluation
        (s): the best of ``repeats`` updates divided by their evaluations."""
        cfg = copy.deepcopy(self.cfg)
        pso = factory.make_pso(cfg)
        theta = factory.gain_bounds(cfg).project(np.array([5.0, 5.0, 3.0, 3.0]))
        ref = np.array([[0.5, 0.5], [0.0, 0.0], [0.0, 0.0]])
        best = float('inf')
        for i in range(repeats + 1):
            t0 = time.perf_counter()
            res = pso.update(theta, np.zeros(2), np.zeros(2), ref, np.zeros(2), np.zeros(2))
            t = time.perf_counter() - t0
            if i and res.evaluations:        # the first call may compile
                best = min(best, t / res.evaluations)
        return best if np.isfinite(best) else 0.0

    # ------------------------------------------------------------------ time budget

    @staticmethod
    def evaluations(cfg) -> int:
        p = cfg['pso']
        return int(p['particles']) * (int(p['iterations']) + 1)

    def search_time(self, cfg) -> float:
        """Estimated time of one update with ``cfg``'s swarm (s)."""
        return self.evaluations(cfg) * self.eval_time

    def _budget_reason(self, cfg) -> str:
        p = cfg['pso']
        return (f"pso.particles/pso.iterations: {p['particles']} x ({p['iterations']} + 1) "
                f"evaluations x {self.eval_time * 1e6:.3g} us = "
                f"{self.search_time(cfg) * 1e3:.3g} ms exceed the budget of "
                f"{C.PSO_BUDGET_FRACTION:g} dt = {self.budget_s * 1e3:.3g} ms")

    def _check_budget(self, trial, names):
        if not any(n in ('pso.particles', 'pso.iterations') for n in names):
            return None
        if self.search_time(trial) > self.budget_s and \
                self.evaluations(trial) > self.evaluations(self.cfg):
            return self._budget_reason(trial)
        return None

    # ------------------------------------------------------------------ real time

    def apply_realtime(self) -> list[str]:
        """From ``main()``: the executor thread (it receives /controller_state) at SCHED_FIFO
        ``rt.priority``, the middleware's threads just below, mlockall; the search thread
        takes ``rt.priority`` at its next update. Lockstep: the priorities alone
        (``rt.lockstep``). (With the executor at normal priority,
        two busy processes beside the graph made 7,609 of 150,000 gains late in 10 min.)"""
        warnings = self.rt.apply_for(self.realtime)
        if not self.rt.prioritised:
            return warnings
        self._worker_rt = True
        with self.worker.cv:                       # the worker re-checks on its next item
            self.worker.cv.notify()
        return warnings

    def _worker_priority(self):
        if self._worker_rt and self.rt.priority > 0:
            self._worker_rt = False
            w = rt.set_thread_priority(self.rt.priority)
            if w:
                self.rt.warnings.append(w)
                self.get_logger().warning(w)
            else:
                self.rt.applied.append(f'search thread SCHED_FIFO {self.rt.priority}')

    def _on_state(self, msg):
        t0 = time.perf_counter()
        st = self.decode(G.CONTROLLER_STATE, G.decode_controller_state, msg, self.dt)
        if st is None:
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
            self.hot.warning(f'/controller_state({k}) refused: {why}')
            return
        self.next_k = k + 1
        # a copy: the worker must not see the message's buffer
        self.worker.submit((k, np.array(st.a), time.perf_counter()))
        self.busy.add(time.perf_counter() - t0)

    def _search(self, item):
        """The worker: one update, then publish (in arrival order)."""
        k, a, t_in = item
        self._worker_priority()
        st = G.ControllerState(k, a)
        with self._pso_lock:
            pend, self._pending_cfg = self._pending_cfg, None
            if pend is not None:
                self._apply_config(pend)
            c0 = time.perf_counter()
            res = self.pso.update(st.gains, st.q, st.qd, st.ref, st.z_prev, st.u)
            c1 = time.perf_counter()
            self.last_u.append(st.u.copy())
            bad = (None if np.all(np.isfinite(res.gains)) else 'non-finite gains') \
                or self.pso.bounds.violation(res.gains)
        if bad is not None:             # never publish gains the controller must refuse
            self.counters.inc('gains_invalid')
            self.hot.error(f'step {k}: the swarm gave {bad}; not published')
            return
        self.gains_pub.publish(G.encode_gains(self.g_enc, k + 1, res.gains))
        self.status_pub.publish(G.encode_pso_status(self.s_enc, k, res.cost, res.increment,
                                                    res.iterations, res.evaluations, c1 - c0))
        self.counters.inc('out ' + G.GAINS)
        self.compute.add(c1 - c0)
        self.answered = k + 1
        if self.realtime:
            self.rt.between_ticks()

    def _on_ready_decl(self, msg):
        """A plant side's /session/ready: the command delay it applies; taken by the
        swarm's predictor when ``controller.delay_samples`` is -1."""
        got = self.declared_delay(msg)
        if got is None:
            return
        self.plant_delay = got
        name, declared = got
        if not self.follows_plant_side or declared == self.pso.delay_samples:
            return
        with self._pso_lock:
            # the commands already sent: the last ones of /controller_state (none yet, or
            # just after the start: the declaration may come after the first state)
            last = list(self.last_u)[-declared:] if declared else []
            cmds = np.zeros((declared, 2))
            if last:
                cmds[declared - len(last):] = last
            self.pso.follow_delay(declared, cmds)
        self.get_logger().info(f'command delay: {name} declares {declared} samples; the '
                               f'swarm predicts over them (controller.delay_samples -1)')

    def on_ready(self):
        self.lock_writers()
        if self.realtime:
            self.rt.after_startup()


    def destroy_node(self):
        self.worker.close()
        return super().destroy_node()

    def close(self):
        self.worker.close()

    def on_done(self, steps):
        """Finish (on the executor's thread) once the search has answered step
        ``steps - 1``: now, or from a short timer polling the worker's progress."""
        if not self.exit_on_done:
            return
        if self.realtime or self.answered >= steps:
            self.finish(0, 'session done')
            return

        def poll():
            if self.answered >= steps and not self.finished.done():
                self.finish(0, 'session done')
            if self.finished.done():
                timer.cancel()
        timer = self.create_timer(0.005, poll)

    def diagnostic_values(self):
        v = super().diagnostic_values()
        v['step'] = self.answered - 1
        v['search_pending'] = self.worker.pending()
        v['search_replaced'] = self.worker.replaced
        if self.worker.error is not None:
            v['search_error'] = repr(self.worker.error)
        v['eval_time_s'] = self.eval_time
        v['search_budget_s'] = self.budget_s
        v['search_estimate_s'] = self.search_time(self.cfg)
        v['delay_samples'] = self.pso.delay_samples
        v['gain_rate_limit'] = G.vector_value(self.pso.bounds.rate(self.pso.delay_samples))
        v['plant_delay_samples'] = '' if self.plant_delay is None else self.plant_delay[1]
        v.update(self.authority_values())
        for name, st in (('compute_time_s', self.compute), ('state_period_s', self.period)):
            for key, val in st.summary(self.recent()).items():
                v[f'{name}.{key}'] = val
        return v

    def diagnostic_level(self) -> int:
        if self.worker.error is not None or self.authority_errors:
            return 2
        return super().diagnostic_level()

    def on_config_change(self, cfg, names):
        """Applied now when no update runs, else by the worker before its next update."""
        if self._pso_lock.acquire(blocking=False):
            try:
                self._pending_cfg = None
                self._apply_config(cfg)
            finally:
                self._pso_lock.release()
        else:
            self._pending_cfg = copy.deepcopy(cfg)

    def _apply_config(self, cfg):
        c = cfg['controller']
        self.pso.reconfigure(config=factory.pso_config(cfg), bounds=factory.gain_bounds(cfg),
                             lam=float(c['lambda']), torque_limit=c['torque_limit'],
                             z_max=float(c['z_max']))


def _realtime_server(**kwargs):
    node = PsoGainServer(**kwargs)
    for w in node.apply_realtime():
        node.get_logger().warning(w)
    return node


#: how ``main()`` (and a container, :mod:`ulel_session.container`) builds this node
NODE_FACTORY = _realtime_server


def main(args=None):
    return run_node(NODE_FACTORY, args, G.PSO_SERVER)


if __name__ == '__main__':
    import sys
    sys.exit(main())
