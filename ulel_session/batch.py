"""``ulel-batch``: one session (or a sweep) of the pure cores in a plain loop, no ROS.

Step ``k`` (``t_k = k dt``), in the same order as the node graph in lockstep::

    q, q'      = plant.measure()                      plant_sim      -> /joint_states(k)
    ref, d     = scenario at t_k                      reference_gen  -> /reference, /disturbance
    u          = controller.step(q, q', ref)          st_smc         -> /torque_command(k)
    plant.step(u, d)                                  plant_sim integrates t_k -> t_k+1
    gains(k+1) = pso.update(gains(k), state(k))       pso_gain_server -> /gains(k+1)

The graph runs these same objects on the values carried by its messages (float64, exact),
so a lockstep session of the nodes reproduces this loop bit for bit.
"""
from __future__ import annotations

import argparse
import itertools
import math
import os
import sys
import time

from . import config as C
from .analysis import to_json
# the factories and the trace live in their own modules (nodes import those, never batch);
# re-exported here for the callers of ``batch.make_plant``, ``batch.Trace``, ...
from .factory import (SessionCores, build, disturbance_at, make_controller,  # noqa: F401
                      make_plant, make_pso, plant_model, reference_at)
from .plan import UsageError, check_start, plan, session_config  # noqa: F401
from .trace import CostStats, Trace, empty_trace, summary_extra, summary_of  # noqa: F401


def _simulate(s: SessionCores, buf_len: int, on_full, progress=None) -> float:
    """The loop of the module docstring; rows go to a buffer of ``buf_len`` samples that is
    handed to ``on_full(trace, rows)`` whenever it is full and at the end. Returns wall s."""
    n, dt = s.n_steps, s.dt
    tr = empty_trace(buf_len, dt)
    kind = s.scenario.disturbance_kind
    t0 = time.perf_counter()
    i = 0
    applied = None                  # the plant's echo of the torque of the previous sample
    ctrl, pso = s.controller, s.pso
    for k in range(n):
        q, qd = s.plant.measure()
        ref = reference_at(s.scenario, k, dt)
        d = disturbance_at(s.scenario, k, dt)
        out = ctrl.step(q, qd, ref, applied)
        if pso is not None and pso.delay_samples != ctrl.delay_samples:
            pso.follow_delay(ctrl.delay_samples, ctrl.detector.commands(ctrl.delay_samples))
        applied = s.plant.step(out.u, d, kind)
        tr.t[i] = k * dt
        tr.q[i], tr.qd[i], tr.ref[i] = q, qd, ref
        tr.e[i], tr.e_dot[i], tr.s[i], tr.z[i] = out.e, out.e_dot, out.s, out.z
        tr.u[i], tr.u_applied[i], tr.d[i], tr.gains[i] = out.u, applied, d, out.gains
        if s.pso is not None:
            res = s.pso.update(out.gains, q, qd, ref, out.z_prev, out.u, out.predicted)
            s.controller.set_gains(res.gains)
            tr.cost[i] = res.cost
            tr.increment[i] = res.increment
        i += 1
        if i == buf_len:
            on_full(tr, i)
            i = 0
        if progress is not None and k % 2500 == 0:
            progress(k, n)
    if i:
        on_full(tr, i)
    return time.perf_counter() - t0


def run(cfg, progress=None) -> tuple[Trace, float]:
    """Run one session; returns its whole trace and the wall time of the loop (s)."""
    s = build(cfg)
    n = max(s.n_steps, 1)
    kept = []
    wall = _simulate(s, n, lambda tr, rows: kept.append(tr), progress)
    return (kept[0] if kept else empty_trace(0, s.dt)), wall


def run_streaming(cfg, progress=None) -> tuple[dict, float]:
    """Run one session keeping no trace (memory independent of the duration).

    Returns the summary (the same numbers as ``summary_of(cfg, *run(cfg))``) and the wall
    time of the loop (s).
    """
    from .analysis import CHUNK, SummaryAccumulator
    from .law_figures import LawFigures
    s = build(cfg)
    acc = SummaryAccumulator()
    lf = LawFigures(cfg['gains']['k1_max'])
    first: list = []
    costs = CostStats()

    def sink(tr, rows):
        if not first:
            first.append(tr.gains[0].copy())
        acc.add(tr.t[:rows], tr.e[:rows], tr.e_dot[:rows], tr.u_applied[:rows],
                tr.gains[:rows])
        lf.add(tr.t[:rows], tr.e[:rows], tr.gains[:rows])
        costs.add(tr.cost[:rows])

    wall = _simulate(s, CHUNK, sink, progress)
    extra = summary_extra(cfg, first[0] if first else None, costs) | lf.result()
    return acc.result(wall_time_s=wall, extra=extra), wall


