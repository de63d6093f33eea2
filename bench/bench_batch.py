"""Benchmark: ``ulel-batch`` sessions through ``ulel_session.batch.run`` (no ROS).

1. Scenario ``paper``, 100 s simulated, for ``classic``, ``adaptive`` and ``shtessel``: wall
   time of the loop, of the whole session (config, build, loop, summary), and the ratio to
   real time. Goals: adaptive < 2 s (50x real time), classic < 0.5 s.
2. Memory over a 1-hour simulated session (3600 s, adaptive by default): RSS sampled with
   psutil every simulated 5 minutes through the ``progress`` callback of ``batch.run``;
   RSS at start and end and the slope. ``batch.run`` keeps the whole trace in preallocated
   arrays that the OS maps in as they are first written, so part of the slope is the trace
   itself: its size per simulated minute is printed beside the slope, and the difference
   (the part that is not the trace) is what must stay near zero.
3. Optional (``--chunks N``): N sessions of 300 s one after another, RSS after each, to see
   that nothing is kept from one session to the next.
4. Optional (``--against REV``): this tree beside commit REV, the CLI and the loop of each
   controller timed in alternating fresh processes (``bench/batch_against.py``); with it,
   parts 1-3 are skipped.

Part 1b (``--delay 1``): adaptive on a plant with a command delay (the controller and the
PSO predict over it) against the run without; goal <= 1.2x.

Figures only, no assertions. Run: ``.venv/bin/python bench/bench_batch.py``
(``--memory-controller classic`` for a quicker memory run, ``--repeat 3`` for best-of-3).
"""
from __future__ import annotations

import argparse
import gc
import os
import platform
import time

import numpy as np
import psutil


def rss_mb(proc):
    return proc.memory_info().rss / 2**20


def session(controller, duration, seed=0, sets=None):
    from ulel_session import batch
    t0 = time.perf_counter()
    cfg = batch.session_config('paper', controller, 'none', duration=duration, seed=seed,
                               sets=sets)
    tr, wall = batch.run(cfg)
    summ = batch.summary_of(cfg, tr, wall)
    return wall, time.perf_counter() - t0, summ, tr


