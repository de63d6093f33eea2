"""The Fast DDS transport candidates side by side, interleaved in one run.

    .venv/bin/python bench/bench_transport.py [--rounds 2] [--candidates udp,shm]
        [--pingpong 5] [--lockstep 20] [--realtime 15] [--controller adaptive]

Candidates are the ``ULEL_TRANSPORT`` values (:data:`ulel_session.rosenv.TRANSPORTS`):
``udp`` (the default: UDPv4 bound to 127.0.0.1 only, no shared memory, discovery confined
to loopback by the profile) and ``shm`` (rmw_fastrtps's own LOCALHOST transports, shared
memory + UDPv4: the transport before). Each round runs, for every candidate in turn (the
order alternates between rounds, so a slow minute of the shared machine is spread over
both), with every process of that candidate's transport:

1. the plain rclpy lockstep ping-pong (``bench/pingpong.py``, reliable keep-all): mean RTT;
2. the plain rclpy real-time ping-pong at 250 Hz (best effort): RTT p50 / p99;
3. a lockstep session through the launcher (``--lockstep`` s of simulated time, the nodes in
   their two containers as session.sh runs them): wall time per step;
4. a real-time session (``--realtime`` s): state-to-command latency p99, deadline misses,
   watchdog trips.

Prints each figure per round, the median per candidate and the ratio of every candidate to
the first one (``udp`` / ``shm`` with the default order). Figures only, no assertions;
every child runs in this run's ROS domain and is stopped by PID.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ulel_session.rosenv import TRANSPORTS, reserve_domain_id, use_ulel_transport  # noqa: E402

#: figure -> (label, unit scale, unit)
FIGURES = {
    'pp_lockstep_rtt': ('ping-pong lockstep RTT mean', 1e6, 'us'),
    'pp_rt_p50': ('ping-pong 250 Hz RTT p50', 1e6, 'us'),
    'pp_rt_p99': ('ping-pong 250 Hz RTT p99', 1e6, 'us'),
    'lockstep_step': ('lockstep session, wall per step', 1e6, 'us'),
    'rt_latency_p99': ('real-time session, latency p99', 1e3, 'ms'),
    'rt_misses_pct': ('real-time session, deadline misses', 1.0, '%'),
    'rt_watchdog': ('real-time session, watchdog trips', 1.0, ''),
}


def use(transport: str) -> None:
    """This process and its children from now on: ``transport``'s profile and range."""
    os.environ['ULEL_TRANSPORT'] = transport
    for v in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE'):
        if os.environ.get(v) in TRANSPORTS.values():
            del os.environ[v]
    use_ulel_transport(os.environ)


def session_figures(out: Path, args, realtime: bool, domain: int) -> dict:
    from ulel_session.launch import session as make_session
    dur = args.realtime if realtime else args.lockstep
    prep = ['--controller', args.controller, '--scenario', 'paper', '--subject', 'none',
            '--duration', repr(float(dur))] + (['--realtime'] if realtime else [])
    res = make_session(out, prep, record=False, domain_id=domain).run()
    p = next((d for n, d in res.diagnostics.items() if n in ('plant_sim',)), {})
    steps = int(p.get('steps', p.get('step', 0)) or 0)
    if realtime:
        misses = int(p.get('deadline_misses', 0) or 0)
        return {'rt_latency_p99': float(p.get('latency_s.p99', 'nan')),
                'rt_misses_pct': 100.0 * misses / max(steps, 1),
                'rt_watchdog': float(p.get('watchdog_trips', 'nan')),
                'rt_exit': res.exit_code}
    return {'lockstep_step': float(p.get('wall_s', 'nan')) / max(steps, 1),
            'lockstep_exit': res.exit_code}


def one_round(transport: str, args, domain: int, d: Path, k: int) -> dict:
    import pingpong
    use(transport)
    fig = {}
    if args.pingpong > 0:
        pp = pingpong.run('lockstep', args.pingpong, domain)
        fig['pp_lockstep_rtt'] = pp['rtt_mean']
        pp = pingpong.run('realtime', args.pingpong, domain)
        fig['pp_rt_p50'], fig['pp_rt_p99'] = pp['rtt_p50'], pp['rtt_p99']
    if args.lockstep > 0:
        fig.update(session_figures(d / f'{transport}_{k}_ls', args, False, domain))
    if args.realtime > 0:
        fig.update(session_figures(d / f'{transport}_{k}_rt', args, True, domain))
    return fig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--rounds', type=int, default=2)
    ap.add_argument('--candidates', default=','.join(TRANSPORTS),
                    help=f'ULEL_TRANSPORT values, the first is the one judged '
                         f'(default {",".join(TRANSPORTS)})')
    ap.add_argument('--pingpong', type=float, default=5.0, help='s per ping-pong (0: skip)')
    ap.add_argument('--lockstep', type=float, default=20.0,
                    help='simulated s of the lockstep session (0: skip)')
    ap.add_argument('--realtime', type=float, default=15.0,
                    help='s of the real-time session (0: skip)')
    ap.add_argument('--controller', default='adaptive')
    args = ap.parse_args(argv)
    cands = [c.strip() for c in args.candidates.split(',') if c.strip()]
    bad = [c for c in cands if c not in TRANSPORTS]
    if bad or not cands:
        ap.error(f'--candidates: from {", ".join(TRANSPORTS)}, got {args.candidates!r}')
    if args.rounds < 1:
        ap.error('--rounds: at least 1')

    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    sys.path.insert(0, str(ROOT / 'bench'))
    print(f'transports {", ".join(cands)}, {args.rounds} rounds interleaved, {os.cpu_count()} '
          f'cores shared (load average {os.getloadavg()[0]:.1f} before), controller '
          f'{args.controller}', flush=True)
    runs: dict[str, list[dict]] = {c: [] for c in cands}
    with tempfile.TemporaryDirectory(prefix='bench_transport_') as d:
        for k in range(args.rounds):
            order = cands if k % 2 == 0 else cands[::-1]
            for c in order:
                fig = one_round(c, args, domain, Path(d), k)
                runs[c].append(fig)
                shown = ', '.join(f'{key} {fig[key] * FIGURES[key][1]:.4g} {FIGURES[key][2]}'
                                  for key in FIGURES if key in fig)
                codes = ', '.join(f'{key} {fig[key]}' for key in fig if key.endswith('_exit'))
                print(f'  round {k + 1} {c:<4} {shown}; {codes}', flush=True)
    print(f'median over {args.rounds} rounds (load average {os.getloadavg()[0]:.1f} after):')
    base = cands[0]
    for key, (label, scale, unit) in FIGURES.items():
        med = {c: statistics.median([f[key] for f in runs[c] if key in f])
               for c in cands if any(key in f for f in runs[c])}
        if not med:
            continue
        row = '  '.join(f'{c} {med[c] * scale:8.3f} {unit}' for c in cands if c in med)
        ratio = '  '.join(f'{base}/{c} {med[base] / med[c]:.2f}x' for c in cands[1:]
                          if c in med and med[c] not in (0, 0.0))
        print(f'  {label:<36} {row}  {ratio}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