# ------------------------------------------------------------------------------- CLI

def _one(job, bag=None):
    """Pool / cluster worker: ``job`` = dict of session_config kwargs; returns the summary.

    With ``bag`` (a folder), the whole trace is kept and written there as a session folder
    (``bag/`` + ``summary.json``); the summary is the same either way.
    """
    cfg = session_config(**job)
    if bag is None:
        return run_streaming(cfg)[0]
    from pathlib import Path
    from .batch_bag import write_trace_bag
    tr, wall = run(cfg)
    summ = summary_of(cfg, tr, wall)
    write_trace_bag(str(Path(bag) / 'bag'), cfg, tr)
    to_json(summ, str(Path(bag) / 'summary.json'))
    return summ


FIGURES = ('rms_e', 'rms_e_dot', 'max_abs_e', 'rms_u', 'tv_u')


def sweep_table(results) -> str:
    """Mean and standard deviation per figure and joint, grouped by controller/start/subject."""
    from .analysis import aggregate
    lines = [f'{"controller":<10} {"subject":<10} {"start":<6} {"n":>3}  '
             + '  '.join(f'{f + "[" + j[0] + "]":>20}' for f in FIGURES for j in ('sh', 'el'))]
    for g in aggregate(results):
        cells = [f'{_g4(g["mean"][f][j]):>11} ± {_g2(g["std"][f][j]):<6}'
                 for f in FIGURES for j in range(2)]
        lines.append(f'{g["controller"]:<10} {g["subject"]:<10} {g["start"]:<6} {g["n"]:>3}  '
                     + '  '.join(cells))
    return '\n'.join(lines)


def _g4(v):
    return 'n/a' if v is None else f'{v:.4g}'


def _g2(v):
    return 'n/a' if v is None else f'{v:.2g}'


def _split(v):
    return [x.strip() for x in v.split(',') if x.strip()] if isinstance(v, str) else v


def main(argv=None):
    from . import cli
    ap = cli.Parser(prog='ulel-batch', description=__doc__.split('\n')[0])
    ap.add_argument('--scenario', default='paper')
    ap.add_argument('--controller', default='adaptive',
                    help='classic|adaptive|shtessel (with --sweep: a comma list)')
    ap.add_argument('--subject', default='none', help='none|subject_1|subject_2 (sweep: list)')
    ap.add_argument('--duration', type=float, default=None,
                    help='simulated seconds (default: session.duration, 100)')
    ap.add_argument('--seed', default=None,
                    help='integer (sweep: comma list or A-B range); default: session.seed')
    ap.add_argument('--initial-gains', default=None,
                    help="good|bad|K1_1,K1_2,K2_1,K2_2 (sweep: ';'-separated list); "
                         "default: controller.initial_gains")
    ap.add_argument('--set', action='append', default=[], metavar='SECTION.KEY=VALUE',
                    help='override any config value (repeatable)')
    ap.add_argument('--config', action='append', default=[], metavar='FILE',
                    help='extra ROS parameter file applied after the profiles')
    ap.add_argument('--out', dest='out', metavar='FILE.json',
                    help='write the summary JSON here (sweep: settings, runs, groups)')
    ap.add_argument('--json', dest='out', help=argparse.SUPPRESS)     # the old name
    ap.add_argument('--bag', metavar='DIR',
                    help='also record the session as a bag in DIR (a new or empty folder); '
                         'with --sweep: one session folder per run, DIR/<run>/{bag,summary.json}')
    ap.add_argument('--sweep', action='store_true',
                    help='run the product of the lists on a process pool over all cores')
    ap.add_argument('--jobs', type=int, default=os.cpu_count() or 1,
                    help='local pool size (--sweep)')
    ap.add_argument('--scheduler', metavar='ADDRESS',
                    help='run the sweep on a Dask distributed cluster, e.g. tcp://host:8786')
    ap.add_argument('--quiet', action='store_true', help='no progress lines on stderr')
    args = ap.parse_args(argv)
    try:
        sets = C.parse_set(args.set)
        if args.duration is not None and not (math.isfinite(args.duration)
                                              and args.duration > 0):
            raise C.ConfigError(f'--duration: must be a positive number, got {args.duration}')
        if args.out:
            cli.check_out_file('--out', args.out, '.json')
        for f in args.config:
            cli.check_in_text('--config', f)
        if args.scheduler and not args.sweep:
            raise C.ConfigError('--scheduler: only with --sweep')
        if args.jobs < 1:
            raise C.ConfigError(f'--jobs: must be >= 1, got {args.jobs}')
        if args.sweep:
            if args.bag:
                cli.check_out_dir('--bag', args.bag)
            return _sweep(args, sets)
        if args.bag:
            cli.check_new_bag('--bag', args.bag)
        seed = None
        if args.seed is not None:
            seeds = _parse_seeds(args.seed)
            if len(seeds) != 1:
                raise C.ConfigError('--seed: one integer expected without --sweep')
            seed = seeds[0]
        args.seed = seed
        cfg = plan(args, prog='ulel-batch').cfg
    except (C.ConfigError, cli.CliError) as exc:
        return cli.fail('ulel-batch', exc)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return cli.EXIT_USAGE
    if args.bag:
        from .batch_bag import write_trace_bag
        tr, wall = run(cfg)
        summ = summary_of(cfg, tr, wall)
        with cli.OutDir(args.bag):
            write_trace_bag(args.bag, cfg, tr)
    else:
        summ, _ = run_streaming(cfg)
    summ['initial_gains_spec'] = cfg['controller']['initial_gains']
    text = to_json(summ)
    if args.out:
        cli.write_text_atomic(args.out, text + '\n')
    print(text)
    return 0


