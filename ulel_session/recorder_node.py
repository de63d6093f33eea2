"""``session_recorder``: every graph topic, as received (CDR bytes), into a rosbag2 MCAP bag.

Subscriptions are ``raw=True``; the bytes go to :class:`~ulel_session.bag.BagWriter`
unchanged. Log time = receive time, publish time = the DDS source timestamp (both from
the rclpy ``MessageInfo``). Each callback also drains whatever else its subscription holds
(``take_message`` until empty), so a burst costs one executor wake-up, not one per message.

End of a lockstep session: on ``/session/done`` (the step count) the recorder keeps
spinning until its ``/joint_states`` count reaches that count and every topic has been
quiet for ``quiet_s`` (bounded by ``drain_timeout_s``), closes the bag and exits 0.
SIGINT/SIGTERM: the bag is closed cleanly (summary, footer, metadata.yaml).
"""
from __future__ import annotations

import json
import os
import re
import sys
import time

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .bag import BagWriter, message_class
from .bag_trace import SESSION_INFO_KEY, graph_topics

DONE_TOPIC = '/session/done'


def ensure_env(domain_default: int = 0) -> None:
    """LOCALHOST discovery always; graph's rosenv.ensure_ros_env when present."""
    try:
        from .rosenv import ensure_ros_env
        ensure_ros_env()
    except Exception:
        pass
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'


def qos_for(topic: str) -> QoSProfile:
    """The publishers' QoS: reliable keep-all (lockstep); /estop latched."""
    try:
        from . import graph
        fn = getattr(graph, 'qos_for', None) or getattr(graph, 'topic_qos', None)
        if fn is not None:
            q = fn(topic)
            if isinstance(q, QoSProfile):
                return q
    except Exception:
        pass
    if topic == '/estop':
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def select_topics(table, topics=(), regex=''):
    """Topics of ``table`` picked by the list and/or regex (all when both are empty)."""
    if not topics and not regex:
        return dict(table)
    rx = re.compile(regex) if regex else None
    out = {}
    for t, ty in table.items():
        if (topics and t in topics) or (rx is not None and rx.search(t)) or t == DONE_TOPIC:
            out[t] = ty
    return out


class SessionRecorder(Node):
    """Records the graph topics into one bag; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__('session_recorder', **kwargs)
        S, D, I, A = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_DOUBLE,
                      ParameterType.PARAMETER_INTEGER, ParameterType.PARAMETER_STRING_ARRAY)

        def p(name, default, typ, desc, read_only=False):
            return self.declare_parameter(name, default, ParameterDescriptor(
                type=typ, description=desc, read_only=read_only)).value

        out = p('output_dir', 'session_bag', S, 'bag directory (must not hold a bag)', True)
        name = p('bag_name', 'session', S, 'file stem: <bag_name>_<i>.mcap', True)
        comp = p('compression', 'zstd', S, 'chunk compression: zstd, lz4 or none', True)
        topics = p('topics', [''], A, 'topics to record (empty: every graph topic)', True)
        regex = p('topics_regex', '', S, 'also record graph topics matching this regex', True)
        split_d = p('split_duration_s', 0.0, D, 'new file after this many s (0: never)', True)
        split_b = p('split_size_bytes', 0, I, 'new file at this size (0: never)', True)
        info = p('session_info', '', S, 'session info JSON stored in custom_data', True)
        self.drain_timeout_s = p('drain_timeout_s', 10.0, D,
                                 'max wait after /session/done before closing')
        self.quiet_s = p('quiet_s', 0.2, D, 'topics quiet this long = drained')
        self.exit_on_done = p('exit_on_done', True, ParameterType.PARAMETER_BOOL,
                              'close and exit when the session is done')
        topics = [t for t in topics if t]
        if regex:
            re.compile(regex)
        custom = {SESSION_INFO_KEY: info} if info else None
        if info:
            json.loads(info)   # refuse a bad JSON at start, with its reason
        self.bag = BagWriter(out, name=name, compression=comp,
                             split_duration_s=split_d or None,
                             split_size_bytes=split_b or None, custom_data=custom)
        self.counts = {}
        self.done_count = None
        self.done_at = None
        self.finished = False
        self.last_rx = time.monotonic()
        self._subs = {}
        for topic, type_name in select_topics(graph_topics(), topics, regex).items():
            qos = qos_for(topic)
            cid = self.bag.add_topic(topic, type_name, qos)
            self.counts[topic] = 0
            self._subscribe(topic, type_name, qos, cid)
        self._timer = self.create_timer(0.05, self._check_done)
        self.get_logger().info(f'recording {len(self._subs)} topics into {out}')

    def _subscribe(self, topic, type_name, qos, cid):
        cls = message_class(type_name)
        write = self.bag.write
        counts = self.counts
        holder = []
        is_done = topic == DONE_TOPIC

        def on_msg(data, info):
            sub = holder[0]
            n = 0
            while True:
                rx = info.get('received_timestamp') or time.time_ns()
                src = info.get('source_timestamp') or rx
                write(cid, data, rx, src)
                n += 1
                if is_done:
                    self._on_done(data, cls)
                with sub.handle:
                    got = sub.handle.take_message(cls, True)
                if got is None:
                    break
                data, info = got
            counts[topic] += n
            self.last_rx = time.monotonic()

        holder.append(self.create_subscription(cls, topic, on_msg, qos, raw=True))
        self._subs[topic] = holder[0]

    def _on_done(self, data, cls):
        from rclpy.serialization import deserialize_message
        msg = deserialize_message(data, cls)
        v = getattr(msg, 'data', None)
        if v is None:
            v = getattr(msg, 'steps', None)
        try:
            self.done_count = int(v)
        except (TypeError, ValueError):
            self.done_count = -1
        self.done_at = time.monotonic()

    def _check_done(self):
        if self.done_at is None or self.finished or not self.exit_on_done:
            return
        now = time.monotonic()
        js = self.counts.get('/joint_states', 0)
        complete = self.done_count is None or self.done_count < 0 or js >= self.done_count
        quiet = now - self.last_rx >= self.quiet_s
        timed_out = now - self.done_at > self.drain_timeout_s
        if (complete and quiet) or timed_out:
            if timed_out and not complete:
                self.get_logger().error(
                    f'drain timeout: /joint_states {js} of {self.done_count}')
            self.close()

    def close(self):
        """Close the bag (idempotent); the node is finished after this."""
        if not self.finished:
            self.finished = True
            meta = self.bag.close()
            self.get_logger().info(
                f'bag closed: {meta["message_count"]} messages in {self.bag.directory}')

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(args=None):
    """Record until the session is drained or SIGINT/SIGTERM (then the bag is closed
    cleanly); the shared node ``main()`` of :func:`ulel_session.rosenv.run_node`."""
    from .rosenv import run_node
    return run_node(SessionRecorder, args, 'session_recorder', executor_kind='single')


if __name__ == '__main__':
    sys.exit(main())
