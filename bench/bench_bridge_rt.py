"""Real-time CANopen path: the product adaptive controller against the classic, same hour.

    python bench/bench_bridge_rt.py [--duration 60] [--seed 0] [--runs N] [--keep DIR] [--json F]

Runs, in one process and one after the other: the plain rclpy real-time ping-pong
(``bench/pingpong.py``'s baseline, ``--pingpong`` s), ``session.sh --bridge virtual
--realtime --controller classic`` and the same with ``--controller adaptive`` (the bridge on
its virtual drives, 250 Hz wall timer, one SYNC of command delay: the controller predicts
over 1), the ping-pong again; each session's bag is analysed like ``ulel-analyze`` and the
bench prints RMS e and TV(u) per joint and the ratios adaptive / classic beside the goal
(RMS e <= 0.5x, TV(u) <= 1x on both joints), and each session's deadline misses. A figure,
not a test: quote the machine's load and the ping-pong beside it; a loaded machine makes a
real-time session miss periods, which shows as missed answers, not only as a slower figure.

``--runs N`` repeats the adaptive session N times (the first is the one compared with the
classic) and prints how many of them held real time: exit 0, deadline misses < 1 %, no
sample in a latched safe state (the goal: N of N, in any hour, with the ping-pong beside).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ulel_session.rosenv import ensure_ros_env  # noqa: E402

ensure_ros_env()

GOALS = {'rms_e': 0.5, 'tv_u': 1.0}


def _session(out, controller, args) -> dict:
    """One real-time bridge session; its outcome and the bag's summary figures."""
    from ulel_session.analyze_cli import analyze
    from ulel_session.launch import session
    prep = ['--controller', controller, '--duration', str(args.duration),
            '--seed', str(args.seed), '--realtime']
    s = session(out, prep, record=True, bridge='virtual')
    s.run()
    o = json.loads((Path(out) / 'outcome.json').read_text())
    summ = analyze(out)
    q = o.get('quality') or {}
    return {'exit_code': o.get('exit_code'), 'reason': o.get('reason'),
            'miss_rate': q.get('miss_rate'), 'safe_steps': q.get('safe_steps'),
            'watchdog_trips': q.get('watchdog_trips'),
            'rms_e': [float(x) for x in summ['rms_e']],
            'tv_u': [float(x) for x in summ['tv_u']],
            'missing_samples': summ.get('missing_samples'),
            'delay_samples': summ.get('delay_samples')}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--pingpong', type=float, default=10.0)
    ap.add_argument('--runs', type=int, default=1, help='adaptive sessions (k of N held)')
    ap.add_argument('--keep', type=Path, help='keep the two session folders here')
    ap.add_argument('--json', type=Path, help='also write the figures here')
    args = ap.parse_args(argv)
    if not (args.duration > 0):
        print('bench_bridge_rt: --duration must be > 0', file=sys.stderr)
        return 2
    if args.runs < 1:
        print('bench_bridge_rt: --runs must be >= 1', file=sys.stderr)
        return 2
    import pingpong
    from ulel_session.rosenv import reserve_domain_id
    res = {'load_before': os.getloadavg()}
    res['pingpong_before'] = pingpong.run('realtime', args.pingpong, reserve_domain_id())
    print(f'ping-pong (real time, plain rclpy): {json.dumps(res["pingpong_before"])}',
          flush=True)
    with tempfile.TemporaryDirectory(prefix='ulel-bench-brt-') as tmp:
        base = args.keep or Path(tmp)
        runs = [('classic', 'classic')] + [('adaptive', 'adaptive' if i == 0 else
                                            f'adaptive{i}') for i in range(args.runs)]
        res['adaptive_runs'] = []
        from bench_common import Steal
        for c, tag in runs:
            steal = Steal()
            r = _session(os.path.join(base, tag), c, args)
            r['steal_pct'] = steal.pct()
            if tag in ('classic', 'adaptive'):
                res[c] = r
            if c == 'adaptive':
                res['adaptive_runs'].append(r)
            mr = r['miss_rate']
            print(f'{tag:9s} real-time bridge {args.duration:g} s: exit {r["exit_code"]} '
                  f'({r["reason"]}), misses '
                  f'{"?" if mr is None else f"{100 * mr:.2f} %"}, safe samples '
                  f'{r["safe_steps"]}, '
                  f'RMS e {1e3 * r["rms_e"][0]:.3f}, {1e3 * r["rms_e"][1]:.3f} mrad, '
                  f'TV(u) {r["tv_u"][0]:.0f}, {r["tv_u"][1]:.0f} N m, missing samples '
                  f'{r["missing_samples"]}, delay {r["delay_samples"]}, load '
                  f'{os.getloadavg()[0]:.1f}, CPU steal {r["steal_pct"]:.1f} %', flush=True)
    res['pingpong_after'] = pingpong.run('realtime', args.pingpong, reserve_domain_id())
    res['load_after'] = os.getloadavg()
    print(f'ping-pong again: {json.dumps(res["pingpong_after"])}', flush=True)
    held = [r['exit_code'] == 0 and r['miss_rate'] is not None and r['miss_rate'] < 0.01
            and not r['safe_steps'] for r in res['adaptive_runs']]
    res['held'] = sum(held)
    print(f'adaptive real time held in {sum(held)} of {len(held)} runs (exit 0, misses '
          f'< 1 %, no safe state)', flush=True)
    ok = all(held)
    for key, goal in GOALS.items():
        ratio = [a / c if c > 0 else float('inf')
                 for a, c in zip(res['adaptive'][key], res['classic'][key])]
        res[f'{key}_ratio'] = ratio
        met = all(r <= goal for r in ratio)
        ok &= met
        print(f'{key} adaptive / classic: shoulder {ratio[0]:.2f}, elbow {ratio[1]:.2f} '
              f'(goal <= {goal:g}x: {"met" if met else "NOT met"})', flush=True)
    print(f'load average before {res["load_before"][0]:.1f}, after '
          f'{res["load_after"][0]:.1f}', flush=True)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
