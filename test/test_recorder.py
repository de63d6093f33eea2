"""session_recorder: in-process round trip (bytes equal), drain on /session/done, rosbags."""
import copy
import os
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(170 + os.getpid() % 60))

import pytest  # noqa: E402
import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from std_msgs.msg import Int64  # noqa: E402

from ulel_session.bag import BagReader, decode  # noqa: E402
from ulel_session import graph as G  # noqa: E402
from ulel_session.bag_trace import session_info  # noqa: E402
from ulel_session.recorder_node import SessionRecorder, qos_for  # noqa: E402


@pytest.fixture
def ctx():
    c = rclpy.Context()
    rclpy.init(context=c)
    ex = SingleThreadedExecutor(context=c)
    yield c, ex
    ex.shutdown()
    rclpy.try_shutdown(context=c)


def _spin_until(ex, cond, timeout=20.0):
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    return cond()


def _messages(n):
    out = []
    enc = G.TORQUE_LAYOUT.encoder()
    for k in range(n):
        js = JointState(name=['shoulder', 'elbow'], position=[0.1 * k, -k],
                        velocity=[k * 1e-3, 2.0], effort=[0.0, k / 7])
        js.header.stamp.sec, js.header.stamp.nanosec = divmod(k * 4_000_000, 10**9)
        out.append(('/joint_states', JointState, js))
        m = G.encode_torque(enc, k, 0.004, [k / 3, -k])
        out.append(('/torque_command', Float64MultiArray, copy.deepcopy(m)))
        c = Clock()
        c.clock.sec, c.clock.nanosec = js.header.stamp.sec, js.header.stamp.nanosec
        out.append(('/clock', Clock, c))
    return out


def _run_session(ctx, tmp_path, n, info=''):
    c, ex = ctx
    out = tmp_path / 'bag'
    rec = SessionRecorder(context=c, parameter_overrides=[
        Parameter('output_dir', value=str(out)), Parameter('session_info', value=info),
        Parameter('quiet_s', value=0.1)])
    pub_node = rclpy.create_node('test_pub', context=c)
    ex.add_node(rec)
    ex.add_node(pub_node)
    msgs = _messages(n)
    pubs = {t: pub_node.create_publisher(cls, t, qos_for(t)) for t, cls, _ in msgs[:3]}
    done = pub_node.create_publisher(Int64, '/session/done', qos_for('/session/done'))
    # An independent raw subscriber sees the very bytes the DDS writer sent (CDR padding
    # bytes are not deterministic, so re-serializing is no reference).
    seen = {t: [] for t in pubs}
    for t, cls, _ in msgs[:3]:
        pub_node.create_subscription(cls, t, lambda d, t=t: seen[t].append(d), qos_for(t),
                                     raw=True)
    assert _spin_until(ex, lambda: all(p.get_subscription_count() == 2 for p in pubs.values())
                       and done.get_subscription_count())
    for i, (t, _, m) in enumerate(msgs):
        pubs[t].publish(m)
        if i % 50 == 0:
            ex.spin_once(timeout_sec=0)
    done.publish(G.done_msg(n))
    assert _spin_until(ex, lambda: rec.finished), rec.counts
    assert _spin_until(ex, lambda: all(len(v) == n for v in seen.values()))
    rec.destroy_node()
    pub_node.destroy_node()
    return out, msgs, seen


def test_round_trip_bytes_equal_and_drain(ctx, tmp_path):
    n = 300
    out, msgs, seen = _run_session(ctx, tmp_path, n, info='{"controller": "classic"}')
    r = BagReader(out)
    tops = r.topics()
    assert tops['/joint_states'] == ('sensor_msgs/msg/JointState', n)
    assert tops['/torque_command'] == ('std_msgs/msg/Float64MultiArray', n)
    assert tops['/clock'] == ('rosgraph_msgs/msg/Clock', n)
    assert tops['/session/done'][1] == 1
    for topic in ('/joint_states', '/torque_command', '/clock'):
        got = [m.data for m in r.messages([topic])]
        assert got == seen[topic]
        want = [m for t, _, m in msgs if t == topic]
        assert [decode(r.type_of(topic), d) for d in got] == want
    for m in r.messages(['/joint_states']):
        assert m.log_time_ns >= m.publish_time_ns > 0
    assert session_info(r) == {'controller': 'classic'}
    assert (out / 'metadata.yaml').exists()


def test_rosbags_reads_recording(ctx, tmp_path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    n = 50
    out, msgs, _ = _run_session(ctx, tmp_path, n)
    ts = get_typestore(Stores.ROS2_JAZZY)
    counts = {}
    with Reader(out) as rd:
        for conn, _, raw in rd.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            m = ts.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == '/joint_states':
                k = counts[conn.topic] - 1
                assert list(m.position) == [0.1 * k, -k]
        types = {c.topic: c.msgtype for c in rd.connections}
    assert counts['/joint_states'] == counts['/clock'] == n
    assert types['/joint_states'] == 'sensor_msgs/msg/JointState'


def test_topic_selection(ctx, tmp_path):
    c, _ = ctx
    rec = SessionRecorder(context=c, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path / 'b')),
        Parameter('topics', value=['/joint_states']),
        Parameter('topics_regex', value='^/pso')])
    assert set(rec.counts) == {'/joint_states', '/pso/status', '/session/done'}
    rec.destroy_node()
