"""A writer never dies of a slow reader (lockstep keep-all topics).

A reliable reader that stops taking (SIGSTOP) fills its writers' histories; rclpy's publish
then raises "Failed to publish: cannot publish data" after the writer's max blocking time,
which used to be a FATAL in a subscription callback and the end of the plant's container.
The session test shrinks the writers' history (a Fast DDS profile of its own, derived from
the project's) so that a 2 s stall of the recorder fills it: without the pacing of
:mod:`ulel_session.paced` it fails with exit 1 and a FATAL in the logs.
"""
from __future__ import annotations

import os
import re
import signal
import time

import pytest

from ulel_session import launch as L
from ulel_session import rosenv
from ulel_session.paced import PacedPublisher, PublishBook, PublishError
from ulel_session.wire import Counters


# ------------------------------------------------------------------------ the book (no DDS)

class _Pub:
    """A publisher whose first ``fails`` writes raise what rclpy raises on a full history."""

    topic_name = '/x'

    def __init__(self, fails):
        self.fails = fails
        self.sent = []

    def raw_publish(self, msg):
        if self.fails > 0:
            self.fails -= 1
            raise PublishError('Failed to publish: cannot publish data, at rmw_publish.cpp')
        self.sent.append(msg)


def _book(timeout=5.0, realtime=False, ended=lambda: False, on_blocked=lambda: None):
    stalled = []
    c = Counters()
    book = PublishBook(c, timeout, realtime, lambda *a: stalled.append(a), lambda t: None,
                       ended=ended, on_blocked=on_blocked)
    return book, c, stalled


def test_lockstep_publish_waits_until_the_reader_makes_room():
    said = []
    book, c, stalled = _book(on_blocked=lambda: said.append(1))
    pub = _Pub(fails=3)
    assert book.blocked(pub, b'm', PublishError('first'))
    assert said == [1]                                         # diagnostics at once
    assert pub.sent == [b'm'] and not stalled                  # the same message, once
    assert c.get('publish_blocked') == 1 and c.get('publish_failed') == 0
    assert book.values()['publish_wait_s'] >= 0.0


def test_lockstep_publish_gives_up_after_the_timeout_and_ends_the_session():
    book, c, stalled = _book(timeout=0.05)
    pub = _Pub(fails=10 ** 9)
    assert not book.blocked(pub, b'm', PublishError('first'))
    assert pub.sent == [] and len(stalled) == 1 and stalled[0][0] == '/x'
    assert 'cannot publish data' in stalled[0][2]
    assert c.get('publish_failed') == 1
    # after that the node is ending: later publishes are dropped at once, never retried
    pub.fails = 1
    assert not book.blocked(pub, b'n', PublishError('again'))
    assert pub.sent == [] and len(stalled) == 1 and c.get('publish_failed') == 2
    assert 'publish_stalled' in book.values()


def test_real_time_publish_is_dropped_and_counted_never_waited_for():
    book, c, stalled = _book(realtime=True)
    pub = _Pub(fails=1)
    assert not book.blocked(pub, b'm', PublishError('full'))
    assert pub.fails == 1 and pub.sent == [] and not stalled   # no retry at all
    assert c.get('publish_failed') == 1 and c.get('publish_blocked') == 0


def test_paced_publisher_hands_a_failed_write_to_its_book(ros_context, monkeypatch):
    import rclpy
    from rclpy.publisher import Publisher
    from std_msgs.msg import Int64

    node = rclpy.create_node('paced_probe', context=ros_context)
    try:
        pub = node.create_publisher(Int64, '/paced_probe', 1, publisher_class=PacedPublisher)
        calls = []

        class Book:
            def blocked(self, p, msg, exc):
                calls.append((p, msg, str(exc)))
                return True
        pub.book = Book()
        pub.publish(Int64(data=1))                   # a good write never reaches the book
        assert calls == []
        real = Publisher.publish

        def full(self, msg):                          # what rmw says on a full history
            raise PublishError('Failed to publish: cannot publish data')
        monkeypatch.setattr(Publisher, 'publish', full)
        pub.publish(Int64(data=2))
        assert len(calls) == 1 and calls[0][0] is pub and calls[0][1].data == 2
        pub.book = None
        with pytest.raises(PublishError):             # without a book: rclpy's behaviour
            pub.publish(Int64(data=3))
        monkeypatch.setattr(Publisher, 'publish', real)
    finally:
        node.destroy_node()


# ------------------------------------------------------------------------ a session

def small_history_profile(path, samples=200):
    """The project's Fast DDS profile with the writers' history cut to ``samples`` (a 2 s
    stall of a reader then fills it)."""
    text = open(rosenv.FASTDDS_PROFILE).read()
    limits = (f'<topic><resourceLimitsQos><max_samples>{samples}</max_samples>'
              f'<max_instances>1</max_instances><max_samples_per_instance>{samples}'
              f'</max_samples_per_instance><allocated_samples>{samples // 4}'
              f'</allocated_samples></resourceLimitsQos></topic>')
    new, n = re.subn(r'(<data_writer[^>]*is_default_profile="true"[^>]*>)',
                     lambda m: m.group(1) + limits, text, count=1)
    assert n == 1, 'no default data_writer profile in ' + rosenv.FASTDDS_PROFILE
    path.write_text(new)
    return path


