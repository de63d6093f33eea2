"""session_recorder: in-process round trip (bytes equal), drain on /session/done, rosbags."""
import copy
import json
import os
import time

import pytest
import rclpy
from conftest import spin_until
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import Int64

from ulel_session import bag as B
from ulel_session.bag import BagReader, decode
from ulel_session import graph as G
from ulel_session import rt
from ulel_session.bag_trace import session_info
from ulel_session.recorder_node import SessionRecorder, qos_for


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


def _run_session(c, ex, tmp_path, n, info='', poll=False, snapshot=None):
    """Publish ``n`` samples to a recorder in this process; ``poll``: the recorder is not in
    the executor and records through :meth:`SessionRecorder.run` (what main() does);
    ``snapshot``: copy the bag files there before /session/done (what kill -9 leaves)."""
    out = tmp_path / 'bag'
    rec = SessionRecorder(context=c, parameter_overrides=[
        Parameter('output_dir', value=str(out)), Parameter('session_info', value=info),
        Parameter('quiet_s', value=0.1), Parameter('poll_s', value=0.01)])
    pub_node = rclpy.create_node('test_pub', context=c)
    if not poll:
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
    assert spin_until(ex, lambda: all(p.get_subscription_count() == 2 for p in pubs.values())
                       and done.get_subscription_count())
    for i, (t, _, m) in enumerate(msgs):
        pubs[t].publish(m)
        if i % 50 == 0:
            ex.spin_once(timeout_sec=0)
            if poll:
                rec.drain()
    if snapshot is not None:
        assert spin_until(ex, lambda: rec.drain() >= 0 and rec.counts['/clock'] == n)
        rec.bag.flush()
        snapshot.mkdir()
        for f in out.glob('*.mcap'):
            snapshot.joinpath(f.name).write_bytes(f.read_bytes())
    done.publish(G.done_msg(n))
    if poll:
        end = time.monotonic() + 20
        rec.run(lambda: time.monotonic() < end)
    assert spin_until(ex, lambda: rec.finished), rec.counts
    assert spin_until(ex, lambda: all(len(v) == n for v in seen.values()))
    rec.destroy_node()
    pub_node.destroy_node()
    return out, msgs, seen


def test_round_trip_bytes_equal_and_drain(ros_context, executor, tmp_path):
    n = 300
    out, msgs, seen = _run_session(ros_context, executor, tmp_path, n, info='{"controller": "classic"}')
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
    info = session_info(r)
    assert info['controller'] == 'classic' and info['start_time_ns'] > 0
    assert r.complete and r.time_base == 'receive'      # no realtime key: wall clock
    assert (out / 'metadata.yaml').exists()


def test_rosbags_reads_recording(ros_context, executor, tmp_path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    n = 50
    out, msgs, _ = _run_session(ros_context, executor, tmp_path, n)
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


def test_topic_selection(ros_context, executor, tmp_path):
    c = ros_context
    rec = SessionRecorder(context=c, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path / 'b')),
        Parameter('topics', value=['/joint_states']),
        Parameter('topics_regex', value='^/pso')])
    assert set(rec.counts) == {'/joint_states', '/pso/status', '/session/done'}
    rec.destroy_node()


LOCKSTEP_INFO = ('{"controller": "adaptive", "scenario": "paper", "subject": "none", "seed": 3, '
                 '"dt": 0.004, "realtime": false, "config_digest": "sha256:ab", '
                 '"software_version": "ulel test", "subject_id": "S07", "operator": "op", '
                 '"notes": "trial 2"}')


