"""The hardware bridge as a managed node: its ``rclpy.lifecycle`` transitions.

``ros2 lifecycle get/set/list /hardware_bridge`` (the lifecycle_msgs services
``~/change_state``, ``~/get_state``, ``~/get_available_states``,
``~/get_available_transitions`` and the ``~/transition_event`` topic) walk the drives
through :mod:`ulel_sim.hardware.bringup`. The node starts *unconfigured* (``autostart:
true`` configures and activates at once, as ``session.sh --bridge`` asks):

* ``configure``: bus open, every drive configured and checked (device type, rated torque,
  identity 0x1018 against the rig file, PDO mapping, heartbeats), homing state read; then
  *inactive*: drives held in *Ready to switch on*, no torque. In real time the bus cycles
  (SYNC, heartbeats) on an idle timer and /joint_states flows when the node runs on its own
  (``participants: []``; in a session the session's step clock owns /joint_states and the
  state is in /diagnostics). In lockstep the bus waits for the session's SYNCs.
* ``activate``: refused (FAILURE; the reason in the log and ``lifecycle.reason`` of
  /diagnostics) on a joint that is not homed or outside its position limits; else Operation
  enabled, and the session may start (the start barrier waits for it: ``start_allowed``);
  until the session's first command the idle tick holds the arm against gravity (the
  controller's nominal model), so it does not fall while the rest of the graph starts.
* ``deactivate``: quick stop, zero torque, drives stay powered (held); a running session is
  faulted (torque after a new activate needs ``~/rearm``); a session that ends deactivates
  the bridge by itself (``bridge.reason`` 'deactivated': the launcher's planned end).
* ``cleanup`` / ``shutdown``: drives disabled, bus closed (shutdown also ends the node).
* an exception in a transition goes through ErrorProcessing (bus closed, back to
  unconfigured), its reason logged and kept in ``lifecycle.reason``.
* a transition that is not available from the current state answers ``success: false``
  and names why (rclpy would raise in the executor).
"""
from __future__ import annotations

import numpy as np
from rclpy.lifecycle import LifecycleNodeMixin, TransitionCallbackReturn

from ulel_session import factory

from .hardware import bringup
from .hardware.bridge import Bridge, BridgeError
from .hardware.rig import release
from .hardware.virtual_drive import VirtualDrives
from .model import gravity_vector


