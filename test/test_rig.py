"""Bring-up of a rig: the rig file's schema, CiA 402 homing on the virtual drives, the
managed bridge's steps, and ``hardware_bridge`` driven through the lifecycle_msgs
services and topic that ``ros2 lifecycle`` uses."""
import copy
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from ulel_sim.hardware import bringup
from ulel_sim.hardware.bridge import Bridge, BridgeConfig, BridgeError
from ulel_sim.hardware.rig import RigPair
from ulel_sim.hardware.rigfile import RigFileError, load_rig, parse_rig, write_offsets
from ulel_sim.hardware.virtual_drive import VirtualDrives, unique_channel
from ulel_sim.integrate import Plant
from ulel_sim.model import ModelParams

RIG = Path(__file__).resolve().parents[1] / 'config' / 'rig_virtual.yaml'
DT = 0.004


def rig_data():
    return yaml.safe_load(RIG.read_text())


# ------------------------------------------------------------------ the rig file

def test_the_virtual_rig_file_loads():
    rig = load_rig(RIG)
    assert [j.name for j in rig.joints] == ['shoulder', 'elbow']
    assert [j.node_id for j in rig.joints] == [1, 2]
    for j in rig.joints:
        assert j.units.position_offset == j.expected_offset()
        lo, hi = j.position_limits
        assert j.homing.reference_angle < lo < hi     # the reference lies beyond q_min


def _set(d, path, value):
    *head, last = path.split('.')
    for k in head:
        d = d[k]
    if value is DELETE:
        del d[last]
    else:
        d[last] = value


DELETE = object()
J = 'rig.joints.shoulder'


@pytest.mark.parametrize('path,value,fragment', [
    (f'{J}.node_id', DELETE, f'{J}.node_id: missing'),
    (f'{J}.node_id', 0, f'{J}.node_id: must be in [1, 127]'),
    ('rig.joints.elbow.node_id', 1, 'rig.joints.elbow.node_id: 1 is also the shoulder'),
    (f'{J}.gear_ratio', 'fast', f'{J}.gear_ratio: must be a finite number'),
    (f'{J}.gear_ratio', -160.0, f'{J}.gear_ratio: must be a positive finite number'),
    (f'{J}.direction', 2, f'{J}.direction: must be 1 or -1'),
    (f'{J}.encoder_counts_per_rev', 4096.5, f'{J}.encoder_counts_per_rev: must be a positive '
                                           f'integer'),
    (f'{J}.torque_limit', 90.0, f'{J}.torque_limit: 90.0 N m exceeds what the drive gives'),
    (f'{J}.position_limits', [2.1, -0.35], f'{J}.position_limits: high -0.35 must exceed'),
    (f'{J}.position_limits', [0.1], f'{J}.position_limits: must be [low, high] (rad)'),
    (f'{J}.identity.vendor_id', DELETE, f'{J}.identity.vendor_id: missing'),
    (f'{J}.homing.method', 6, f'{J}.homing.method: must be one of'),
    (f'{J}.homing.speed_zero', 0.5, f'{J}.homing.speed_zero: 0.5 rad/s must not exceed'),
    (f'{J}.homing.speed_search', 9.0, f'{J}.homing.speed_search: must be in [0.0001, 2.0] '
                                      f'rad/s'),
    (f'{J}.homing.current_threshold', 20.0, f'{J}.homing.current_threshold: must be in (0, '
                                            f'current_limit'),
    (f'{J}.homing.reference_angle', 0.5, f'{J}.homing.reference_angle: 0.5 rad must lie '
                                         f'beyond the position limit'),
    (f'{J}.homing.timeout', DELETE, f'{J}.homing.timeout: missing'),
    (f'{J}.position_offset', 1000, f'{J}.position_offset: 1000 counts disagrees with the '
                                   f'homing'),
    (f'{J}.colour', 'red', f'{J}.colour: unknown field'),
    ('rig.bus.bitrate', 5, 'rig.bus.bitrate: must be in [10000, 1000000] bit/s'),
    ('rig.virtual.elbow.homed', 'yes', 'rig.virtual.elbow.homed: must be true or false'),
])
def test_the_schema_refuses_each_malformed_field_in_one_line(path, value, fragment):
    d = rig_data()
    _set(d, path, value)
    with pytest.raises(RigFileError) as e:
        parse_rig(d, RIG)
    msg = str(e.value)
    assert '\n' not in msg and msg.startswith(f'{RIG}: ') and fragment in msg, msg