@pytest.mark.parametrize('poll', [False, True], ids=['executor', 'poll'])
def test_lockstep_bag_is_in_sim_time(ros_context, executor, tmp_path, poll):
    """Log time = each sample's sim time (k dt), publish time = the DDS source time (wall);
    the other topics follow /clock; info shows the simulated duration; rosbags agrees."""
    n = 200
    out, msgs, seen = _run_session(ros_context, executor, tmp_path, n, info=LOCKSTEP_INFO, poll=poll)
    r = BagReader(out)
    assert r.time_base == 'sim' and r.complete
    for topic in ('/joint_states', '/torque_command', '/clock'):
        ms = list(r.messages([topic]))
        assert [m.data for m in ms] == seen[topic]
        assert [m.log_time_ns for m in ms] == [k * 4_000_000 for k in range(n)]
        assert all(m.publish_time_ns > 1.7e18 for m in ms)      # wall clock, 2023 or later
    done = list(r.messages(['/session/done']))
    assert done[0].log_time_ns == (n - 1) * 4_000_000             # latest sim time seen
    info = r.info()
    assert info['start_ns'] == 0 and info['duration_ns'] == (n - 1) * 4_000_000
    text = B.format_info(info)
    assert 'Duration:          0.796s' in text and '(sim time)' in text
    assert 'Complete:          yes' in text and 'subject_id=S07' in text
    from rosbags.rosbag2 import Reader
    with Reader(out) as rd:
        stamps = [t for c, t, _ in rd.messages() if c.topic == '/joint_states']
    assert stamps == [k * 4_000_000 for k in range(n)]


def test_killed_recording_keeps_provenance_and_reads_incomplete(ros_context, executor, tmp_path):
    """The files as a kill -9 leaves them: provenance readable, complete false, also after
    recover; the cleanly closed bag of the same session is complete."""
    snap = tmp_path / 'killed'
    out, _, _ = _run_session(ros_context, executor, tmp_path, 120, info=LOCKSTEP_INFO, snapshot=snap)
    with pytest.raises(B.BagTruncatedError):
        BagReader(snap)
    r = BagReader(snap, allow_truncated=True)
    assert not r.complete and r.truncated
    info = session_info(r)
    assert (info['controller'], info['seed'], info['subject_id'], info['notes']) == (
        'adaptive', 3, 'S07', 'trial 2')
    assert info['config_digest'] == 'sha256:ab' and info['start_time_ns'] > 0
    res = B.recover(snap)
    assert res['messages'] >= 120
    r2 = BagReader(snap)
    assert not r2.complete and not r2.truncated
    assert session_info(r2)['operator'] == 'op'
    assert 'Complete:          NO' in B.format_info(r2.info())
    assert BagReader(out).complete


def test_session_recorder_killed_with_sigkill_keeps_provenance(ros_context, executor, tmp_path):
    """The console script, killed -9 mid-session: the provenance written at start is on
    disk, the recording reads incomplete, before and after `ulel-bag recover`."""
    import signal
    import subprocess
    import sys
    from pathlib import Path
    c, ex = ros_context, executor
    out = tmp_path / 'bag'
    exe = Path(sys.executable).parent / 'session_recorder'
    proc = subprocess.Popen([str(exe), '--ros-args', '-p', f'output_dir:={out}',
                             '-p', f"session_info:='{LOCKSTEP_INFO}'"],
                            env=dict(os.environ), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    node = rclpy.create_node('kill_probe', context=c)
    try:
        pub = node.create_publisher(JointState, '/joint_states', qos_for('/joint_states'))
        assert spin_until(ex, lambda: pub.get_subscription_count() >= 1, timeout=60)
        for k in range(50):
            m = JointState(name=['shoulder', 'elbow'], position=[0.0, 0.0])
            m.header.stamp.nanosec = k * 4_000_000
            pub.publish(m)
        time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        node.destroy_node()
    assert not (out / 'metadata.yaml').exists()
    r = BagReader(out, allow_truncated=True)
    assert not r.complete and r.time_base == 'sim'
    info = session_info(r)
    assert (info['controller'], info['seed'], info['subject_id']) == ('adaptive', 3, 'S07')
    B.recover(out)
    r2 = BagReader(out)
    assert not r2.complete and session_info(r2)['notes'] == 'trial 2'
    assert r2.info()['complete'] is False


@pytest.mark.parametrize('realtime, closes', [(True, True), (False, False)])
def test_end_after_a_lost_sample_waits_only_in_lockstep(ros_context, executor, tmp_path, realtime, closes):
    """/session/done says 100 steps, 97 /joint_states came, every topic quiet: a real-time
    recording (best-effort streams: the 3 are lost for good) closes now; a lockstep one
    (reliable: they are on the way) keeps waiting, until drain_timeout_s."""
    c = ros_context
    info = json.dumps({'controller': 'classic', 'dt': 0.004, 'realtime': realtime})
    rec = SessionRecorder(context=c, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path / 'b')), Parameter('session_info', value=info),
        Parameter('quiet_s', value=0.2), Parameter('drain_timeout_s', value=30.0)])
    try:
        now = time.monotonic()
        rec.counts['/joint_states'] = 97
        rec.done_count, rec.done_at, rec.last_rx = 100, now - 1.0, now - 1.0
        rec._check_done()
        assert rec.finished is closes
        if not closes:                                 # still taking its backlog: waits
            rec.done_at, rec.last_rx = now - 31.0, now - 1.0
            rec._check_done()
            assert not rec.finished
        rec.done_at = rec.last_rx = now - 31.0         # nothing for drain_timeout_s: closes
        rec._check_done()
        assert rec.finished
    finally:
        rec.destroy_node()