def _parse_seeds(spec):
    out = []
    for part in str(spec).split(','):
        part = part.strip()
        if not part:
            continue
        try:
            if '-' in part[1:]:
                a, b = part.split('-', 1)
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise C.ConfigError(f'--seed: {part!r} is not an integer or A-B range') from None
    if not out or any(s < 0 for s in out):
        raise C.ConfigError(f'--seed: expected non-negative integers, got {spec!r}')
    return out


def run_name(job) -> str:
    """Folder name of one sweep run: ``controller_start_subject_sSEED``."""
    import re
    start = job['initial_gains'] if job['controller'] != 'classic' else 'fixed'
    name = f'{job["controller"]}_{start}_{job["subject"]}_s{job["seed"]}'
    return re.sub(r'[^A-Za-z0-9_.+-]', '-', name)


def sweep_jobs(args, sets) -> list[dict]:
    """The runs of a sweep (session_config kwargs), each checked in the parent."""
    from . import cli
    jobs, seen = [], []
    for ctrl, subj, start, seed in itertools.product(
            _split(args.controller), _split(args.subject),
            [g for g in (args.initial_gains or 'good').split(';') if g],
            _parse_seeds(args.seed if args.seed is not None else '0')):
        job = dict(scenario=args.scenario, controller=ctrl, subject=subj,
                   duration=args.duration, seed=seed, initial_gains=start, sets=sets,
                   extra_files=tuple(os.path.abspath(f) for f in args.config))
        if ctrl == 'classic':      # fixed gains: the start is irrelevant, run each seed once
            job['initial_gains'] = 'good'
            if job in seen:
                continue
        seen.append(dict(job))
        cfg = session_config(**job)      # fail fast, in the parent, on a bad combination
        check_start(cfg)
        job['duration'] = float(cfg['session']['duration'])    # stored as run
        jobs.append(job)
    if not jobs:
        raise cli.CliError('--sweep: no runs (empty --controller/--subject/--seed lists)')
    return jobs


