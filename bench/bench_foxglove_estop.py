"""E-stop from a Foxglove WebSocket client through ``live_view``, real time.

One process, one executor: a real-time plant_sim (250 Hz), st_smc_controller (classic),
reference_generator and live_view (the operator's console, port 0), plus a Foxglove
WebSocket client (``websockets``, the foxglove.websocket.v1 protocol, as the Foxglove app
speaks it) that advertises /estop (std_msgs/msg/Bool, json) and, to show the allowlist, a
/torque_command channel too. Each trial waits a random 5-25 samples, then the client sends
``{"data": true}`` on /estop; measured: the periods from the last state the plant published
before the stop (state ``k0``) to the first state whose effort (the torque applied over the
sample before it) is zero: 1 = the very next state reports zero torque, i.e. the torque was
zero within one period; and the wall time from the client's send to the tick that first
applied zero torque, in periods. Then the client sends false and the plant and controller
are re-armed over their ``~/rearm``. Between trials the client's /torque_command (a torque
of its own signature) is sent too: none may be applied. Baselines of the same run: the same
trials with the stop published by a plain rclpy writer of the same process (``ros2 topic
pub``'s default QoS) instead of the client, interleaved; and ``bench/pingpong.py``'s plain
rclpy 250 Hz ping-pong (two processes) before and after the trials.

    python bench/bench_foxglove_estop.py [--trials 20] [--pingpong 10] [--rt-thread]

Figures are wall-clock real time and depend on load: say the machine's load with them.
Every node is destroyed and the pingpong children stopped by PID at the end.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

import numpy as np  # noqa: E402

#: the client's /torque_command: a torque no controller gives (inside the limits)
ROGUE = [13.125, -7.375]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--trials', type=int, default=20)
    ap.add_argument('--pingpong', type=float, default=10.0, help='s of baseline (0: none)')
    ap.add_argument('--rt-thread', action='store_true', help='plant tick on its SCHED_FIFO '
                    'thread (rt.thread) instead of the executor timer')
    args = ap.parse_args(argv)
    from ulel_session.rosenv import ensure_ros_env, reserve_domain_id
    if not os.environ.get('ROS_DOMAIN_ID'):
        os.environ['ROS_DOMAIN_ID'] = str(reserve_domain_id())
    ensure_ros_env()
    import pingpong
    domain = int(os.environ['ROS_DOMAIN_ID'])
    print(f'Foxglove e-stop bench: {args.trials} trials, {os.cpu_count()} cores (load '
          f'average {os.getloadavg()[0]:.1f})', flush=True)
    pp = [pingpong.run('realtime', args.pingpong, domain)] if args.pingpong > 0 else []

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger
    from websockets.sync.client import connect

    from bench_authority import realtime_graph, record_applied, spinner
    from ulel_session import foxglove_client as FC
    from ulel_session import graph as G
    from ulel_session.live_node import LiveView

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    plant, ctl, ref = realtime_graph(ctx, 3600.0, args.rt_thread)
    live = LiveView(context=ctx, parameter_overrides=[Parameter('port', value=0),
                                                      Parameter('wait_ready', value=False)])
    probe = rclpy.create_node('foxglove_estop_probe', context=ctx)
    nodes = [plant, ctl, ref, live, probe]
    for n in nodes:
        ex.add_node(n)
    applied, walls = [], []                     # (k, u) and wall time of every sample
    direct = probe.create_publisher(Bool, G.ESTOP, 10)   # `ros2 topic pub`'s QoS
    spin_until = spinner(ex, 0.002)

    stack = contextlib.ExitStack()
    res = {'foxglove': ([], []), 'rclpy': ([], [])}      # (periods, wall periods)
    rogue_applied, refused_rearms = 0, 0
    try:
        if not spin_until(lambda: plant.started and plant.plant is not None, 60.0):
            sys.exit(f'bench_foxglove_estop: the plant did not start: {plant.status_message}')
        record_applied(plant, applied, walls)
        ws = stack.enter_context(connect(live.url, subprotocols=FC.SUBPROTOCOLS))
        FC.advertise(ws, {1: (G.ESTOP, 'std_msgs/msg/Bool'),
                         2: (G.TORQUE_COMMAND, 'std_msgs/msg/Float64MultiArray')})
        if not spin_until(lambda: live.console.estop_pub.get_subscription_count() >= 2
                          and direct.get_subscription_count() >= 2 and plant.k > 250):
            sys.exit('bench_foxglove_estop: live_view\'s /estop writer is not matched')
        rearm = [probe.create_client(Trigger, f'/{n}/rearm') for n in (G.PLANT, G.CONTROLLER)]
        rng = np.random.default_rng(0)
        for trial in range(2 * args.trials):
            via = 'foxglove' if trial % 2 == 0 else 'rclpy'
            k_wait = plant.k + int(rng.integers(5, 25))
            n_rogue = len(applied)
            while plant.k < k_wait:
                ws.send(FC.client_message(2, {'data': ROGUE}))   # refused by live_view
                spin_until(lambda: False, float(rng.uniform(0.001, 0.004)))
            rogue_applied += sum(1 for _, u in applied[n_rogue:]
                                 if np.allclose(u, ROGUE, rtol=0, atol=1e-9))
            # the executor (and the plant's timer) is this thread: no state comes between
            k0 = plant.k
            n0 = len(applied)
            t_send = time.monotonic()
            if via == 'foxglove':
                ws.send(FC.client_message(1, {'data': True}))
            else:
                direct.publish(Bool(data=True))
            periods, wall = res[via]
            if not spin_until(lambda: any(np.all(u == 0) for _, u in applied[n0:]), 5.0):
                periods.append(float('inf'))
            else:
                i = next(i for i in range(n0, len(applied)) if np.all(applied[i][1] == 0))
                periods.append(applied[i][0] + 1 - k0)
                wall.append((walls[i] - t_send) / plant.dt)
            if via == 'foxglove':
                ws.send(FC.client_message(1, {'data': False}))
            else:
                direct.publish(Bool(data=False))
            spin_until(lambda: not plant.estop.book.asserted, 5.0)
            for cli in rearm:
                for _ in range(50):             # a late duplicate may still assert
                    fut = cli.call_async(Trigger.Request())
                    spin_until(fut.done)
                    if fut.done() and fut.result().success:
                        break
                    refused_rearms += 1
                    spin_until(lambda: False, 0.05)
            spin_until(lambda: plant.sup.mode.value == 'running', 5.0)
        c = live.console.counts
    finally:
        stack.close()
        ex.shutdown()
        for n in nodes:
            if hasattr(n, 'close'):
                n.close()
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
    if args.pingpong > 0:
        pp.append(pingpong.run('realtime', args.pingpong, domain))
    print(f'e-stop reaction, real time 250 Hz '
          f'({"tick thread" if args.rt_thread else "executor timer"}), {args.trials} trials '
          f'each: periods from the last state before the stop to the first state with zero '
          f'torque (1 = within one period); wall from the send to the zero tick (periods)')
    ok = True
    for via, (periods, wall) in res.items():
        fin = [p for p in periods if p != float('inf')]
        ok = ok and bool(fin) and len(fin) == len(periods)
        name = ('Foxglove client -> live_view' if via == 'foxglove'
                else 'baseline: rclpy writer (ros2 topic pub QoS)')
        print(f'  {name:44s} states: median {statistics.median(fin) if fin else "-"}, max '
              f'{max(fin) if fin else "-"}, within one period {sum(1 for p in fin if p <= 1)}'
              f'/{len(periods)}, missed {len(periods) - len(fin)}; wall: median '
              f'{statistics.median(wall) if wall else float("nan"):.2f}, max '
              f'{max(wall) if wall else float("nan"):.2f}; states {periods}')
    fin = [p for p in res['foxglove'][0] if p != float('inf')]
    print(f'  console: estops forwarded {c["estops_forwarded"]}, refused channels '
          f'{c["refused_channels"]}, refused messages {c["refused_messages"]}; rogue samples '
          f'applied {rogue_applied}; re-arm retries {refused_rearms}')
    for i, r in enumerate(pp):
        print(f'  baseline {"before" if i == 0 else "after"}: plain rclpy ping-pong 250 Hz '
              f'RTT p50 {r["rtt_p50"] * 1e3:.3f} ms, p99 {r["rtt_p99"] * 1e3:.3f} ms '
              f'({r["received"]}/{r["sent"]})')
    print(f'  load average after: {os.getloadavg()[0]:.1f}')
    return 0 if ok and max(fin) <= 1 and not rogue_applied else 3


if __name__ == '__main__':
    sys.exit(main())
