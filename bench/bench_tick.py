"""The machine's own timing floor: a bare 250 Hz tick thread, no ROS, no message.

    .venv/bin/python bench/bench_tick.py [--duration 120] [--priority 80]

:class:`ulel_session.rt.TickThread` (absolute deadlines, SCHED_FIFO ``--priority``,
mlockall) with an empty tick, for ``--duration`` s: wake-up lateness p50/p99/max and the
largest gaps between ticks, each with the time it happened. The graph's real-time loop
cannot be steadier than this; a stall seen here (the whole CPU held by something outside
the process: the hypervisor, the kernel) is one the node graph will show too. Also prints
the steal time of the run (``/proc/stat``). Figures only, no assertions.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from ulel_session import rt  # noqa: E402


def _steal_ticks() -> int | None:
    try:
        with open('/proc/stat') as f:
            return int(f.readline().split()[8])
    except (OSError, IndexError, ValueError):
        return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=120.0)
    ap.add_argument('--priority', type=int, default=80)
    a = ap.parse_args(argv)
    n = int(a.duration * 250)
    wake = np.zeros(n)
    late = np.zeros(n)
    i = [0]

    def tick(k, deadline_ns):
        now = time.monotonic_ns()
        j = i[0]
        if j < n:
            wake[j] = now * 1e-9
            late[j] = (now - deadline_ns) * 1e-9
            i[0] = j + 1

    w = rt.lock_memory()
    s0, t0 = _steal_ticks(), time.monotonic()
    th = rt.TickThread(4_000_000, tick, priority=a.priority, name='bench-tick')
    th.start()
    th.started_rt.wait(1.0)
    while i[0] < n:
        time.sleep(0.2)
    th.stop()
    s1, t1 = _steal_ticks(), time.monotonic()
    m = i[0]
    gaps = np.diff(wake[:m])
    order = np.argsort(gaps)[::-1][:5]
    print(f'bare tick thread, 250 Hz, {a.duration:g} s, SCHED_FIFO {a.priority} '
          f'({"; ".join(th.warnings + ([w] if w else [])) or "granted, mlockall"})')
    print(f'  wake-up lateness p50 {np.percentile(late[:m], 50) * 1e3:.3f} ms, p99 '
          f'{np.percentile(late[:m], 99) * 1e3:.3f} ms, max {late[:m].max() * 1e3:.3f} ms')
    print(f'  period jitter |period - 4 ms| p99 {np.percentile(np.abs(gaps - 0.004), 99) * 1e3:.3f}'
          f' ms; largest gaps: ' + ', '.join(f'{gaps[j] * 1e3:.1f} ms at {wake[j] - wake[0]:.1f} s'
                                             for j in order))
    if s0 is not None and s1 is not None:
        print(f'  steal time over the run: {(s1 - s0) * 10} ms of {(t1 - t0) * 1e3:.0f} ms wall '
              f'(per CPU ticks of 10 ms, /proc/stat)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
