"""Shared fixtures of the node tests (rclpy-tests style: one Context per test).

At import: localhost-only discovery and a ROS_DOMAIN_ID of this test session's own (locked
for the session by ``rosenv.reserve_domain_id``, unless the caller set one), before anything
initialises rclpy.
"""
from __future__ import annotations

import contextlib
import os
import socket
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
if not os.environ.get('ROS_DOMAIN_ID'):
    from ulel_session.rosenv import reserve_domain_id  # noqa: E402 (stdlib only, no rclpy)
    os.environ['ROS_DOMAIN_ID'] = str(reserve_domain_id())

import pytest  # noqa: E402


def pytest_configure(config):
    config.addinivalue_line(
        'markers', 'realtime: a real-time session of several processes on the wall clock '
        '(its bounds are judged against a loaded machine; `-m "not realtime"` leaves them out, '
        '.ci/run runs them)')


def spin_until(executor, predicate, timeout: float = 10.0, step: float = 0.01) -> bool:
    """Spin ``executor`` until ``predicate()`` is true or ``timeout`` s passed; the result."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() > deadline:
            return bool(predicate())
        executor.spin_once(timeout_sec=step)


@contextlib.contextmanager
def spinning(executor, step: float = 0.01):
    """``executor`` spun by a thread of its own while the block runs, the thread stopped
    and joined on the way out (before any ``shutdown()``: an EventsExecutor's shutdown from
    another thread while it spins can hang). Make the entities before: a ``create_*`` while
    an EventsExecutor spins in another thread can deadlock on the GIL."""
    import threading
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            executor.spin_once(timeout_sec=step)
    th = threading.Thread(target=spin, daemon=True)
    th.start()
    try:
        yield th
    finally:
        stop.set()
        th.join(5.0)


def free_port() -> int:
    """A TCP port of 127.0.0.1 free now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def alive(pid: int) -> bool:
    """True while process ``pid`` runs. A zombie has ended (it holds nothing but its entry
    in the process table until its parent reaps it), so it is not alive."""
    try:
        state = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != 'Z'


def collect_graph_session(ctx, executor, classes, cli, until, timeout: float = 300.0):
    """Run the graph nodes ``classes`` (each built with ``cli``) in ``executor`` beside a
    stand-in recorder (a node named ``session_recorder``: the start barrier counts the
    recorder's readers by node name) that keeps the CDR bytes of every data topic and of
    /session/done. Waits until every node finished with exit 0 and ``until(raw)`` holds
    (``raw``: ``{topic: [bytes]}``); closes the nodes that have ``close``. Returns
    ``({topic: [message]}, nodes)``."""
    import rclpy
    from rclpy.serialization import deserialize_message

    from ulel_session import graph as G
    collector = rclpy.create_node(G.RECORDER, context=ctx)
    raw = {}
    for topic in G.DATA_TOPICS + (G.SESSION_DONE,):
        raw[topic] = []
        collector.create_subscription(G.message_class(topic), topic, raw[topic].append,
                                      G.qos_for(topic), raw=True)
    executor.add_node(collector)
    nodes = [cls(context=ctx, cli_args=cli) for cls in classes]
    for n in nodes:
        executor.add_node(n)
    try:
        assert spin_until(executor, lambda: all(n.finished.done() for n in nodes),
                          timeout=timeout), [(n.get_name(), n.status_message) for n in nodes]
        assert [n.exit_code for n in nodes] == [0] * len(nodes), \
            [(n.get_name(), n.status_message) for n in nodes]
        assert spin_until(executor, lambda: until(raw)), {t: len(v) for t, v in raw.items()}
    finally:
        for n in nodes:
            if hasattr(n, 'close'):
                n.close()
    msgs = {t: [deserialize_message(b, G.message_class(t)) for b in v] for t, v in raw.items()}
    return msgs, nodes


@pytest.fixture
def ros_context():
    """A fresh, initialised rclpy Context, shut down after the test."""
    import rclpy
    from ulel_session.rosenv import ensure_ros_env
    ensure_ros_env()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.fixture
def executor(ros_context):
    """A SingleThreadedExecutor on the test's context; its nodes are destroyed after."""
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor(context=ros_context)
    try:
        yield ex
    finally:
        nodes = list(ex.get_nodes())
        ex.shutdown()
        for n in nodes:
            try:
                n.destroy_node()
            except Exception:
                pass


def profile_cli(scenario='paper', subject='none', controller='classic', sets=None,
                extra_files=()):
    """``(files, cli_args)`` of a session profile for a node constructor's ``cli_args=``."""
    from ulel_session import config as C
    files = [str(f) for f in C.profile_files(scenario, subject, controller)]
    files += [str(f) for f in extra_files]
    cli = ['--ros-args']
    for f in files:
        cli += ['--params-file', f]
    for k, v in (sets or {}).items():
        if isinstance(v, bool):
            v = 'true' if v else 'false'
        cli += ['-p', f'{k}:={v}']
    return files, cli


class Peer:
    """A test node speaking the graph's wire format: publishers and recording readers."""

    def __init__(self, context, name='peer', realtime=False):
        import rclpy
        from ulel_session import graph as G
        self.G = G
        self.node = rclpy.create_node(name, context=context)
        self.realtime = realtime
        self.pubs = {}
        self.got = {}
        self.subs = []
        self.stand_ins = {}     # node name -> node (see listen)

    def publisher(self, topic, qos=None):
        G = self.G
        if topic not in self.pubs:
            self.pubs[topic] = self.node.create_publisher(
                G.message_class(topic), topic, qos or G.qos_for(topic, self.realtime))
        return self.pubs[topic]

    def listen(self, topic, as_nodes=(), qos=None):
        """Record every message of ``topic``.

        ``as_nodes``: names of the graph nodes this peer stands in for as readers of
        ``topic``. The start barrier counts a topic's readers by node name (a foreign reader
        never stands in for a graph node), so a reader is also made under a node of each of
        these names; those nodes are not spun (their readers only have to exist)."""
        import rclpy
        G = self.G
        self.got.setdefault(topic, [])
        qos = qos or G.qos_for(topic, self.realtime)
        self.subs.append(self.node.create_subscription(
            G.message_class(topic), topic, self.got[topic].append, qos))
        for name in as_nodes:
            if name not in self.stand_ins:
                self.stand_ins[name] = rclpy.create_node(name, context=self.node.context)
            self.subs.append(self.stand_ins[name].create_subscription(
                G.message_class(topic), topic, lambda m: None, qos))
        return self.got[topic]

    def matched(self, topic, n=1):
        return self.pubs[topic].get_subscription_count() >= n
