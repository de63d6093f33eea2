"""The client side of the Foxglove WebSocket protocol, as the Foxglove app speaks it to
``live_view``: the tests' and benches' stand-in for an operator's browser (no rclpy).

A connection is ``websockets.sync.client.connect(url, subprotocols=SUBPROTOCOLS)``; the
server's JSON messages come as dicts and its binary frames as bytes from :func:`incoming`.
"""
from __future__ import annotations

import json
import struct
import time
from typing import Callable, Iterator

#: what the Foxglove app offers (live_view's SDK server takes either)
SUBPROTOCOLS = ['foxglove.websocket.v1', 'foxglove.sdk.v1']


def incoming(ws, until: Callable[[], bool], poll: float = 0.1) -> Iterator:
    """Every message of ``ws`` until ``until()`` is true: text as its JSON document (a
    dict), binary frames as bytes; ``poll`` s at most between two looks at ``until``."""
    while not until():
        try:
            m = ws.recv(timeout=poll)
        except TimeoutError:
            continue
        yield json.loads(m) if isinstance(m, str) else m


def recv_json(ws, op: str, timeout: float = 5.0) -> dict:
    """The next JSON message of ``ws`` whose ``op`` is ``op`` (others are dropped); raises
    AssertionError naming it after ``timeout`` s."""
    end = time.monotonic() + timeout
    for doc in incoming(ws, lambda: time.monotonic() > end):
        if isinstance(doc, dict) and doc.get('op') == op:
            return doc
    raise AssertionError(f'no {op} from the server')


def advertise(ws, channels: dict, encoding: str = 'json') -> None:
    """Advertise client channels ``{id: (topic, schema name)}`` for publishing."""
    ws.send(json.dumps({'op': 'advertise', 'channels': [
        {'id': cid, 'topic': topic, 'encoding': encoding, 'schemaName': schema}
        for cid, (topic, schema) in channels.items()]}))


def client_message(cid: int, doc: dict) -> bytes:
    """A client message frame (opcode 1) of channel ``cid`` carrying ``doc`` as JSON."""
    return struct.pack('<BI', 1, cid) + json.dumps(doc).encode()
