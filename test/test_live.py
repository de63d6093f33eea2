"""live_view: a real Foxglove WebSocket client watches /joint_states of a running lockstep
session (plant, reference generator and controller in this process) and decodes its CDR."""
from __future__ import annotations

import json
import struct
import threading
import time

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosedOK
from conftest import profile_cli, spin_until

from ulel_session import graph as G

DURATION = 1.0
# foxglove-sdk 0.30 speaks the Foxglove WebSocket protocol under its current name
# (foxglove.sdk.v1: same ops, serverInfo/advertise/subscribe/messageData); a client that
# offers the old name too is what Foxglove itself sends.
SUBPROTOCOLS = ['foxglove.websocket.v1', 'foxglove.sdk.v1']


class Client(threading.Thread):
    """A protocol client: reads the advertised channels, subscribes, collects messageData."""

    def __init__(self, url, topics):
        super().__init__(daemon=True)
        from websockets.sync.client import connect
        self.ws = connect(url, subprotocols=SUBPROTOCOLS)
        self.topics = topics
        self.channels = {}
        self.subscribed = threading.Event()
        self.stop = threading.Event()
        self.data = {t: [] for t in topics}    # topic -> [(timestamp, payload)]
        self.error = None

    def run(self):
        try:
            sub_ids = {}
            while not self.stop.is_set():
                try:
                    m = self.ws.recv(timeout=0.1)
                except TimeoutError:
                    continue
                if isinstance(m, str):
                    doc = json.loads(m)
                    if doc['op'] == 'advertise':
                        for c in doc['channels']:
                            self.channels[c['topic']] = c
                        if not sub_ids and all(t in self.channels for t in self.topics):
                            subs = [{'id': i + 1, 'channelId': self.channels[t]['id']}
                                    for i, t in enumerate(self.topics)]
                            sub_ids = {s['id']: t for s, t in zip(subs, self.topics)}
                            self.ws.send(json.dumps({'op': 'subscribe',
                                                     'subscriptions': subs}))
                            self.subscribed.set()
                    continue
                op, sid, ts = struct.unpack_from('<BIQ', m)
                assert op == 1, op                 # messageData
                self.data[sub_ids[sid]].append((ts, bytes(m[13:])))
        except ConnectionClosedOK:
            pass                                   # the server ended after the session
        except Exception as exc:                   # reported by the test
            self.error = exc
        finally:
            self.ws.close()


def test_live_view_serves_a_running_lockstep_session(ros_context, executor):
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from ulel_control.controller_node import StSmcController
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator
    from ulel_session.bag import message_definition
    from ulel_session.live_node import LiveView

    live = LiveView(context=ros_context, parameter_overrides=[
        Parameter('port', value=0), Parameter('linger_s', value=3.0),
        Parameter('rate_hz', value=0.0)])              # every sample
    assert live.url.startswith('ws://127.0.0.1:') and live.port > 0
    client = Client(live.url, [G.JOINT_STATES, G.CONTROLLER_STATE])
    client.start()
    try:
        assert client.subscribed.wait(20), client.error
        assert client.ws.subprotocol in SUBPROTOCOLS
        js_ch = client.channels[G.JOINT_STATES]
        assert (js_ch['encoding'], js_ch['schemaName'], js_ch['schemaEncoding']) == (
            'cdr', 'sensor_msgs/msg/JointState', 'ros2msg')
        assert js_ch['schema'] == message_definition('sensor_msgs/msg/JointState')[1]
        # the server has the subscription before the session starts
        end = time.monotonic() + 10
        while not live.channels[G.JOINT_STATES].has_sinks() and time.monotonic() < end:
            time.sleep(0.01)
        assert live.channels[G.JOINT_STATES].has_sinks()
        # no data reader before the writers said ready: the start barrier counts readers
        live.poll()
        assert not live.subscribed and G.JOINT_STATES not in {t for t, *_ in live._taps}

        _, cli = profile_cli('paper', 'none', 'classic', {'session.duration': DURATION,
                                                          'exit_on_done': True})
        nodes = [cls(context=ros_context, cli_args=cli)
                 for cls in (PlantSim, ReferenceGenerator, StSmcController)]
        for n in nodes:
            executor.add_node(n)

        def running():
            live.poll()                    # what live_view's main loop does every poll_s
            return all(n.finished.done() for n in nodes)
        assert spin_until(executor, running, timeout=300.0)
        assert {G.PLANT, G.CONTROLLER} <= live.ready_seen
        assert {G.JOINT_STATES, G.CONTROLLER_STATE} <= {t for t, *_ in live._taps}
        n_steps = int(round(DURATION / 0.004))

        def last_seen():
            live.poll()
            return any(G.step_of_stamp(deserialize_message(p, JointState).header.stamp,
                                       G.dt_ns(0.004)) == n_steps - 1
                       for _, p in client.data[G.JOINT_STATES][-3:])
        assert spin_until(executor, last_seen, timeout=20.0)
        # live_view ends by itself linger_s after /session/done, like the recorder
        assert spin_until(executor, lambda: live.poll() or live.finished, timeout=20.0)
    finally:
        client.stop.set()
        client.join(10)
        live.destroy_node()
    assert client.error is None, client.error
    js = [deserialize_message(p, JointState) for _, p in client.data[G.JOINT_STATES]]
    assert len(js) > n_steps // 2                 # best effort: typically every sample
    period = G.dt_ns(0.004)
    steps = [G.step_of_stamp(m.header.stamp, period) for m in js]
    assert steps == sorted(set(steps)) and steps[-1] == n_steps - 1
    assert all(list(m.name) == list(G.JOINTS) for m in js)
    q = np.array([m.position for m in js])
    assert q.shape == (len(js), 2) and np.all(np.isfinite(q)) and np.ptp(q[:, 0]) > 0
    cs = [deserialize_message(p, Float64MultiArray) for _, p in client.data[G.CONTROLLER_STATE]]
    assert cs, 'no /controller_state'
    for m in cs[:5]:
        k, a = G.CONTROLLER_STATE_LAYOUT.decode(m, 0.004)
        assert a.shape == (len(G.CONTROLLER_STATE_LAYOUT.quantities), 2)
    assert live.forwarded >= len(js) + len(cs)