def test_lockstep_recorder_frozen_2s_paces_the_session_nothing_lost(tmp_path, monkeypatch):
    monkeypatch.setenv('FASTRTPS_DEFAULT_PROFILES_FILE',
                       str(small_history_profile(tmp_path / 'fastdds.xml')))
    state = {}

    def poll(sess):
        step = int(float(sess.listener.values.get('plant_sim', {}).get('step', 0) or 0))
        pid = sess.children.pids()[L.RECORDER]
        if 'stopped' not in state and step >= 100:
            os.kill(pid, signal.SIGSTOP)
            state['stopped'] = time.monotonic()
        elif 'stopped' in state and 'cont' not in state \
                and time.monotonic() - state['stopped'] > 2.0:
            os.kill(pid, signal.SIGCONT)
            state['cont'] = True

    s = L.session(tmp_path / 's', ['--controller', 'adaptive', '--duration', '20'],
                  domain_id=int(os.environ['ROS_DOMAIN_ID']), poll=poll)
    try:
        res = s.run()
    finally:
        if 'stopped' in state and 'cont' not in state:
            os.kill(s.children.pids()[L.RECORDER], signal.SIGCONT)
    logs = {p.name: p.read_text(errors='replace') for p in (tmp_path / 's' / 'logs').iterdir()}
    assert 'cont' in state, 'the session ended before the recorder was resumed'
    assert not [n for n, t in logs.items() if 'FATAL' in t or 'Traceback' in t], \
        {n: t[-800:] for n, t in logs.items() if 'FATAL' in t or 'Traceback' in t}
    assert res.exit_code == L.EXIT_OK, res.reason
    q = res.summary['quality']
    assert q['complete'] is True and q['missing_samples'] == 0 and q['steps'] == 5000, q
    # the stall did hold a writer (else this test would not test the pacing)
    blocked = sum(int(v.get('publish_blocked', 0) or 0) for v in res.diagnostics.values())
    assert blocked > 0, {n: v.get('publish_blocked') for n, v in res.diagnostics.items()}
    assert s.nice.recorder_fell_behind    # the launcher gave the recorder that held it nice 0


# ------------------------------------------------------------------------ start barrier

def test_start_barrier_counts_readers_by_node_a_foreign_reader_never_stands_in(
        ros_context, executor):
    """The reference generator's /reference needs the controller's and the plant side's
    readers (and the recorder's): two foreign readers (ros2 topic echo, a plotter) on
    every topic do not make it ready; the named nodes do (the plant's also writes
    /joint_states, the generator's input)."""
    import rclpy
    from conftest import spin_until
    from std_msgs.msg import Float64MultiArray
    from test_safety import make_node

    from ulel_session import graph as G
    ref = make_node(G.REFERENCE_GENERATOR, ros_context, executor,
                    sets={'expect_recorder': True})
    nodes = []

    def reader(name, topics):
        n = rclpy.create_node(name, context=ros_context)
        executor.add_node(n)
        nodes.append(n)
        for t in topics:
            n.create_subscription(Float64MultiArray, t, lambda m: None, G.qos_for(t))
        return n
    try:
        both = (G.REFERENCE, G.DISTURBANCE)
        reader('echo', both)
        reader('plotter', both)
        spin_until(executor, lambda: ref.ref_pub.get_subscription_count() >= 2)
        for _ in range(20):
            executor.spin_once(timeout_sec=0.02)
        why = '; '.join(ref.unmatched())
        assert 'graph reader nodes' in why and 'no session_recorder reader' in why, why
        assert not ref.ready
        reader(G.CONTROLLER, (G.REFERENCE,))
        from sensor_msgs.msg import JointState
        plant = reader(G.PLANT, both)
        plant.create_publisher(JointState, G.JOINT_STATES, G.qos_for(G.JOINT_STATES))
        for _ in range(20):
            executor.spin_once(timeout_sec=0.02)
        why = '; '.join(ref.unmatched())
        assert 'graph reader nodes' not in why and 'session_recorder' in why, why
        reader(G.RECORDER, both)
        assert spin_until(executor, lambda: not ref.unmatched()), ref.unmatched()
        assert spin_until(executor, lambda: ref.ready)
        assert ref.ref_pub.get_subscription_count() == 5       # every reader matched
    finally:
        for n in nodes:
            executor.remove_node(n)
            n.destroy_node()


# ------------------------------------------------------------------------ real-time history

def test_realtime_answer_writers_keep_a_short_history_the_streams_a_long_one():
    """A reliable writer resends up to its whole history to a reader that fell behind: the
    per-step answers, which the graph reads best effort (newest only), keep 64 ms; the
    streams that run ahead of the loop keep more than the reference's lead. The graph's own
    readers and the recorder's stay compatible with both."""
    from rclpy.qos import HistoryPolicy, ReliabilityPolicy

    from ulel_session import wire as W
    lead = 0.4 / 0.004                          # the reference generator's lead (samples)
    for topic in (W.JOINT_STATES, W.TORQUE_COMMAND, W.CONTROLLER_STATE, W.PSO_STATUS):
        q = W.qos_for(topic, realtime=True)
        assert q.history == HistoryPolicy.KEEP_LAST and q.depth == W.REALTIME_ANSWER_DEPTH
        assert q.reliability == ReliabilityPolicy.RELIABLE      # the recorder repairs from it
        assert W.sub_qos(topic, realtime=True).reliability == ReliabilityPolicy.BEST_EFFORT
    assert W.REALTIME_ANSWER_DEPTH <= 16
    for topic in (W.REFERENCE, W.DISTURBANCE, W.GAINS):
        q = W.qos_for(topic, realtime=True)
        assert q.depth == W.REALTIME_DEPTH and q.depth > 2 * lead
        assert W.sub_qos(topic, realtime=True).depth >= q.depth
    for topic in W.DATA_TOPICS:                 # lockstep: every sample, as before
        assert W.qos_for(topic).history == HistoryPolicy.KEEP_ALL