def trace_bytes_per_step(tr):
    n = len(tr.t)
    return sum(a.nbytes for a in (tr.t, tr.q, tr.qd, tr.ref, tr.e, tr.e_dot, tr.s, tr.z, tr.u,
                                  tr.u_applied, tr.d, tr.gains, tr.cost, tr.increment)) / n


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=100.0)
    ap.add_argument('--repeat', type=int, default=3, help='best of N for the timing runs')
    ap.add_argument('--memory-controller', default='adaptive')
    ap.add_argument('--memory-duration', type=float, default=3600.0)
    ap.add_argument('--sample-every', type=float, default=300.0, help='simulated s')
    ap.add_argument('--chunks', type=int, default=0, help='also N x 300 s sessions')
    ap.add_argument('--skip-memory', action='store_true', help='timing only (part 1)')
    ap.add_argument('--against', metavar='REV',
                    help='only part 4: this tree vs commit REV, side by side')
    ap.add_argument('--controllers', default='classic,adaptive',
                    help="with --against: a comma list; 'NEW=OLD' times this tree's NEW "
                         "beside REV's OLD (e.g. adaptive_paper=adaptive: the paper variant "
                         "was REV's adaptive)")
    ap.add_argument('--delay', type=int, action='append', default=[],
                    help='also time adaptive on a plant with this command delay (1 or 2; '
                         'repeatable) against the run without')
    ap.add_argument('--pingpong', type=float, default=0.0, metavar='S',
                    help='with --against: then S s of the plain rclpy lockstep ping-pong '
                         '(bench/pingpong.py), the machine\'s baseline of the same minute')
    args = ap.parse_args(argv)
    if args.against:
        from batch_against import compare
        compare(args.against, args.controllers.split(','), args.duration, args.repeat)
        if args.pingpong > 0:
            import pingpong
            from ulel_session.rosenv import ensure_ros_env, reserve_domain_id
            ensure_ros_env()
            pp = pingpong.run('lockstep', args.pingpong, reserve_domain_id())
            print(f'baseline, plain rclpy lockstep ping-pong (same minute): mean round trip '
                  f'{pp["rtt_mean"] * 1e6:.0f} us; load average '
                  f'{", ".join(f"{x:.1f}" for x in os.getloadavg())}')
        return

    proc = psutil.Process(os.getpid())
    t0 = time.perf_counter()
    from ulel_session import batch  # noqa: F401  (imports and JIT cache load)
    session('adaptive', 0.1)        # load every compiled kernel once
    print(f'# python {platform.python_version()}, numpy {np.__version__}, '
          f'{psutil.cpu_count()} cpus; import + first tiny session '
          f'{time.perf_counter() - t0:.2f} s')

    # ---- 1. timing -------------------------------------------------------------------
    goals = {'classic': 0.5, 'adaptive': 2.0, 'adaptive_paper': 2.0, 'shtessel': None}
    print(f'\n## paper, {args.duration:g} s simulated (best of {args.repeat})')
    print(f'{"controller":<10} {"loop s":>8} {"session s":>10} {"x real time":>12} '
          f'{"us/step":>8} {"goal s":>7}   rms_e [sh, el] (rad)')
    for ctrl in ('classic', 'adaptive', 'adaptive_paper', 'shtessel'):
        best = None
        for _ in range(args.repeat):
            wall, total, summ, _ = session(ctrl, args.duration)
            if best is None or wall < best[0]:
                best = (wall, total, summ)
        wall, total, summ = best
        goal = goals[ctrl]
        verdict = '' if goal is None else (' ok' if wall < goal else ' MISSED')
        print(f'{ctrl:<10} {wall:8.3f} {total:10.3f} {args.duration / wall:12.1f} '
              f'{wall / summ["steps"] * 1e6:8.1f} {goal if goal else "-":>7}{verdict:<7}'
              f' [{summ["rms_e"][0]:.3g}, {summ["rms_e"][1]:.3g}]')

    # ---- 1b. the delay predictor: the same session on a plant with a command delay -------
    # (controller.delay_samples follows plant.command_delay_samples, as in ulel-batch);
    # runs interleaved, best of N each, so the ratio sees the same machine load
    for delay in args.delay:
        sets = {'plant.command_delay_samples': delay}
        session('adaptive', 0.1, sets=sets)          # its kernels loaded
        best = {0: None, delay: None}
        for _ in range(args.repeat):
            for d in best:
                wall = session('adaptive', args.duration,
                               sets={'plant.command_delay_samples': d})[0]
                best[d] = wall if best[d] is None else min(best[d], wall)
        ratio = best[delay] / best[0]
        print(f'adaptive, plant delay {delay} (predictor on): {best[delay]:.3f} s against '
              f'{best[0]:.3f} s without delay: {ratio:.2f}x (goal <= 1.2x'
              f'{", ok" if ratio <= 1.2 else ", MISSED"})')

    if args.skip_memory:
        return
    # ---- 2. memory over one long session ------------------------------------------------
    gc.collect()
    dt = 0.004
    every = int(round(args.sample_every / dt))
    samples = []                               # (simulated s, wall s, RSS MB)
    start_wall = time.perf_counter()

    def progress(k, n):
        if k % every == 0:
            samples.append((k * dt, time.perf_counter() - start_wall, rss_mb(proc)))

    rss0 = rss_mb(proc)
    cfg = batch.session_config('paper', args.memory_controller, 'none',
                               duration=args.memory_duration, seed=0)
    tr, wall = batch.run(cfg, progress=progress)
    samples.append((len(tr.t) * dt, time.perf_counter() - start_wall, rss_mb(proc)))
    per_step = trace_bytes_per_step(tr)
    print(f'\n## memory: {args.memory_controller}, {args.memory_duration:g} s simulated in '
          f'{wall:.1f} s ({args.memory_duration / wall:.0f}x real time)')
    print(f'RSS before building the session {rss0:.1f} MB; trace arrays '
          f'{per_step:.0f} B/step = {per_step * 250 * 60 / 2**20:.2f} MB per simulated min, '
          f'{per_step * len(tr.t) / 2**20:.1f} MB in all')
    print(f'{"sim s":>7} {"wall s":>7} {"RSS MB":>8}')
    for s, w, r in samples:
        print(f'{s:7.0f} {w:7.1f} {r:8.1f}')
    sim = np.array([s for s, _, _ in samples])
    rss = np.array([r for _, _, r in samples])
    slope = np.polyfit(sim / 60.0, rss, 1)[0] if len(sim) > 1 else float('nan')
    trace_slope = per_step * 250 * 60 / 2**20
    print(f'RSS start {rss[0]:.1f} MB, end {rss[-1]:.1f} MB, slope {slope:.3f} MB per '
          f'simulated min; of which trace {trace_slope:.3f}; other '
          f'{slope - trace_slope:+.3f} MB/min ({(slope - trace_slope) * 60:+.1f} MB/h)')
    del tr
    gc.collect()
    print(f'RSS after dropping the trace {rss_mb(proc):.1f} MB')

    # ---- 2b. the same session streamed (what ulel-batch runs: no trace kept) -------------
    gc.collect()
    samples.clear()
    start_wall = time.perf_counter()
    summ, wall = batch.run_streaming(cfg, progress=progress)
    samples.append((summ['steps'] * dt, time.perf_counter() - start_wall, rss_mb(proc)))
    sim = np.array([s for s, _, _ in samples])
    rss = np.array([r for _, _, r in samples])
    slope = np.polyfit(sim / 60.0, rss, 1)[0] if len(sim) > 1 else float('nan')
    print(f'\n## memory, streamed (batch.run_streaming, as ulel-batch without --bag): '
          f'{args.memory_duration:g} s in {wall:.1f} s')
    print(f'RSS start {rss[0]:.1f} MB, end {rss[-1]:.1f} MB, max {rss.max():.1f} MB, '
          f'slope {slope:.4f} MB per simulated min ({slope * 60:+.2f} MB/h)')

    # ---- 3. many sessions ---------------------------------------------------------------
    if args.chunks:
        print(f'\n## {args.chunks} sessions of 300 s ({args.memory_controller}), RSS after each')
        vals = []
        for i in range(args.chunks):
            session(args.memory_controller, 300.0, seed=i)
            gc.collect()
            vals.append(rss_mb(proc))
            print(f'session {i + 1:3d}: RSS {vals[-1]:.1f} MB')
        if len(vals) > 2:
            print(f'slope over sessions 2..{len(vals)}: '
                  f'{np.polyfit(np.arange(len(vals) - 1), vals[1:], 1)[0]:+.3f} MB/session')


if __name__ == '__main__':
    main()
