"""``hardware_bridge``: the exoskeleton's CiA 402 drives as a node, plant_sim's twin.

Same topics, QoS, semantics and safety as ``plant_sim`` in real time: both are backends of
:class:`ulel_sim.plant_base.PlantNodeBase` (gate, e-stop, re-arm, supervisor, limits,
recovery, watchdog, single writer, diagnostics are one code). It publishes /joint_states(k) (stamp ``k * dt``, effort = the torque the drives applied over
the previous period, from torque actual), takes the newest /torque_command, obeys the latched
/estop and ``~/rearm`` (std_srvs/Trigger), subscribes /reference until the start (initial
state of the virtual plant) and /disturbance (applied only to the virtual drives: a real arm
has its own), publishes /diagnostics, waits for the same start barrier (``participants``,
/session/ready) and ends the session with /session/done after ``session.duration``.

**Real time** (``session.realtime: true``; the bus clock drives it): a 250 Hz wall timer
ticks :class:`ulel_sim.hardware.bridge.Bridge` (RPDO target torque + SYNC, TPDO actuals) with
the newest command. Safety, last line, as plant_sim plus the bus:

* watchdog (hold / ramp / loss), joint limits and recovery: the supervisor's torque, drives
  stay enabled (as plant_sim);
* e-stop (any source) or a latched fault (refused writer, ...): the bridge's safe state (zero
  torque + quick stop) at the next SYNC, latched until ``~/rearm`` succeeds (every source
  released, state finite; beyond a limit: recovery) and the drives are walked back to
  Operation enabled through the controlword (a few periods);
* live ``plant.torque_limit`` / ``limits.*`` changes: checked against the bridge's own rules
  (INT16 target, drive max torque 0x6072 set at bring-up) before they are accepted, then
  applied through ``PlantSupervisor.reconfigure`` and the bridge config;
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

**Lockstep** (``session.realtime: false``, virtual drives on the ``loopback`` bus): one SYNC
per step of the session, sent once the step's command and disturbance are in, no wall clock
(:mod:`ulel_sim.bridge_lockstep`); equal to ``ulel-batch`` with
``plant.command_delay_samples=1`` up to the drives' integer scaling.

**Managed node** (:mod:`ulel_sim.bridge_lifecycle`; ``ros2 lifecycle get/set/list
/hardware_bridge``): it starts *unconfigured*; ``configure`` opens the bus and checks the
drives (inactive: torque off, drives held), ``activate`` enables them (refused on a joint
that is not homed or outside its limits), ``deactivate`` quick-stops them (zero torque,
powered), ``cleanup`` / ``shutdown`` disable them and close the bus. ``autostart: true``
(``session.sh --bridge``) configures and activates at once; the session's end deactivates.

``rig_file`` (``config/rig_virtual.yaml``, see :mod:`ulel_sim.hardware.rigfile`) replaces
the ``drives.*`` parameters: node ids, identity, scaling, torque and position limits,
homing; the virtual drives then simulate that rig (hard stop, index, homing state).

``--virtual-drives`` (or ``-p virtual_drives:=true``) runs the simulated drives of
:mod:`ulel_sim.hardware.virtual_drive` in this process, on a CAN channel of its own
(``virtual.bus``: :mod:`ulel_sim.hardware.loopback` by default, or python-can's threaded
``virtual`` bus),
moving the plant model of the session's config (``plant.*``, ``model``, ``subject``), with
/disturbance applied; otherwise the bus is ``can.interface`` / ``can.channel``.

Exit codes: 0 done, 1 bad parameters, 2 start barrier not met, 4 drive bring-up failed,
5 CAN bus errors for ``bus_error_limit`` consecutive cycles.
"""
from __future__ import annotations

import gc
import sys
import time
from dataclasses import fields, replace

import numpy as np
from sensor_msgs.msg import JointState

from ulel_session import config as C
from ulel_session import factory
from ulel_session import graph as G
from ulel_session.rosenv import run_node

