"""The e-stop thread (ulel_session.estop_waiter): a stop that reaches the plant side's
readers latches on that thread at once, with no executor and no tick taking them, from
every sender QoS; beside the graph's EventsExecutor it is taken once; it stops on demand."""
from __future__ import annotations

import threading
import time

import pytest
from conftest import spin_until, spinning

from ulel_session import authority as A
from ulel_session.estop_waiter import EstopWaiter

from test_authority import SENDERS, _node, _qos


#: a topic of these tests' own: an /estop writer or reader that another test left on the
#: session's domain (every test of a session shares it) would count here too
TOPIC = '/estop_waiter_test'


def _wait(pred, timeout=10.0):
    end = time.monotonic() + timeout
    while not pred() and time.monotonic() < end:
        time.sleep(0.002)
    return pred()


@pytest.mark.parametrize('sender', list(SENDERS))
def test_a_stop_latches_on_the_waiter_thread_with_no_executor_and_no_tick(ros_context, sender):
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Bool
    n, s = _node(ros_context, 'waiter_node'), _node(ros_context, 'waiter_sender')
    lock = threading.RLock()
    threads = []

    def on_stop(src, detail):
        threads.append(threading.current_thread().name)
    er = A.EstopReaders(n, on_stop=on_stop, lock=lock, latched_gid=True, service=False,
                        topic=TOPIC)
    w = EstopWaiter(er, ros_context).start()
    assert w.alive
    pub = s.create_publisher(Bool, TOPIC, _qos(*SENDERS[sender]))
    side = SingleThreadedExecutor(context=ros_context)     # the sender's discovery only
    side.add_node(s)
    try:
        assert spin_until(side, lambda: pub.get_subscription_count() >= 1)
        time.sleep(0.05)
        assert not er.latched and w.wakeups == 0            # nothing to wake for yet
        pub.publish(Bool(data=True))
        assert _wait(lambda: er.latched)
        assert threads == ['ulel.estop'] and er.last_stop[1] == 'waiter'
        assert w.taken == 1 and w.error is None
        assert er.book.asserted
    finally:
        w.stop()
        side.shutdown()
    assert not w.alive
    for x in (n, s):
        x.destroy_node()


def test_beside_the_events_executor_a_stop_counts_once(ros_context):
    from std_msgs.msg import Bool
    from ulel_session.rosenv import make_executor
    n, s = _node(ros_context, 'waiter_node2'), _node(ros_context, 'waiter_sender2')
    ex = make_executor(ros_context, 'events')
    ex.add_node(n)
    ex.add_node(s)
    lock = threading.RLock()
    stops = []
    er = A.EstopReaders(n, on_stop=lambda src, d: stops.append(src), lock=lock, topic=TOPIC,
                        latched_gid=True, service=False)
    pub = s.create_publisher(Bool, TOPIC, _qos('reliable', 'volatile'))
    w = EstopWaiter(er, ros_context).start()
    try:
        with spinning(ex, 0.05):           # (the entities are made before it)
            assert _wait(lambda: pub.get_subscription_count() >= 2)
            for k in range(5):              # stop, release, stop, ...: each heard once
                pub.publish(Bool(data=(k % 2 == 0)))
                assert _wait(lambda: er.book.asserted == (k % 2 == 0) and er.heard >= k + 1)
            assert _wait(lambda: er.heard + er.duplicates >= 10)   # both readers' copies
            assert er.heard == 5 and len(stops) == 1                # latched once
            assert w.error is None and w.alive
    finally:
        w.stop()
        ex.shutdown()
    assert not w.alive
    for x in (n, s):
        x.destroy_node()


def test_no_reader_no_thread(ros_context):
    n = _node(ros_context, 'waiter_node3')
    er = A.EstopReaders(n, service=False, start=False)      # readers not created yet
    w = EstopWaiter(er, ros_context).start()
    assert not w.alive
    w.stop()
    n.destroy_node()
