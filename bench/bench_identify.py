"""``ulel-identify`` of a 60 s excitation session: wall and CPU time, with baselines.

Records the session first (``ulel-batch --bag`` in this process: the classic controller,
encoder quantisation and velocity noise), then times the command's whole ``main`` (bag
reading, filtering, three least-squares passes, validation, report and figure, YAML) in
this process, best of ``--repeats``; the bag read alone (``ulel-analyze``'s loader) is
printed beside it, and the plain rclpy ping-pong (``bench/pingpong.py``) as the machine's
speed that minute.

    python bench/bench_identify.py [--duration 60] [--repeats 3] [--pingpong 5]
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

from ulel_session.rosenv import ensure_ros_env, reserve_domain_id  # noqa: E402


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--pingpong', type=float, default=5.0, help='ping-pong seconds (0: skip)')
    args = ap.parse_args(argv)
    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    from ulel_session import analyze_cli, batch, identify_cli
    from ulel_session.batch_bag import write_trace_bag
    with tempfile.TemporaryDirectory() as tmp:
        cfg = batch.session_config('excitation', 'classic', 'none', duration=args.duration,
                                   sets={'plant.encoder_counts': 4096 * 4 * 100,
                                         'plant.velocity_noise_std': 0.01})
        tr, _ = batch.run(cfg)
        bag = Path(tmp) / 'bag'
        write_trace_bag(bag, cfg, tr)
        print(f'ulel-identify of a {args.duration:g} s excitation session ({len(tr.t)} samples)')
        walls, cpus = [], []
        for i in range(args.repeats):
            out = Path(tmp) / f'arm{i}.yaml'
            c0, w0 = _cpu(), time.perf_counter()
            rc = identify_cli.main([str(bag), '--out', str(out), '--quiet'])
            walls.append(time.perf_counter() - w0)
            cpus.append(_cpu() - c0)
            if rc != 0:
                print(f'  ulel-identify failed (exit {rc})')
                return 1
        print(f'  whole command (in process): best wall {min(walls):.2f} s, CPU {min(cpus):.2f} s '
              f'(all: {", ".join(f"{w:.2f}" for w in walls)} s)')
        w0 = time.perf_counter()
        analyze_cli.load(str(bag))
        print(f'  baseline, reading the bag alone (ulel-analyze\'s loader): '
              f'{time.perf_counter() - w0:.2f} s')
    if args.pingpong > 0:
        import pingpong
        pp = pingpong.run('lockstep', args.pingpong, domain)
        print(f'  baseline, plain rclpy lockstep ping-pong (same minute): mean round trip '
              f'{pp["rtt_mean"] * 1e6:.0f} us')
    print(f'  load average: {", ".join(f"{x:.1f}" for x in os.getloadavg())}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
