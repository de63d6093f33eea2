"""ulel_session.authority: e-stop book, writer lock (pure) and their rclpy wiring, probed with
real rclpy publishers of every QoS and a real service client."""
from __future__ import annotations

import sys

import time

import pytest
from conftest import spin_until

from ulel_session import authority as A

# ------------------------------------------------------------------ pure part


def test_module_imports_no_rclpy():
    import subprocess
    code = ('import sys; import ulel_session.authority, ulel_session.rt; '
            'print("rclpy" in sys.modules)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == 'False'


def test_two_sources_release_only_their_own_stop():
    b = A.EstopBook()
    assert b.update('A', True) is True          # newly latched
    assert b.update('B', False) is False
    ok, why = b.may_release()
    assert not ok and 'A' in why
    assert b.rearm() == (False, why) and b.latched
    b.update('B', True)
    b.update('A', False)
    assert not b.may_release()[0] and 'B' in b.may_release()[1]
    b.update('B', False)
    assert b.may_release() == (True, '')
    ok, msg = b.rearm()
    assert ok and msg == 're-armed' and not b.latched and b.rearms == 1
    assert b.stops == 2 and b.state()['A']['stops'] == 1


def test_pulse_sources_and_writers_gone_are_cleared_by_rearm():
    b = A.EstopBook()
    assert b.stop(A.SERVICE_SOURCE, 'call')
    assert b.asserted and b.may_release()[0]   # a pulse does not block a re-arm...
    assert b.rearm()[0]
    assert not b.asserted and not b.latched    # ...and the re-arm clears it
    b.update('gidX', True)
    assert not b.may_release()[0]
    b.gone('gidX')                             # its writer left: nobody can release it
    assert b.may_release()[0] and b.rearm()[0] and not b.asserted
    b.update(A.qos_source('/estop'), False, pulse=True)   # a pulse cannot be "released"
    assert b.stop(A.qos_source('/estop'))
    b.update(A.qos_source('/estop'), False)
    assert b.asserted


def test_writer_lock_first_expected_and_graph():
    lk = A.WriterLock('/gains')
    assert lk.check('aa') is None and lk.locked == 'aa'
    assert lk.check('aa') is None
    assert lk.check('bb') == 'unknown_writer'
    assert lk.check('bb') == 'unknown_writer'
    assert lk.refused == 2 and lk.intruders == {'bb': 2}
    assert 'locked onto aa' in lk.describe('bb')
    ex = A.WriterLock('/gains', expected='cc')
    assert ex.check('aa') == 'unknown_writer' and ex.check('cc') is None
    nolock = A.WriterLock('/gains', lock_on_first=False)
    assert nolock.check('aa') == 'no_lock'
    g = A.WriterLock('/torque_command')
    why = g.lock_from_graph({'aa': '/st_smc_controller', 'bb': '/rogue'})
    assert 'cannot lock' in why and g.locked is None
    assert g.lock_from_graph({'aa': '/st_smc_controller', 'bb': '/rogue'},
                             '/st_smc_controller') is None and g.locked == 'aa'
    assert 'cannot lock' in A.WriterLock('/x').lock_from_graph({})
    among = A.WriterLock('/x')
    among.allowed = {'aa', 'bb'}              # two candidates: the first heard of them
    assert among.check('cc') == 'unknown_writer' and among.locked is None
    assert among.check('bb') is None and among.locked == 'bb'
    assert among.check('aa') == 'unknown_writer'
    anon = A.WriterLock('/x')
    assert anon.check(None, n_writers=1) is None
    assert anon.check(None, n_writers=2) == 'second_writer'


# ------------------------------------------------------------------ rclpy wiring


def _qos(rel, dur, depth=1):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability={'reliable': ReliabilityPolicy.RELIABLE,
                                   'best_effort': ReliabilityPolicy.BEST_EFFORT}[rel],
                      durability={'tl': DurabilityPolicy.TRANSIENT_LOCAL,
                                  'volatile': DurabilityPolicy.VOLATILE}[dur])


