"""The baseline of the graph benches: a plain rclpy ping-pong between two processes.

Same message (the /torque_command layout), same executor (``ULEL_EXECUTOR``) and localhost
discovery as the graph; the two roles run as children of :class:`ulel_session.procs.Children`
(started and stopped by PID), in the caller's ROS domain.

- ``realtime``: the pinger publishes on a 250 Hz wall timer (best-effort depth 1, the graph's
  real-time QoS), the ponger echoes; round-trip time and the pinger's timer jitter.
- ``lockstep``: reliable keep-all (the graph's lockstep QoS); the pinger sends the next
  message when the echo of the previous one is back, as fast as it goes; round trips per
  second and the mean round trip: the transport's own cost of one lockstep hop pair.

    python bench/pingpong.py --role ping|pong --mode realtime|lockstep --seconds S --out F
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def _executor():
    from ulel_session.rosenv import make_executor
    return make_executor()


def role(name: str, mode: str, seconds: float, out: str | None) -> int:
    from ulel_session.rosenv import StopSignals, ensure_ros_env
    stop = StopSignals()
    ensure_ros_env()
    import numpy as np
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float64MultiArray

    from ulel_session import graph as G
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f'bench_{name}')
    ex = _executor()
    ex.add_node(node)
    pub_qos, sub_qos = ((G.REALTIME_PUB_QOS, G.REALTIME_LATEST_QOS) if mode == 'realtime'
                        else (G.LOCKSTEP_QOS, G.LOCKSTEP_QOS))
    enc = G.TORQUE_LAYOUT.encoder()

    def spin_for(s, until=lambda: False):
        end = time.monotonic() + s
        while time.monotonic() < end and not stop.signum and not until():
            ex.spin_once(timeout_sec=0.05)

    try:
        if name == 'pong':
            pub = node.create_publisher(Float64MultiArray, '/bench/pong', pub_qos)
            node.create_subscription(Float64MultiArray, '/bench/ping', pub.publish, sub_qos)
            spin_for(seconds)
            return 0
        pub = node.create_publisher(Float64MultiArray, '/bench/ping', pub_qos)
        n_max = int(seconds * 250) + 10 if mode == 'realtime' else 10_000_000
        sent = np.full(min(n_max, 2_000_000), np.nan)
        rtt, ticks = [], []
        st = {'k': 0, 'go': False}

        def send():
            k = st['k']
            if k < len(sent):
                sent[k] = time.perf_counter()
                pub.publish(G.encode_torque(enc, k, 0.004, (0.0, 0.0)))
                st['k'] = k + 1

        def on_pong(msg):
            k = int(msg.data[0])
            if 0 <= k < len(sent) and np.isfinite(sent[k]):
                rtt.append(time.perf_counter() - sent[k])
            if mode == 'lockstep' and st['go']:
                send()

        node.create_subscription(Float64MultiArray, '/bench/pong', on_pong, sub_qos)
        if mode == 'realtime':
            def tick():
                if st['go']:
                    ticks.append(time.perf_counter())
                    send()
            node.create_timer(0.004, tick)
        spin_for(20.0, lambda: pub.get_subscription_count() >= 1
                 and node.count_publishers('/bench/pong') >= 1)
        spin_for(0.5)
        st['go'] = True
        t0 = time.perf_counter()
        if mode == 'lockstep':
            send()
        spin_for(seconds)
        wall = time.perf_counter() - t0
        r = np.array(rtt)
        jit = np.abs(np.diff(np.array(ticks)) - 0.004)
        res = {'mode': mode, 'sent': st['k'], 'received': len(r), 'wall_s': wall,
               'rtt_mean': float(r.mean()) if len(r) else float('nan'),
               'rtt_p50': float(np.percentile(r, 50)) if len(r) else float('nan'),
               'rtt_p99': float(np.percentile(r, 99)) if len(r) else float('nan'),
               'jitter_p99': float(np.percentile(jit, 99)) if len(jit) else float('nan')}
        Path(out).write_text(json.dumps(res))
        return 0
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def run(mode: str, seconds: float, domain_id: int) -> dict:
    """Run the two roles as child processes in ``domain_id``; the pinger's figures."""
    from ulel_session.procs import Children
    from ulel_session.rosenv import ros_env
    with tempfile.TemporaryDirectory(prefix='ulel_pingpong_') as d:
        out = Path(d) / 'ping.json'
        ch = Children(Path(d), ros_env(domain_id))
        me = [sys.executable, str(Path(__file__).resolve()), '--mode', mode]
        try:
            ch.spawn('pong', me + ['--role', 'pong', '--seconds', str(seconds + 30)])
            ch.spawn('ping', me + ['--role', 'ping', '--seconds', str(seconds),
                                   '--out', str(out)])
            ch.wait_for(['ping'], seconds + 60)
        finally:
            ch.stop(['ping', 'pong'])
        if not out.exists():
            raise RuntimeError(f'ping-pong failed: {ch.tail("ping")} {ch.tail("pong")}')
        return json.loads(out.read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--role', choices=('ping', 'pong'), required=True)
    ap.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime')
    ap.add_argument('--seconds', type=float, default=10.0)
    ap.add_argument('--out')
    a = ap.parse_args(argv)
    return role(a.role, a.mode, a.seconds, a.out)


if __name__ == '__main__':
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    sys.exit(main())
