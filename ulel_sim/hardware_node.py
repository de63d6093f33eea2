"""``hardware_bridge``: the exoskeleton's CiA 402 drives as a node, plant_sim's twin.

Same topics, QoS and semantics as ``plant_sim`` in real time (see :mod:`ulel_sim.plant_node`):
it publishes /joint_states(k) (stamp ``k * dt``, effort = the torque the drives applied over
the previous period, from torque actual), takes the newest /torque_command, obeys the latched
/estop and ``~/rearm`` (std_srvs/Trigger), subscribes /reference until the start (initial
state of the virtual plant) and /disturbance (applied only to the virtual drives: a real arm
has its own), publishes /diagnostics, waits for the same start barrier (``participants``,
/session/ready) and ends the session with /session/done after ``session.duration``.

**Real time only** (``session.realtime: true``; the bus clock drives it): a 250 Hz wall timer
ticks :class:`ulel_sim.hardware.bridge.Bridge` (RPDO target torque + SYNC, TPDO actuals) with
the newest command. Safety, last line, as plant_sim plus the bus:

* watchdog: zero torque while the newest /torque_command is older than ``watchdog_periods``
  periods (drives stay enabled; torque resumes with fresh commands, as plant_sim);
* /estop true: the bridge's safe state (zero torque + quick stop) at the next SYNC, latched
  until ``~/rearm`` succeeds (stop signal false, state finite) and the drives are walked back
  to Operation enabled through the controlword (a few periods);
* every command goes through the bridge's last-line limit (``plant.torque_limit``;
  non-finite -> 0) and the drive's own max torque (0x6072);
* drive fault (EMCY), lost heartbeat, missing TPDO answers, a late cycle, a drive leaving
  Operation enabled: the bridge's safe state with its reason in /diagnostics (level ERROR);
  ``~/rearm`` resets drive faults once their cause is gone.

Steps: drives latch their actuals at the SYNC, so /joint_states(k) is the state at SYNC k
(SYNC 0 goes out with zero torque) and the command answering it acts from SYNC k+1 on: one
period more transport delay than plant_sim, as on real hardware (virtual drives with
``virtual.sample: after_step`` remove it: state 0 is then the bring-up measurement and the
loop is plant_sim's). A cycle without every drive's answer publishes no /joint_states
(counted as ``stale_measurements``): the controller's own staleness watchdog sees the gap.
After bring-up the process freezes its GC-tracked objects (``gc_freeze``): a full
collection otherwise stalls one cycle by 15-35 ms, a missed SYNC deadline.

``--virtual-drives`` (or ``-p virtual_drives:=true``) runs the simulated drives of
:mod:`ulel_sim.hardware.virtual_drive` in this process, on a virtual CAN channel of its own,
moving the plant model of the session's config (``plant.*``, ``model``, ``subject``), with
/disturbance applied; otherwise the bus is ``can.interface`` / ``can.channel``.

Exit codes: 0 done, 1 bad parameters, 2 start barrier not met, 4 drive bring-up failed,
5 CAN bus errors for ``bus_error_limit`` consecutive cycles.
"""
from __future__ import annotations

import copy
import gc
import sys
import time
from dataclasses import fields, replace

import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, Int64, String
from std_srvs.srv import Trigger

from ulel_control.safety import JointLimits
from ulel_session import batch
from ulel_session import config as C
from ulel_session import graph as G
from ulel_session.rosenv import run_node

from .hardware.bridge import Bridge, BridgeConfig
from .hardware.units import DEFAULT_JOINTS, DriveUnits, JointConfig
from .hardware.virtual_drive import SAMPLE_MODES, VirtualDrives, unique_channel