#: how senders send a stop: a latched button node, ``ros2 topic pub --once`` (reliable,
#: volatile, depth 1), a best-effort script
SENDERS = {'transient_local': ('reliable', 'tl'), 'topic_pub_default': ('reliable', 'volatile'),
           'best_effort': ('best_effort', 'volatile')}


def _node(ctx, name):
    import rclpy
    return rclpy.create_node(name, context=ctx)


def _nodes(ctx, executor, *names):
    """Nodes of these names, added to ``executor``."""
    out = [_node(ctx, n) for n in names]
    for x in out:
        executor.add_node(x)
    return out


@pytest.mark.parametrize('kind', ['single', 'events'])
def test_gid_of_each_message_is_its_writers_endpoint_gid(ros_context, kind):
    """With both executors the node processes may use (rosenv.make_executor)."""
    from std_msgs.msg import Bool
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor(context=ros_context)
    else:
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor(context=ros_context)
    n = _node(ros_context, 'gid_reader')
    w1, w2 = _node(ros_context, 'gid_w1'), _node(ros_context, 'gid_w2')
    for x in (n, w1, w2):
        executor.add_node(x)
    got = []
    A.create_gid_subscription(n, Bool, '/gid_probe', lambda m, i: got.append((m.data, i)),
                              _qos('reliable', 'volatile', 10))
    p1 = w1.create_publisher(Bool, '/gid_probe', 10)
    p2 = w2.create_publisher(Bool, '/gid_probe', 10)
    assert spin_until(executor, lambda: p1.get_subscription_count() and
                      p2.get_subscription_count())
    p1.publish(Bool(data=True))
    p2.publish(Bool(data=False))
    assert spin_until(executor, lambda: len(got) == 2)
    graph = A.writer_gids(n, '/gid_probe')
    by_node = {v: k for k, v in graph.items()}
    gids = {d: A.message_gid(i) for d, i in got}
    assert gids[True] == by_node['/gid_w1'] and gids[False] == by_node['/gid_w2']
    assert gids[True] != gids[False]
    assert all(i['publication_sequence_number'] == 1 for _, i in got)
    executor.shutdown()


@pytest.mark.parametrize('sender', list(SENDERS))
def test_estop_heard_from_every_sender_qos_once(ros_context, executor, sender):
    from std_msgs.msg import Bool
    n, s = _nodes(ros_context, executor, 'estop_node', 'estop_sender')
    stops = []
    er = A.EstopReaders(n, on_stop=lambda src, d: stops.append(src))
    pub = s.create_publisher(Bool, '/estop', _qos(*SENDERS[sender]))
    matched = {'transient_local': 3, 'topic_pub_default': 2, 'best_effort': 1}[sender]
    assert spin_until(executor, lambda: pub.get_subscription_count() >= matched)
    pub.publish(Bool(data=True))
    gid = A.writer_gids(n, '/estop')
    # every matched reader hears a live sample (the transient-local one too: it cannot
    # tell a live sample from a latched one); it counts once
    want = matched
    assert spin_until(executor, lambda: er.heard + er.duplicates >= want)
    spin_until(executor, lambda: False, timeout=0.1)
    assert er.latched and stops == list(gid)          # one stop, from that writer
    assert er.heard == 1 and er.duplicates == want - 1  # heard by `want` readers, once
    assert not er.rearm()[0]                          # the writer is there and asserts
    pub.publish(Bool(data=False))
    assert spin_until(executor, lambda: not er.book.asserted)
    assert er.rearm()[0] and not er.latched


