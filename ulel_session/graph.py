"""The graph for the nodes: the wire contract and the node base under one name.

``from ulel_session import graph as G`` gives every name of :mod:`ulel_session.wire` (topic
names and types, QoS, layouts, encoders and validating decoders, ``/session/ready`` and
``/session/done`` helpers, ``/diagnostics`` helpers and counters: no Node) and of
:mod:`ulel_session.node_base` (:class:`GraphNode`, :class:`PlantBarrier`). Layer 2 (README,
Design): for nodes and node tests; code below the nodes (bag tools, the batch bag writer,
plot layouts) imports :mod:`ulel_session.wire` instead.
"""
from __future__ import annotations

from .node_base import GraphNode, PlantBarrier, realtime_factory, vector_value  # noqa: F401
from .wire import *  # noqa: F401,F403
