"""The node base of the two polling nodes, ``session_recorder`` and ``live_view``.

They read every graph topic and must not cost the graph a wake-up per message: instead of
callbacks, :meth:`PollingNode.run` takes whatever each reader holds every ``poll_s``
(:func:`take_all`; reliable keep-all readers hold it, the writers wait if a reader fills up,
nothing is lost) and hands it on in one go. :func:`ulel_session.rosenv.run_node`, the run
function of every node, calls :meth:`PollingNode.run` for such a node instead of spinning an
executor (in tests, an executor drives their callbacks, which drain the same way).
Their options come from :data:`~ulel_session.config.NODE_OPTIONS` (:meth:`option`).
Layer 2 (README, Design).
"""
from __future__ import annotations

import time

from rclpy.node import Node

from .params import declare_option


def take_all(sub, cls):
    """Yield ``(cdr bytes, message info)`` of everything a raw subscription holds now."""
    with sub.handle:
        take = sub.handle.take_message
        while True:
            got = take(cls, True)
            if got is None:
                return
            yield got


class PollingNode(Node):
    """A node that takes its readers' queues every :attr:`poll_s` (see the module docstring).

    Subclasses set :attr:`poll_s` (s), implement :meth:`poll` and :meth:`close`, and set
    :attr:`finished` once their session is over.
    """

    #: :func:`ulel_session.rosenv.run_node` runs this node with :meth:`run`, not an executor
    polls = True

    def __init__(self, name: str, **kwargs):
        super().__init__(name, **kwargs)
        self.finished = False
        self.poll_s = 0.05

    def option(self, name: str):
        """Declare node option ``name`` from its Setting in
        :data:`~ulel_session.config.NODE_OPTIONS` (descriptor, range, choices); its value."""
        return declare_option(self, name)

    def poll(self) -> None:   # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def close(self) -> None:   # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def run(self, ok=None) -> None:
        """:meth:`poll` every :attr:`poll_s` until :attr:`finished` or not ``ok()``."""
        ok = ok or (lambda: True)
        while ok() and not self.finished:
            time.sleep(self.poll_s)
            self.poll()

    def destroy_node(self):
        self.close()
        return super().destroy_node()