@pytest.mark.parametrize('sender', list(SENDERS))
def test_take_pending_applies_a_stop_no_executor_dispatched(ros_context, sender):
    """The plant side's take before each torque: a stop that reached the readers is applied
    by :meth:`EstopReaders.take_pending` on the calling thread, under the node's lock,
    although no executor ever ran the reading node, from every sender QoS through the one
    reader it takes (best effort, volatile); every reader taken: counted once; a second
    take finds nothing."""
    import threading

    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Bool
    n, s = _node(ros_context, 'estop_taker'), _node(ros_context, 'estop_sender2')
    lock = threading.RLock()
    stops, held = [], []

    def on_stop(src, detail):
        held.append(lock._is_owned())
        stops.append(src)
    er = A.EstopReaders(n, on_stop=on_stop, lock=lock, latched_gid=True, service=False)
    assert all(r.take_lock is lock for r in er.readers.values())
    pub = s.create_publisher(Bool, '/estop', _qos(*SENDERS[sender]))
    matched = {'transient_local': 3, 'topic_pub_default': 2, 'best_effort': 1}[sender]
    side = SingleThreadedExecutor(context=ros_context)   # the sender's discovery only
    side.add_node(s)
    try:
        assert spin_until(side, lambda: pub.get_subscription_count() >= matched)
        assert er.take_pending() == 0 and not er.latched
        pub.publish(Bool(data=True))
        end = time.monotonic() + 10.0
        taken = 0
        while not er.latched and time.monotonic() < end:
            taken += er.take_pending()
            time.sleep(0.002)
        assert er.latched and stops == list(A.writer_gids(n, '/estop'))
        assert taken == 1 and er.last_stop[1] == 'poll'
        time.sleep(0.1)
        taken += er.take_pending(list(er.readers))    # the other readers' copies
        assert held == [True]                         # applied under the node's lock
        assert taken == matched and er.taken_by_poll == matched
        assert er.heard == 1 and er.duplicates == matched - 1
        assert er.take_pending(list(er.readers)) == 0
    finally:
        side.shutdown()


def test_two_sources_a_latched_b_releases(ros_context, executor):
    """A asserts (transient local, stays); B publishes false: re-arm refused while A asserts."""
    from std_msgs.msg import Bool
    n = _node(ros_context, 'estop_node2')
    a, b = _node(ros_context, 'source_a'), _node(ros_context, 'source_b')
    for x in (n, a, b):
        executor.add_node(x)
    er = A.EstopReaders(n)
    pa = a.create_publisher(Bool, '/estop', _qos('reliable', 'tl'))
    pb = b.create_publisher(Bool, '/estop', _qos('reliable', 'volatile'))
    assert spin_until(executor, lambda: pa.get_subscription_count() >= 3
                      and pb.get_subscription_count() >= 2)
    pa.publish(Bool(data=True))
    assert spin_until(executor, lambda: er.latched)
    pb.publish(Bool(data=False))
    assert spin_until(executor, lambda: er.heard >= 2)
    ok, why = er.rearm()
    assert not ok and A.writer_gids(n, '/estop') and 'still asserted' in why
    gid_a = next(g for g, name in A.writer_gids(n, '/estop').items() if name == '/source_a')
    assert gid_a in why
    pa.publish(Bool(data=False))
    assert spin_until(executor, lambda: not er.book.asserted)
    assert er.rearm()[0]


def test_once_sender_that_left_can_be_rearmed(ros_context, executor):
    """``ros2 topic pub --once /estop true``: the writer exits; its stop stays latched until
    a re-arm, which then succeeds (it can never say false)."""
    from std_msgs.msg import Bool
    n = _node(ros_context, 'estop_node3')
    s = _node(ros_context, 'once_sender')
    executor.add_node(n)
    er = A.EstopReaders(n)
    pub = s.create_publisher(Bool, '/estop', _qos('reliable', 'volatile'))
    assert spin_until(executor, lambda: pub.get_subscription_count() >= 2)
    pub.publish(Bool(data=True))
    assert spin_until(executor, lambda: er.latched)
    assert not er.rearm()[0]
    s.destroy_node()
    assert spin_until(executor, lambda: not A.writer_gids(n, '/estop'))
    assert er.latched and er.rearm()[0] and not er.latched


