"""What the launcher hears and what it returns: its own rclpy node (:class:`Listener`:
the last ``/diagnostics`` values per node, ``/session/done``) and a session's
:class:`Result` (its exit code, the one-line reason, the nodes that failed it or left it
degraded, the quality figures, ``outcome.json``)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from . import rosenv


@dataclass
class Result:
    """How a session ended (see the module docstring for :attr:`exit_code`)."""
    exit_code: int
    reason: str = ''                       # one line when exit_code != 0
    failed: list = field(default_factory=list)
    degraded: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    quality: dict = field(default_factory=dict)
    summary: dict | None = None
    diagnostics: dict = field(default_factory=dict)
    rc: dict = field(default_factory=dict)
    wall_s: float = float('nan')           # spawn of the first node to the plant's exit
    phases: dict = field(default_factory=dict)   # {phase: s since the launcher started}

    def as_json(self) -> dict:
        return {'exit_code': self.exit_code, 'reason': self.reason, 'failed': self.failed,
                'degraded': self.degraded, 'warnings': self.warnings,
                'quality': self.quality, 'exit_codes': self.rc,
                'phases_s': {k: round(v, 3) for k, v in self.phases.items()}}


class Listener:
    """The launcher's own rclpy node: last /diagnostics values per node, /session/done."""

    def __init__(self, domain_id: int, setup=None):
        rosenv.ensure_ros_env()
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Int64

        from . import wire
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('ulel_launch', context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.values: dict[str, dict] = {}
        self.status: dict[str, tuple[int, str]] = {}
        self.done_steps = None
        self.node.create_subscription(DiagnosticArray, wire.DIAGNOSTICS, self._on_diag,
                                      wire.DIAGNOSTICS_QOS)
        self.node.create_subscription(Int64, wire.SESSION_DONE, self._on_done, wire.LATCHED_QOS)
        if setup is not None:
            setup(self.node)

    def _on_diag(self, msg):
        for st in msg.status:
            self.values.setdefault(st.name, {}).update({kv.key: kv.value for kv in st.values})
            self.status[st.name] = (st.level[0] if isinstance(st.level, bytes) else st.level,
                                    st.message)

    def _on_done(self, msg):
        self.done_steps = int(msg.data)

    def spin(self, timeout: float):
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            self.executor.spin_once(timeout_sec=max(0.0, min(left, 0.05)))
            if left <= 0:
                return

    def close(self):
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