NODE_NAME = 'hardware_bridge'
#: the sections of plant_sim: the virtual drives move the same plant
SECTIONS = C.NODE_SECTIONS[G.PLANT]
#: BridgeConfig fields exposed as ``bridge.<name>`` parameters (others come from elsewhere)
_BRIDGE_KEYS = ('torque_mode', 'safe_action', 'response_timeout', 'max_missed_responses',
                'overrun_periods', 'heartbeat_period_ms', 'heartbeat_timeout',
                'master_node_id', 'master_heartbeat_ms', 'drive_consumer_timeout_ms',
                'check_rated_torque', 'sdo_timeout', 'bringup_timeout',
                'rearm_timeout_cycles')
_UNIT_KEYS = tuple(f.name for f in fields(DriveUnits) if f.name != 'where')


class HardwareBridge(G.PlantBarrier, G.GraphNode):
    """The hardware bridge node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, sections=SECTIONS, **kwargs)
        if not self.realtime:
            raise C.ConfigError(
                f'{NODE_NAME}: session.realtime must be true (the CAN bus runs on the wall '
                f'clock; there is no lockstep through hardware): pass '
                f'-p session.realtime:=true')
        p = self.params
        self.declare_plant_options()
        self.virtual = p.local('virtual_drives', False, 'run simulated drives (the plant '
                               'model) on a virtual CAN bus in this process')
        self.gc_freeze = p.local('gc_freeze', True, 'after bring-up, move every object to '
                                 'the permanent GC generation (no 15-35 ms full collections '
                                 'in the cycle)')
        self.bus_error_limit = p.local('bus_error_limit', 25, 'exit 5 after this many '
                                       'consecutive cycles with CAN errors', 1, 100000)
        self.bridge_cfg = self._bridge_config()
        self.vd_sample = p.local('virtual.sample', 'at_sync', 'virtual drives: when TPDO '
                                 'actuals are sampled (at_sync: as real drives; after_step: '
                                 'no transport delay)')
        if self.vd_sample not in SAMPLE_MODES:
            raise C.ConfigError(f'virtual.sample: must be one of {SAMPLE_MODES}, '
                                f'got {self.vd_sample!r}')
        self.sdo_state0 = self.virtual and self.vd_sample == 'after_step'
        self.vd_rpdo_timeout = p.local('virtual.rpdo_timeout_syncs', 0, 'virtual drives: '
                                       'fault after this many SYNCs without RPDO (0: off)',
                                       0, 100000)
        self.plant = None
        if self.virtual and self.cfg['plant']['q0']:
            self.plant = batch.make_plant(self.cfg)
        if self.virtual:
            self._warm_up()

        self.js_enc = G.JointStateEncoder(self.dt)
        self.js_pub = self.data_publisher(JointState, G.JOINT_STATES, 2)
        self.done_pub = self.create_publisher(Int64, G.SESSION_DONE, G.LATCHED_QOS)
        self.data_subscription(Float64MultiArray, G.TORQUE_COMMAND, self._on_torque)
        self.data_subscription(Float64MultiArray, G.DISTURBANCE, self._on_disturbance)
        self.ref_sub = self.data_subscription(Float64MultiArray, G.REFERENCE,
                                              self._on_reference)
        self.create_subscription(String, G.SESSION_READY, self._on_ready_msg, G.READY_QOS)
        self.create_subscription(Bool, G.ESTOP, self._on_estop, G.LATCHED_QOS)
        self.create_service(Trigger, '~/rearm', self._on_rearm)

        self.bridge: Bridge | None = None
        self.drives: VirtualDrives | None = None
        self.k = 0
        self.last = None                 # last TickResult
        self.dist: dict[int, tuple] = {}
        self.latest_cmd = None           # (step, u, receive time)
        self.latest_dist = None
        self.ready_nodes: dict[str, tuple] = {}
        self.started = False
        self.ended = False
        self.estopped = False
        self.estop_signal = False
        self.safe = False                # watchdog zero torque (not latched)
        self.bus_errors = 0
        self.pub_time = np.full(4096, np.nan)
        self.pub_step = np.full(4096, -1, dtype=np.int64)
        self.jitter = G.RingStats()
        self.latency = G.RingStats()
        self.last_tick = None
        self.tick_timer = None
        self.tick_count = 0
        self.wall_started = None
        self.progress_timer = self.create_timer(0.25, self._check_progress)

    # ------------------------------------------------------------------ config

    def _bridge_config(self) -> BridgeConfig:
        p = self.params
        d = BridgeConfig()
        vals = {}
        for key in _BRIDGE_KEYS:
            default = getattr(d, key)
            vals[key] = p.local(f'bridge.{key}', default, f'bridge: {key} (see '
                                f'ulel_sim.hardware.bridge.BridgeConfig)')
        check_limits = p.local('bridge.check_joint_limits', True, 'safe state when a joint '
                               'is beyond bridge.joint_limits_min/max')
        jl = C.joint_limits(self.cfg) if 'limits' in self.cfg else JointLimits()
        lo = p.local('bridge.joint_limits_min', [float(x) for x in jl.q_min],
                     'hard joint limits (rad), lower (default: the limits section)')
        hi = p.local('bridge.joint_limits_max', [float(x) for x in jl.q_max],
                     'hard joint limits (rad), upper (default: the limits section)')
        self.clear_faults = p.local('bridge.clear_faults_on_start', False, 'reset drive '
                                    'faults at bring-up (else a faulted drive stops the start)')
        eds = p.local('bridge.eds_path', '', 'EDS of the real drives (empty: the built-in '
                      'EPOS-like dictionary)')
        interface = p.local('can.interface', 'socketcan', 'python-can interface of the bus')
        channel = p.local('can.channel', 'can0', 'python-can channel of the bus')
        bitrate = p.local('can.bitrate', 1_000_000, 'bit rate (bit/s)', 10_000, 1_000_000)
        joints = []
        for default in DEFAULT_JOINTS:
            name = default.name
            node_id = p.local(f'drives.{name}.node_id', default.node_id,
                              f'CANopen node id of the {name} drive', 1, 127)
            uv = {}
            for key in _UNIT_KEYS:
                dv = getattr(default.units, key)
                uv[key] = p.local(f'drives.{name}.{key}', dv, f'{name} drive scaling: {key} '
                                  f'(see ulel_sim.hardware.units.DriveUnits)')
            try:
                joints.append(JointConfig(name, node_id,
                                          DriveUnits.from_mapping(uv, where=f'drives.{name}')))
            except ValueError as exc:
                raise C.ConfigError(str(exc)) from None
        if self.virtual:
            interface, channel = 'virtual', unique_channel(NODE_NAME)
        limits = (tuple(lo), tuple(hi)) if check_limits else None
        try:
            return BridgeConfig(joints=tuple(joints), interface=interface, channel=channel,
                                bitrate=bitrate, period=self.dt,
                                torque_limit=tuple(self.cfg['plant']['torque_limit']),
                                joint_limits=limits, eds_path=eds or None, **vals)
        except ValueError as exc:
            raise C.ConfigError(str(exc).replace('bridge.torque_limit',
                                                 'plant.torque_limit')) from None

    def _warm_up(self):
        cfg = copy.deepcopy(self.cfg)
        cfg['plant']['q0'] = [0.5, 0.5]
        batch.make_plant(cfg).step(np.zeros(2), np.zeros(2))

    # ------------------------------------------------------------------ start

    def _maybe_start(self):
        if self.started or not self.ready or self.finished.done():
            return
        if self.missing_participants() or (self.virtual and self.plant is None):
            return
        self.started = True
        self.destroy_subscription(self.ref_sub)
        self.ref_sub = None
        try:
            self._bring_up()
        except Exception as exc:             # BridgeError, CAN errors: say which and why
            self.get_logger().error(f'drive bring-up failed: {exc}')
            self.ended = True
            self.finish(4, f'drive bring-up failed: {exc}')
            return
        if self.gc_freeze:
            # a full collection of this process walks ~1e5 objects (rclpy, numpy, ...):
            # 15-35 ms, i.e. a missed SYNC deadline; after freeze() it walks only new ones
            gc.collect()
            gc.freeze()
        self.wall_started = time.monotonic()
        self.status_message = 'running (realtime, ' + (
            f'virtual drives on {self.bridge_cfg.channel})' if self.virtual
            else f'{self.bridge_cfg.interface} {self.bridge_cfg.channel})')
        self.get_logger().info(f'start: {self.n_steps} steps of {self.dt * 1e3:g} ms, '
                               f'{self.status_message}, participants '
                               f'{", ".join(sorted(self.ready_nodes))}')
        if self.n_steps <= 0:
            self._end()
        else:
            self.tick_timer = self.create_timer(self.dt, self._tick)

    def _bring_up(self):
        if self.virtual:
            self.drives = VirtualDrives(self.plant, self.bridge_cfg.channel,
                                        self.bridge_cfg.joints, sample=self.vd_sample,
                                        heartbeat_clock='timer', history=2000,
                                        rpdo_timeout_syncs=self.vd_rpdo_timeout).open()
        self.bridge = Bridge(self.bridge_cfg)
        t0 = time.perf_counter()
        self.last = self.bridge.start(clear_faults=self.clear_faults)
        self.get_logger().info(f'drives in operation enabled ({self.bridge_cfg.torque_mode}) '
                               f'after {(time.perf_counter() - t0) * 1e3:.1f} ms')

    def _on_reference(self, msg):
        try:
            k, ref = G.decode_reference(msg, self.dt)
        except G.MessageError as exc:
            self.reject(G.REFERENCE, exc)
            return
        self.counters.inc('in ' + G.REFERENCE)
        if k == 0 and self.virtual and self.plant is None:
            cfg = copy.deepcopy(self.cfg)
            cfg['plant']['q0'] = [float(ref[0, 0]), float(ref[0, 1])]
            self.plant = batch.make_plant(cfg)
            self._maybe_start()

    # ------------------------------------------------------------------ inputs

    def _on_torque(self, msg):
        now = time.perf_counter()
        try:
            k, u = G.decode_torque(msg, self.dt)
        except G.MessageError as exc:
            self.reject(G.TORQUE_COMMAND, exc)
            return
        self.counters.inc('in ' + G.TORQUE_COMMAND)
        i = k % self.pub_time.size
        if self.pub_step[i] == k:
            self.latency.add(now - self.pub_time[i])
        if k < self.k:
            self.counters.inc('late_commands')
        if self.latest_cmd is None or k > self.latest_cmd[0]:
            self.latest_cmd = (k, np.array(u), now)

    def _on_disturbance(self, msg):
        try:
            k, d, kind = G.decode_disturbance(msg, self.dt)
        except G.MessageError as exc:
            self.reject(G.DISTURBANCE, exc)
            return
        self.counters.inc('in ' + G.DISTURBANCE)
        if k < self.k or k in self.dist:
            self.counters.reject(G.DISTURBANCE, 'stale')
            return
        self.dist[k] = (np.array(d), kind)
        if self.latest_dist is None or k > self.latest_dist[0]:
            self.latest_dist = (k, np.array(d), kind)

    # ------------------------------------------------------------------ the cycle

    def _publish_state(self, r):
        k = self.k
        self.js_pub.publish(self.js_enc.msg(k, r.q, r.qd, r.effort))
        self.counters.inc('out ' + G.JOINT_STATES)
        i = k % self.pub_time.size
        self.pub_time[i] = time.perf_counter()
        self.pub_step[i] = k

    def _command(self, now) -> np.ndarray:
        k = self.k
        lc = self.latest_cmd
        if lc is None or lc[0] != k:
            self.counters.inc('deadline_misses')
        if self.estopped:
            self.counters.inc('estop_samples')
            return np.zeros(2)
        if lc is not None and now - lc[2] <= self.watchdog_periods * self.dt:
            if self.safe:
                self.safe = False
                self.get_logger().info('watchdog: commands back, leaving the safe state')
            u = lc[1]
            if np.any(np.abs(u) > np.asarray(self.bridge.cfg.torque_limit)):
                self.counters.inc('torque_clipped')
            return u
        if not self.safe:
            self.safe = True
            self.counters.inc('watchdog_trips')
            self.get_logger().warning(
                f'watchdog: no /torque_command for {self.watchdog_periods} periods at step '
                f'{k}: safe state (zero torque)', throttle_duration_sec=1.0)
        self.counters.inc('safe_samples')
        return np.zeros(2)

    def _disturbance(self, k: int):
        """Disturbance of sample ``k`` (held from t_k to t_k+1), or the newest before."""
        dd = self.dist.pop(k, None)
        if dd is None:
            self.counters.inc('disturbance_missing')
            ld = self.latest_dist
            dd = (ld[1], ld[2]) if ld is not None and ld[0] <= k else (np.zeros(2),
                                                                       'acceleration')
        for j in [j for j in self.dist if j < k]:
            del self.dist[j]
        return dd

    def _tick(self):
        t0 = time.perf_counter()
        if self.last_tick is not None:
            self.jitter.add(abs((t0 - self.last_tick) - self.dt))
        self.last_tick = t0
        if self.ended:
            return
        if self.tick_count == 0 and self.sdo_state0:
            # virtual 'after_step' drives answer SYNC k with x(t_k+1): state 0 is the
            # bring-up measurement, exactly as plant_sim's
            self.tick_count = 1
            self._publish_state(self.last)
            self.busy.add(time.perf_counter() - t0)
            return
        # real drives (and 'at_sync') answer SYNC k with x(t_k): SYNC 0 goes out with zero
        # torque and gives state 0; the command for state k acts from SYNC k+1 on
        u = self._command(t0) if self.tick_count else np.zeros(2)
        if self.drives is not None:
            # the sample this SYNC integrates: t_k -> t_k+1 (after_step) or, as the SYNC
            # samples x(t_k+1) first, t_k+1 -> t_k+2 (at_sync; t_0 -> t_1 for SYNC 0)
            d, kind = self._disturbance(self.k + (1 if self.tick_count and not
                                                  self.sdo_state0 else 0))
            self.drives.disturbance = np.asarray(d, dtype=float).copy()
            self.drives.disturbance_kind = kind
        was_safe = self.bridge.safe
        try:
            r = self.bridge.tick(u)
            self.bus_errors = 0
        except Exception as exc:             # python-can / canopen errors: the bus is sick
            self.bus_errors += 1
            self.counters.inc('bus_errors')
            self.bridge.enter_safe_state(f'CAN error: {exc}')
            self.get_logger().error(f'CAN error: {exc}', throttle_duration_sec=1.0)
            if self.bus_errors >= self.bus_error_limit:
                self.ended = True
                self.finish(5, f'{self.bus_errors} consecutive cycles with CAN errors: {exc}')
            return
        if r.safe and not was_safe:
            self.get_logger().error(f'bridge safe state: {r.reason}')
        if self.tick_count:
            self.k += 1
        self.last = r
        self.tick_count += 1
        if self.k >= self.n_steps:              # as plant_sim: state n is not published
            self._end()
            return
        if r.fresh:
            self._publish_state(r)
        else:
            self.counters.inc('stale_measurements')
        self.busy.add(time.perf_counter() - t0)

    # ------------------------------------------------------------------ safety

    def _on_estop(self, msg):
        self.estop_signal = bool(msg.data)
        if self.estop_signal and not self.estopped:
            self.estopped = True
            self.counters.inc('estops')
            if self.bridge is not None:
                self.bridge.enter_safe_state('/estop')
            self.get_logger().error(f'/estop: safe state (zero torque, quick stop) from step '
                                    f'{self.k}')

    def _on_rearm(self, request, response):
        r = self.last
        if self.estop_signal:
            response.success, response.message = False, 'refused: /estop is still true'
        elif r is not None and not (np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.qd))):
            response.success, response.message = False, 'refused: state not finite'
        elif self.bridge is None or not self.bridge.started:
            self.estopped = False
            response.success, response.message = True, 're-armed (drives not started yet)'
        else:
            ok, why = self.bridge.request_rearm()
            if ok:
                self.estopped = False
            response.success = ok
            response.message = ('re-armed: ' + why) if ok else ('refused: ' + why)
        return response

    # ------------------------------------------------------------------ end

    def _check_progress(self):
        if self.finished.done() or self.started:
            return
        if self.start_timeout and time.monotonic() - self.wall_start > self.start_timeout:
            why = self.unmatched() + [f'no /session/ready from {m}'
                                      for m in self.missing_participants()]
            if self.virtual and self.plant is None:
                why.append('no /reference(0) for the initial state')
            self.get_logger().error('start barrier not met after '
                                    f'{self.start_timeout:g} s: {"; ".join(why)}')
            self.finish(2, 'start barrier not met: ' + '; '.join(why))

    def _end(self):
        self.ended = True
        if self.tick_timer is not None:
            self.tick_timer.cancel()
        if self.bridge is not None:
            self.bridge.stop()
        wall = time.monotonic() - (self.wall_started or self.wall_start)
        self.done_pub.publish(G.done_msg(self.k))
        self.get_logger().info(f'session done: {self.k} steps in {wall:.2f} s wall')
        if self.bridge is not None:
            st = self.bridge.stats.summary()
            figs = ', '.join(f'{k} mean {st[k]["mean"]:.3f} p99 {st[k]["p99"]:.3f} max '
                             f'{st[k]["max"]:.3f} ms' for k in ('period', 'latency', 'tick')
                             if st[k].get('n'))
            c = self.bridge.counters
            self.get_logger().info(
                f'bridge: {figs}; missed answers {c["missed_responses"]}, overruns '
                f'{c["overruns"]}, safe entries {c["safe_entries"]}'
                + (f' (first: {self.bridge.reasons[0]})' if self.bridge.reasons else ''))
        self.finish(0, f'done: {self.k} steps')

    def on_done(self, steps):
        pass

    def close(self):
        if self.bridge is not None:
            try:
                self.bridge.stop()
            finally:
                self.bridge.close()
        if self.drives is not None:
            self.drives.close()

    # ------------------------------------------------------------------ diagnostics

    def diagnostic_values(self):
        v = super().diagnostic_values()
        v['step'] = self.k
        v['started'] = self.started
        v['estopped'] = self.estopped
        v['safe_state'] = self.safe
        v['virtual_drives'] = self.virtual
        v['bus'] = f'{self.bridge_cfg.interface}:{self.bridge_cfg.channel}'
        if self.wall_started is not None:
            v['wall_s'] = time.monotonic() - self.wall_started
        if not self.started:
            v['waiting_for'] = ', '.join(self.missing_participants())
        for name, st in (('period_jitter_s', self.jitter), ('latency_s', self.latency)):
            for key, val in st.summary().items():
                v[f'{name}.{key}'] = val
        if self.bridge is not None:
            for key, val in self.bridge.diagnostics().items():
                v[f'bridge.{key}'] = val
        return v

    def diagnostic_level(self) -> int:
        level = super().diagnostic_level()
        if self.bridge is not None and self.bridge.started and self.bridge.safe:
            level = 2
        return level

    def on_config_change(self, cfg, names):
        if 'plant.torque_limit' in names and self.bridge is not None:
            # the drives' 0x6072 stays at its bring-up value (just above the first limit)
            self.bridge.cfg = replace(self.bridge.cfg,
                                      torque_limit=tuple(cfg['plant']['torque_limit']))


def ros_args(argv):
    """``argv`` with ``--virtual-drives`` turned into ``-p virtual_drives:=true``."""
    argv = list(argv)
    if '--virtual-drives' in argv:
        argv = [a for a in argv if a != '--virtual-drives']
        argv += ['--ros-args', '-p', 'virtual_drives:=true']
    return argv


def main(args=None):
    return run_node(HardwareBridge, ros_args(sys.argv if args is None else args), NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
