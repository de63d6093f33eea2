"""Lockstep node graph, every node its own process: wall time and per-step time by node.

    .venv/bin/python bench/bench_graph.py [--duration 100] [--controller adaptive]
        [--scenario paper] [--subject none] [--seed 0] [--check]

Starts plant_sim, reference_generator, st_smc_controller and (adaptive) pso_gain_server as
separate processes (the console scripts in the venv, ``--ros-args --params-file ...``) in a
ROS domain of its own with localhost discovery, waits for the plant to end the session,
and prints the wall time, the speed against real time, and each node's busy time per step
(from its final /diagnostics). ``--check`` also records /torque_command and compares it with
``ulel-batch`` (exact equality). Every child is stopped by PID in a ``finally``. Figures
only, no assertions.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ulel_session.rosenv import ensure_ros_env, reserve_domain_id, ros_env  # noqa: E402

NODES = ('plant_sim', 'reference_generator', 'st_smc_controller', 'pso_gain_server')


def bin_dir() -> Path:
    return Path(sys.executable).parent


def node_cmd(name, files, sets):
    cmd = [str(bin_dir() / name), '--ros-args']
    for f in files:
        cmd += ['--params-file', str(f)]
    for k, v in sets.items():
        cmd += ['-p', f'{k}:={v}']
    return cmd


def stop_all(procs, grace=5.0):
    """SIGINT every child still running, then SIGTERM, then SIGKILL; by PID only."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        alive = [p for p in procs.values() if p.poll() is None]
        if not alive:
            return
        for p in alive:
            p.send_signal(sig)
        end = time.monotonic() + grace
        while time.monotonic() < end and any(p.poll() is None for p in alive):
            time.sleep(0.05)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=100.0)
    ap.add_argument('--controller', default='adaptive')
    ap.add_argument('--scenario', default='paper')
    ap.add_argument('--subject', default='none')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--check', action='store_true', help='compare /torque_command with batch')
    args = ap.parse_args(argv)

    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    env = ros_env(domain)

    from ulel_session import batch
    from ulel_session import config as C
    from ulel_session.warmup import warm
    warm()                                   # numba cache filled before the children start
    files = C.profile_files(args.scenario, args.subject, args.controller)
    sets = {'session.duration': float(args.duration), 'session.seed': int(args.seed),
            'exit_on_done': 'true'}
    names = [n for n in NODES if n != 'pso_gain_server' or args.controller == 'adaptive']

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    from ulel_session import graph as G

    rclpy.init()
    node = rclpy.create_node('bench_graph')
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    diag = {}
    node.create_subscription(
        DiagnosticArray, G.DIAGNOSTICS,
        lambda m: diag.update(G.diagnostics_values(m)), G.DIAGNOSTICS_QOS)
    torques = []
    node_sets = dict(sets)
    if args.check:   # a recorder-like reader of every data topic (raw CDR, cheap)
        for topic in G.DATA_TOPICS:
            cls = G.message_class(topic)
            store = torques if topic == G.TORQUE_COMMAND else []
            node.create_subscription(cls, topic, store.append, G.LOCKSTEP_QOS, raw=True)
        node_sets['expect_recorder'] = 'true'   # the writers wait for these subscriptions
    procs = {}
    logs = {}
    try:
        t_launch = time.perf_counter()
        for n in names:
            logs[n] = open(f'/tmp/bench_graph_{domain}_{n}.log', 'w')
            procs[n] = subprocess.Popen(node_cmd(n, files, node_sets), env=env,
                                        stdout=logs[n], stderr=subprocess.STDOUT)
        plant = procs['plant_sim']
        while plant.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        t_end = time.perf_counter()
        end = time.monotonic() + 5.0
        while time.monotonic() < end and any(p.poll() is None for p in procs.values()):
            ex.spin_once(timeout_sec=0.05)
        rc = {n: p.poll() for n, p in procs.items()}
    finally:
        stop_all(procs)
        for f in logs.values():
            f.close()
    for _ in range(20):
        ex.spin_once(timeout_sec=0.01)

    pd = diag.get('plant_sim', {})
    steps = int(pd.get('step', 0))
    wall = float(pd.get('wall_s', 'nan'))
    sim = steps * 0.004
    print(f'lockstep {args.controller} {args.scenario} {args.duration:g} s, nodes as separate '
          f'processes, {os.cpu_count()} cores')
    print(f'  exit codes: {rc}')
    print(f'  steps {steps}, session wall {wall:.2f} s (from the start barrier), launch to end '
          f'{t_end - t_launch:.2f} s, {sim / wall:.2f}x real time, '
          f'{wall / max(steps, 1) * 1e6:.0f} us per step')
    print('  busy time per step by node (data callbacks, wall):')
    total = 0.0
    for n in names:
        d = diag.get(n, {})
        busy = float(d.get('busy_total_s', 'nan'))
        total += busy
        extra = ''
        if n == 'pso_gain_server' and 'compute_time_s.mean' in d:
            extra = f'  (of which PSO search {float(d["compute_time_s.mean"]) * 1e6:.0f} us)'
        print(f'    {n:<22} {busy / max(steps, 1) * 1e6:7.0f} us/step{extra}')
    print(f'    {"sum":<22} {total / max(steps, 1) * 1e6:7.0f} us/step (the nodes overlap on '
          f'{os.cpu_count()} cores; busy time includes publishing, not the executor\'s wake-up)')
    if args.check:
        import numpy as np
        cfg = batch.session_config(args.scenario, args.controller, args.subject,
                                   args.duration, args.seed)
        tr, bwall = batch.run(cfg)
        from rclpy.serialization import deserialize_message
        u = np.array([G.decode_torque(deserialize_message(b, Float64MultiArray), 0.004)[1]
                      for b in torques]).reshape(-1, 2)
        same = u.shape == tr.u.shape and np.array_equal(u, tr.u)
        print(f'  /torque_command equals ulel-batch exactly: {same} ({len(u)} steps; batch '
              f'loop {bwall:.2f} s)')
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
