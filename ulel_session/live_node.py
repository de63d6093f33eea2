"""``live_view``: the graph's topics, live, over the Foxglove WebSocket protocol.

Open Foxglove (app or browser) -> *Open connection* -> *Foxglove WebSocket* ->
``ws://127.0.0.1:8765`` (the node logs ``live view: ws://HOST:PORT``), then import
``config/foxglove_layout.json``. Every graph topic is one channel with the same schema
(``ros2msg``, the full definition text the bag stores) and the same raw CDR bytes the graph
sends, so the panels of a recorded session and of a live one are the same.

Built on the ``foxglove-sdk`` package (its server runs in its own native threads). The node
does not wake per message: every ``poll_s`` it takes what each subscription holds and
forwards it to the channels a client subscribed to (nothing is copied for a channel no
client watches). By default (``rate_hz`` 50) it forwards the newest sample of each data
topic 50 times a second, which is what a plot redraws, at a small fraction of the cost of the
full 250 Hz x 8 topics stream (``rate_hz: 0.0`` forwards every sample; the bag always has
them all). Its data readers are reliable keep-last (``depth``, 1 when decimating): such a reader
acknowledges a sample when it arrives and drops its oldest when full, so a slow viewer never
holds up the lockstep graph's keep-all writers; it is not a start-barrier participant. It exits after ``/session/done`` (like the recorder),
``linger_s`` later.

It subscribes to a data topic only once every node writing it said ready on
``/session/ready`` (``wait_ready``): the plant's start barrier counts matched readers, so an
early reader of ours could stand in for a participant's own and let the session start
without it (seen: a stall at step 0 with ``bench/bench_live.py``). The first samples of a
session may be missed; the bag has them all.

**Operator's console** (:mod:`ulel_session.operator_console`, layout
``config/foxglove_operator.json``): a client may publish on /estop only (std_msgs/msg/Bool;
every other client channel refused and counted), call the plant side's ``~/rearm`` and
``~/estop``, and read (never set) the parameters given to this node. It binds 127.0.0.1 by
default: on a lab network put it behind an authenticating TLS proxy (see the README), never
on 0.0.0.0 of an open network.

Parameters: ``port`` (int, default 8765; 0 picks a free port), ``host`` (default
127.0.0.1), ``topics`` (default: :data:`DEFAULT_TOPICS`, the ones the layouts plot; ``['*']``
every graph topic), ``rate_hz``, ``poll_s``, ``depth``, ``linger_s``, ``exit_on_done``,
``wait_ready``.
"""
from __future__ import annotations

import sys
import time

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import graph as G
from .bag import BagError, message_class, message_definition
from .bag_trace import graph_topics
from .operator_console import OperatorConsole
from .polling import PollingNode, take_all
from .rosenv import run_node


#: the node's name
LIVE_VIEW = 'live_view'

#: the data topics served by default: the ones the layouts plot (config/*_layout.*); each
#: topic served costs every writer of it one more delivery per sample
DEFAULT_TOPICS = (G.JOINT_STATES, G.CONTROLLER_STATE, G.PSO_STATUS)


