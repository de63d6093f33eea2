"""Real-time node graph at 250 Hz, every node its own process, against a plain rclpy round trip.

    .venv/bin/python bench/bench_realtime.py [--duration 60] [--controller adaptive]
        [--pingpong 20]

1. A plain rclpy ping-pong between two processes (same message size, QoS and executor as
   the graph): the pinger publishes on a 250 Hz wall timer, the ponger echoes; round-trip
   time and the pinger's timer jitter. This is the transport's own cost on this machine.
2. The graph in real time (``session.realtime: true``) for ``--duration`` s: from the
   plant's final /diagnostics, p99 period jitter, missed deadlines (no command for a sample
   at its tick), late commands, watchdog trips, state-to-command latency (publish of
   /joint_states(k) to arrival of /torque_command(k), matched by step); the controller's
   and the PSO server's figures; CPU per node (psutil, user + system over the session).

Prints figures and the graph/transport ratios; no assertions. Children run in a ROS domain
of their own with localhost discovery and are stopped by PID in a ``finally``.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from ulel_session.rosenv import ensure_ros_env, reserve_domain_id, ros_env  # noqa: E402

NODES = ('plant_sim', 'reference_generator', 'st_smc_controller', 'pso_gain_server')


# ----------------------------------------------------------------------- ping-pong roles

def _executor():
    if os.environ.get('ULEL_EXECUTOR', 'events') == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor()


def pingpong_role(role: str, duration: float, out: str | None):
    """``ping``: 250 Hz timer, measures round trips; ``pong``: echoes."""
    from rclpy.executors import ExternalShutdownException
    try:
        _pingpong(role, duration, out)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def _pingpong(role, duration, out):
    ensure_ros_env()
    import numpy as np
    import rclpy
    from std_msgs.msg import Float64MultiArray

    from ulel_session import graph as G
    rclpy.init()
    node = rclpy.create_node(f'bench_{role}')
    ex = _executor()
    ex.add_node(node)
    enc = G.TORQUE_LAYOUT.encoder()
    if role == 'pong':
        pub = node.create_publisher(Float64MultiArray, '/bench/pong', G.REALTIME_PUB_QOS)
        node.create_subscription(Float64MultiArray, '/bench/ping', pub.publish,
                                 G.REALTIME_LATEST_QOS)
        end = time.monotonic() + duration
        try:
            while time.monotonic() < end and rclpy.ok():
                ex.spin_once(timeout_sec=0.1)
        finally:
            node.destroy_node()
            rclpy.try_shutdown()
        return
    pub = node.create_publisher(Float64MultiArray, '/bench/ping', G.REALTIME_PUB_QOS)
    n_max = int(duration * 250) + 10
    sent = np.full(n_max, np.nan)
    rtt = []
    ticks = []
    state = {'k': 0, 'go': False}

    def on_pong(msg):
        k = int(msg.data[0])
        if 0 <= k < n_max and np.isfinite(sent[k]):
            rtt.append(time.perf_counter() - sent[k])

    node.create_subscription(Float64MultiArray, '/bench/pong', on_pong, G.REALTIME_LATEST_QOS)

    def tick():
        now = time.perf_counter()
        if not state['go']:
            return
        ticks.append(now)
        k = state['k']
        if k >= n_max:
            return
        sent[k] = now
        pub.publish(G.encode_torque(enc, k, 0.004, (0.0, 0.0)))
        state['k'] = k + 1

    node.create_timer(0.004, tick)
    t0 = time.monotonic()
    try:
        while rclpy.ok() and pub.get_subscription_count() < 1 and time.monotonic() - t0 < 20:
            ex.spin_once(timeout_sec=0.05)
        t1 = time.monotonic() + 0.5
        while time.monotonic() < t1:
            ex.spin_once(timeout_sec=0.05)
        state['go'] = True
        end = time.monotonic() + duration
        while time.monotonic() < end and rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    jit = np.abs(np.diff(np.array(ticks)) - 0.004)
    r = np.array(rtt)
    res = {'sent': state['k'], 'received': len(r),
           'rtt_p50': float(np.percentile(r, 50)) if len(r) else float('nan'),
           'rtt_p99': float(np.percentile(r, 99)) if len(r) else float('nan'),
           'jitter_p99': float(np.percentile(jit, 99)) if len(jit) else float('nan')}
    import json
    Path(out).write_text(json.dumps(res))


def run_pingpong(duration, env, domain):
    import json
    out = f'/tmp/bench_rt_{domain}_pingpong.json'
    me = [sys.executable, __file__]
    procs = {}
    try:
        procs['pong'] = subprocess.Popen(me + ['--role', 'pong', '--role-duration',
                                               str(duration + 25)], env=env)
        procs['ping'] = subprocess.Popen(me + ['--role', 'ping', '--role-duration',
                                               str(duration), '--out', out], env=env)
        procs['ping'].wait(timeout=duration + 60)
    finally:
        from bench_graph import stop_all
        stop_all(procs)
    return json.loads(Path(out).read_text())


# ----------------------------------------------------------------------- the graph

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--controller', default='adaptive')
    ap.add_argument('--scenario', default='paper')
    ap.add_argument('--subject', default='none')
    ap.add_argument('--pingpong', type=float, default=20.0, help='ping-pong seconds (0: skip)')
    ap.add_argument('--role', help=argparse.SUPPRESS)
    ap.add_argument('--role-duration', type=float, help=argparse.SUPPRESS)
    ap.add_argument('--out', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role:
        return pingpong_role(args.role, args.role_duration, args.out) or 0

    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    env = ros_env(domain)
    import numpy as np
    import psutil

    from bench_graph import node_cmd, stop_all
    from ulel_session import config as C
    from ulel_session.warmup import warm
    warm()
    print(f'real time, {args.controller} {args.scenario}, {os.cpu_count()} cores, executor '
          f'{os.environ.get("ULEL_EXECUTOR", "events")}', flush=True)
    pp = None
    if args.pingpong > 0:
        pp = run_pingpong(args.pingpong, env, domain)
        print(f'  plain rclpy ping-pong, 2 processes, 250 Hz, {args.pingpong:g} s: '
              f'{pp["received"]}/{pp["sent"]} round trips, RTT p50 {pp["rtt_p50"] * 1e3:.3f} ms '
              f'p99 {pp["rtt_p99"] * 1e3:.3f} ms, timer jitter p99 '
              f'{pp["jitter_p99"] * 1e3:.3f} ms', flush=True)

    files = C.profile_files(args.scenario, args.subject, args.controller)
    sets = {'session.duration': float(args.duration), 'session.realtime': 'true',
            'exit_on_done': 'true'}
    names = [n for n in NODES if n != 'pso_gain_server' or args.controller == 'adaptive']

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    from ulel_session import graph as G
    rclpy.init()
    node = rclpy.create_node('bench_realtime')
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    diag = {}
    node.create_subscription(DiagnosticArray, G.DIAGNOSTICS,
                             lambda m: diag.update(G.diagnostics_values(m)), G.DIAGNOSTICS_QOS)
    procs, logs, cpu = {}, {}, {}
    try:
        for n in names:
            logs[n] = open(f'/tmp/bench_rt_{domain}_{n}.log', 'w')
            procs[n] = subprocess.Popen(node_cmd(n, files, sets), env=env, stdout=logs[n],
                                        stderr=subprocess.STDOUT)
        ps = {n: psutil.Process(p.pid) for n, p in procs.items()}
        started = None
        last_sample = 0.0
        while procs['plant_sim'].poll() is None:
            ex.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if started is None and diag.get('plant_sim', {}).get('started') == 'True':
                started = now
                cpu0 = {n: _cpu(p) for n, p in ps.items()}
                t_cpu0 = now
            if started is not None and now - last_sample > 0.5:
                last_sample = now
                for n, p in ps.items():
                    c = _cpu(p)
                    if c is not None:
                        cpu[n] = (now - t_cpu0, c - (cpu0[n] or 0.0))
        end = time.monotonic() + 5
        while time.monotonic() < end and any(p.poll() is None for p in procs.values()):
            ex.spin_once(timeout_sec=0.05)
        rc = {n: p.poll() for n, p in procs.items()}
    finally:
        stop_all(procs)
        for f in logs.values():
            f.close()
    for _ in range(10):
        ex.spin_once(timeout_sec=0.01)
    node.destroy_node()
    rclpy.try_shutdown()

    p = diag.get('plant_sim', {})
    f = lambda d, k: float(d.get(k, 'nan'))  # noqa: E731
    ticks = int(p.get('step', 0))
    misses = int(p.get('deadline_misses', 0))
    print(f'  graph, {args.duration:g} s at 250 Hz, exit codes {rc}')
    print(f'    plant: {ticks} samples, period jitter p99 {f(p, "period_jitter_s.p99") * 1e3:.3f}'
          f' ms (max {f(p, "period_jitter_s.max") * 1e3:.3f}), deadline misses {misses} '
          f'({100.0 * misses / max(ticks, 1):.3f} %), late commands {p.get("late_commands")}, '
          f'watchdog trips {p.get("watchdog_trips")}')
    lat99 = f(p, 'latency_s.p99')
    print(f'    state-to-command latency p50 {f(p, "latency_s.p50") * 1e3:.3f} ms, p99 '
          f'{lat99 * 1e3:.3f} ms, max {f(p, "latency_s.max") * 1e3:.3f} ms '
          f'({p.get("latency_s.count")} matched)')
    c = diag.get('st_smc_controller', {})
    ctl_jit = f(c, 'state_period_s.p99') - 0.004
    print(f'    controller: state period p99 {f(c, "state_period_s.p99") * 1e3:.3f} ms, gains '
          f'late {c.get("gains_late")}, held {c.get("gains_held")}, reference late '
          f'{c.get("reference_late")}')
    if 'pso_gain_server' in diag:
        s = diag['pso_gain_server']
        print(f'    pso: search p50 {f(s, "compute_time_s.p50") * 1e6:.0f} us, p99 '
              f'{f(s, "compute_time_s.p99") * 1e6:.0f} us, skipped states '
              f'{s.get("skipped_states")}')
    print('    CPU per node (user + system over the session):')
    for n in names:
        if n in cpu:
            wall, used = cpu[n]
            print(f'      {n:<22} {100.0 * used / max(wall, 1e-9):5.1f} % of one core')
    if pp is not None:
        print(f'    ratio to the plain round trip: latency p99 {lat99 / pp["rtt_p99"]:.2f}x, '
              f'p50 {f(p, "latency_s.p50") / pp["rtt_p50"]:.2f}x; period jitter p99 '
              f'{f(p, "period_jitter_s.p99") / pp["jitter_p99"]:.2f}x the bare timer\'s; '
              f'controller state-period jitter p99 {ctl_jit * 1e3:.3f} ms')
    return 0


def _cpu(p):
    try:
        t = p.cpu_times()
        return t.user + t.system
    except Exception:
        return None


if __name__ == '__main__':
    sys.exit(main())
