"""Benchmark: one online-PSO update (10 particles x 10 iterations, the real cost).

Prints, for the same controller states taken from a short adaptive batch session:

* ``OnlinePSO.update`` (what the gain server does each 4 ms sample: random block, context,
  compiled swarm, projection): median and p99 in microseconds;
* the bare compiled swarm ``search_gain_increment`` alone;
* PySwarms ``GlobalBestPSO`` (pyswarms 1.3.0) on the same cost (``cost_many(ctx, X)`` as its
  objective), same swarm size, iterations and box, built and run once per sample as an
  online PSO must be; and the ratios.

Goal: >= 20x faster than PySwarms and < 50 us per update. ``--delay 1``: the states of a
session on a plant with a command delay, and the update with the swarm's own predictor (as
the gain server runs it) timed beside the same update without delay. Figures only, no
assertions. Run: ``.venv/bin/python bench/bench_pso.py [--samples N] [--delay 1]``.
"""
from __future__ import annotations

import argparse
import logging
import platform
import time

import numpy as np


def percentile_us(ns, q):
    return float(np.percentile(np.asarray(ns, dtype=float), q)) / 1e3


def realistic_states(duration, seed, controller='adaptive', delay=0):
    """Controller states (theta, q, q', ref, z_prev, u) of an adaptive paper session: the
    arguments ``batch.run`` gives ``OnlinePSO.update`` at each sample (``delay``: on a plant
    with that command delay; the swarm then runs its own predictor, as the gain server)."""
    from ulel_session import batch
    cfg = batch.session_config('paper', controller, 'none', duration=duration, seed=seed,
                               sets={'plant.command_delay_samples': delay})
    tr, wall = batch.run(cfg)
    z_prev = np.vstack([np.zeros((1, 2)), tr.z[:-1]])
    states = [(tr.gains[k].copy(), tr.q[k].copy(), tr.qd[k].copy(), tr.ref[k].copy(),
               z_prev[k].copy(), tr.u[k].copy()) for k in range(len(tr.t))]
    return cfg, states, wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--samples', type=int, default=5000, help='timed updates (and swarms)')
    ap.add_argument('--pyswarms-samples', type=int, default=300)
    ap.add_argument('--duration', type=float, default=25.0,
                    help='simulated seconds of the session the states come from')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--controller', default='adaptive',
                    help='controller profile: adaptive (product) or adaptive_paper')
    ap.add_argument('--delay', type=int, default=0,
                    help='command delay of the plant (0, 1, 2): the update then includes the '
                    'swarm\'s own prediction over it, as in the gain server; the same update '
                    'without delay is timed beside it')
    args = ap.parse_args(argv)

    from ulel_pso.cost import context_from_state, cost_many
    from ulel_pso.pso import search_gain_increment
    from ulel_session import batch

    t0 = time.perf_counter()
    cfg, states, wall = realistic_states(args.duration, args.seed, args.controller,
                                         args.delay)
    print(f'# python {platform.python_version()}, numpy {np.__version__}, '
          f'{platform.machine()}; states: {len(states)} samples of an adaptive paper '
          f'session ({args.duration:g} s simulated in {wall:.2f} s, setup incl. JIT load '
          f'{time.perf_counter() - t0:.2f} s)')
    pso = batch.make_pso(cfg)
    pc = pso.config
    n, it = pc.particles, pc.iterations
    print(f'# swarm: {n} particles x {it} iterations, box +-{list(pc.search_box)}, '
          f'{n * (it + 1)} cost evaluations per update')
    rng = np.random.default_rng(args.seed)
    pick = rng.integers(0, len(states), args.samples)

    # ---- OnlinePSO.update ------------------------------------------------------------
    for k in pick[:200]:                              # warm-up (JIT already cached)
        pso.update(*states[k])
    upd = np.empty(args.samples, dtype=np.int64)
    clock = time.perf_counter_ns
    for i, k in enumerate(pick):
        st = states[k]
        a = clock()
        pso.update(*st)
        upd[i] = clock() - a
    upd0 = None
    if args.delay:                  # the same states, the swarm without a delay predictor
        cfg0 = batch.session_config('paper', args.controller, 'none', duration=1.0,
                                    seed=args.seed)
        pso0 = batch.make_pso(cfg0)
        for k in pick[:200]:
            pso0.update(*states[k])
        upd0 = np.empty(args.samples, dtype=np.int64)
        for i, k in enumerate(pick):
            a = clock()
            pso0.update(*states[k])
            upd0[i] = clock() - a

    # ---- bare compiled swarm ------------------------------------------------------------
    lo, hi, vmax = pso.lo, pso.hi, pso.vmax
    ctxs, xs, vs, rc3s = [], [], [], []
    r12 = np.empty((0, 2, n, 4))
    for k in pick:
        theta, q, qd, ref, zp, u = states[k]
        ctxs.append(context_from_state(pso.p, q, qd, ref, zp, theta, lam=pso.lam, dt=pso.dt,
                                       horizon=pc.horizon, torque_limit=pso.torque_limit,
                                       z_max=pso.z_max, alpha=pc.alpha, beta=pc.beta,
                                       gamma=pc.gamma, u_now=u, kappa=pc.smoothness,
                                       disc=pso.disc, pred=pso.pred))
        xs.append(lo + (hi - lo) * rng.random((n, 4)))
        vs.append((rng.random((n, 4)) - 0.5) * vmax)
        rc3s.append(rng.random((it, n, 4)))
    for i in range(200):
        search_gain_increment(ctxs[i], xs[i].copy(), vs[i].copy(), rc3s[i], r12, lo, hi, vmax,
                              pc.c1, pc.c2, pc.c3, pc.w_min, pc.w_max, pc.v_floor, False, it)
    bare = np.empty(args.samples, dtype=np.int64)
    for i in range(args.samples):
        x, v, ctx, rc3 = xs[i], vs[i], ctxs[i], rc3s[i]
        a = clock()
        search_gain_increment(ctx, x, v, rc3, r12, lo, hi, vmax, pc.c1, pc.c2, pc.c3,
                              pc.w_min, pc.w_max, pc.v_floor, False, it)
        bare[i] = clock() - a

    # ---- the cost alone, all particles of one iteration ----------------------------------
    X = xs[0].copy()
    cost_many(ctxs[0], X)
    cm = np.empty(args.samples, dtype=np.int64)
    for i in range(args.samples):
        a = clock()
        cost_many(ctxs[i], X)
        cm[i] = clock() - a

    # ---- PySwarms GlobalBestPSO on the same cost -------------------------------------------
    import pyswarms
    from pyswarms.single import GlobalBestPSO
    logging.getLogger('pyswarms').setLevel(logging.ERROR)
    options = {'c1': pc.c1, 'c2': pc.c2, 'w': 0.5 * (pc.w_min + pc.w_max)}
    ps_total = np.empty(args.pyswarms_samples, dtype=np.int64)
    ps_opt = np.empty(args.pyswarms_samples, dtype=np.int64)
    ps_best = []
    for i in range(args.pyswarms_samples + 5):
        ctx = ctxs[i % len(ctxs)]
        a = clock()
        opt = GlobalBestPSO(n_particles=n, dimensions=4, options=options,
                            bounds=(lo.copy(), hi.copy()), velocity_clamp=(-vmax[0], vmax[0]))
        b = clock()
        best_cost, best_pos = opt.optimize(lambda X, ctx=ctx: cost_many(ctx, X), iters=it,
                                           verbose=False)
        c = clock()
        if i >= 5:                                    # the first few include imports/warm-up
            ps_total[i - 5] = c - a
            ps_opt[i - 5] = c - b
            ps_best.append(best_cost)

    # ---- ours on the same contexts, for a like-for-like cost comparison -------------------
    ours_best = []
    for i in range(args.pyswarms_samples):
        ctx = ctxs[(i + 5) % len(ctxs)]
        _, j = search_gain_increment(ctx, xs[i].copy(), vs[i].copy(), rc3s[i], r12, lo, hi,
                                     vmax, pc.c1, pc.c2, pc.c3, pc.w_min, pc.w_max,
                                     pc.v_floor, False, it)
        ours_best.append(j)

    def row(name, ns):
        print(f'{name:<44} median {percentile_us(ns, 50):9.2f} us   p99 '
              f'{percentile_us(ns, 99):9.2f} us   (n={len(ns)})')

    print()
    row('OnlinePSO.update (full gain-server step)'
        + (f', delay {args.delay}' if args.delay else ''), upd)
    if upd0 is not None:
        row('OnlinePSO.update without delay (baseline)', upd0)
    row('search_gain_increment (compiled swarm only)', bare)
    row('cost_many, 10 particles (one iteration)', cm)
    row(f'PySwarms {pyswarms.__version__} GlobalBestPSO build+optimize', ps_total)
    row('PySwarms optimize only', ps_opt)
    med = {k: percentile_us(v, 50) for k, v in
           (('upd', upd), ('bare', bare), ('ps', ps_total), ('pso', ps_opt))}
    print()
    print(f'ratio PySwarms (build+optimize) / OnlinePSO.update : {med["ps"] / med["upd"]:8.1f}x'
          f'   (goal >= 20x)')
    print(f'ratio PySwarms (optimize only)  / OnlinePSO.update : {med["pso"] / med["upd"]:8.1f}x')
    print(f'ratio PySwarms (build+optimize) / compiled swarm   : {med["ps"] / med["bare"]:8.1f}x')
    print(f'OnlinePSO.update median {med["upd"]:.1f} us: '
          f'{"meets" if med["upd"] < 50 else "MISSES"} the < 50 us goal; '
          f'{med["upd"] / 4000 * 100:.2f} % of the 4 ms sample')
    print(f'overhead of OnlinePSO.update around the swarm: {med["upd"] - med["bare"]:.1f} us')
    print(f'best J, mean over the same {args.pyswarms_samples} states: ours '
          f'{np.mean(ours_best):.6g}, PySwarms {np.mean(ps_best):.6g} '
          f'(PySwarms: constant w, random r1 r2, no c3 term, no X=0 particle)')


if __name__ == '__main__':
    main()