def live_qos(topic: str, depth: int) -> QoSProfile:
    """Reliable keep-last ``depth`` for data; the other topics as their writers offer."""
    if topic not in G.DATA_TOPICS:
        return G.qos_for(topic)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class LiveView(PollingNode):
    """Relays the graph topics to Foxglove WebSocket clients; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__(LIVE_VIEW, **kwargs)
        import foxglove
        # the console's /estop is published on the SDK's thread, which needs the GIL: with
        # Python's 5 ms switch interval a drain on the main thread could hold it for more
        # than a period (only ever lowered: a plant's tick thread in the process sets it too)
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))

        p = self.option
        port = p('port')
        host = p('host')
        self.poll_s = p('poll_s')
        depth = p('depth')
        self.rate_hz = p('rate_hz')
        if self.rate_hz > 0:
            depth = 1                       # the reader keeps only the newest sample
            self.poll_s = max(self.poll_s, 1.0 / self.rate_hz)
        self.linger_s = p('linger_s')
        self.exit_on_done = p('exit_on_done')
        wanted = p('topics')
        self._fg = foxglove.Context()
        snapshot = {k: v.value for k, v in self._parameter_overrides.items()}
        self.console = OperatorConsole(self, snapshot)
        try:
            self.server = foxglove.start_server(name='ulel', host=host, port=port,
                                                context=self._fg,
                                                **self.console.server_kwargs())
        except Exception as exc:
            raise BagError(f'live view: cannot listen on {host}:{port}: '
                           f'{" ".join(str(exc).split())}') from None
        self.host = host
        self.port = int(self.server.port)
        self.url = f'ws://{host}:{self.port}'
        self.counts = {}
        self.forwarded = 0
        self.done_at = None
        self.wait_ready = p('wait_ready')
        self._depth = depth
        self._taps = []
        self._pending = {}
        self.channels = {}
        self.ready_seen = set()             # nodes that said ready on /session/ready
        self._next_graph_check = 0.0
        table = graph_topics()
        unknown = sorted(set(wanted) - set(table) - {'*'})
        if unknown:
            raise BagError(f'live view: topics: not graph topics: {", ".join(unknown)}')
        for topic, type_name in table.items():
            if '*' not in wanted and topic in G.DATA_TOPICS and topic not in wanted:
                continue
            encoding, text = message_definition(type_name)
            ch = foxglove.Channel(topic, schema=foxglove.Schema(
                name=type_name, encoding=encoding, data=text.encode('utf-8')),
                message_encoding='cdr', context=self._fg)
            self.counts[topic] = 0
            self.channels[topic] = ch
            self._pending[topic] = (message_class(type_name), ch)
        for topic in list(self._pending):
            if topic not in G.DATA_TOPICS or not self.wait_ready:
                self._subscribe(topic)
        self.get_logger().info(f'live view: {self.url}')

    def _subscribe(self, topic: str) -> None:
        cls, ch = self._pending.pop(topic)
        sub = self.create_subscription(cls, topic, lambda *_: None,
                                       live_qos(topic, self._depth), raw=True)
        self._taps.append((topic, sub, cls, ch))

    @property
    def subscribed(self) -> bool:
        """True once every graph topic has its reader (topics nobody writes stay pending)."""
        return not self._pending

    def _subscribe_ready_topics(self) -> None:
        # The plant's start barrier counts matched readers: a reader of ours matched before a
        # participant's own could stand in for it and let the session start without it. A
        # node says ready only once its own writers have their readers, so after that ours
        # can join.
        for topic in list(self._pending):
            writers = {i.node_name for i in self.get_publishers_info_by_topic(topic)}
            if writers and writers <= self.ready_seen:
                self._subscribe(topic)

    def _on_ready(self, data: bytes) -> None:
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import String
        try:
            self.ready_seen.add(G.parse_ready(deserialize_message(data, String).data)[0])
        except Exception:
            pass

    def drain(self) -> int:
        """Take what every subscription holds and forward it; returns the count taken."""
        total = 0
        for topic, sub, cls, ch in list(self._taps):
            watched = ch.has_sinks()
            log = ch.base.log
            n = 0
            for data, info in take_all(sub, cls):
                n += 1
                if watched:
                    log(data, info['received_timestamp'] or time.time_ns(), None)
                if topic == G.SESSION_READY:
                    self._on_ready(data)
            if n:
                self.counts[topic] += n
                total += n
                if watched:
                    self.forwarded += n
                if topic == G.SESSION_DONE and self.done_at is None:
                    self.done_at = time.monotonic()
        return total

    def poll(self) -> None:
        """One poll: forward, and finish ``linger_s`` after /session/done."""
        self.drain()
        now = time.monotonic()
        if self._pending and now >= self._next_graph_check:
            self._next_graph_check = now + 0.1
            self._subscribe_ready_topics()
        if (self.exit_on_done and self.done_at is not None
                and time.monotonic() - self.done_at >= self.linger_s):
            self.close()

    def close(self) -> None:
        """Stop the server (idempotent)."""
        if not self.finished:
            self.finished = True
            try:
                self.server.stop()
            except Exception:
                pass

def main(args=None):
    return run_node(LiveView, args, LIVE_VIEW, error_rc=2)


if __name__ == '__main__':
    sys.exit(main())
