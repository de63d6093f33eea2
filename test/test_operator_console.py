"""live_view's operator console: a Foxglove WebSocket client may publish on /estop only,
call the plant side's ~/rearm / ~/estop, and never set a parameter."""
from __future__ import annotations

import json
import struct
import time

import pytest

from conftest import spin_until, spinning
from ulel_session import foxglove_client as FC
from ulel_session import graph as G
from ulel_session import plot_layouts
from ulel_session.operator_console import decode_estop

DT = 0.004


def _pump(live, executor, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        live.poll()
        executor.spin_once(timeout_sec=0.01)


@pytest.fixture
def live(ros_context):
    from rclpy.parameter import Parameter

    from ulel_session.live_node import LiveView
    node = LiveView(context=ros_context, parameter_overrides=[
        Parameter('port', value=0), Parameter('wait_ready', value=False)])
    try:
        yield node
    finally:
        node.destroy_node()


def test_client_publishes_on_estop_only(ros_context, executor, live):
    from rclpy.node import Node
    from std_msgs.msg import Bool, Float64MultiArray
    from websockets.sync.client import connect
    probe = Node('console_probe', context=ros_context)
    got = {G.ESTOP: [], G.TORQUE_COMMAND: []}
    probe.create_subscription(Bool, G.ESTOP, lambda m: got[G.ESTOP].append(m.data),
                              G.LATCHED_QOS)
    probe.create_subscription(Float64MultiArray, G.TORQUE_COMMAND,
                              lambda m: got[G.TORQUE_COMMAND].append(m), 10)
    executor.add_node(probe)
    assert live.host == '127.0.0.1'                  # the default bind
    ws = connect(live.url, subprotocols=FC.SUBPROTOCOLS)
    try:
        info = FC.recv_json(ws, 'serverInfo')
        assert {'clientPublish', 'services', 'parameters'} <= set(info['capabilities'])
        FC.advertise(ws, {1: (G.ESTOP, 'std_msgs/msg/Bool'),
                         2: (G.TORQUE_COMMAND, 'std_msgs/msg/Float64MultiArray'),
                         3: (G.ESTOP, 'std_msgs/msg/String')})
        time.sleep(0.2)

        def send(cid, doc):
            ws.send(FC.client_message(cid, doc))
        send(2, {'data': [1e3, 1e3]})
        send(3, {'data': 'stop'})
        send(1, {'data': 'yes'})                     # malformed: never forwarded
        send(1, {'data': True})
        assert spin_until(executor, lambda: live.poll() or got[G.ESTOP], timeout=10.0)
        _pump(live, executor, 0.5)
        assert got[G.ESTOP] == [True]
        assert got[G.TORQUE_COMMAND] == []
        c = live.console.counts
        assert c['refused_channels'] == 2 and c['refused_messages'] == 2, c
        assert c['malformed_estops'] == 1 and c['estops_forwarded'] == 1, c
        # parameters: readable, never set
        ws.send(json.dumps({'op': 'setParameters', 'parameters': [
            {'name': 'port', 'value': 1}], 'id': 'x'}))
        doc = FC.recv_json(ws, 'parameterValues')
        assert all(p['name'] != 'port' or p.get('value') != 1 for p in doc['parameters'])
        assert live.console.counts['refused_parameter_sets'] == 1
    finally:
        ws.close()


def test_decode_estop():
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Bool
    assert decode_estop('json', b'{"data": true}') is True
    assert decode_estop('json', b'{"data": 1}') is None
    assert decode_estop('json', b'nope') is None
    assert decode_estop('cdr', serialize_message(Bool(data=True))) is True
    assert decode_estop('protobuf', b'') is None


def test_a_relayed_rearm_reaches_the_plant_side_service(ros_context, executor, live):
    from rclpy.node import Node
    from std_srvs.srv import Trigger
    from websockets.sync.client import connect
    plant = Node('hardware_bridge', context=ros_context)
    calls = []

    def rearm(req, resp):
        calls.append(1)
        resp.success, resp.message = False, 'refused: /estop still asserted'
        return resp
    plant.create_service(Trigger, '~/rearm', rearm)
    executor.add_node(plant)
    with spinning(executor):
        ws = connect(live.url, subprotocols=FC.SUBPROTOCOLS)
        try:
            FC.recv_json(ws, 'serverInfo')
            adv = FC.recv_json(ws, 'advertiseServices')
            sid = {s['name']: s['id'] for s in adv['services']}['/hardware_bridge/rearm']
            time.sleep(0.5)                              # discovery of the service
            ws.send(struct.pack('<BIII', 2, sid, 7, 4) + b'json' + b'{}')
            end = time.monotonic() + 10.0
            resp = None
            while time.monotonic() < end and resp is None:
                try:
                    m = ws.recv(timeout=0.1)
                except TimeoutError:
                    continue
                if isinstance(m, bytes) and m[0] == 3:
                    _, s, call, n = struct.unpack_from('<BIII', m)
                    resp = json.loads(m[13 + n:])
            assert resp == {'success': False, 'message': 'refused: /estop still asserted'}, resp
            assert calls == [1]
        finally:
            ws.close()


def test_the_operator_layout_is_the_generated_one():
    text = plot_layouts.OPERATOR_FILE.read_text()
    assert text == json.dumps(plot_layouts.operator_layout(), indent=2) + '\n'
    cfg = json.loads(text)['configById']
    assert cfg['Publish!estop']['topicName'] == G.ESTOP
    assert json.loads(cfg['Publish!estop']['value']) == {'data': True}
    assert cfg['CallService!rearm']['serviceName'] == '/hardware_bridge/rearm'
    assert {'Plot!ulel0', 'DiagnosticSummary!plant'} <= set(cfg)


def _lockstep_plant_side(ctx, executor, plant_name):
    """A lockstep plant side started with a peer standing in for the controller and the
    reference generator (``_start_plant`` of test_nodes for plant_sim; the managed bridge
    with virtual drives, autostarted)."""
    import numpy as np

    from conftest import profile_cli
    from test_nodes import _plant_peer, _start_plant
    if plant_name == G.PLANT:
        plant, peer, js, _, _ = _start_plant(ctx, executor)
        return plant, peer, js
    from ulel_sim.hardware_node import HardwareBridge
    _, cli = profile_cli('paper', 'none', 'classic', {'session.duration': 10.0})
    plant = HardwareBridge(context=ctx, cli_args=cli + [
        '-p', 'virtual_drives:=true', '-p', 'autostart:=true'])
    executor.add_node(plant)
    peer, js, _ = _plant_peer(ctx, executor)
    for name in (G.REFERENCE_GENERATOR, G.CONTROLLER):
        peer.pubs[G.SESSION_READY].publish(G.ready_msg(name))
    assert spin_until(executor, lambda: plant.ready and peer.matched(G.REFERENCE)
                      and peer.matched(G.TORQUE_COMMAND) and peer.matched(G.DISTURBANCE))
    assert plant.lifecycle_state == 'active' and not plant.started
    ref0 = np.array([[0.4, 0.7], [0.0, 0.0], [0.0, 0.0]])
    peer.pubs[G.REFERENCE].publish(G.encode_reference(G.REFERENCE_LAYOUT.encoder(), 0, DT,
                                                      ref0))
    assert spin_until(executor, lambda: len(js) == 1), plant.status_message
    return plant, peer, js


@pytest.mark.parametrize('plant_name', [G.PLANT, 'hardware_bridge'])
def test_estop_from_a_foxglove_client_within_one_period_in_a_lockstep_session(
        ros_context, executor, live, plant_name):
    """Lockstep plant side (a peer stands in for the controller and the reference
    generator) and live_view; a Foxglove client publishes /estop while the plant side waits
    for command S, i.e. after state S. The stop reaches the plant side's reader, and then
    command S and disturbance S are handed to the plant side *before* the executor
    dispatched the stop (taken from their readers here, the order an executor may choose:
    its dispatch order is not the arrival order). The plant side reads /estop right before
    it commits a sample's torque, so the stop is obeyed by the very next torque that goes
    out: plant_sim applies zero over sample S (the effort /joint_states(S + 1) reports);
    the bridge's next SYNC (S + 1) carries zero torque and a quick stop, so the drives,
    which apply a target from the SYNC after it (one sample of delay), report the command of
    state S - 1 over sample S and zero from sample S + 1 on: within one period of the stop
    either way. A plant side that left the stop to the executor applies command S instead
    (one period late). The client's /torque_command, sent before, never reaches the plant
    side: every sample before the stop applies the peer's command."""
    import numpy as np
    from websockets.sync.client import connect

    plant, peer, js = _lockstep_plant_side(ros_context, executor, plant_name)
    bridge = plant_name != G.PLANT
    u_enc, d_enc = G.TORQUE_LAYOUT.encoder(), G.DISTURBANCE_LAYOUTS['acceleration'].encoder()
    u, stop_at = [5.0, 2.0], 6
    # the drives' torque resolution (per mille of the rated torque at the joint)
    tol = 0.03 if bridge else 0.0

    def step(k):
        peer.pubs[G.TORQUE_COMMAND].publish(G.encode_torque(u_enc, k, DT, u))
        peer.pubs[G.DISTURBANCE].publish(G.encode_disturbance(d_enc, k, DT, [0.0, 0.0]))
        assert spin_until(executor, lambda: len(js) >= k + 2), (k, plant.status_message)
        kk, _, _, eff = G.decode_joint_state(js[k + 1], plant.period_ns)
        assert kk == k + 1
        return np.asarray(eff)

    def applies(eff, want):
        return bool(np.all(np.abs(eff - np.asarray(want)) <= tol))

    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Bool
    side = SingleThreadedExecutor(context=ros_context)
    probe = Node('estop_probe', context=ros_context)
    heard = []
    probe_sub = probe.create_subscription(Bool, G.ESTOP, lambda m: heard.append(m.data), 10)
    side.add_node(probe)
    ws = connect(live.url, subprotocols=FC.SUBPROTOCOLS)
    try:
        FC.recv_json(ws, 'serverInfo')
        FC.advertise(ws, {1: (G.ESTOP, 'std_msgs/msg/Bool'),
                          2: (G.TORQUE_COMMAND, 'std_msgs/msg/Float64MultiArray')})
        # live_view's /estop writer matched by the plant side's reader (and the peer's)
        assert spin_until(executor, lambda: live.console.estop_pub.get_subscription_count()
                          >= 1 and probe_sub.get_publisher_count() >= 1
                          and live.console.counts['refused_channels'] == 1)

        def send(cid, doc):
            ws.send(FC.client_message(cid, doc))
        for k in range(stop_at):
            if k == 2:                               # a rogue command through the console
                send(2, {'layout': {'dim': [], 'data_offset': 0}, 'data': [30.0, 30.0]})
            # the bridge's sample 0 runs on SYNC 0's zero torque (its delay)
            want = [0.0, 0.0] if bridge and k == 0 else u
            assert applies(step(k), want), k
        # the client's socket is read on live_view's own thread: the refusal is counted
        # once that message was read, not necessarily by the step the loop reached
        assert spin_until(executor, lambda: live.console.counts['refused_messages'] >= 1)
        assert plant.sup.mode.value == 'running' and not plant.estopped
        # the plant side published state S and waits for command S: the operator presses
        # the console's e-stop
        assert plant.k == stop_at
        send(1, {'data': True})
        # the stop is in the plant side's reader (a probe beside it heard it, on its own
        # executor); the test's executor has not run since
        assert spin_until(side, lambda: heard, timeout=10.0)
        time.sleep(0.05)
        assert live.console.counts['estops_forwarded'] == 1 and not plant.estopped
        peer.pubs[G.TORQUE_COMMAND].publish(G.encode_torque(u_enc, stop_at, DT, u))
        peer.pubs[G.DISTURBANCE].publish(G.encode_disturbance(d_enc, stop_at, DT, [0.0, 0.0]))
        for topic in (G.TORQUE_COMMAND, G.DISTURBANCE):   # dispatched before the stop
            sub = plant._subs[topic]
            end = time.monotonic() + 10.0
            got = sub.take()
            while got is None and time.monotonic() < end:
                time.sleep(0.005)
                got = sub.take()
            assert got is not None, topic
            sub.callback(got[0], got[1])
        assert plant.k == stop_at + 1                # sample S committed
        assert spin_until(executor, lambda: len(js) >= stop_at + 2)
        eff = np.asarray(G.decode_joint_state(js[stop_at + 1], plant.period_ns)[3])
        if bridge:                                   # sample S: the target of SYNC S
            assert applies(eff, u)
        else:
            assert np.all(eff == 0.0), eff           # sample S: zero
        assert plant.estopped
        first_zero = stop_at + 1
        for k in range(first_zero, first_zero + 4):
            assert np.all(step(k) == 0.0), k         # zero, latched until re-armed
        assert plant.counters.get('estops') == 1
        if bridge:
            assert plant.bridge.safe and plant.bridge.reason == '/estop'
    finally:
        ws.close()
        side.shutdown()
        probe.destroy_node()
        plant.close()                                # the bridge: drives off, bus closed