@pytest.mark.parametrize('realtime,receive,prio', [(True, 61, 7), (True, 61, 20),
                                                   (False, 61, 7), (False, 0, 7)])
def test_the_recorder_runs_at_its_rt_priority_and_receives_above_a_lockstep_session(
        ros_context, tmp_path, monkeypatch, realtime, receive, prio):
    """Real time: the polling thread and every middleware thread at SCHED_FIFO
    ``rt.priority`` (so busy processes beside the session cannot starve the bag); lockstep:
    the polling thread at ``rt.priority``, the middleware's receive threads at
    ``rt.lockstep_receive_priority`` (above the session's nodes, which keep the cores busy
    at SCHED_FIFO: below them the socket overflowed); its event threads at ``rt.priority``
    or :data:`rt.BACKGROUND_PRIORITY`, the lower; with that option 0 (the default) normal
    scheduling in lockstep."""
    import os
    calls = []
    monkeypatch.setattr(os, 'sched_setscheduler',
                        lambda tid, pol, param: calls.append((tid, pol, param.sched_priority)))
    c = ros_context
    info = LOCKSTEP_INFO.replace('"realtime": false', f'"realtime": {str(realtime).lower()}')
    rec = SessionRecorder(context=c, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path / 'b')), Parameter('session_info', value=info),
        Parameter('rt.priority', value=prio),
        Parameter('rt.lockstep_receive_priority', value=receive)])
    rec.finished = True                  # run() applies the priority, then returns at once
    rec.run()
    if not realtime and not receive:
        assert calls == []
        rec.finished = False
        rec.destroy_node()
        return
    assert calls[0] == (0, os.SCHED_FIFO, prio)         # the polling thread
    assert len(calls) > 1 and all(pol == os.SCHED_FIFO for _, pol, _ in calls)
    names = {}
    for tid, _, _ in calls[1:]:
        with open(f'/proc/self/task/{tid}/comm') as f:
            names[tid] = f.read().strip()
    receiving = [p for tid, _, p in calls[1:]
                 if not names[tid].startswith(rt.BACKGROUND_THREADS)]
    background = [p for tid, _, p in calls[1:] if names[tid].startswith(rt.BACKGROUND_THREADS)]
    assert receiving and background
    assert set(receiving) == ({prio} if realtime else {receive})
    assert set(background) == {min(rt.BACKGROUND_PRIORITY, prio)}
    rec.finished = False
    rec.destroy_node()
