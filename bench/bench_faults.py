"""Deliverable figures of issue 5 (safety and fault tolerance), measured.

    /work/main/.venv/bin/python bench/bench_faults.py [--repeats N] [--pso-kill-s T]

1. fuzzed messages per topic and crashes (hypothesis, in process, into the callbacks:
   test/test_fuzz.py), worst published / applied torque over its limit;
2. e-stop reaction in sample periods (plant applied torque, controller command);
3. controller-loss reaction (kill -9 st_smc_controller in a real-time session.sh session):
   periods from the last /torque_command to the plant's safe state, from the bag;
4. PSO-loss effect on RMS error: the adaptive batch session with the gains frozen from
   ``--pso-kill-s`` (what the controller does when the server is gone) against the
   undisturbed adaptive run, 100 s paper scenario; plus the real-time session.sh kill -9 of
   pso_gain_server (gains after the kill, max |e| in the recorded window).
Every process started here is stopped by PID; ROS_DOMAIN_ID 220..229, localhost only.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'test'))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '220')

import numpy as np  # noqa: E402


def fuzz_figures():
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    import test_fuzz as F
    from ulel_session import graph as G
    crashes, worst = {}, {}
    for name, fn in (('plant_sim', F.fuzz_plant), ('st_smc_controller', F.fuzz_controller),
                     ('reference_generator', F.fuzz_reference_generator),
                     ('pso_gain_server', F.fuzz_pso)):
        ctx = rclpy.Context()
        rclpy.init(context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        try:
            res = fn(ctx, ex)
            crashes[name] = 0
            if name == 'plant_sim':
                node, a = res
                worst['applied by plant_sim'] = float(np.max(np.abs(a) - node.torque_limit))
            elif name == 'st_smc_controller':
                node, u = res
                lim = np.asarray(node.cfg['controller']['torque_limit'])
                worst['published /torque_command'] = float(np.max(np.abs(u) - lim))
            elif name == 'pso_gain_server':
                node, g = res
                print(f'  pso_gain_server published {node.fuzz_refused_gains} /gains the '
                      f'controller would refuse (non-finite or infeasible), {len(g)} valid')
        except Exception as exc:                      # a crash or a failed promise
            crashes[name] = 1
            print(f'  {name}: FAILED: {type(exc).__name__}: {str(exc)[:300]}')
        finally:
            for n in list(ex.get_nodes()):
                ex.remove_node(n)
                n.destroy_node()
            ex.shutdown()
            rclpy.try_shutdown(context=ctx)
    print('fuzz (messages per topic, into the callbacks, interleaved with valid traffic):')
    for (node, topic), n in sorted(F.COUNTS.items()):
        print(f'  {node:<20} {topic:<18} {n:>6}')
    print(f'  crashes / failed promises per node: {crashes}')
    for k, v in worst.items():
        print(f'  worst {k} over its limit: {max(v, 0.0):.3g} N m (max |u| - limit = {v:.3g})')


def estop_figures():
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Bool

    import test_safety as S
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    try:
        plant = S.started_plant(ctx, ex)
        for _ in range(25):
            S.feed_plant(plant, [8.0, 3.0])
        plant._on_estop(Bool(data=True))
        n = 0
        while S.feed_plant(plant, [8.0, 3.0]).tolist() != [0.0, 0.0]:
            n += 1
        print(f'e-stop: plant applies the safe torque {n} periods after the stop arrives '
              f'(0 = the very next sample); controller: zero from the next state '
              f'(test_faults.py)')
    finally:
        for nd in list(ex.get_nodes()):
            ex.remove_node(nd)
            nd.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)


def controller_loss(repeats: int):
    import test_faults as T
    from ulel_session import graph as G
    out = []
    for i in range(repeats):
        with tempfile.TemporaryDirectory() as d:
            rc, err, nodes, k = T.run_session_with_kill(Path(d) / 's', G.CONTROLLER, 221 + i,
                                                        realtime=True, controller='classic',
                                                        after_steps=500)
            msgs, trunc = T.read_bag(Path(d) / 's' / 'bag')
            react, last_cmd, last_state = T.controller_loss_reaction(msgs)
            out.append(react)
            left = [p for p in nodes.values() if T._alive(p)]
            print(f'  run {i}: session.sh rc {rc} (names st_smc_controller: '
                  f'{G.CONTROLLER in err}); last command step {last_cmd}; plant safe '
                  f'{react} periods later; states recorded through {last_state}; '
                  f'truncated bag: {trunc}; processes left: {len(left)}')
    print(f'controller loss -> safe state: {out} periods (watchdog_periods 3; goal <= 4)')


def pso_loss(kill_s: float):
    from ulel_session import batch
    cfg = batch.session_config('paper', 'adaptive', 'none', duration=100.0, seed=0)
    ref, _ = batch.run(cfg)
    s = batch.build(cfg)
    k_kill = int(round(kill_s / cfg['session']['dt']))
    calls = [0]
    orig = s.controller.set_gains

    def set_gains(g):
        calls[0] += 1
        if calls[0] < k_kill:
            orig(g)
    s.controller.set_gains = set_gains
    build = batch.build
    try:
        batch.build = lambda c: s
        frozen, _ = batch.run(cfg)
    finally:
        batch.build = build
    rms0 = np.sqrt(np.mean(ref.e ** 2, axis=0))
    rms1 = np.sqrt(np.mean(frozen.e ** 2, axis=0))
    print(f'PSO loss at {kill_s:g} s (batch, 100 s paper, adaptive, seed 0; gains frozen '
          f'at {frozen.gains[k_kill].round(3).tolist()}):')
    print(f'  RMS e undisturbed {rms0.tolist()} rad; PSO lost {rms1.tolist()} rad; ratio '
          f'{(rms1 / rms0).round(3).tolist()}')
    import test_faults as T
    from ulel_session import config as C
    from ulel_session import graph as G
    with tempfile.TemporaryDirectory() as d:
        rc, err, nodes, k = T.run_session_with_kill(Path(d) / 's', G.PSO_SERVER, 228,
                                                    realtime=True, after_steps=750)
        msgs, _ = T.read_bag(Path(d) / 's' / 'bag')
    last = max(G.decode_gains(m)[0] for m in msgs[G.GAINS])
    cs = sorted((G.decode_controller_state(m, 0.004) for m in msgs[G.CONTROLLER_STATE]),
                key=lambda x: x.k)
    after = [x for x in cs if x.k > last]
    g = np.array([x.gains for x in after])
    b = C.gain_bounds(C.load_config([C.config_dir() / 'ulel.yaml']))
    print(f'  real time session.sh kill -9 pso_gain_server at step ~{k}: rc {rc} (session.sh '
          f'ends the session on any lost node), {len(after)} samples recorded after the '
          f'last /gains: gains constant {bool(np.all(g == g[0]))}, feasible '
          f'{all(b.violation(x) is None for x in g)}, max |e| '
          f'{np.abs([x.e for x in after]).max():.4g} rad')


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--pso-kill-s', type=float, default=10.0)
    a = ap.parse_args()
    fuzz_figures()
    estop_figures()
    controller_loss(a.repeats)
    pso_loss(a.pso_kill_s)


if __name__ == '__main__':
    main()
