"""``live_view``: the graph's topics, live, over the Foxglove WebSocket protocol.

Open Foxglove (app or browser) -> *Open connection* -> *Foxglove WebSocket* ->
``ws://127.0.0.1:8765`` (the node logs ``live view: ws://HOST:PORT``), then import
``config/foxglove_layout.json``. Every graph topic is one channel with the same schema
(``ros2msg``, the full definition text the bag stores) and the same raw CDR bytes the graph
sends, so the panels of a recorded session and of a live one are the same.

Built on the ``foxglove-sdk`` package (its server runs in its own native threads). The node
does not wake per message: every ``poll_s`` it takes what each subscription holds and
forwards it to the channels a client subscribed to (nothing is copied for a channel no
client watches). Its data readers are reliable keep-last ``depth``: such a reader
acknowledges a sample when it arrives and drops its oldest when full, so a slow viewer never
holds up the lockstep graph's keep-all writers; it is not a start-barrier participant.
(Best-effort readers were tried first: with the graph's nodes in separate processes, a
best-effort reader on the lockstep topics stalled the session at step 0, reproducibly, with
``bench/bench_live.py``.) It exits after ``/session/done`` (like the recorder),
``linger_s`` later.

Parameters: ``port`` (int, default 8765; 0 picks a free port), ``host`` (default
127.0.0.1), ``poll_s``, ``depth``, ``linger_s``, ``exit_on_done``.
"""
from __future__ import annotations

import sys
import time

import rclpy
from rcl_interfaces.msg import (IntegerRange, FloatingPointRange, ParameterDescriptor,
                                ParameterType)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import graph as G
from .bag import BagError, message_class, message_definition
from .bag_trace import graph_topics
from .recorder_node import ensure_env


def live_qos(topic: str, depth: int) -> QoSProfile:
    """Reliable keep-last ``depth`` for data; the latched topics as their writers offer."""
    if topic in (G.ESTOP, G.SESSION_DONE, G.SESSION_READY):
        return G.qos_for(topic)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class LiveView(Node):
    """Relays the graph topics to Foxglove WebSocket clients; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__('live_view', **kwargs)
        import foxglove

        def p(name, default, typ, desc, **rng):
            return self.declare_parameter(name, default, ParameterDescriptor(
                type=typ, description=desc, read_only=True, **rng)).value

        I, D, S = (ParameterType.PARAMETER_INTEGER, ParameterType.PARAMETER_DOUBLE,
                   ParameterType.PARAMETER_STRING)
        port = p('port', 8765, I, 'WebSocket port (0: any free port)',
                 integer_range=[IntegerRange(from_value=0, to_value=65535, step=1)])
        host = p('host', '127.0.0.1', S, 'address to listen on (0.0.0.0: every interface)')
        self.poll_s = p('poll_s', 0.02, D, 'forward what arrived this often (s)',
                        floating_point_range=[FloatingPointRange(
                            from_value=0.001, to_value=1.0, step=0.0)])
        depth = p('depth', 256, I, 'per-topic queue of the best-effort readers',
                  integer_range=[IntegerRange(from_value=1, to_value=100000, step=1)])
        self.linger_s = p('linger_s', 1.0, D, 'keep serving this long after /session/done',
                          floating_point_range=[FloatingPointRange(
                              from_value=0.0, to_value=3600.0, step=0.0)])
        self.exit_on_done = p('exit_on_done', True, ParameterType.PARAMETER_BOOL,
                              'exit after /session/done')
        self._fg = foxglove.Context()
        try:
            self.server = foxglove.start_server(name='ulel', host=host, port=port,
                                                context=self._fg)
        except Exception as exc:
            raise BagError(f'live view: cannot listen on {host}:{port}: '
                           f'{" ".join(str(exc).split())}') from None
        self.host = host
        self.port = int(self.server.port)
        self.url = f'ws://{host}:{self.port}'
        self.counts = {}
        self.forwarded = 0
        self.done_at = None
        self.finished = False
        self._taps = []
        for topic, type_name in graph_topics().items():
            encoding, text = message_definition(type_name)
            ch = foxglove.Channel(topic, schema=foxglove.Schema(
                name=type_name, encoding=encoding, data=text.encode('utf-8')),
                message_encoding='cdr', context=self._fg)
            cls = message_class(type_name)
            sub = self.create_subscription(cls, topic, lambda *_: None,
                                           live_qos(topic, depth), raw=True)
            self.counts[topic] = 0
            self._taps.append((topic, sub, cls, ch))
        self.get_logger().info(f'live view: {self.url}')

    def drain(self) -> int:
        """Take what every subscription holds and forward it; returns the count taken."""
        total = 0
        for topic, sub, cls, ch in self._taps:
            watched = ch.has_sinks()
            log = ch.base.log
            n = 0
            with sub.handle:
                take = sub.handle.take_message
                while True:
                    got = take(cls, True)
                    if got is None:
                        break
                    n += 1
                    if watched:
                        data, info = got
                        log(data, info['received_timestamp'] or time.time_ns(), None)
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
        if (self.exit_on_done and self.done_at is not None
                and time.monotonic() - self.done_at >= self.linger_s):
            self.close()

    def run(self, ok=None) -> None:
        """Serve until the session is done (or ``ok()`` turns false)."""
        ok = ok or (lambda: True)
        while ok() and not self.finished:
            time.sleep(self.poll_s)
            self.poll()

    def close(self) -> None:
        """Stop the server (idempotent)."""
        if not self.finished:
            self.finished = True
            try:
                self.server.stop()
            except Exception:
                pass

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(args=None):
    ensure_env()
    rclpy.init(args=args)
    node = None
    rc = 0
    try:
        node = LiveView()
        node.run(rclpy.ok)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:      # bad parameter, port in use, ...
        print(f'live_view: error: {" ".join(str(exc).split())}', file=sys.stderr)
        rc = 2
    finally:
        if node is not None:
            node.close()
            try:
                node.destroy_node()
            except Exception:
                pass
        rclpy.try_shutdown()
    return rc


if __name__ == '__main__':
    sys.exit(main())
