"""Real-time node graph at 250 Hz, every node its own process, against two baselines.

    .venv/bin/python bench/bench_realtime.py [--duration 60] [--controller adaptive]
        [--pingpong 20] [--load N] [--record] [--bridge virtual] [--flood HZ]

1. Baseline: a plain rclpy ping-pong between two processes (``bench/pingpong.py``, same
   message size, QoS and executor as the graph): the pinger publishes on a 250 Hz wall timer,
   the ponger echoes; round-trip time and the pinger's timer jitter: the transport's own cost.
2. Baseline: the batch loop on the same settings (``batch.run``): the arithmetic of a sample.
3. The graph in real time through the launcher (:func:`ulel_session.launch.session`) for
   ``--duration`` s, with ``--load N`` busy processes beside it (each a Python spin loop,
   started before the graph and ended by PID after it: a browser and a plotter on a lab PC):
   from the plant's final /diagnostics, p99 period jitter, missed deadlines, late commands,
   watchdog trips, state-to-command latency; the controller's and the PSO server's figures;
   CPU per node (psutil, user + system over the session); the launcher's verdict.

4. ``--flood HZ``: the same session again with a rogue process publishing /torque_command
   at ``HZ`` (default QoS of ``ros2 topic pub``: reliable, volatile, keep last 10; 30 N m on
   both joints) from the plant's start to the end: the plant's period jitter p99 with and
   without the flood, and the rogue samples refused. With the default ``writer_policy``
   (go_safe) the plant latches its safe state at the first rogue sample (that run ends with
   exit code 3, as it should) and keeps ticking: its loop is what is measured.

Prints figures and the ratios graph / ping-pong (latency, jitter) and graph CPU per sample /
batch-loop time per sample; no assertions. Every child runs in a ROS domain of its own with
localhost discovery and is stopped by PID.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_common import add_session_flags, node_params, session_args  # noqa: E402
from ulel_session.rosenv import ensure_ros_env, reserve_domain_id  # noqa: E402

BUSY = 'import signal, sys\nsignal.signal(signal.SIGINT, lambda *a: sys.exit(0))\nwhile True: pass'

#: the rogue of ``--flood``: /torque_command at argv[1] Hz, the ros2 CLI's default QoS
FLOOD = """
import signal, sys, time
import rclpy
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray
sys.path.insert(0, sys.argv[2])
from ulel_session import wire as W
stop = []
signal.signal(signal.SIGINT, lambda *a: stop.append(1))
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('rogue_flood')
pub = node.create_publisher(Float64MultiArray, W.TORQUE_COMMAND, QoSProfile(depth=10))
enc = W.TORQUE_LAYOUT.encoder(raw=True)
period = 1.0 / float(sys.argv[1])
t = time.monotonic()
k = 0
while not stop:
    pub.publish(W.encode_torque(enc, k, 0.004, (30.0, 30.0)))
    k += 1
    t += period
    d = t - time.monotonic()
    if d > 0:
        time.sleep(d)
    else:
        t = time.monotonic()
print('sent', k, flush=True)
node.destroy_node()
rclpy.try_shutdown()
"""


class CpuSampler:
    """``poll`` of the session: CPU seconds per node from the plant's start on."""

    def __init__(self):
        self.ps, self.cpu0, self.cpu, self.t0 = {}, {}, {}, None

    def __call__(self, session):
        import psutil
        now = time.monotonic()
        plant = session.listener.values.get(session.plant, {})
        if self.t0 is None:
            if plant.get('started') != 'True':
                return
            self.t0 = now
            for n, pid in session.children.pids().items():
                try:
                    self.ps[n] = psutil.Process(pid)
                    self.cpu0[n] = _cpu(self.ps[n])
                except psutil.Error:
                    pass
            return
        for n, p in self.ps.items():
            c = _cpu(p)
            if c is not None and self.cpu0.get(n) is not None:
                self.cpu[n] = (now - self.t0, c - self.cpu0[n])


def _cpu(p):
    try:
        t = p.cpu_times()
        return t.user + t.system
    except Exception:
        return None