from .bridge_lifecycle import BridgeLifecycle
from .bridge_lockstep import LockstepCycle
from .hardware import bringup
from .hardware.bridge import STOP_REASON, BridgeConfig, BridgeError
from .hardware.rigfile import RigFileError, load_rig
from .hardware.units import DEFAULT_JOINTS, DriveUnits, JointConfig
from .hardware.virtual_drive import SAMPLE_MODES, unique_channel
from .plant_base import PlantNodeBase
from .supervisor import Mode

NODE_NAME = 'hardware_bridge'
#: the sections of plant_sim: the virtual drives move the same plant
SECTIONS = C.NODE_SECTIONS[G.PLANT]
#: BridgeConfig fields exposed as ``bridge.<name>`` parameters (others come from elsewhere)
_BRIDGE_KEYS = ('torque_mode', 'safe_action', 'immediate_stop', 'response_timeout',
                'max_missed_responses', 'overrun_periods', 'gap_periods',
                'burst_late_periods', 'burst_window', 'recover_cycles',
                'heartbeat_period_ms', 'heartbeat_timeout', 'master_node_id',
                'master_heartbeat_ms', 'drive_consumer_timeout_ms', 'check_rated_torque',
                'sdo_timeout', 'bringup_timeout', 'rearm_timeout_cycles', 'grace_cycles')
_UNIT_KEYS = tuple(f.name for f in fields(DriveUnits) if f.name != 'where')