def test_estop_service_and_rearm_clears_it(ros_context, executor):
    from std_srvs.srv import Trigger
    n, c = _nodes(ros_context, executor, 'svc_node', 'operator')
    stops = []
    er = A.EstopReaders(n, on_stop=lambda src, d: stops.append(src))
    cli = c.create_client(Trigger, '/svc_node/estop')
    assert cli.wait_for_service(timeout_sec=10.0)
    fut = cli.call_async(Trigger.Request())
    assert spin_until(executor, fut.done)
    assert fut.result().success and er.latched and stops == [A.SERVICE_SOURCE]
    assert er.rearm()[0] and not er.book.asserted


def test_writer_no_estop_reader_hears_is_an_error_and_a_stop(ros_context, executor):
    """With only the transient-local reader (a node built the old way), a volatile sender
    matches nothing: the incompatible-QoS event latches a stop and reports the error."""
    from std_msgs.msg import Bool
    n, s = _nodes(ros_context, executor, 'deaf_node', 'volatile_sender')
    errors, stops = [], []
    prof = {'reliable_transient_local': A.estop_qos_profiles()['reliable_transient_local']}
    er = A.EstopReaders(n, on_stop=lambda src, d: stops.append(src),
                        on_qos_error=lambda t, text: errors.append(text), start=False)
    er.profiles = prof                  # the old way: one reader only
    er.start()
    s.create_publisher(Bool, '/estop', _qos('reliable', 'volatile'))
    assert spin_until(executor, lambda: errors)
    assert stops == [A.qos_source('/estop')] and er.latched and er.qos_errors >= 1
    assert 'volatile_sender' in errors[0]


def test_expected_mismatch_on_estop_is_not_an_error(ros_context, executor):
    """A volatile sender does not match the transient-local reader: expected, no error."""
    from std_msgs.msg import Bool
    n, s = _nodes(ros_context, executor, 'estop_node4', 'v_sender')
    errors = []
    er = A.EstopReaders(n, on_qos_error=lambda t, text: errors.append(text))
    pub = s.create_publisher(Bool, '/estop', _qos('best_effort', 'volatile'))
    assert spin_until(executor, lambda: pub.get_subscription_count() >= 1)
    spin_until(executor, lambda: False, timeout=0.3)
    assert errors == [] and not er.latched


def test_qos_event_callbacks_report_incompatible_writer(ros_context, executor):
    from std_msgs.msg import Float64MultiArray
    n, s = _nodes(ros_context, executor, 'qos_reader', 'be_writer')
    seen = []
    n.create_subscription(Float64MultiArray, '/gains', lambda m: None,
                          _qos('reliable', 'volatile', 10),
                          event_callbacks=A.qos_event_callbacks(
                              '/gains', lambda t, text: seen.append((t, text))))
    s.create_publisher(Float64MultiArray, '/gains', _qos('best_effort', 'volatile'))
    assert spin_until(executor, lambda: seen)
    assert seen[0][0] == '/gains' and 'RELIABILITY' in seen[0][1]


def _first(m):
    """data[0] of a Float64MultiArray a LockedReader gives (CDR bytes by default)."""
    from ulel_session.wire import parse_cdr_float64_multi_array
    return float(parse_cdr_float64_multi_array(m).data[0])


def test_locked_reader_refuses_a_second_writer(ros_context, executor):
    from std_msgs.msg import Float64MultiArray
    n = _node(ros_context, 'locked_reader')
    own, rogue = _node(ros_context, 'owner'), _node(ros_context, 'rogue')
    for x in (n, own, rogue):
        executor.add_node(x)
    accepted, refused = [], []
    lr = A.LockedReader(n, Float64MultiArray, '/gains', lambda m: accepted.append(_first(m)),
                        _qos('reliable', 'volatile', 10),
                        lambda reason, text: refused.append(reason), expected_node='owner')
    po = own.create_publisher(Float64MultiArray, '/gains', 10)
    assert spin_until(executor, lambda: lr.lock_now() is None)
    pr = rogue.create_publisher(Float64MultiArray, '/gains', 10)
    assert spin_until(executor, lambda: pr.get_subscription_count() and
                      po.get_subscription_count())
    for v in (1.0, 2.0):
        po.publish(Float64MultiArray(data=[v]))
        pr.publish(Float64MultiArray(data=[100.0 + v]))
    assert spin_until(executor, lambda: len(accepted) + len(refused) == 4)
    assert accepted == [1.0, 2.0] and refused == ['unknown_writer'] * 2
    assert lr.lock.refused == 2 and list(lr.lock.intruders) == \
        [g for g, name in A.writer_gids(n, '/gains').items() if name == '/rogue']