def run_pool(jobs, bags=None, jobs_n=1, progress=None) -> list[dict]:
    """Summaries of ``jobs`` on a local process pool, in job order.

    The workers come from a fork server (``forkserver``, this module preloaded), never a
    fork of the caller: a fork copies a process with other threads running (rclpy's and
    the middleware's in a test process or a node, numba's) in whatever state they held,
    and a worker of the plain fork pool once died of it (SIGSEGV in its garbage collector,
    in the full test suite).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    bags = bags or [None] * len(jobs)
    results = [None] * len(jobs)
    ctx = multiprocessing.get_context('forkserver')
    ctx.set_forkserver_preload([__name__])
    with ProcessPoolExecutor(max_workers=max(1, min(jobs_n, len(jobs))),
                             mp_context=ctx) as ex:
        futs = {ex.submit(_one, j, b): i for i, (j, b) in enumerate(zip(jobs, bags))}
        for f in as_completed(futs):
            results[futs[f]] = f.result()
            if progress:
                progress.step()
    return results


#: Seconds to wait for the scheduler of ``--scheduler`` before giving up.
CONNECT_TIMEOUT = 10.0


def connect_scheduler(address, timeout: float | None = None):
    """A ``distributed.Client`` of the cluster at ``address`` (one-line error if none)."""
    from . import cli
    try:
        from distributed import Client
    except ImportError as exc:
        raise cli.CliError(f'--scheduler: Dask distributed is not installed ({exc})') from None
    try:
        timeout = CONNECT_TIMEOUT if timeout is None else timeout
        return Client(address, timeout=f'{timeout:g}s', set_as_default=False)
    except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, ValueError(bad address)
        raise cli.CliError(f'--scheduler {address}: cannot connect '
                           f'({type(exc).__name__}: {cli.one_line(exc)})') from None


def run_cluster(client, jobs, bags=None, progress=None) -> list[dict]:
    """Summaries of ``jobs`` on a Dask distributed cluster, in job order (the same worker
    function as the local pool: identical results per seed)."""
    from distributed import as_completed
    bags = bags or [None] * len(jobs)
    futs = client.map(_one, jobs, bags, pure=False)
    index = {f.key: i for i, f in enumerate(futs)}
    results = [None] * len(jobs)
    for f in as_completed(futs, loop=client.loop):
        results[index[f.key]] = f.result()
        if progress:
            progress.step()
    return results


def _sweep(args, sets):
    from pathlib import Path
    from . import cli
    from .analysis import aggregate
    try:
        jobs = sweep_jobs(args, sets)
        bags = None
        if args.bag:
            bags = [str(Path(args.bag) / run_name(j)) for j in jobs]
            for b in bags:
                cli.check_new_bag('--bag', b)
        client = connect_scheduler(args.scheduler) if args.scheduler else None
    except (C.ConfigError, cli.CliError) as exc:
        return cli.fail('ulel-batch', exc)
    try:
        workers = (sum(client.nthreads().values()) if client is not None
                   else min(args.jobs, len(jobs)))
        where = f'cluster {args.scheduler}' if client is not None else 'local pool'
        prog = None
        if not args.quiet:
            print(f'ulel-batch: sweep of {len(jobs)} runs on {where} ({workers} workers)',
                  file=sys.stderr)
            prog = cli.Progress('ulel-batch', len(jobs), 'runs', workers=workers)
        import contextlib
        with (cli.OutDir(args.bag) if args.bag else contextlib.nullcontext()):
            if client is not None:
                results = run_cluster(client, jobs, bags, prog)
            else:
                results = run_pool(jobs, bags, args.jobs, prog)
    except Exception as exc:  # noqa: BLE001 - a worker lost, a package missing on a worker
        return cli.fail('ulel-batch', f'--sweep: a run failed: {type(exc).__name__}: '
                        f'{cli.one_line(exc)}')
    finally:
        if client is not None:
            client.close()
    for i, (job, r) in enumerate(zip(jobs, results)):
        r['initial_gains_spec'] = job['initial_gains'] if job['controller'] != 'classic' else '-'
        r['settings'] = sweep_settings(job)
        if bags:
            r['session_dir'] = os.path.abspath(bags[i])
    print(sweep_table(results))
    if args.out:
        doc = {'kind': 'ulel-sweep', 'settings': {
                   'scenario': args.scenario, 'controller': _split(args.controller),
                   'subject': _split(args.subject),
                   'initial_gains': [g for g in (args.initial_gains or 'good').split(';') if g],
                   'seeds': _parse_seeds(args.seed if args.seed is not None else '0'),
                   'duration': args.duration, 'set': sets,
                   'config': [os.path.abspath(f) for f in args.config],
                   'scheduler': args.scheduler or 'local'},
               'runs': results, 'groups': aggregate(results)}
        cli.write_text_atomic(args.out, to_json(doc) + '\n')
    return 0


def sweep_settings(job) -> dict:
    """The settings of one run as stored in the sweep JSON (enough to run it again)."""
    return {'scenario': job['scenario'], 'controller': job['controller'],
            'subject': job['subject'], 'seed': job['seed'],
            'initial_gains': job['initial_gains'], 'duration': job['duration'],
            'set': dict(job['sets'] or {}), 'config': list(job['extra_files'])}


if __name__ == '__main__':
    sys.exit(main())
