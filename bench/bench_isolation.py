"""Foreign readers killed inside message processing and frozen, beside a real-time
adaptive session: the isolation goal, run after run.

    .venv/bin/python bench/bench_isolation.py [--runs 10] [--duration 100] [--kills 10]
        [--freezes 2] [--freeze-s 5] [--out DIR]

Each run: a real-time adaptive session through the launcher (recorded, as
``scripts/session.sh --controller adaptive --realtime --duration 100`` runs it), and beside
it short-lived foreign readers of /controller_state, /torque_command and /joint_states
(reliable, best effort, both; depth 10; rmw's own LOCALHOST transports, as ``ros2 topic
echo`` or a plotter opens them: :mod:`ulel_session.foreign`). ``--kills`` of them are killed
by gdb while a Fast DDS reception thread is inside ``processCDRMsg``
(:class:`ulel_session.foreign.GdbKill`), evenly over the session, each one started again
0.5 s later (so ten kills are ten short-lived readers); ``--freezes`` others are stopped for
``--freeze-s`` s (SIGSTOP, SIGCONT). The event machinery is the chaos bench's
(``bench_chaos.Chaos``).

Per run: exit code, the plant's watchdog trips, safe samples, deadline misses, latency max,
kills that happened inside processing; then how many runs met the goal (0 trips, 0 safe
samples, misses < 1 %, exit 0). A plain rclpy real-time ping-pong first (the hour's
baseline). Figures only; every process is stopped by PID.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

from ulel_session import foreign as F  # noqa: E402
from ulel_session.rosenv import ensure_ros_env, reserve_domain_id  # noqa: E402

#: reader slots: the first three are killed in turn, the others frozen
KILL_SLOTS = ('reader0_reliable', 'reader1_best_effort', 'reader2_both')
FREEZE_SLOTS = ('reader3_both', 'reader4_reliable')


def make_plan(args):
    """``[(t, kind, slot)]``: the kills evenly from 4 s to 8 s before the end, the freezes
    evenly in between, each on its own slot."""
    lo, hi = 4.0, max(5.0, args.duration - 8.0)
    plan = []
    for i in range(args.kills):
        t = lo + (hi - lo) * i / max(args.kills - 1, 1)
        plan.append((t, 'kill_inside', KILL_SLOTS[i % len(KILL_SLOTS)]))
    for i in range(args.freezes):
        t = lo + (hi - lo) * (i + 0.5) / max(args.freezes, 1)
        plan.append((t, 'freeze', FREEZE_SLOTS[i % len(FREEZE_SLOTS)]))
    return sorted(plan)


def one_run(args, domain: int, d: Path) -> dict:
    import bench_chaos as BC

    from ulel_session.launch import session as make_session
    chaos = BC.Chaos(d, domain, args, [])
    try:
        for name in KILL_SLOTS + FREEZE_SLOTS[:max(args.freezes, 0)]:
            chaos._spawn_reader(name)
        chaos.plan = make_plan(args)
        s = make_session(d / 's', ['--controller', 'adaptive', '--scenario', 'paper',
                                   '--subject', 'none', '--duration', repr(args.duration),
                                   '--realtime'],
                         record=True, domain_id=domain, poll=chaos)
        res = s.run()
    finally:
        chaos.close()
    precord = BC.plant_record_summary(d / 's' / 'plant_record.bin')
    p = res.diagnostics.get('plant_sim', {})
    steps = int(p.get('steps', 0) or 0)
    misses = int(p.get('deadline_misses', 0) or 0)
    inside = sum(1 for e in chaos.log if e[3] == 'killed inside')
    frozen = sum(1 for e in chaos.log if e[3] == 'SIGSTOP')
    out = {'exit': res.exit_code, 'reason': res.reason, 'steps': steps,
           'trips': int(p.get('watchdog_trips', 0) or 0),
           'safe': int(p.get('safe_steps', 0) or 0), 'misses': misses,
           'miss_pct': 100.0 * misses / max(steps, 1),
           'lat_max_ms': float(p.get('latency_s.max', 'nan')) * 1e3,
           'inside': inside, 'frozen': frozen, 'log': chaos.log,
           'record': BC.precord_text(precord, steps)}
    out['goal'] = (out['exit'] == 0 and out['trips'] == 0 and out['safe'] == 0
                   and out['miss_pct'] < 1.0 and inside == args.kills
                   and frozen == args.freezes)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--runs', type=int, default=10)
    ap.add_argument('--duration', type=float, default=100.0, help='s of real time per run')
    ap.add_argument('--kills', type=int, default=10, help='readers killed inside processing')
    ap.add_argument('--freezes', type=int, default=2, help='readers frozen')
    ap.add_argument('--freeze-s', dest='freeze_s', type=float, default=5.0)
    ap.add_argument('--pingpong', type=float, default=10.0)
    ap.add_argument('--out', help='keep each run in DIR/run<i>')
    args = ap.parse_args(argv)
    # gdb at nice 0: niced 19 on a loaded machine it took 10-30 s to attach, and half the
    # planned kills never happened (it is the test's tool, not a process of the session)
    args.gdb_nice = 0
    if args.duration < 20:
        ap.error('--duration: at least 20 s')
    if args.freezes > len(FREEZE_SLOTS):
        ap.error(f'--freezes: at most {len(FREEZE_SLOTS)}')
    if F.gdb_missing():
        print(f'bench_isolation: {F.gdb_missing()}', file=sys.stderr)
        return 2
    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    import bench_common
    import pingpong
    print(f'isolation: {args.runs} runs of {args.duration:g} s real time, adaptive; per run '
          f'{args.kills} readers killed inside processing, {args.freezes} frozen '
          f'{args.freeze_s:g} s; transport {os.environ.get("ULEL_TRANSPORT", "udp")}; '
          f'{os.cpu_count()} cores (load average {os.getloadavg()[0]:.1f})', flush=True)
    if args.pingpong > 0:
        pp = pingpong.run('realtime', args.pingpong, domain)
        print(f'  baseline, plain rclpy ping-pong 250 Hz: RTT p50 {pp["rtt_p50"] * 1e3:.3f} '
              f'ms, p99 {pp["rtt_p99"] * 1e3:.3f} ms', flush=True)
    met = 0
    for i in range(args.runs):
        keep = contextlib.nullcontext(Path(args.out) / f'run{i}') if args.out else \
            tempfile.TemporaryDirectory(prefix='bench_isolation_')
        t0 = time.monotonic()
        steal = bench_common.Steal()
        with keep as d:
            d = Path(d)
            d.mkdir(parents=True, exist_ok=True)
            r = one_run(args, domain, d)
        met += r['goal']
        print(f'  run {i + 1}: exit {r["exit"]}, watchdog trips {r["trips"]}, safe samples '
              f'{r["safe"]}, deadline misses {r["misses"]} ({r["miss_pct"]:.2f} %), latency '
              f'max {r["lat_max_ms"]:.1f} ms, killed inside {r["inside"]}/{args.kills}, '
              f'frozen {r["frozen"]}/{args.freezes}: {"goal met" if r["goal"] else "MISSED"}'
              f' ({time.monotonic() - t0:.0f} s wall, load {os.getloadavg()[0]:.1f}, '
              f'CPU steal {steal.pct():.1f} %)',
              flush=True)
        print(f'    plant record: {r["record"]}')
        if not r['goal']:
            print(f'    {r["reason"]}')
            for t, k, name, ev, outc in r['log']:
                if ev not in ('start',):
                    print(f'    {t:7.2f} {k:6d} {name:<22} {ev:<14} {outc}')
    print(f'  goal met in {met} of {args.runs} runs')
    return 0


if __name__ == '__main__':
    sys.exit(main())