def test_locked_reader_with_a_stale_owner_entry_locks_the_one_that_sends(ros_context,
                                                                          executor):
    """Two writers under the owner's name (a stale entry of a restarted owner): the first
    heard is locked, the silent one is refused later; a writer of another node too."""
    from std_msgs.msg import Float64MultiArray
    n, live, stale, other = _nodes(ros_context, executor, 'lr_reader', 'owner', 'owner',
                                   'someone')
    accepted, refused = [], []
    lr = A.LockedReader(n, Float64MultiArray, '/stale_probe',
                        lambda m: accepted.append(_first(m)), _qos('reliable', 'volatile', 10),
                        lambda reason, text: refused.append(reason), expected_node='owner')
    pubs = [x.create_publisher(Float64MultiArray, '/stale_probe', 10)
            for x in (live, stale, other)]
    assert spin_until(executor, lambda: all(p.get_subscription_count() for p in pubs)
                      and len(A.writer_gids(n, '/stale_probe')) == 3)
    assert lr.lock_now() is None and lr.lock.locked is None and len(lr.lock.allowed) == 2
    pubs[0].publish(Float64MultiArray(data=[1.0]))
    assert spin_until(executor, lambda: accepted == [1.0])
    pubs[1].publish(Float64MultiArray(data=[2.0]))
    pubs[2].publish(Float64MultiArray(data=[3.0]))
    pubs[0].publish(Float64MultiArray(data=[4.0]))
    assert spin_until(executor, lambda: len(accepted) + len(refused) == 4)
    assert accepted == [1.0, 4.0] and refused == ['unknown_writer'] * 2
    locked = lr.lock.locked
    assert lr.lock_now() is None and lr.lock.locked == locked   # the one heard stays


def test_stop_latched_before_the_readers_existed(ros_context, executor):
    """A stop button latched true before the node started: heard at start (transient
    local), attributed to that writer, so only its own false releases it."""
    from std_msgs.msg import Bool
    button, n = _nodes(ros_context, executor, 'latched_button', 'late_node')
    pub = button.create_publisher(Bool, '/estop', _qos('reliable', 'tl'))
    pub.publish(Bool(data=True))
    er = A.EstopReaders(n)
    assert spin_until(executor, lambda: er.latched)
    (gid,) = A.writer_gids(n, '/estop')
    assert er.book.asserting(pulses=False) == [gid]
    assert not er.rearm()[0]
    pub.publish(Bool(data=False))
    assert spin_until(executor, lambda: not er.book.asserted)
    assert er.rearm()[0]


def test_stop_latched_before_the_readers_existed_under_the_events_executor(ros_context):
    """The executor the node processes spin: a (msg, info) callback of a plain
    subscription made rclpy 7.1's EventsExecutor raise SystemError ('null argument to
    internal routine') at the latched sample, and the controller died at start."""
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import Bool
    executor = EventsExecutor(context=ros_context)
    button, n = _node(ros_context, 'latched_button_ev'), _node(ros_context, 'late_node_ev')
    for x in (button, n):
        executor.add_node(x)
    pub = button.create_publisher(Bool, '/estop', _qos('reliable', 'tl'))
    pub.publish(Bool(data=True))
    er = A.EstopReaders(n)
    try:
        assert spin_until(executor, lambda: er.latched)
        (gid,) = A.writer_gids(n, '/estop')
        assert er.book.asserting(pulses=False) == [gid]
        pub.publish(Bool(data=False))
        assert spin_until(executor, lambda: not er.book.asserted)
        assert er.rearm()[0]
    finally:
        executor.shutdown()
        for x in (button, n):
            x.destroy_node()