class BridgeLifecycle(LifecycleNodeMixin):
    """Lifecycle part of :class:`ulel_sim.hardware_node.HardwareBridge` (a mixin of it: it
    uses the node's ``bridge_cfg``, ``rig``, ``plant``, ``lock``, ``sup`` and ``js_*``)."""

    def lifecycle_init(self, autostart: bool):
        """The lifecycle services and topic; ``autostart``: configure + activate now
        (a refusal ends the node with exit 4, naming why)."""
        self.bridge: Bridge | None = None
        self.drives: VirtualDrives | None = None
        self.idle_timer = None
        self.active = False
        self.lc_reason = ''
        self.idle_k = 0
        self.idle_cycles = 0
        LifecycleNodeMixin.__init__(self, enable_communication_interface=True)
        # rclpy raises (in the executor: the node would die) on a transition that is not
        # available from the current state; ``ros2 lifecycle set`` gets success false
        srv = self._service_change_state
        handler = srv.callback

        def change_state(req, resp):
            try:
                return handler(req, resp)
            except Exception as exc:         # noqa: BLE001 - rclpy's RCLError
                self._refuse(f'transition {req.transition.id} {req.transition.label!r}',
                             f'not available from {self.lifecycle_state}: {exc}')
                resp.success = False
                return resp
        srv.callback = change_state
        if autostart:
            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS or \
                    self.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                self.get_logger().error(f'autostart: {self.lc_reason}')
                self.finish(4, f'drive bring-up failed: {self.lc_reason}')

    @property
    def lifecycle_state(self) -> str:
        """The primary state's label ('unconfigured', 'inactive', 'active', 'finalized')."""
        return self._state_machine.current_state[1]

    def _refuse(self, what, why):
        self.lc_reason = f'{what} refused: {why}'
        self.get_logger().error(self.lc_reason)
        self.publish_diagnostics()           # the reason at once, not at the next period
        return TransitionCallbackReturn.FAILURE

    def _release(self, forget: bool = True):
        """Drives disabled, bus closed (cleanup, shutdown, error; ``forget`` false: the
        node's close, which keeps the bridge's and drives' counters for a look after)."""
        if self.idle_timer is not None:
            self.destroy_timer(self.idle_timer)
            self.idle_timer = None
        self.active = False
        br, vd = self.bridge, self.drives
        if forget:
            self.bridge = self.drives = None
        release(br, vd)

    def _open_drives(self):
        """The virtual drives of the session's plant (of the rig file's rig, if any)."""
        cfg = self.bridge_cfg
        lim = factory.joint_limits(self.cfg)
        plant = self.plant if self.plant is not None else self.make_plant(
            [0.5 * (a + b) for a, b in zip(lim.q_min, lim.q_max)])
        rig = None if self.rig is None else [j.virtual for j in self.rig.joints]
        # heartbeats and the consumer check on the SYNC, in the tick's own thread: a
        # thread of normal priority (canopen's heartbeat producers, the consumer watchdog)
        # that takes the GIL and the bus locks beside a SCHED_FIFO tick and is preempted on
        # a loaded machine stalls the tick for as long as it waits
        return VirtualDrives(plant, cfg.channel, cfg.joints, sample=self.vd_sample,
                             heartbeat_clock='sync', consumer_thread=False, history=2000,
                             lockstep=not self.realtime, rig=rig,
                             rpdo_timeout_syncs=self.vd_rpdo_timeout,
                             interface=cfg.interface).open()

    def on_configure(self, state):
        if self.finished.done():
            return self._refuse('configure', 'the session is over')
        cfg = self.bridge_cfg
        try:
            if self.virtual:
                self.drives = self._open_drives()
            self.bridge = Bridge(cfg, **({} if self.realtime else {'clock': self.bridge_clock}))
            ident = None if self.rig is None else [(j.vendor_id, j.product_code)
                                                   for j in self.rig.joints]
            self.last = bringup.configure(self.bridge, ident)
        except BridgeError as exc:
            self._release()
            return self._refuse('configure', str(exc))
        except Exception as exc:             # CAN / OS errors: ErrorProcessing
            self.lc_reason = f'configure: {type(exc).__name__}: {exc}'
            self._release()
            return TransitionCallbackReturn.ERROR
        self.hold_params = factory.nominal_params(self.cfg).as_array()
        # its kernel's first dispatch (a numba cache load or a compilation, up to a second)
        # here, not in the first idle tick, where it latched the bridge's loss limit
        self.hold_torque(self.last)
        homed = bringup.referenced(self.bridge)
        self.lc_reason = ''
        self.get_logger().info(
            'configured: drives held, torque off; homed: ' + ', '.join(
                f'{j.name} {"yes" if h else "NO"}' for j, h in zip(cfg.joints, homed)))
        if self.realtime:                    # lockstep: the session's SYNCs only
            self.idle_timer = self.create_timer(self.dt, self._idle_tick)
        self.status_message = 'inactive (configured, torque off)'
        return TransitionCallbackReturn.SUCCESS

    def _idle_tick(self):
        """Before the session's tick: the bus cycles, with zero torque while inactive and
        the hold torque while active (:meth:`hold_torque`); the state goes out when the node
        is on its own (no session's clock)."""
        with self.lock:
            if self.bridge is None or self.started or self.ended:
                return
            try:
                r = self.bridge.tick(self.hold_torque(self.last) if self.active
                                     else np.zeros(len(self.bridge.joints)))
            except Exception as exc:         # the bus is sick: say so, keep trying
                self.counters.inc('bus_errors')
                self.get_logger().error(f'CAN error (idle): {exc}', throttle_duration_sec=1.0)
                return
            self.last = r
            if r.fresh and not self.participants:
                self.js_pub.publish(self.js_enc.msg(self.idle_k, r.q, r.qd, r.effort))
                self.idle_k += 1

    def hold_torque(self, r) -> np.ndarray:
        """Torque that holds the arm where it is, active before the session's first
        command: the gravity of the controller's nominal model at the measured position
        (N m, shape (2,), inside the torque limit). Zero torque with the drives enabled let
        the arm fall from activation to the session's start (124 mrad in 1.7 s measured on
        the virtual rig, the session's first error); a torque-controlled drive has no
        position hold of its own, so the bridge gives it, as the law's model knows it."""
        n = len(self.bridge.joints)
        if r is None or not r.fresh:
            return np.zeros(n)
        g = gravity_vector(self.hold_params, np.asarray(r.q, dtype=float))
        lim = np.asarray(self.bridge_cfg.torque_limit, dtype=float)
        return np.clip(np.where(np.isfinite(g), g, 0.0), -lim, lim)

    def on_activate(self, state):
        if self.bridge is None:
            return self._refuse('activate', 'not configured')
        with self.lock:
            lim = factory.joint_limits(self.cfg)
            limits = (self.rig.position_limits if self.rig is not None
                      else (lim.q_min, lim.q_max))
            try:
                # the drives' master-loss watchdog is armed with the session's real-time
                # tick (begin): before it the executor's idle tick sends zero torque and an
                # executor stall must not fault the drives
                bringup.enable(self.bridge, limits=limits, require_homed=self.require_homed,
                               clear_faults=self.clear_faults, watchdog=False)
            except BridgeError as exc:
                bringup.disable(self.bridge, 'activate refused')
                return self._refuse('activate', str(exc))
            self.active = True
            self.lc_reason = ''
            self.status_message = 'active (drives enabled)'
        self.get_logger().info(f'active: drives in operation enabled '
                               f'({self.bridge_cfg.torque_mode})')
        self._maybe_start()
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state):
        with self.lock:
            self.active = False
            if self.bridge is not None:
                bringup.disable(self.bridge)
            if self.started and not self.ended:
                self.sup.fault('lifecycle: deactivated')
        self.status_message = 'inactive (torque off)'
        self.get_logger().info('inactive: quick stop, zero torque, drives held')
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state):
        with self.lock:
            self._release()
        self.status_message = 'unconfigured (drives disabled, bus closed)'
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state):
        with self.lock:
            if self.started and not self.ended:
                self.sup.fail('lifecycle: shutdown')
            self._release()
        if not self.finished.done():
            self.finish(0, 'lifecycle shutdown')
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state):
        self.lc_reason = self.lc_reason or f'error in a transition from {state.label}'
        self.get_logger().error(f'ErrorProcessing: {self.lc_reason}; drives disabled, bus '
                                f'closed')
        with self.lock:
            self._release()
        return TransitionCallbackReturn.SUCCESS

    def lifecycle_end(self):
        """The session is over: deactivate (quick stop, zero torque, drives held)."""
        if self.lifecycle_state == 'active':
            self.trigger_deactivate()
        elif self.bridge is not None:
            self.bridge.stop()

    def lifecycle_diagnostics(self, v):
        v['lifecycle.state'] = self.lifecycle_state
        v['lifecycle.reason'] = self.lc_reason
        if self.rig is not None:
            v['rig'] = f'{self.rig.name} ({self.rig.path})'
        if self.bridge is not None and self.last is not None:
            v['homed'] = ' '.join(str(h) for h in bringup.referenced(self.bridge))
