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
    A wall timer at ``1 / dt`` (250 Hz): each tick integrates the last sample with the newest
    valid command and publishes the next state. The watchdog applies the safe state (zero
    torque) when the newest /torque_command is older than ``watchdog_periods`` periods (wall
    time since it arrived). Counted and shown in /diagnostics: period jitter, state-to-command
    latency (by step), deadline misses (no command for the sample at its tick), late
    commands, watchdog trips, clipped torques.

Always: /estop (latched Bool) true -> safe state from the next sample, until ``~/rearm``
(std_srvs/Trigger) succeeds, which needs the stop signal false and a finite state within
the joint limits. A state beyond a hard limit of the ``limits`` section (checked before
each sample) latches the safe state too (counted ``limit_trips``, ``limit_samples``) until
a successful ``~/rearm``. The safe state is zero torque, or ``-safe_damping * q_dot`` when
that parameter is > 0. The applied torque always goes through :meth:`Plant.limit_torque`
(non-finite -> 0, clip). Disturbances beyond ``safety.DISTURBANCE_ABS_MAX`` and implausible
references are refused (``out_of_range``).
"""
from __future__ import annotations

import copy
import time

import numpy as np
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, Int64, String
from std_srvs.srv import Trigger

from ulel_control import safety
from ulel_session import batch
from ulel_session import config as C
from ulel_session import graph as G
from ulel_session.rosenv import run_node


class PlantSim(G.PlantBarrier, G.GraphNode):
    """The plant node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__(G.PLANT, **kwargs)
        p = self.params
        self.declare_plant_options()
        self.lockstep_timeout = p.local('lockstep_timeout', 10.0, 'lockstep: exit 3 when one '
                                        'step waits longer than this many s', 0.01, 1e6)
        self.safe_damping = p.local(
            'safe_damping', 0.0, 'safe state torque -safe_damping * q_dot (N m s/rad); 0: zero '
            'torque', 0.0, 1e3)
        self.limits = C.joint_limits(self.cfg)
        self.plant = None
        if self.cfg['plant']['q0']:
            self.plant = batch.make_plant(self.cfg)
        self.torque_limit = np.asarray(self.cfg['plant']['torque_limit'], dtype=float)
        self._warm_up()

        self.js_enc = G.JointStateEncoder(self.dt)
        # readers of /joint_states: controller and reference generator
        self.js_pub = self.data_publisher(JointState, G.JOINT_STATES, 2)
        self.clock_pub = None if self.realtime else self.data_publisher(Clock, G.CLOCK, 0)
        self.done_pub = self.create_publisher(Int64, G.SESSION_DONE, G.LATCHED_QOS)
        self._flush_pubs.append(self.done_pub)
        self.data_subscription(Float64MultiArray, G.TORQUE_COMMAND, self._on_torque)
        self.data_subscription(Float64MultiArray, G.DISTURBANCE, self._on_disturbance,
                               drain=True)
        # /reference only until the start: its step 0 is the initial state when q0 is empty
        self.ref_sub = self.data_subscription(Float64MultiArray, G.REFERENCE,
                                              self._on_reference)
        self.create_subscription(String, G.SESSION_READY, self._on_ready_msg, G.READY_QOS)
        self.create_subscription(Bool, G.ESTOP, self._on_estop, G.LATCHED_QOS)
        self.create_service(Trigger, '~/rearm', self._on_rearm)

        self.counters.declare('late_commands', 'safe_samples', 'torque_clipped', 'estops',
                              'disturbance_missing', 'estop_samples', 'limit_trips',
                              'limit_samples')
        self.limit_tripped = False       # beyond a hard limit: safe state until ~/rearm
        self.k = 0                       # index of the current state
        self.effort = (0.0, 0.0)         # torque applied over the previous sample
        self.cmd: dict[int, np.ndarray] = {}
        self.dist: dict[int, tuple] = {}
        self.ready_nodes: dict[str, tuple] = {}
        self.started = False
        self.ended = False
        self.estopped = False
        self.estop_signal = False
        self.safe = False
        # real-time bookkeeping
        self.latest_cmd = None           # (step, u, receive time)
        self.latest_dist = None
        self.pub_time = np.full(4096, np.nan)
        self.pub_step = np.full(4096, -1, dtype=np.int64)
        self.jitter = G.RingStats()
        self.latency = G.RingStats()
        self.last_tick = None
        self.tick_timer = None
        self.tick_count = 0
        self.wall_step = time.monotonic()
        self.wall_started = None
        self.last_progress = (0, time.monotonic())
        self.progress_timer = self.create_timer(0.25, self._check_progress)

    def _warm_up(self):
        """Load (or compile) the integrator once, so the first step is not slow."""
        cfg = copy.deepcopy(self.cfg)
        cfg['plant']['q0'] = [0.5, 0.5]
        batch.make_plant(cfg).step(np.zeros(2), np.zeros(2))

    # ------------------------------------------------------------------ start

    def _maybe_start(self):
        if self.started or not self.ready or self.finished.done():
            return
        if self.missing_participants() or self.plant is None:
            return
        self.started = True
        self.wall_started = time.monotonic()
        self.last_progress = (0, self.wall_started)
        self.status_message = f'running ({self.mode_name})'
        self.get_logger().info(f'start: {self.n_steps} steps of {self.dt * 1e3:g} ms, '
                               f'{self.mode_name}, participants '
                               f'{", ".join(sorted(self.ready_nodes))}')
        self.destroy_subscription(self.ref_sub)
        self.ref_sub = None
        if self.n_steps <= 0:
            self._end()
        elif self.realtime:
            self.tick_timer = self.create_timer(self.dt, self._tick)
        else:
            self._publish_state()

    def _on_reference(self, msg):
        got = self.take_reference(msg)
        if got is None:
            return
        k, ref = got
        if k == 0 and self.plant is None:
            cfg = copy.deepcopy(self.cfg)
            cfg['plant']['q0'] = [float(ref[0, 0]), float(ref[0, 1])]
            self.plant = batch.make_plant(cfg)
            self._maybe_start()

    # ------------------------------------------------------------------ data path

    def _publish_state(self):
        q, qd = self.plant.measure()
        k = self.k
        self.js_pub.publish(self.js_enc.msg(k, q, qd, self.effort))
        if self.clock_pub is not None:
            self.clock_pub.publish(G.clock_msg(k, self.period_ns))
        self.counters.inc('out ' + G.JOINT_STATES)
        if self.realtime:
            i = k % self.pub_time.size
            self.pub_time[i] = time.perf_counter()
            self.pub_step[i] = k

    def safe_torque(self) -> np.ndarray:
        """Torque of the safe state: zero, or ``-safe_damping * q_dot``."""
        return safety.safe_torque(self.plant.qd, self.safe_damping, self.torque_limit)

    def _apply(self, u, d, kind):
        """One sample of the plant with the last-line torque filter; returns applied."""
        if not self.limit_tripped and safety.outside_hard_limits(self.plant.q,
                                                                 self.limits).any():
            self.limit_tripped = True
            self.counters.inc('limit_trips')
            self.get_logger().error(
                f'joint limits: position {self.plant.q.tolist()} beyond [{self.limits.q_min}, '
                f'{self.limits.q_max}] at step {self.k}: safe state until ~/rearm')
        if self.estopped:
            u = self.safe_torque()
            self.counters.inc('estop_samples')
        elif self.limit_tripped:
            u = self.safe_torque()
            self.counters.inc('limit_samples')
        elif np.any(np.abs(u) > self.torque_limit):
            self.counters.inc('torque_clipped')
        applied = self.plant.step(u, d, kind)
        self.effort = (float(applied[0]), float(applied[1]))
        self.k += 1
        return applied

    def _on_torque(self, msg):
        t0 = time.perf_counter()
        try:
            k, u = G.decode_torque(msg, self.dt)
        except G.MessageError as exc:
            self.reject(G.TORQUE_COMMAND, exc)
            return
        self.counters.inc('in ' + G.TORQUE_COMMAND)
        if self.realtime:
            self._rt_command(k, u, t0)
            return
        if k < self.k or k in self.cmd:
            self.counters.reject(G.TORQUE_COMMAND, 'stale')
            return
        self.cmd[k] = u
        self._advance()
        self.busy.add(time.perf_counter() - t0)

    def _on_disturbance(self, msg):
        t0 = time.perf_counter()
        try:
            k, d, kind = G.decode_disturbance(msg, self.dt)
        except G.MessageError as exc:
            self.reject(G.DISTURBANCE, exc)
            return
        if np.any(np.abs(d) > safety.DISTURBANCE_ABS_MAX):
            self.reject(G.DISTURBANCE, G.MessageError(
                'out_of_range', f'|d| > {safety.DISTURBANCE_ABS_MAX:g}'))
            return
        self.counters.inc('in ' + G.DISTURBANCE)
        if k < self.k or k in self.dist:
            self.counters.reject(G.DISTURBANCE, 'stale')
            return
        self.dist[k] = (d, kind)
        if self.realtime:
            if self.latest_dist is None or k > self.latest_dist[0]:
                self.latest_dist = (k, d, kind)
            return
        self._advance()
        self.busy.add(time.perf_counter() - t0)

    def _advance(self):
        """Lockstep: integrate while the command and disturbance of the step are in."""
        while self.started and not self.ended:
            k = self.k
            u = self.cmd.get(k)
            dd = self.dist.get(k)
            if u is None or dd is None:
                return
            del self.cmd[k]
            del self.dist[k]
            self._apply(u, dd[0], dd[1])
            self.last_progress = (self.k, None)
            if self.k >= self.n_steps:
                self._end()
                return
            self._publish_state()

    # ------------------------------------------------------------------ real time

    def _rt_command(self, k, u, now):
        i = k % self.pub_time.size
        if self.pub_step[i] == k:
            self.latency.add(now - self.pub_time[i])
        if k < self.k:
            self.counters.inc('late_commands')        # its sample was already integrated
        if self.latest_cmd is None or k > self.latest_cmd[0]:
            self.latest_cmd = (k, np.array(u), now)

    def _tick(self):
        t0 = time.perf_counter()
        if self.last_tick is not None:
            self.jitter.add(abs((t0 - self.last_tick) - self.dt))
        self.last_tick = t0
        if self.ended:
            return
        if self.tick_count:
            self._rt_integrate(t0)
            if self.k >= self.n_steps:
                self._end()
                return
        self.tick_count += 1
        self._publish_state()
        self.busy.add(time.perf_counter() - t0)

    def _rt_integrate(self, now):
        k = self.k
        lc = self.latest_cmd
        if lc is None or lc[0] != k:
            self.counters.inc('deadline_misses')
        if lc is not None and now - lc[2] <= self.watchdog_periods * self.dt:
            u = lc[1]
            if self.safe:
                self.safe = False
                self.get_logger().info('watchdog: commands back, leaving the safe state')
        else:
            u = self.safe_torque()
            if not self.safe:
                self.safe = True
                self.counters.inc('watchdog_trips')
                self.get_logger().warning(
                    f'watchdog: no /torque_command for {self.watchdog_periods} periods at '
                    f'step {k}: safe state (zero torque)', throttle_duration_sec=1.0)
            self.counters.inc('safe_samples')
        dd = self.dist.pop(k, None)
        if dd is None:
            self.counters.inc('disturbance_missing')
            ld = self.latest_dist
            dd = (ld[1], ld[2]) if ld is not None and ld[0] <= k else (np.zeros(2),
                                                                       'acceleration')
        for j in [j for j in self.dist if j < k]:
            del self.dist[j]
        self._apply(u, dd[0], dd[1])

    # ------------------------------------------------------------------ safety

    def _on_estop(self, msg):
        self.estop_signal = bool(msg.data)
        if self.estop_signal and not self.estopped:
            self.estopped = True
            self.counters.inc('estops')
            self.get_logger().error(f'/estop: safe state (zero torque) from step {self.k}')

    def _on_rearm(self, request, response):
        if self.estop_signal:
            response.success, response.message = False, 'refused: /estop is still true'
        elif self.plant is not None and not (np.all(np.isfinite(self.plant.q))
                                             and np.all(np.isfinite(self.plant.qd))):
            response.success, response.message = False, 'refused: state not finite'
        elif self.plant is not None and safety.outside_hard_limits(self.plant.q,
                                                                   self.limits).any():
            response.success, response.message = False, (
                f'refused: position {self.plant.q.tolist()} outside the joint limits')
        else:
            self.estopped = False
            self.limit_tripped = False
            response.success, response.message = True, 're-armed'
        return response

    # ------------------------------------------------------------------ end

    def _check_progress(self):
        if self.finished.done():
            return
        now = time.monotonic()
        if not self.started:
            if self.start_timeout and now - self.wall_start > self.start_timeout:
                why = self.unmatched() + [f'no /session/ready from {m}'
                                          for m in self.missing_participants()]
                if self.plant is None:
                    why.append('no /reference(0) for the initial state')
                self.get_logger().error('start barrier not met after '
                                        f'{self.start_timeout:g} s: {"; ".join(why)}')
                self.finish(2, 'start barrier not met: ' + '; '.join(why))
            return
        if now - getattr(self, '_last_progress_log', 0.0) >= 2.0:
            # a progress line for launchers (session.sh shows it); wall timer, off the data path
            self._last_progress_log = now
            self.get_logger().info(f'progress: step {self.k}/{self.n_steps}')
        if self.realtime or self.ended:
            return
        k, t = self.last_progress
        if t is None:
            self.last_progress = (k, now)
        elif now - t > self.lockstep_timeout:
            missing = []
            if self.k not in self.cmd:
                missing.append(f'/torque_command({self.k}) (writers: '
                               f'{self.count_publishers(G.TORQUE_COMMAND)})')
            if self.k not in self.dist:
                missing.append(f'/disturbance({self.k}) (writers: '
                               f'{self.count_publishers(G.DISTURBANCE)})')
            msg = (f'lockstep stalled at step {self.k}: waited {now - t:.1f} s for '
                   f'{" and ".join(missing) or "?"}')
            self.get_logger().error(msg)
            self.ended = True
            self.done_pub.publish(G.done_msg(self.k))
            self.finish(3, msg)

    def _end(self):
        self.ended = True
        if self.tick_timer is not None:
            self.tick_timer.cancel()
        wall = time.monotonic() - (self.wall_started or self.wall_start)
        self.done_pub.publish(G.done_msg(self.k))
        self.get_logger().info(f'session done: {self.k} steps in {wall:.2f} s wall '
                               f'({self.k * self.dt / max(wall, 1e-9):.1f}x real time)')
        self.finish(0, f'done: {self.k} steps')

    def on_done(self, steps):       # the plant is the one that says it
        pass

    def diagnostic_values(self):
        v = super().diagnostic_values()
        v['step'] = self.k
        v['started'] = self.started
        v['estopped'] = self.estopped
        v['safe_state'] = self.safe
        v['limit_tripped'] = self.limit_tripped
        if self.wall_started is not None:
            v['wall_s'] = time.monotonic() - self.wall_started
        if not self.started:
            v['waiting_for'] = ', '.join(self.missing_participants())
        if self.realtime:
            for name, st in (('period_jitter_s', self.jitter), ('latency_s', self.latency)):
                for key, val in st.summary(self.recent()).items():
                    v[f'{name}.{key}'] = val
        return v

    def on_config_change(self, cfg, names):
        if any(n.startswith('limits.') for n in names):
            self.limits = C.joint_limits(cfg)
        if 'plant.torque_limit' in names:
            self.torque_limit = np.asarray(cfg['plant']['torque_limit'], dtype=float)
            if self.plant is not None:
                self.plant.torque_limit = self.torque_limit.copy()


def main(args=None):
    return run_node(PlantSim, args, G.PLANT)


if __name__ == '__main__':
    import sys
    sys.exit(main())
