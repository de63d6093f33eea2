"""The main job, run after run, beside busy processes: ``scripts/demo.sh`` passes or not.

    .venv/bin/python bench/bench_demo.py [--runs 5] [--load 2] [--duration 100]

Each run is the newcomer's command (``scripts/demo.sh OUT``: four recorded lockstep
sessions of the node graph and the report) with ``--load`` busy processes beside it (each a
Python spin loop at normal priority, as a browser and a plotter on a lab PC); a run passes
when demo.sh exits 0 and wrote the report. Prints each run's exit, wall time and the last
line of its output, then how many passed, and the plain rclpy ping-pong of the hour (the
baseline) before the runs. Every process is stopped by PID.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

from bench_realtime import BUSY  # noqa: E402
from ulel_session.procs import Children  # noqa: E402
from ulel_session.rosenv import ensure_ros_env, reserve_domain_id, ros_env  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--runs', type=int, default=5)
    ap.add_argument('--load', type=int, default=2, metavar='N', help='busy processes')
    ap.add_argument('--duration', type=float, default=100.0, help='s per session')
    ap.add_argument('--pingpong', type=float, default=10.0)
    args = ap.parse_args(argv)
    if args.runs < 1 or args.load < 0:
        ap.error('--runs >= 1 and --load >= 0')
    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    import pingpong
    print(f'demo: {args.runs} runs of scripts/demo.sh ({args.duration:g} s sessions) beside '
          f'{args.load} busy processes; {os.cpu_count()} cores (load average '
          f'{os.getloadavg()[0]:.1f})', flush=True)
    if args.pingpong > 0:
        pp = pingpong.run('lockstep', args.pingpong, domain)
        print(f'  baseline, plain rclpy lockstep ping-pong: RTT p50 {pp["rtt_p50"] * 1e6:.0f} us',
              flush=True)
    passed = 0
    with tempfile.TemporaryDirectory(prefix='bench_demo_') as d:
        load = Children(Path(d), ros_env(domain))
        try:
            for i in range(args.load):
                load.spawn(f'busy{i}', [sys.executable, '-c', BUSY], block_signals=False)
            for r in range(args.runs):
                out = Path(d) / f'demo{r}'
                t0 = time.monotonic()
                p = subprocess.run(['bash', str(ROOT / 'scripts' / 'demo.sh'), str(out),
                                    '--duration', repr(args.duration)],
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                wall = time.monotonic() - t0
                report = out / 'report' / 'index.html'
                ok = p.returncode == 0 and report.exists()
                passed += ok
                tail = [ln for ln in p.stdout.splitlines() if ln.strip()][-1:] or ['']
                print(f'  run {r + 1}: exit {p.returncode}, {wall:.1f} s wall, report '
                      f'{"written" if report.exists() else "MISSING"}: '
                      f'{"pass" if ok else "FAIL"} (load {os.getloadavg()[0]:.1f}) | '
                      f'{tail[0][:160]}', flush=True)
                if not ok:
                    print('\n'.join('    ' + ln for ln in p.stdout.splitlines()[-25:]))
        finally:
            load.stop(list(load.procs))
    print(f'  passed {passed} of {args.runs}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
