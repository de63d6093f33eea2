"""The operator's side of ``live_view``: what a Foxglove client may send into the graph.

Over the Foxglove WebSocket protocol a client can publish, call services and get/set
parameters. ``live_view`` allows exactly this much:

* **publishing on /estop only** (``std_msgs/msg/Bool``, ``cdr`` or ``json`` encoded, e.g. the
  e-stop button of ``config/foxglove_operator.json``): forwarded to the graph by one
  /estop writer with the e-stop QoS. A channel advertised on any other topic, or with
  another schema, is refused, and every message on it dropped and counted
  (``refused_channels``, ``refused_messages``); a malformed /estop message is counted
  (``malformed_estops``) and never forwarded;
* **the plant side's** ``~/rearm`` **and** ``~/estop`` (std_srvs/Trigger) as the Foxglove
  services ``/<plant>/rearm`` and ``/<plant>/estop`` for both plant sides (plant_sim,
  hardware_bridge): the request is relayed to the graph, the response's ``success`` and
  ``message`` are the reply (JSON);
* **parameters read-only**: a client gets ``live_view``'s snapshot of the session's
  parameters; every set is refused (the values sent back unchanged) and counted
  (``refused_parameter_sets``).

Foxglove's callbacks run on the SDK's own threads: publishing is thread-safe in rclpy; a
service call is sent and its response taken directly (no executor: ``live_view`` polls).
"""
from __future__ import annotations

import json
import threading
import time

from std_msgs.msg import Bool
from std_srvs.srv import Trigger

from . import graph as G

ESTOP_SCHEMAS = ('std_msgs/msg/Bool', 'std_msgs/Bool')
PLANTS = (G.PLANT, 'hardware_bridge')
SERVICES = ('rearm', 'estop')
#: how long a relayed service call waits for the plant side (s)
CALL_TIMEOUT = 3.0


def decode_estop(encoding: str, data: bytes):
    """The bool of one /estop message from a client (``cdr`` or ``json``), else None."""
    try:
        if encoding == 'json':
            v = json.loads(bytes(data).decode('utf-8')).get('data')
            return v if isinstance(v, bool) else None
        if encoding == 'cdr':
            from rclpy.serialization import deserialize_message
            return bool(deserialize_message(bytes(data), Bool).data)
    except Exception:               # noqa: BLE001 - anything malformed is refused
        return None
    return None


class OperatorConsole:
    """The Foxglove server listener, services and counters of ``live_view``."""

    def __init__(self, node, params: dict | None = None):
        self.node = node
        self.lock = threading.Lock()
        self.allowed: dict[tuple[int, int], str] = {}
        self.refused: dict[tuple[int, int], str] = {}
        self.counts = {k: 0 for k in ('refused_channels', 'refused_messages',
                                      'malformed_estops', 'estops_forwarded',
                                      'refused_parameter_sets', 'service_calls')}
        self.params = dict(params or {})
        #: ``(time.monotonic() at the callback, after the publish, value)`` of the newest
        #: /estop forwarded (the e-stop bench's latency split)
        self.last_estop = None
        # latched as every e-stop writer of the graph: a late plant side still hears it
        self.estop_pub = node.create_publisher(Bool, G.ESTOP, G.LATCHED_QOS)
        self._clients = {}

    # ---------------------------------------------------------------- server set-up

    def server_kwargs(self) -> dict:
        import foxglove
        from foxglove.websocket import Capability
        services = []
        for plant in PLANTS:
            for s in SERVICES:
                name = f'/{plant}/{s}'
                services.append(foxglove.Service(
                    name, schema=foxglove.ServiceSchema('std_srvs/srv/Trigger'),
                    handler=lambda req, name=name: self._call(name, req)))
        return dict(capabilities=[Capability.ClientPublish, Capability.Services,
                                  Capability.Parameters],
                    supported_encodings=['json', 'cdr'], server_listener=self,
                    services=services)

    # ---------------------------------------------------------------- client publishing

    def on_client_advertise(self, client, channel) -> None:
        key = (client.id, channel.id)
        with self.lock:
            if channel.topic == G.ESTOP and channel.schema_name in ESTOP_SCHEMAS \
                    and channel.encoding in ('json', 'cdr'):
                self.allowed[key] = channel.encoding
                return
            self.refused[key] = channel.topic
            self.counts['refused_channels'] += 1
        self.node.get_logger().warning(
            f'live view: client {client.id} channel on {channel.topic} '
            f'({channel.schema_name}, {channel.encoding}) refused: clients publish on '
            f'{G.ESTOP} (std_msgs/msg/Bool) only')

    def on_client_unadvertise(self, client, client_channel_id) -> None:
        with self.lock:
            self.allowed.pop((client.id, client_channel_id), None)
            self.refused.pop((client.id, client_channel_id), None)

    def on_message_data(self, client, client_channel_id, data) -> None:
        # on the SDK's thread: the /estop message is published from here at once (rclpy's
        # publish is thread-safe), never queued to live_view's poll
        t_in = time.monotonic()
        with self.lock:
            enc = self.allowed.get((client.id, client_channel_id))
            if enc is None:
                self.counts['refused_messages'] += 1
                return
        value = decode_estop(enc, data)
        if value is None:
            with self.lock:
                self.counts['malformed_estops'] += 1
            return
        self.estop_pub.publish(Bool(data=value))
        t_out = time.monotonic()
        with self.lock:
            self.counts['estops_forwarded'] += 1
            self.last_estop = (t_in, t_out, value)

    # ---------------------------------------------------------------- parameters

    def _snapshot(self, names=None):
        import foxglove
        out = []
        for k, v in sorted(self.params.items()):
            if names and k not in names:
                continue
            try:
                out.append(foxglove.Parameter(k, value=v))
            except Exception:           # noqa: BLE001 - a value Foxglove cannot carry
                out.append(foxglove.Parameter(k, value=str(v)))
        return out

    def on_get_parameters(self, client, param_names, request_id=None):
        return self._snapshot(param_names)

    def on_set_parameters(self, client, parameters, request_id=None):
        with self.lock:
            self.counts['refused_parameter_sets'] += len(parameters)
        self.node.get_logger().warning(
            f'live view: client {client.id} set of '
            f'{", ".join(p.name for p in parameters)} refused: parameters are read-only here')
        return self._snapshot([p.name for p in parameters])

    # ---------------------------------------------------------------- services

    def _call(self, name, request) -> bytes:
        with self.lock:
            self.counts['service_calls'] += 1
            cli = self._clients.get(name)
            if cli is None:
                cli = self._clients[name] = self.node.create_client(Trigger, name)
        ok, msg = False, f'{name}: no such service on the graph'
        if cli.service_is_ready():
            with cli.handle:
                seq = cli.handle.send_request(Trigger.Request())
            end = time.monotonic() + CALL_TIMEOUT
            msg = f'{name}: no response within {CALL_TIMEOUT:g} s'
            while time.monotonic() < end:
                with cli.handle:
                    got = cli.handle.take_response(Trigger.Response)
                header, resp = (got if got is not None else (None, None))
                if resp is not None and (header is None or getattr(
                        header, 'request_id', None) is None
                        or header.request_id.sequence_number == seq):
                    ok, msg = bool(resp.success), resp.message
                    break
                time.sleep(0.002)
        return json.dumps({'success': ok, 'message': msg}).encode('utf-8')

    def diagnostic_values(self) -> dict:
        with self.lock:
            return dict(self.counts)
