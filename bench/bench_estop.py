"""Controller e-stop reaction in real time, per sender QoS.

One process: st_smc_controller (real time, classic) fed at 250 Hz by a peer (/joint_states,
/reference from a wall timer), and one stopper node per sender QoS (transient local,
``ros2 topic pub`` default = reliable volatile, best effort). Each trial publishes /estop
true at a random moment and measures, in sample periods, from the last state sent before the
stop to the first zero /torque_command; then releases and re-arms. Baseline of the same run:
the periods from a state to its command (1 = answered within its own period).

    python bench/bench_estop.py --trials 20
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--trials', type=int, default=20, help='stops per sender QoS')
    args = ap.parse_args(argv)
    from ulel_session.rosenv import ensure_ros_env, reserve_domain_id
    if not os.environ.get('ROS_DOMAIN_ID'):
        os.environ['ROS_DOMAIN_ID'] = str(reserve_domain_id())
    ensure_ros_env()
    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Bool, Float64MultiArray
    from std_srvs.srv import Trigger

    from ulel_control.controller_node import StSmcController
    from ulel_session import config as C
    from ulel_session import graph as G

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    cli = ['--ros-args']
    for f in C.profile_files('paper', 'none', 'classic'):
        cli += ['--params-file', str(f)]
    cli += ['-p', 'session.realtime:=true']
    ctl = StSmcController(context=ctx, cli_args=cli)
    peer = rclpy.create_node('estop_bench_peer', context=ctx)
    dt = ctl.dt
    js_pub = peer.create_publisher(G.message_class(G.JOINT_STATES), G.JOINT_STATES,
                                   G.qos_for(G.JOINT_STATES, True))
    ref_pub = peer.create_publisher(Float64MultiArray, G.REFERENCE,
                                    G.qos_for(G.REFERENCE, True))
    js, r_enc = G.JointStateEncoder(dt), G.REFERENCE_LAYOUT.encoder()
    ref = np.array([[0.6, 0.7], [0.1, 0.1], [0.0, 0.0]])
    state = {'k': 0, 'sent': {}, 'cmd': []}

    def tick():
        k = state['k']
        ref_pub.publish(G.encode_reference(r_enc, k, dt, ref))
        js_pub.publish(js.msg(k, (0.5, 0.6), (0.0, 0.0), (0.0, 0.0)))
        state['sent'][k] = time.monotonic()
        state['k'] = k + 1

    def on_cmd(m):
        k, u = G.decode_torque(m, dt)
        state['cmd'].append((k, bool(np.all(np.asarray(u) == 0.0))))

    peer.create_subscription(Float64MultiArray, G.TORQUE_COMMAND, on_cmd,
                             G.sub_qos(G.TORQUE_COMMAND, True))
    senders = {'transient_local': (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL),
               'topic_pub_default': (ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE),
               'best_effort': (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)}
    stoppers = {}
    for name, (rel, dur) in senders.items():
        n = rclpy.create_node(f'stopper_{name}', context=ctx)
        stoppers[name] = (n, n.create_publisher(Bool, G.ESTOP, QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1, reliability=rel, durability=dur)))
    ex = SingleThreadedExecutor(context=ctx)
    for n in [ctl, peer] + [n for n, _ in stoppers.values()]:
        ex.add_node(n)

    def spin_until(pred, timeout=10.0):
        end = time.monotonic() + timeout
        while not pred() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.001)
        return pred()

    if not spin_until(lambda: ctl.ready and js_pub.get_subscription_count()
                      and all(p.get_subscription_count() for _, p in stoppers.values())):
        sys.exit('bench_estop: the controller did not become ready')
    peer.create_timer(dt, tick)
    rng = np.random.default_rng(0)
    spin_until(lambda: len(state['cmd']) > 50)
    results = {}
    for name, (_, pub) in stoppers.items():
        periods = []
        for _ in range(args.trials):
            k0 = state['k']
            spin_until(lambda k0=k0: state['k'] > k0 + int(rng.integers(5, 25)), 2.0)
            k_pub = state['k'] - 1
            pub.publish(Bool(data=True))
            spin_until(lambda: any(z and k > k_pub for k, z in state['cmd'][-20:]), 2.0)
            zero = [k for k, z in state['cmd'] if z and k > k_pub]
            periods.append(zero[0] - k_pub if zero else float('inf'))
            pub.publish(Bool(data=False))
            spin_until(lambda: not ctl.estop.book.asserted, 2.0)
            ctl._on_rearm(Trigger.Request(), Trigger.Response())
            spin_until(lambda: state['cmd'] and not state['cmd'][-1][1], 2.0)
        results[name] = periods
    done = [k for k, z in state['cmd'] if not z]
    base = sum(1 for k, _ in state['cmd']) / max(1, state['k'])
    print(f'controller e-stop reaction, real time 250 Hz, {args.trials} stops per sender QoS '
          f'(periods from the last state before the stop to the first zero command)')
    for name, p in results.items():
        print(f'  {name:18s} median {statistics.median(p):.0f}  max {max(p):.0f}  '
              f'missed {sum(1 for x in p if x == float("inf"))}')
    print(f'baseline: {len(done)} non-zero commands, {base:.3f} commands per state sent '
          '(1.000 = every state answered)')
    ex.shutdown()
    for n in list(ex.get_nodes()):
        n.destroy_node()
    rclpy.try_shutdown(context=ctx)
    return 0


if __name__ == '__main__':
    sys.exit(main())
