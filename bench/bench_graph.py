"""Lockstep node graph, every node its own process: wall time against two baselines.

    .venv/bin/python bench/bench_graph.py [--duration 100] [--controller adaptive]
        [--scenario paper] [--subject none] [--seed 0] [--record] [--check]
        [--pingpong 10] [--load N] [--recorder-nice NICE]

Runs one lockstep session through the launcher (:func:`ulel_session.launch.session`: the
nodes as the console scripts of the venv, in a ROS domain of their own with localhost
discovery, stopped by PID) and prints the wall time, the speed against real time and each
node's busy time per step (from its final /diagnostics). ``--record`` adds the recorder (the
case ``session.sh`` and ``demo.sh`` run) and prints what it cost. ``--check`` also collects
/torque_command and compares it with ``ulel-batch`` (exact equality).

Baselines, run in the same invocation: the batch loop on the same settings (``batch.run``:
the arithmetic alone) and a plain rclpy lockstep ping-pong between two processes
(``bench/pingpong.py``: the transport's cost of one round trip). Ratios: graph wall / batch
wall, and graph wall per step / ping-pong round trip (a lockstep step needs at least two
dependent hops: state -> command -> state). Figures only, no assertions.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_common import add_session_flags, node_params, session_args  # noqa: E402
from ulel_session.rosenv import ensure_ros_env, reserve_domain_id  # noqa: E402


#: one busy process of ``--load`` (as bench_realtime's)
BUSY = 'import signal, sys\nsignal.signal(signal.SIGINT, lambda *a: sys.exit(0))\nwhile True: pass'


def busy_table(res, names, steps):
    """Print each node's busy time per step from its final /diagnostics."""
    total = 0.0
    for n in names:
        d = res.diagnostics.get(n, {})
        if 'busy_total_s' not in d:          # the recorder reports no busy time
            continue
        busy = float(d['busy_total_s'])
        total += busy if busy == busy else 0.0
        extra = ''
        if n == 'pso_gain_server' and 'compute_time_s.mean' in d:
            extra = f'  (of which PSO search {float(d["compute_time_s.mean"]) * 1e6:.0f} us)'
        print(f'    {n:<22} {busy / max(steps, 1) * 1e6:7.0f} us/step{extra}')
    print(f'    {"sum":<22} {total / max(steps, 1) * 1e6:7.0f} us/step (the nodes overlap on '
          f'{os.cpu_count()} cores; busy time includes publishing, not the executor\'s wake-up)')


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    add_session_flags(ap, duration=100.0)
    how = ap.add_mutually_exclusive_group()
    how.add_argument('--record', action='store_true', help='with the recorder')
    how.add_argument('--check', action='store_true', help='compare /torque_command with batch '
                     '(the data writers wait for the bench\'s reader as for a recorder)')
    ap.add_argument('--pingpong', type=float, default=10.0, help='ping-pong seconds (0: skip)')
    ap.add_argument('--no-compose', action='store_true',
                    help='one process per node (default: two containers, as session.sh)')
    ap.add_argument('--load', type=int, default=0, metavar='N',
                    help='N busy processes (Python spin loops, nice 0) beside the session')
    ap.add_argument('--recorder-nice', type=int, default=None, metavar='NICE',
                    help="the recorder's nice once the session runs (default: the "
                         "launcher's, 19, back to 0 if a writer waits for it)")
    args = ap.parse_args(argv)
    if args.load < 0:
        ap.error('--load: a number of processes >= 0')

    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    import pingpong

    from ulel_session import batch
    from ulel_session import graph as G
    from ulel_session.launch import session
    torques = []

    def listen(node):      # a second reader of /torque_command (raw CDR, cheap), named as
        import rclpy       # the recorder: the start barrier counts its readers by node name
        rec = rclpy.create_node('session_recorder', context=node.context)
        node.executor.add_node(rec)
        rec.create_subscription(G.message_class(G.TORQUE_COMMAND), G.TORQUE_COMMAND,
                                torques.append, G.LOCKSTEP_QOS, raw=True)

    with tempfile.TemporaryDirectory(prefix='bench_graph_') as d:
        # --check: the data writers also wait for this reader (as for a recorder)
        params = node_params(args)
        if args.check:
            params.setdefault('*', {})['expect_recorder'] = True
        s = session(Path(d) / 's', session_args(args), record=args.record, domain_id=domain,
                    listen=listen if args.check else None, node_params=params,
                    compose=not args.no_compose)
        if args.recorder_nice is not None:
            s.LOCKSTEP_NICE = dict(s.LOCKSTEP_NICE, session_recorder=args.recorder_nice)
            s.nice.recorder_boosted = True     # the given nice stays
        from ulel_session.procs import Children
        load = Children(Path(d), dict(os.environ))
        try:
            for i in range(args.load):
                load.spawn(f'busy{i}', [sys.executable, '-c', BUSY], block_signals=False)
            res = s.run()
        finally:
            load.stop(list(load.procs))
        rec_bytes = sum(f.stat().st_size for f in (Path(d) / 's' / 'bag').glob('*')) \
            if args.record else 0
        names = s.plan.nodes
    pd = res.diagnostics.get('plant_sim', {})
    steps = int(pd.get('step', 0))
    wall = float(pd.get('wall_s', 'nan'))
    sim = steps * 0.004
    how_run = ('one process per node' if args.no_compose else
               'in two containers (controller + PSO, plant + reference)')
    print(f'lockstep {args.controller} {args.scenario} {args.duration:g} s, nodes '
          f'{how_run}{", recorded" if args.record else ""}, {os.cpu_count()} cores '
          f'(load average {os.getloadavg()[0]:.1f})')
    print(f'  exit code {res.exit_code} {res.reason}; nodes {res.rc}; --load {args.load}')
    blocked = {n: v.get('publish_blocked') for n, v in res.diagnostics.items()
               if v.get('publish_blocked') not in (None, '0')}
    waits = {n: v.get('publish_wait_s') for n, v in res.diagnostics.items()
             if v.get('publish_wait_s') is not None}
    if args.record:
        print(f'  writers that waited for a reader: {blocked or "none"} (s waited: '
              f'{waits or 0}); recorder nice '
              f'{args.recorder_nice if args.recorder_nice is not None else 19}'
              f'{", raised to 0 when it fell behind" if s.nice.recorder_fell_behind else ""}')
        q = (res.summary or {}).get('quality') or {}
        print(f'  recording: complete {q.get("complete")}, missing samples '
              f'{q.get("missing_samples")}')
    print(f'  steps {steps}, session wall {wall:.2f} s (from the start barrier), launch to end '
          f'{res.wall_s:.2f} s, {sim / wall:.2f}x real time, '
          f'{wall / max(steps, 1) * 1e6:.0f} us per step')
    print('  busy time per step by node (data callbacks, wall):')
    busy_table(res, names, steps)
    if args.record:
        r = res.diagnostics.get('session_recorder', {})
        print(f'  recorder: bag {rec_bytes / 1e6:.1f} MB'
              + (f', busy {float(r["busy_total_s"]) / max(steps, 1) * 1e6:.0f} us/step'
                 if 'busy_total_s' in r else ''))

    cfg = batch.session_config(args.scenario, args.controller, args.subject, args.duration,
                               args.seed)
    tr, bwall = batch.run(cfg)
    print(f'  baseline, batch loop (same settings, this process): {bwall:.2f} s; graph / batch '
          f'{wall / bwall:.1f}x')
    if args.pingpong > 0:
        pp = pingpong.run('lockstep', args.pingpong, domain)
        rt = pp['rtt_mean']
        print(f'  baseline, plain rclpy lockstep ping-pong (2 processes, reliable keep-all): '
              f'{pp["received"] / pp["wall_s"]:.0f} round trips/s, mean {rt * 1e6:.0f} us; '
              f'graph per step / round trip {wall / max(steps, 1) / rt:.2f}x')
    if args.check:
        import numpy as np
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import Float64MultiArray
        u = np.array([G.decode_torque(deserialize_message(b, Float64MultiArray), 0.004)[1]
                      for b in torques]).reshape(-1, 2)
        same = u.shape == tr.u.shape and np.array_equal(u, tr.u)
        print(f'  /torque_command equals ulel-batch exactly: {same} ({len(u)} steps)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