def test_a_missing_file_and_bad_yaml_are_one_line(tmp_path):
    with pytest.raises(RigFileError, match='cannot read the rig file'):
        load_rig(tmp_path / 'nope.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('rig: [1, 2\n')
    with pytest.raises(RigFileError, match='not YAML at line'):
        load_rig(bad)


def test_write_offsets_keeps_the_old_file_and_comments(tmp_path):
    d = rig_data()
    d['rig']['joints']['shoulder']['homing']['reference_angle'] = -0.42
    f = tmp_path / 'rig_x.yaml'
    text = RIG.read_text().replace('reference_angle: -0.40', 'reference_angle: -0.42')
    f.write_text(text)
    with pytest.raises(RigFileError, match='position_offset'):
        load_rig(f)
    rig = load_rig(f, check_offset=False)
    want = rig.joint('shoulder').expected_offset()
    bak = write_offsets(f, {'shoulder': want})
    assert bak.read_text() == text
    assert load_rig(f).joint('shoulder').units.position_offset == want
    assert '# counts at q = 0 after homing' in f.read_text()


# ------------------------------------------------------------------ homing, bring-up

def make_plant(q0):
    return Plant(ModelParams(), dt=DT, substeps=8, q0=q0, torque_limit=(40.0, 20.0))


class VirtualRig(RigPair):
    """The rig file's virtual drives and a bridge on one loopback channel."""

    def __init__(self, rig, q0=(1.0, 1.0), homed=True, faults=None, drive_rig=None):
        self.rig = rig
        self.plant = make_plant(q0)
        ch = unique_channel('ulel-test-rig')
        drive_rig = drive_rig or rig
        vj = [replace(j.virtual, homed=homed) for j in drive_rig.joints]
        self.vd = VirtualDrives(self.plant, ch, drive_rig.joint_configs,
                                heartbeat_clock='sync', interface='loopback', rig=vj,
                                faults=faults)
        self.br = Bridge(BridgeConfig(joints=rig.joint_configs, interface='loopback',
                                      channel=ch, torque_limit=rig.torque_limit,
                                      drive_consumer_timeout_ms=0, response_timeout=1.0,
                                      heartbeat_timeout=5.0, sdo_timeout=0.1))

    def identity(self):
        return [(j.vendor_id, j.product_code) for j in self.rig.joints]


@pytest.mark.parametrize('q0', [(2.05, 2.0), (0.9, 0.05), (-0.3, 1.2), (0.2, 2.09)])
def test_homing_finds_the_reference_to_one_count_from_any_start(q0):
    rig = load_rig(RIG)
    with VirtualRig(rig, q0, homed=False) as r:
        bringup.configure(r.br, r.identity())
        assert bringup.referenced(r.br) == [False, False]
        out = bringup.home(r.br, ['shoulder', 'elbow'], {j.name: j.homing for j in rig.joints},
                           pace=False)
        assert bringup.referenced(r.br) == [True, True]
        for i, j in enumerate(rig.joints):
            u, d = j.units, r.vd.drive(j.name)
            # the counter at the reference (the rig's truth) is the home offset, to a count
            at_ref = d.enc_sign * d.pos_units.rad_to_counts(j.virtual.reference_angle) + d.shift
            assert abs(at_ref - j.homing.home_offset) <= 1, (j.name, at_ref)
            # and the bridge's joint angle is the simulated arm's, to a count
            err = (u.counts_to_rad(out[j.name]) - r.plant.q[i]) / u.rad_per_count
            assert abs(err) <= 1.0, (j.name, err)


def test_activate_is_refused_on_a_joint_that_is_not_homed_and_torque_stays_off():
    rig = load_rig(RIG)
    with VirtualRig(rig, (1.0, 1.0), homed=False) as r:
        bringup.configure(r.br, r.identity())
        with pytest.raises(BridgeError, match='shoulder, elbow not homed'):
            bringup.enable(r.br, rig.position_limits)
        for _ in range(10):
            res = r.br.tick([5.0, 5.0])
            assert res.safe and np.all(res.commanded == 0.0)
        assert all(np.all(rec.applied == 0.0) for rec in r.vd.records)
        assert all(s.value == 'ready to switch on' for s in res.states)


def test_activate_is_refused_outside_the_limits_then_torque_flows_when_inside():
    rig = load_rig(RIG)
    with VirtualRig(rig, (2.3, 1.0)) as r:
        bringup.configure(r.br, r.identity())
        with pytest.raises(BridgeError, match='joint shoulder at 2.3.* outside its limits'):
            bringup.enable(r.br, rig.position_limits)
    with VirtualRig(rig, (1.0, 1.0)) as r:
        bringup.configure(r.br, r.identity())
        bringup.enable(r.br, rig.position_limits)
        res = [r.br.tick([5.0, 2.0]) for _ in range(3)]
        assert not res[-1].safe
        assert np.any(r.vd.records[-1].applied != 0.0)
        bringup.disable(r.br)
        k = r.vd.sync_count
        for _ in range(10):
            r.br.tick([5.0, 2.0])
        assert all(np.all(rec.applied == 0.0) for rec in r.vd.records if rec.k >= k)


def test_configure_refuses_a_drive_of_another_identity():
    rig = load_rig(RIG)
    other = rig.joint('elbow')
    wrong = replace(rig, joints=(rig.joints[0], replace(other, product_code=0x999)))
    with VirtualRig(wrong) as r:
        with pytest.raises(BridgeError, match=r'elbow \(node 2\): identity vendor 0xFB '
                                              r'product 0x402, the rig file expects'):
            bringup.configure(r.br, r.identity())


# ------------------------------------------------------------------ the lifecycle node

class LifecycleCli:
    """What ``ros2 lifecycle get/set/list/nodes`` does: a plain rclpy node, default QoS, the
    lifecycle_msgs services and the transition_event topic of ``/hardware_bridge``; it
    also listens to /joint_states and /diagnostics."""

    def __init__(self, ctx, executor, name='/hardware_bridge'):
        from diagnostic_msgs.msg import DiagnosticArray
        from lifecycle_msgs.msg import TransitionEvent
        from rclpy.node import Node
        from sensor_msgs.msg import JointState

        from ulel_session import graph as G
        self.executor, self.name = executor, name
        self.node = Node('lifecycle_cli', context=ctx)
        self.events, self.states, self.diags = [], [], []
        self.node.create_subscription(TransitionEvent, f'{name}/transition_event',
                                      self.events.append, 10)
        self.node.create_subscription(JointState, G.JOINT_STATES, self.states.append,
                                      G.qos_for(G.JOINT_STATES, True))
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 10)
        self._clients = {}
        executor.add_node(self.node)

    def call(self, srv_type, srv, req):
        from conftest import spin_until
        if srv not in self._clients:
            self._clients[srv] = self.node.create_client(srv_type, f'{self.name}/{srv}')
        cli = self._clients[srv]
        assert cli.wait_for_service(timeout_sec=5.0)
        fut = cli.call_async(req)
        assert spin_until(self.executor, fut.done, timeout=20.0)
        return fut.result()

    def get(self):
        from lifecycle_msgs.srv import GetState
        return self.call(GetState, 'get_state', GetState.Request()).current_state.label

    def set(self, tid):
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState
        return self.call(ChangeState, 'change_state',
                         ChangeState.Request(transition=Transition(id=tid))).success

    def transitions(self):
        from lifecycle_msgs.srv import GetAvailableTransitions
        r = self.call(GetAvailableTransitions, 'get_available_transitions',
                      GetAvailableTransitions.Request())
        return sorted(t.transition.label for t in r.available_transitions)

    def available_states(self):
        from lifecycle_msgs.srv import GetAvailableStates
        r = self.call(GetAvailableStates, 'get_available_states', GetAvailableStates.Request())
        return {s.label for s in r.available_states}

    def diag_value(self, key, node='hardware_bridge'):
        """``key`` of the newest /diagnostics status of ``node`` (None: none heard)."""
        for arr in reversed(self.diags):
            for st in arr.status:
                if st.name.endswith(node):
                    return {kv.key: kv.value for kv in st.values}.get(key)
        return None


BRIDGE_ALONE = {'session.realtime': True, 'virtual_drives': True, 'rig_file': str(RIG),
                'participants': [''], 'plant.q0': [0.6, 0.9], 'session.duration': 1e4,
                'bridge.response_timeout': 0.05, 'bridge.heartbeat_timeout': 5.0,
                'bridge.drive_consumer_timeout_ms': 0, 'bridge.overrun_periods': 1000.0,
                'watchdog_periods': 10000}


def _bridge(ctx, **over):
    from rclpy.parameter import Parameter

    from ulel_sim.hardware_node import HardwareBridge
    return HardwareBridge(context=ctx, parameter_overrides=[
        Parameter(k, value=v) for k, v in {**BRIDGE_ALONE, **over}.items()])


def _unhomed_rig(tmp_path, joint='elbow'):
    d = rig_data()
    d['rig']['virtual'][joint]['homed'] = False
    f = tmp_path / 'rig_unhomed.yaml'
    f.write_text(yaml.safe_dump(copy.deepcopy(d)))
    return str(f)


def test_lifecycle_services_drive_the_bridge_and_torque_flows_only_when_active(
        ros_context, executor):
    from lifecycle_msgs.msg import Transition

    from conftest import spin_until
    hw = _bridge(ros_context)
    executor.add_node(hw)
    lc = LifecycleCli(ros_context, executor)
    joints = ('shoulder', 'elbow')
    try:
        assert lc.get() == 'unconfigured' and hw.bridge is None
        assert {'unconfigured', 'inactive', 'active', 'finalized', 'configuring',
                'activating', 'deactivating', 'cleaningup', 'shuttingdown',
                'errorprocessing'} <= lc.available_states()
        assert lc.transitions() == ['configure', 'shutdown']
        spin_until(executor, lambda: False, timeout=0.3)
        assert lc.states == []                                  # nothing before configure
        # refused: not available from unconfigured, and the reason says so
        assert not lc.set(Transition.TRANSITION_ACTIVATE)
        assert 'refused' in hw.lc_reason and 'unconfigured' in hw.lc_reason, hw.lc_reason
        assert spin_until(executor, lambda: 'refused' in (lc.diag_value('lifecycle.reason')
                                                          or ''), timeout=10.0)
        assert lc.get() == 'unconfigured'
        assert lc.set(Transition.TRANSITION_CONFIGURE)
        assert lc.get() == 'inactive' and hw.lc_reason == ''
        assert lc.transitions() == ['activate', 'cleanup', 'shutdown']
        assert spin_until(executor, lambda: len(lc.states) > 20, timeout=20.0)   # state flows
        assert hw.drives.sync_count > 20
        assert all(np.all(r.applied == 0.0) for r in hw.drives.records)      # torque off
        assert [hw.drives.state(j).value for j in joints] == ['ready to switch on'] * 2
        assert not hw.started
        assert lc.set(Transition.TRANSITION_ACTIVATE)
        assert lc.get() == 'active'
        assert hw.bridge is not None and not hw.bridge.safe
        n = len(lc.states)
        assert spin_until(executor, lambda: len(lc.states) > n + 10, timeout=20.0)
        # on its own (no controller, no session) the drives are enabled with zero torque
        assert [hw.drives.state(j).value for j in joints] == ['operation enabled'] * 2
        assert spin_until(executor, lambda: lc.diag_value('lifecycle.state') == 'active',
                          timeout=10.0)
        assert lc.set(Transition.TRANSITION_DEACTIVATE)
        assert lc.get() == 'inactive'
        k = hw.drives.sync_count
        assert spin_until(executor, lambda: hw.drives.sync_count > k + 10, timeout=20.0)
        assert all(np.all(r.applied == 0.0) for r in hw.drives.records if r.k > k)
        assert all(hw.drives.state(j).value != 'operation enabled' for j in joints)
        assert hw.drives.network is not None                    # drives stay powered
        assert lc.set(Transition.TRANSITION_CLEANUP)
        assert lc.get() == 'unconfigured' and hw.bridge is None and hw.drives is None
        assert lc.set(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert lc.get() == 'finalized' and hw.finished.done() and hw.exit_code == 0
        assert spin_until(executor, lambda: len(lc.events) >= 10, timeout=10.0)
        labels = [e.goal_state.label for e in lc.events]
        for s in ('configuring', 'inactive', 'activating', 'active', 'deactivating',
                  'cleaningup', 'unconfigured', 'shuttingdown', 'finalized'):
            assert s in labels, labels
    finally:
        hw.close()


def test_torque_reaches_the_drives_only_when_active(ros_context, executor):
    """Torque asked of the bridge in each state: the drives apply it only while active."""
    from lifecycle_msgs.msg import Transition

    from conftest import spin_until
    hw = _bridge(ros_context)
    executor.add_node(hw)
    lc = LifecycleCli(ros_context, executor)
    try:
        assert lc.set(Transition.TRANSITION_CONFIGURE)
        k0 = hw.drives.sync_count
        assert spin_until(executor, lambda: hw.drives.sync_count > k0 + 10, timeout=20.0)
        # the bridge cycles with zero torque while inactive, whatever it is sent: the
        # last-line command is zeros and the drives are held
        hw.bridge.tick([5.0, 2.0])
        assert all(np.all(r.applied == 0.0) for r in hw.drives.records)
        assert lc.set(Transition.TRANSITION_ACTIVATE)
        with hw.lock:
            k1 = hw.drives.sync_count
            hw.bridge.tick([5.0, 2.0])
            hw.bridge.tick([5.0, 2.0])
        assert any(np.any(r.applied != 0.0) for r in hw.drives.records if r.k >= k1)
        assert lc.set(Transition.TRANSITION_DEACTIVATE)
        with hw.lock:
            k2 = hw.drives.sync_count
            for _ in range(3):
                hw.bridge.tick([5.0, 2.0])
        assert all(np.all(r.applied == 0.0) for r in hw.drives.records if r.k >= k2)
    finally:
        hw.close()


def test_lifecycle_activate_refused_when_not_homed_names_why(ros_context, executor, tmp_path):
    from lifecycle_msgs.msg import Transition

    from conftest import spin_until
    hw = _bridge(ros_context, rig_file=_unhomed_rig(tmp_path))
    executor.add_node(hw)
    lc = LifecycleCli(ros_context, executor)
    try:
        assert lc.set(Transition.TRANSITION_CONFIGURE)
        assert not lc.set(Transition.TRANSITION_ACTIVATE)
        assert lc.get() == 'inactive'
        assert 'activate refused: joint(s) elbow not homed' in hw.lc_reason, hw.lc_reason
        assert hw.diagnostic_values()['lifecycle.reason'] == hw.lc_reason
        assert spin_until(executor, lambda: lc.diag_value('lifecycle.reason') == hw.lc_reason,
                          timeout=10.0)
        assert spin_until(executor, lambda: lc.diag_value('homed') == 'True False',
                          timeout=10.0)
        # the bus keeps cycling, torque never on: no drive reaches operation enabled
        k = hw.drives.sync_count
        assert spin_until(executor, lambda: hw.drives.sync_count > k + 10, timeout=20.0)
        assert hw.bridge.safe and not hw.started
        assert all(np.all(r.applied == 0.0) for r in hw.drives.records)
        assert all(hw.drives.state(j).value != 'operation enabled'
                   for j in ('shoulder', 'elbow'))
    finally:
        hw.close()


def test_autostart_of_a_bridge_not_homed_exits_4_naming_the_joint(ros_context, tmp_path):
    hw = _bridge(ros_context, rig_file=_unhomed_rig(tmp_path, 'shoulder'), autostart=True)
    try:
        assert hw.finished.done() and hw.exit_code == 4
        assert 'shoulder not homed' in hw.status_message, hw.status_message
        assert hw.lifecycle_state == 'inactive' and not hw.active
        assert all(np.all(r.applied == 0.0) for r in hw.drives.records)
    finally:
        hw.close()


def test_configure_error_goes_through_errorprocessing_back_to_unconfigured(
        ros_context, executor, monkeypatch):
    from lifecycle_msgs.msg import Transition

    hw = _bridge(ros_context)
    executor.add_node(hw)
    lc = LifecycleCli(ros_context, executor)

    def broken(*a, **k):
        raise OSError('bus down')
    try:
        monkeypatch.setattr(bringup, 'configure', broken)
        assert not lc.set(Transition.TRANSITION_CONFIGURE)
        assert lc.get() == 'unconfigured' and hw.bridge is None and hw.drives is None
        assert hw.lc_reason == 'configure: OSError: bus down', hw.lc_reason
        monkeypatch.undo()
        assert lc.set(Transition.TRANSITION_CONFIGURE)         # the cause gone: it configures
        assert lc.get() == 'inactive'
    finally:
        hw.close()


def test_lifecycle_configure_refused_on_a_bad_rig_file_is_a_parameter_error(ros_context,
                                                                            tmp_path):
    from rclpy.parameter import Parameter

    from ulel_session.rosenv import parameter_error
    from ulel_sim.hardware_node import HardwareBridge
    d = rig_data()
    d['rig']['joints']['elbow']['gear_ratio'] = 0
    f = tmp_path / 'rig_bad.yaml'
    f.write_text(yaml.safe_dump(d))
    with pytest.raises(Exception) as e:
        HardwareBridge(context=ros_context, parameter_overrides=[
            Parameter('session.realtime', value=True), Parameter('virtual_drives', value=True),
            Parameter('rig_file', value=str(f))])
    line, is_param = parameter_error(e.value)
    assert is_param and 'rig_file: ' in line and 'rig.joints.elbow.gear_ratio' in line, line