class _Flood:
    """The ``--flood`` rogue: a child started when the plant runs (a session ``poll``)."""

    def __init__(self, children, hz: float):
        self.children, self.hz, self.started = children, hz, False

    def __call__(self, session):
        if not self.started and session.listener.values.get(session.plant, {}).get(
                'started') == 'True':
            self.started = True
            self.children.spawn('rogue_flood', [sys.executable, '-c', FLOOD, repr(self.hz),
                                                str(ROOT)], block_signals=False)

    def stop(self):
        if self.started:
            self.children.stop(['rogue_flood'])

    def sent(self) -> str:
        tail = self.children.tail('rogue_flood') if self.started else ''
        return (tail.strip().splitlines() or ['not started'])[-1]


def _session(args, d, name, domain, extra, also=None):
    """One real-time session through the launcher; ``(result, session, cpu sampler)``."""
    from ulel_session.launch import session
    cpu = CpuSampler()

    def poll(session):
        cpu(session)
        if also is not None:
            also(session)
    s = session(Path(d) / name, session_args(args, realtime=True) + extra,
                record=args.record, bridge=args.bridge, domain_id=domain, poll=poll,
                node_params=node_params(args))
    return s.run(), s, cpu


def figures(args, s, res, cpu, pp, batch):
    """Print a session's figures (and the baselines' ratios when given)."""
    names = s.plan.nodes
    plant = s.plant
    p = res.diagnostics.get(plant, {})
    f = lambda dd, k: float(dd.get(k, 'nan'))  # noqa: E731
    ticks = int(p.get('steps', p.get('step', 0)))
    misses = int(p.get('deadline_misses', 0))
    print(f'  graph, {args.duration:g} s at 250 Hz, exit code {res.exit_code} '
          f'{res.reason}; nodes {res.rc}')
    if res.warnings:
        print(f'    launcher: DEGRADED run: {"; ".join(res.warnings)}')
    print(f'    {plant}: {ticks} samples, period jitter p99 '
          f'{f(p, "period_jitter_s.p99") * 1e3:.3f} ms (max {f(p, "period_jitter_s.max") * 1e3:.3f}'
          f' at step {p.get("period_jitter_s.max_at_step")}), deadline misses {misses} ({100.0 * misses / max(ticks, 1):.3f} %), late commands '
          f'{p.get("late_commands")}, watchdog trips {p.get("watchdog_trips")}, holds '
          f'{p.get("watchdog_holds")}')
    lat99 = f(p, 'latency_s.p99')
    print(f'    state-to-command latency p50 {f(p, "latency_s.p50") * 1e3:.3f} ms, p99 '
          f'{lat99 * 1e3:.3f} ms, max {f(p, "latency_s.max") * 1e3:.3f} ms at step '
          f'{p.get("latency_s.max_at_step")} '
          f'({p.get("latency_s.count")} matched)')
    if plant == 'hardware_bridge':              # the bridge's own cycle and gap policy
        print('    bridge: ' + ', '.join(f'{k} {p.get("bridge." + k)}' for k in (
            'gaps', 'gap_max_ms', 'limp_entries', 'limp_cycles', 'overruns', 'safe_entries',
            'safe', 'tick_max_ms', 'latency_max_ms')) + f'; reason {p.get("bridge.reason")!r}')
    c = res.diagnostics.get('st_smc_controller', {})
    print(f'    controller: state period p99 {f(c, "state_period_s.p99") * 1e3:.3f} ms, gains '
          f'late {c.get("gains_late")}, held {c.get("gains_held")}, reference late '
          f'{c.get("reference_late")}')
    if 'pso_gain_server' in res.diagnostics:
        g = res.diagnostics['pso_gain_server']
        print(f'    pso: search p50 {f(g, "compute_time_s.p50") * 1e6:.0f} us, p99 '
              f'{f(g, "compute_time_s.p99") * 1e6:.0f} us, skipped states '
              f'{g.get("skipped_states")}')
    print('    CPU per node (user + system over the session):')
    used_total = 0.0
    for n in names:
        if n in cpu.cpu:
            wall, used = cpu.cpu[n]
            used_total += used / max(wall, 1e-9)       # cores busy on average
            print(f'      {n:<22} {100.0 * used / max(wall, 1e-9):5.1f} % of one core')
    if batch is None:
        return
    cfg = batch.session_config(args.scenario, args.controller, args.subject, args.duration)
    _, bwall = batch.run(cfg)
    n_b = int(round(args.duration / cfg['session']['dt']))
    per_sample = used_total * cfg['session']['dt']    # CPU s of all nodes per 4 ms sample
    print(f'  baseline, batch loop (same settings, this process): {bwall / n_b * 1e6:.1f} us per '
          f'sample; graph CPU per sample {per_sample * 1e6:.0f} us (all nodes): '
          f'{per_sample / (bwall / n_b):.1f}x the arithmetic')
    if pp is not None:
        print(f'  ratio to the plain round trip: latency p99 {lat99 / pp["rtt_p99"]:.2f}x, '
              f'p50 {f(p, "latency_s.p50") / pp["rtt_p50"]:.2f}x; period jitter p99 '
              f'{f(p, "period_jitter_s.p99") / pp["jitter_p99"]:.2f}x the bare timer\'s')


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    add_session_flags(ap, duration=60.0, seed=False)
    ap.add_argument('--pingpong', type=float, default=20.0, help='ping-pong seconds (0: skip)')
    ap.add_argument('--load', type=int, default=0, metavar='N',
                    help='N busy processes beside the graph')
    ap.add_argument('--record', action='store_true', help='with the recorder')
    ap.add_argument('--bridge', choices=('virtual',), help='hardware_bridge, virtual drives')
    ap.add_argument('--flood', type=float, default=0.0, metavar='HZ',
                    help='then the same session with a rogue /torque_command writer at HZ')
    args = ap.parse_args(argv)
    if args.load < 0:
        ap.error('--load: a number of processes >= 0')

    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    import pingpong

    from ulel_session import batch
    from ulel_session.procs import Children
    from ulel_session.rosenv import ros_env
    print(f'real time, {args.controller} {args.scenario}, {os.cpu_count()} cores, executor '
          f'{os.environ.get("ULEL_EXECUTOR", "events")}, --load {args.load} (load average '
          f'{os.getloadavg()[0]:.1f} before)', flush=True)
    with tempfile.TemporaryDirectory(prefix='bench_rt_') as d:
        load = Children(Path(d), ros_env(domain))
        try:
            for i in range(args.load):
                load.spawn(f'busy{i}', [sys.executable, '-c', BUSY], block_signals=False)
            pp = None
            if args.pingpong > 0:
                pp = pingpong.run('realtime', args.pingpong, domain)
                print(f'  plain rclpy ping-pong, 2 processes, 250 Hz, {args.pingpong:g} s: '
                      f'{pp["received"]}/{pp["sent"]} round trips, RTT p50 '
                      f'{pp["rtt_p50"] * 1e3:.3f} ms p99 {pp["rtt_p99"] * 1e3:.3f} ms, timer '
                      f'jitter p99 {pp["jitter_p99"] * 1e3:.3f} ms', flush=True)
            extra = []
            res, s, cpu = _session(args, d, 's', domain, extra)
            figures(args, s, res, cpu, pp, batch)
            if args.flood:
                rogue = _Flood(load, args.flood)
                res_f, s_f, cpu_f = _session(args, d, 'f', domain, extra, also=rogue)
                rogue.stop()
                print(f'  the same session with a rogue /torque_command writer at '
                      f'{args.flood:g} Hz (ros2 CLI default QoS, refused by the writer lock; '
                      f'{rogue.sent()}):')
                figures(args, s_f, res_f, cpu_f, None, None)
                j0 = float(res.diagnostics.get(s.plant, {}).get('period_jitter_s.p99', 'nan'))
                j1 = float(res_f.diagnostics.get(s_f.plant, {}).get('period_jitter_s.p99',
                                                                      'nan'))
                refused = res_f.diagnostics.get(s_f.plant, {}).get('writer_refusals')
                print(f'  flood: plant period jitter p99 {j0 * 1e3:.3f} -> {j1 * 1e3:.3f} ms '
                      f'(moved {(j1 - j0) * 1e3:+.3f} ms; goal <= 0.5 ms), rogue samples '
                      f'refused {refused}')
        finally:
            load.stop(list(load.procs))
    return 0


if __name__ == '__main__':
    sys.exit(main())