def test_live_view_refuses_a_port_in_use(ros_context):
    from rclpy.parameter import Parameter

    from ulel_session.bag import BagError
    from ulel_session.live_node import LiveView
    first = LiveView(context=ros_context, parameter_overrides=[Parameter('port', value=0)])
    try:
        with pytest.raises(BagError, match=f'cannot listen on 127.0.0.1:{first.port}'):
            LiveView(context=ros_context, parameter_overrides=[
                Parameter('port', value=first.port)])
    finally:
        first.destroy_node()


def test_live_view_forwards_the_newest_sample_at_rate_hz(ros_context):
    """Default decimation: one poll forwards the newest /joint_states, not the backlog (a
    burst of 100 reaches the client as at most one sample per poll, the last one among
    them)."""
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from ulel_session.live_node import LiveView
    live = LiveView(context=ros_context, parameter_overrides=[
        Parameter('port', value=0), Parameter('wait_ready', value=False)])
    client = Client(live.url, [G.JOINT_STATES])
    client.start()
    pub_node = rclpy.create_node('live_probe_pub', context=ros_context)
    try:
        assert client.subscribed.wait(20), client.error
        pub = pub_node.create_publisher(JointState, G.JOINT_STATES, G.qos_for(G.JOINT_STATES))
        end = time.monotonic() + 10
        while (pub.get_subscription_count() < 1
               or not live.channels[G.JOINT_STATES].has_sinks()) and time.monotonic() < end:
            time.sleep(0.01)
        for k in range(100):
            m = JointState(name=list(G.JOINTS), position=[float(k), 0.0])
            m.header.stamp = G.stamp_of(k, 4_000_000)
            pub.publish(m)
        def newest():
            data = client.data[G.JOINT_STATES]
            return deserialize_message(data[-1][1], JointState).position[0] if data else None

        # poll until the client has the burst's last sample (deadline 10 s); each poll may
        # take one /joint_states at the most, however much of the burst has arrived by then
        taken = []
        end = time.monotonic() + 10
        while newest() != 99.0 and time.monotonic() < end:
            n0 = live.counts[G.JOINT_STATES]
            live.poll()
            taken.append(live.counts[G.JOINT_STATES] - n0)
            time.sleep(0.02)
    finally:
        client.stop.set()
        client.join(10)
        pub_node.destroy_node()
        live.destroy_node()
    got = [deserialize_message(p, JointState).position[0] for _, p in client.data[G.JOINT_STATES]]
    assert live.rate_hz == 50.0
    assert got and got[-1] == 99.0, got
    assert max(taken) == 1 and len(got) <= sum(taken) < 100, (taken, got)
