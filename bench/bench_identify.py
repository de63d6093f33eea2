"""``ulel-identify`` of a 60 s excitation session: wall and CPU time, where they go, baselines.

Records the session first (``ulel-batch --bag`` in this process: the classic controller,
encoder quantisation and velocity noise). Then:

* the command as a user runs it, in a fresh process (``python -m
  ulel_session.identify_cli``): wall and CPU, best of ``--repeats``; beside it a fresh
  process that only imports what the command imports (interpreter start and imports);
* the same command in this process (imports done, numba kernels cached), split into its
  stages by its own progress lines: reading the bag, the three least-squares passes,
  validation, report with figure and YAML;
* the plain rclpy ping-pong (``bench/pingpong.py``) as the machine's speed that minute, and
  the load average.

    python bench/bench_identify.py [--duration 60] [--repeats 3] [--pingpong 5]
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

from ulel_session.rosenv import ensure_ros_env, reserve_domain_id  # noqa: E402

#: what a fresh ``ulel-identify`` imports on its way (the later ones lazily)
IMPORTS = ('from ulel_session import identify_cli, analyze_cli, bag_trace; '
           'from ulel_ident import identify, filters; '
           'from matplotlib.backends.backend_agg import FigureCanvasAgg')


def _cpu(who) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def _fresh(cmd, env, repeats):
    """Best wall and CPU (s) of ``cmd`` in a fresh process; raises on a failure."""
    walls, cpus = [], []
    for _ in range(repeats):
        c0, w0 = _cpu(resource.RUSAGE_CHILDREN), time.perf_counter()
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
        walls.append(time.perf_counter() - w0)
        cpus.append(_cpu(resource.RUSAGE_CHILDREN) - c0)
    return min(walls), min(cpus)


def _stages(argv):
    """Wall and CPU of the command in this process, and wall per stage (its progress)."""
    from ulel_session import identify_cli
    marks = []

    def say(text):
        marks.append((time.perf_counter(), text))
    c0, w0 = _cpu(resource.RUSAGE_SELF), time.perf_counter()
    identify_cli.run(identify_cli.parse_args(argv), say)
    wall, cpu = time.perf_counter() - w0, _cpu(resource.RUSAGE_SELF) - c0
    names = [('reading', 'read the bag'), ('pass', 'least squares (3 passes)'),
             ('validating', 'validation'), ('writing', 'report, figure, YAML')]
    stages, t_prev, cur = {}, w0, None
    for t, text in marks + [(w0 + wall, 'end')]:
        if cur is not None:
            stages[cur] = stages.get(cur, 0.0) + t - t_prev
        cur = next((label for key, label in names if text.startswith(key)), cur)
        t_prev = t
    return wall, cpu, stages


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--pingpong', type=float, default=5.0, help='ping-pong seconds (0: skip)')
    args = ap.parse_args(argv)
    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    from ulel_session import batch
    from ulel_session.batch_bag import write_trace_bag
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    with tempfile.TemporaryDirectory() as tmp:
        cfg = batch.session_config('excitation', 'classic', 'none', duration=args.duration,
                                   sets={'plant.encoder_counts': 4096 * 4 * 100,
                                         'plant.velocity_noise_std': 0.01})
        tr, _ = batch.run(cfg)
        bag = Path(tmp) / 'bag'
        write_trace_bag(bag, cfg, tr)
        cli_args = [str(bag), '--out', str(Path(tmp) / 'arm.yaml'), '--quiet']
        print(f'ulel-identify of a {args.duration:g} s excitation session ({len(tr.t)} samples)')
        wall, cpu = _fresh([sys.executable, '-m', 'ulel_session.identify_cli'] + cli_args,
                           env, args.repeats)
        iw, ic = _fresh([sys.executable, '-c', IMPORTS], env, args.repeats)
        print(f'  fresh process, the whole command: best wall {wall:.2f} s, CPU {cpu:.2f} s; '
              f'of which start-up and imports alone: wall {iw:.2f} s, CPU {ic:.2f} s')
        best = None
        for _ in range(args.repeats):
            r = _stages(cli_args)
            best = r if best is None or r[0] < best[0] else best
        print(f'  in this process (imports done): wall {best[0]:.2f} s, CPU {best[1]:.2f} s; '
              + ', '.join(f'{k} {v:.2f} s' for k, v in best[2].items()))
    if args.pingpong > 0:
        import pingpong
        pp = pingpong.run('lockstep', args.pingpong, domain)
        print(f'  baseline, plain rclpy lockstep ping-pong (same minute): mean round trip '
              f'{pp["rtt_mean"] * 1e6:.0f} us')
    print('  load average: ' + ', '.join(f'{x:.1f}' for x in os.getloadavg()))
    return 0


if __name__ == '__main__':
    sys.exit(main())
