"""Per-tick cost of the plant side's own record (ulel_sim/plant_record.py).

    .venv/bin/python bench/bench_plant_record.py [--samples 100000] [--repeats 5] [--pingpong 5]

What one plant tick adds: :meth:`PlantRecord.add` per sample (blocks of 250 appended to a
file in a temporary folder, so the block writes are included), beside the baseline measured
in the same process and loop: the supervisor's own :meth:`PlantSupervisor.choose` of the
same sample (what every tick already does). Prints the best of ``--repeats`` in us per
sample and the ratio, and the record's size per simulated hour. Figures only.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from ulel_sim.plant_record import RECORD_BYTES, PlantRecord  # noqa: E402
from ulel_sim.supervisor import (Counts, PlantSupervisor, SupervisorConfig)  # noqa: E402


def _supervisor():
    sup = PlantSupervisor(SupervisorConfig(torque_limit=(30.0, 20.0), realtime=True,
                                           grace_cycles=0), Counts())
    sup.start()
    return sup


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--samples', type=int, default=100_000)
    ap.add_argument('--repeats', type=int, default=5)
    ap.add_argument('--pingpong', type=float, default=5.0,
                    help="s of bench/pingpong.py after it (the hour's transport; 0: skip)")
    a = ap.parse_args(argv)
    n = a.samples
    q, qd = np.array([0.5, 0.6]), np.array([0.01, -0.02])
    rec_best, sup_best = np.inf, np.inf
    with tempfile.TemporaryDirectory() as d:
        for r in range(a.repeats):
            sup = _supervisor()
            t0 = time.perf_counter()
            for k in range(n):
                sup.command(k, (1.0, 0.5))
                u = sup.choose(k, q, qd)
            sup_best = min(sup_best, (time.perf_counter() - t0) / n)
            rec = PlantRecord(Path(d) / f'r{r}.bin', 0.004, n)
            latest = (0, np.array([1.0, 0.5]))
            t0 = time.perf_counter()
            for k in range(n):
                rec.add(k, q, qd, latest, u, sup.mode)
            rec.close()
            rec_best = min(rec_best, (time.perf_counter() - t0) / n)
    print(f'plant record add (incl. block writes): {rec_best * 1e6:.2f} us per sample; '
          f'baseline PlantSupervisor.command + choose: {sup_best * 1e6:.2f} us per sample '
          f'(record / baseline {rec_best / sup_best:.2f}); best of {a.repeats} x {n} samples')
    print(f'record size: {RECORD_BYTES} B per sample, '
          f'{RECORD_BYTES * 250 * 3600 / 2**20:.0f} MiB per hour at 250 Hz')
    if a.pingpong > 0:
        import os

        import pingpong
        from ulel_session.rosenv import ensure_ros_env, reserve_domain_id
        domain = reserve_domain_id()
        os.environ['ROS_DOMAIN_ID'] = str(domain)
        ensure_ros_env()
        pp = pingpong.run('lockstep', a.pingpong, domain)
        print(f'same minute, plain rclpy lockstep ping-pong: mean round trip '
              f'{pp["rtt_mean"] * 1e6:.0f} us (load average {os.getloadavg()[0]:.1f})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