class HardwareBridge(LockstepCycle, PlantNodeBase, BridgeLifecycle):
    """The hardware bridge node (managed); see the module docstring."""

    def command_delay_samples(self) -> int:
        """The bridge applies a command from the SYNC after its state: one sample."""
        return factory.BRIDGE_DELAY_SAMPLES

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, sections=SECTIONS, **kwargs)
        p = self.params
        self.virtual = p.local('virtual_drives')
        self.rig = None
        rig_file = p.local('rig_file')
        if rig_file:
            try:
                self.rig = load_rig(rig_file)
            except RigFileError as exc:
                raise C.ConfigError(f'rig_file: {exc}') from None
        self.require_homed = p.local('bridge.require_homed')
        # participants:=[''] (a command line cannot give an empty list): a bridge on its own
        self.participants = [n for n in self.participants if n]
        self.gc_freeze = p.local('gc_freeze')
        self.bus_error_limit = p.local('bus_error_limit')
        self.bridge_cfg = self._bridge_config()
        self.vd_sample = p.local('virtual.sample')
        if self.vd_sample not in SAMPLE_MODES:
            raise C.ConfigError(f'virtual.sample: must be one of {SAMPLE_MODES}, '
                                f'got {self.vd_sample!r}')
        self.sdo_state0 = self.virtual and self.vd_sample == 'after_step'
        self.vd_rpdo_timeout = p.local('virtual.rpdo_timeout_syncs')
        if self.virtual and self.cfg['plant']['command_delay_samples']:
            raise C.ConfigError('plant.command_delay_samples: must be 0 with hardware_bridge '
                                '(the virtual drives\' delay is the SYNC\'s, one sample)')
        self.lockstep_init()
        self.q0_pending = self.virtual and not self.cfg['plant']['q0']
        self.plant = self.make_plant() if self.virtual and not self.q0_pending else None
        if self.virtual:
            self.warm_up()

        self.js_enc = G.JointStateEncoder(self.dt, raw=True)
        self.plant_endpoints(self.data_publisher(JointState, G.JOINT_STATES, 2))
        self.last = None                 # last TickResult
        self.bus_errors = 0
        self.lifecycle_init(p.local('autostart'))

    # ------------------------------------------------------------------ config

    def _bridge_config(self) -> BridgeConfig:
        p = self.params
        d = BridgeConfig()
        vals = {}
        for key in _BRIDGE_KEYS:
            default = getattr(d, key)
            vals[key] = p.local(f'bridge.{key}')
        self.clear_faults = p.local('bridge.clear_faults_on_start')
        eds = p.local('bridge.eds_path')
        interface = p.local('can.interface')
        channel = p.local('can.channel')
        bitrate = p.local('can.bitrate')
        joints = []
        for default in (() if self.rig is not None else DEFAULT_JOINTS):
            name = default.name
            node_id = p.local(f'drives.{name}.node_id')
            uv = {}
            for key in _UNIT_KEYS:
                uv[key] = p.local(f'drives.{name}.{key}')
            try:
                joints.append(JointConfig(name, node_id,
                                          DriveUnits.from_mapping(uv, where=f'drives.{name}')))
            except ValueError as exc:
                raise C.ConfigError(str(exc)) from None
        if self.rig is not None:
            joints = list(self.rig.joint_configs)
            interface, channel, bitrate = self.rig.interface, self.rig.channel, self.rig.bitrate
            tl = tuple(min(a, b) for a, b in zip(self.cfg['plant']['torque_limit'],
                                                 self.rig.torque_limit))
            self.cfg['plant']['torque_limit'] = list(tl)
        if self.virtual:
            interface, channel = p.local('virtual.bus'), unique_channel(NODE_NAME)
        try:
            return BridgeConfig(joints=tuple(joints), interface=interface, channel=channel,
                                bitrate=bitrate, period=self.dt,
                                torque_limit=tuple(self.cfg['plant']['torque_limit']),
                                # the joint limits are the supervisor's (limits section,
                                # live changes, recovery): zero torque, drives enabled
                                joint_limits=None, eds_path=eds or None, **vals)
        except ValueError as exc:
            raise C.ConfigError(str(exc).replace('bridge.torque_limit',
                                                 'plant.torque_limit')) from None

    # ------------------------------------------------------------------ backend

    def needs_initial_state(self):
        return self.q0_pending

    def start_allowed(self):
        """The session starts once the managed bridge is active."""
        return self.active

    def set_initial_state(self, q0):
        self.q0_pending = False
        if self.drives is None:
            self.plant = self.make_plant(q0)
            return
        # configured before /reference(0) came: the simulated arm is put there
        self.drives.place(q0)

    def state(self):
        r = self.last
        return (r.q, r.qd) if r is not None else (np.zeros(2), np.zeros(2))

    def begin(self):
        """Session start (the bridge is active: drives enabled; raises: exit 4), the drives'
        master-loss watchdog armed, GC freeze; the base starts the tick."""
        if self.idle_timer is not None:
            self.destroy_timer(self.idle_timer)
            self.idle_timer = None
        if self.bridge is None:
            raise BridgeError('not configured')
        # the session's first measurement (the arm may have moved while inactive)
        self.idle_cycles = self.bridge.counters['cycles']
        t0 = time.perf_counter()
        bringup.arm_watchdog(self.bridge)
        self.last = self.bridge.start_measurement()
        self.get_logger().info(f'session start: watchdog armed, first measurement after '
                               f'{(time.perf_counter() - t0) * 1e3:.1f} ms')
        if self.gc_freeze and self.realtime:   # lockstep has no deadline to protect
            # a full collection of this process walks ~1e5 objects (rclpy, numpy, ...):
            # 15-35 ms, i.e. a missed SYNC deadline; after freeze() it walks only new ones
            gc.collect()
            gc.freeze()
        self.status_message = f'running ({self.mode_name}, ' + (
            f'virtual drives on {self.bridge_cfg.channel})' if self.virtual
            else f'{self.bridge_cfg.interface} {self.bridge_cfg.channel})')
        if self.sup.mode is Mode.ESTOPPED:
            self.bridge.enter_safe_state(STOP_REASON)

    def stop_at_once(self):
        # the drives quick-stop on the SDO's reception: the tick (which holds the node's
        # lock through its CAN cycle and the /joint_states publish) is not waited for
        br = self.bridge
        if br is not None:
            br.stop_at_once()

    def on_safe(self, reason):
        # e-stop and latched faults: quick stop; watchdog and limits: zero torque, enabled
        if self.bridge is not None and self.sup.mode in (Mode.ESTOPPED, Mode.FAULTED):
            self.bridge.enter_safe_state(STOP_REASON if self.sup.mode is Mode.ESTOPPED
                                         else reason, defer=self.defer, immediate=True)

    def backend_rearm(self):
        if self.bridge is None or not self.bridge.started:
            return True, ''
        ok, why = self.bridge.request_rearm()
        return ok, ('' if ok else 'refused: ' + why)

    def backend_check(self, trial, names):
        """``plant.torque_limit`` must fit the drives (INT16 target, 0x6072 from bring-up):
        refused here, before it is accepted (never raised after)."""
        if 'plant.torque_limit' in names:
            try:
                new = replace(self.bridge_cfg, torque_limit=tuple(trial['plant']['torque_limit']))
            except ValueError as exc:
                return str(exc).replace('bridge.torque_limit', 'plant.torque_limit')
            if self.bridge is not None and self.bridge.started and any(
                    a > b for a, b in zip(new.torque_limit, self.bridge_cfg.torque_limit)):
                return (f'plant.torque_limit: {list(new.torque_limit)} exceeds the drives\' '
                        f'max torque set at bring-up {list(self.bridge_cfg.torque_limit)}')
        return None

    def backend_reconfigure(self, cfg, names):
        if 'plant.torque_limit' in names:
            # the drives' 0x6072 stays at its bring-up value (at least the new limit)
            tl = self.sup.cfg.torque_limit
            if self.bridge is not None:
                self.bridge.cfg = replace(self.bridge.cfg, torque_limit=tl)

    # ------------------------------------------------------------------ the cycle

    def _publish_state(self, r):
        self.js_pub.publish(self.js_enc.msg(self.k, r.q, r.qd, r.effort))
        self.counters.inc('out ' + G.JOINT_STATES)
        self.stamp_published(self.k)

    def publish_state(self):
        """Lockstep start (the base calls it once after bring-up): SYNC 0."""
        self.lockstep_sync0()

    def publish_answer(self, r):
        """/joint_states(k) of a cycle's answer; a cycle without every drive's answer is
        counted (``stale_measurements``) and, in real time, not published (the controller's
        staleness watchdog sees the gap); in lockstep it is published (the step must go on)."""
        if not r.fresh:
            self.counters.inc('stale_measurements')
            if self.realtime:
                return
        self._publish_state(r)

    def cycle(self, u):
        """One bridge cycle with torque ``u``: the TickResult, or None after a CAN error
        (safe state; the session ends after ``bus_error_limit`` of them in a row)."""
        was_safe = self.bridge.safe
        try:
            r = self.bridge.tick(u)
            self.bus_errors = 0
        except Exception as exc:             # python-can / canopen errors: the bus is sick
            self.bus_errors += 1
            self.counters.inc('bus_errors')
            self.bridge.enter_safe_state(f'CAN error: {exc}')
            self.hot.error(f'CAN error: {exc}')
            if self.bus_errors >= self.bus_error_limit or not self.realtime:
                self.sup.fail(f'CAN errors: {exc}')
                self.finish(5, f'{self.bus_errors} consecutive cycles with CAN errors: {exc}')
            return None
        if r.limp:
            self.counters.inc('limp_steps')  # zero torque by the bridge: safe samples
            if not self.sup.safe:
                self.counters.inc('safe_steps')
        if r.limp and not getattr(self.last, 'limp', False):
            self.get_logger().warning(f'bridge limps: {self.bridge.gap.text}')
        if r.safe and not was_safe:
            # a stop word another thread took (its SDO stop already out) is applied first:
            # the bridge's safe state is that stop, not a fault
            self.estop.apply_queued()
            self.get_logger().error(f'bridge safe state: {r.reason}')
            if self.sup.mode not in (Mode.ESTOPPED, Mode.FAULTED):
                self.sup.fault(f'bridge: {r.reason}')
        self.last = r
        return r

    def rt_tick(self, t0):
        if self.tick_count == 0 and self.sdo_state0:
            # virtual 'after_step' drives answer SYNC k with x(t_k+1): state 0 is the
            # bring-up measurement, exactly as plant_sim's
            self.tick_count = 1
            self._publish_state(self.last)
            return
        # real drives (and 'at_sync') answer SYNC k with x(t_k): SYNC 0 goes out with zero
        # torque and gives state 0; the command for state k acts from SYNC k+1 on
        u = self.choose(self.last.q, self.last.qd) if self.tick_count else np.zeros(2)
        if self.drives is not None:
            # the sample this SYNC integrates: t_k -> t_k+1 (after_step) or, as the SYNC
            # samples x(t_k+1) first, t_k+1 -> t_k+2 (at_sync; t_0 -> t_1 for SYNC 0)
            d, kind = self.disturbance_of(self.k + (1 if self.tick_count and not
                                                  self.sdo_state0 else 0))
            self.drives.disturbance = np.asarray(d, dtype=float).copy()
            self.drives.disturbance_kind = kind
        r = self.cycle(u)
        if r is None:
            return
        if self.tick_count:
            self.k += 1
        self.tick_count += 1
        if self.k >= self.n_steps:              # as plant_sim: state n is not published
            self._end()
            return
        self.publish_answer(r)

    # ------------------------------------------------------------------ end

    def backend_end(self):
        if self.bridge is None:
            return
        self.lifecycle_end()
        st = self.bridge.stats.summary()
        figs = ', '.join(f'{k} mean {st[k]["mean"]:.3f} p99 {st[k]["p99"]:.3f} max '
                         f'{st[k]["max"]:.3f} ms' for k in ('period', 'latency', 'tick')
                         if st[k].get('n'))
        c = self.bridge.counters
        self.get_logger().info(
            f'bridge: {figs}; missed answers {c["missed_responses"]}, overruns '
            f'{c["overruns"]}, safe entries {c["safe_entries"]}'
            + (f' (first: {self.bridge.reasons[0]})' if self.bridge.reasons else ''))

    def close(self):
        super().close()
        with self.lock:
            self._release(forget=False)

    def destroy_node(self):
        """The lifecycle state machine (and its services) goes with the node, while its
        context is alive: rclpy (Jazzy) leaves it to the garbage collector, and a collect
        after the context's shutdown waited forever inside Fast DDS (``unregister_timer`` of
        a service reader whose participant was gone): the test process hung in a later
        test's ``gc.collect``."""
        sm = getattr(self, '_state_machine', None)
        if sm is not None:
            sm.destroy_when_not_in_use()
        return super().destroy_node()

    # ------------------------------------------------------------------ diagnostics

    def backend_diagnostics(self, v):
        self.lifecycle_diagnostics(v)
        if self.bridge is not None and self.last is not None:
            v['q'] = ' '.join(f'{x:.5f}' for x in self.last.q)
        v['virtual_drives'] = self.virtual
        v['bus'] = f'{self.bridge_cfg.interface}:{self.bridge_cfg.channel}'
        if self.bridge is not None:
            for key, val in self.bridge.diagnostics().items():
                v[f'bridge.{key}'] = val

    def diagnostic_level(self) -> int:
        level = super().diagnostic_level()
        if self.bridge is not None and self.bridge.started and self.bridge.safe \
                and self.sup.mode is not Mode.ESTOPPED:
            level = 2
        return level


def ros_args(argv):
    """``argv`` with ``--virtual-drives`` turned into ``-p virtual_drives:=true``."""
    argv = list(argv)
    if '--virtual-drives' in argv:
        argv = [a for a in argv if a != '--virtual-drives']
        argv += ['--ros-args', '-p', 'virtual_drives:=true']
    return argv


#: how ``main()`` (and a container, :mod:`ulel_session.container`) builds this node
NODE_FACTORY = G.realtime_factory(HardwareBridge)


def main(args=None):
    return run_node(NODE_FACTORY,
                    ros_args(sys.argv if args is None else args), NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
