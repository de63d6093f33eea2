"""Safety and fault-tolerance figures, measured.

    .venv/bin/python bench/bench_faults.py [--repeats N] [--pso-kill-s T] [--skip-tests]

1. fuzzing and e-stop reaction: the test files that assert them (``test/test_fuzz.py``: >=
   1,000 mutated messages per input topic into every node, no crash, no torque over a limit;
   ``test/test_faults.py`` e-stop tests: the very next sample is safe), run by pytest in a
   child process; their verdict is printed;
2. controller-loss reaction: kill -9 st_smc_controller in a real-time session run by the
   launcher (:func:`ulel_session.launch.session`): periods from the last /torque_command to
   the plant's safe state, from the bag;
3. PSO-loss effect on RMS error: the adaptive batch session with the gains frozen from
   ``--pso-kill-s`` (what the controller does when the server is gone) against the
   undisturbed adaptive run, 100 s paper scenario; plus kill -9 of pso_gain_server in a
   real-time session (gains after the kill, max |e| in the recorded window).
Every process started here is stopped by PID, in a ROS domain of its own, localhost only.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ulel_session.rosenv import ensure_ros_env, reserve_domain_id  # noqa: E402

DT = 0.004


def test_figures():
    """Run the tests that assert the fuzz and e-stop figures; print their verdict."""
    for what, target in (('fuzz (>= 1,000 messages per input topic, every node)',
                          'test/test_fuzz.py'),
                         ('e-stop during motion: next sample safe (plant), zero from the '
                          'next state (controller)', 'test/test_faults.py -k estop')):
        r = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                            *target.split()], cwd=ROOT, capture_output=True, text=True)
        last = [x for x in r.stdout.splitlines() if x.strip()][-1:] or ['(no output)']
        print(f'{what}: {"PASS" if r.returncode == 0 else "FAIL"} ({last[0].strip()})')


def kill_at(victim: str, step: int, state: dict):
    """A session ``poll``: kill -9 ``victim`` once the plant reported ``step``."""
    def poll(sess):
        k = int(float(sess.listener.values.get(sess.plant, {}).get('step', 0) or 0))
        if 'k' not in state and k >= step and sess.children.alive(victim):
            os.kill(sess.children.pids()[victim], signal.SIGKILL)
            state['k'] = k
    return poll


def bag_messages(bagdir: Path, topics):
    """``{topic: [message]}`` of a (possibly truncated) bag."""
    from rclpy.serialization import deserialize_message

    from ulel_session import graph as G
    from ulel_session.bag import BagReader
    reader = BagReader(bagdir, allow_truncated=True)
    out = {t: [] for t in topics}
    for m in reader.messages(list(topics)):
        out[m.topic].append(deserialize_message(m.data, G.message_class(m.topic)))
    return out, reader.truncated


def safe_after_loss(msgs):
    """``(periods, last command step, last recorded state step)``: from the last
    /torque_command to the first sample after which every applied torque is zero."""
    from ulel_session import graph as G
    last_cmd = max(G.decode_torque(m, DT)[0] for m in msgs[G.TORQUE_COMMAND])
    js = [G.decode_joint_state(m, G.dt_ns(DT)) for m in msgs[G.JOINT_STATES]]
    after = sorted((k, tuple(e)) for k, _, _, e in js if k > last_cmd)
    if not after:
        return None, last_cmd, None
    ks = np.array([k for k, _ in after])
    moving = np.flatnonzero(np.any(np.array([e for _, e in after]) != 0.0, axis=1))
    i = int(moving[-1]) + 1 if len(moving) else 0
    if i >= len(ks):
        return None, last_cmd, int(ks[-1])
    # effort in state k is the torque applied over sample k - 1
    return int(ks[i] - 1 - last_cmd), last_cmd, int(ks[-1])


def realtime_kill(out: Path, victim: str, step: int, controller: str, domain: int):
    from ulel_session.launch import session
    state = {}
    s = session(out, ['--controller', controller, '--duration', '7', '--seed', '1',
                      '--realtime'], domain_id=domain, poll=kill_at(victim, step, state))
    res = s.run()
    left = [n for n in s.children.procs if s.children.alive(n)]
    return res, state.get('k'), left


def controller_loss(repeats: int, domain: int):
    from ulel_session import graph as G
    out = []
    for i in range(repeats):
        with tempfile.TemporaryDirectory() as d:
            res, k, left = realtime_kill(Path(d) / 's', G.CONTROLLER, 500, 'classic', domain)
            msgs, trunc = bag_messages(Path(d) / 's' / 'bag', (G.TORQUE_COMMAND,
                                                               G.JOINT_STATES))
        react, last_cmd, last_state = safe_after_loss(msgs)
        out.append(react)
        print(f'  run {i}: launcher exit {res.exit_code} ({res.reason}); killed at step {k}; '
              f'last command step {last_cmd}; plant safe {react} periods later; states '
              f'recorded through {last_state}; truncated bag: {trunc}; processes left: '
              f'{len(left)}')
    print(f'controller loss -> safe state: {out} periods (watchdog_periods 3; goal <= 4)')


def pso_loss(kill_s: float, domain: int):
    from ulel_session import batch
    from ulel_session import config as C
    from ulel_session import factory
    from ulel_session import graph as G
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
    with tempfile.TemporaryDirectory() as d:
        res, k, _ = realtime_kill(Path(d) / 's', G.PSO_SERVER, 750, 'adaptive', domain)
        msgs, _ = bag_messages(Path(d) / 's' / 'bag', (G.GAINS, G.CONTROLLER_STATE))
    last = max(G.decode_gains(m)[0] for m in msgs[G.GAINS])
    cs = sorted((G.decode_controller_state(m, DT) for m in msgs[G.CONTROLLER_STATE]),
                key=lambda x: x.k)
    after = [x for x in cs if x.k > last]
    g = np.array([x.gains for x in after])
    b = factory.gain_bounds(factory.load_config([C.config_dir() / 'ulel.yaml']))
    print(f'  real time kill -9 pso_gain_server at step ~{k}: launcher exit {res.exit_code} '
          f'({res.reason}), {len(after)} samples recorded after the last /gains: gains '
          f'constant {bool(np.all(g == g[0]))}, feasible '
          f'{all(b.violation(x) is None for x in g)}, max |e| '
          f'{np.abs([x.e for x in after]).max():.4g} rad')


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--pso-kill-s', type=float, default=10.0)
    ap.add_argument('--skip-tests', action='store_true', help='no fuzz / e-stop tests')
    a = ap.parse_args()
    domain = reserve_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ensure_ros_env()
    if not a.skip_tests:
        test_figures()
    controller_loss(a.repeats, domain)
    pso_loss(a.pso_kill_s, domain)


if __name__ == '__main__':
    main()
