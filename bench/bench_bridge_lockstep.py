"""Lockstep CANopen path against plant_sim in the same run: wall time of a session each.

    python bench/bench_bridge_lockstep.py [--duration 100] [--controller adaptive]
        [--no-compose] [--record]

Runs, in one process and one after the other: the plain rclpy lockstep ping-pong
(``bench/pingpong.py``'s baseline, 10 s), ``session.sh --bridge virtual`` (lockstep: one SYNC
per step) and the same session on ``plant_sim``, and prints each session's speed (simulated
s per wall s, from the plant side's first step to /session/done, ``outcome.json``
``phases_s``), and to the last node's exit (the recorder's drain included), beside the
ping-pong's round trip. A figure, not a test; quote the machine's load beside it.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ulel_session.rosenv import ensure_ros_env  # noqa: E402

ensure_ros_env()


def _session(out, args, bridge):
    from ulel_session.launch import session
    prep = ['--controller', args.controller, '--duration', str(args.duration),
            '--seed', '0']
    s = session(out, prep, record=args.record, bridge='virtual' if bridge else None,
                compose=not args.no_compose)
    res = s.run()
    o = json.loads((Path(out) / 'outcome.json').read_text())
    ph = o['phases_s']
    wall = ph['ended'] - ph['running']
    return res, o, wall, ph['stopped'] - ph['running']


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=100.0)
    ap.add_argument('--controller', default='adaptive')
    ap.add_argument('--no-compose', action='store_true')
    ap.add_argument('--record', action='store_true')
    ap.add_argument('--pingpong', type=float, default=10.0)
    args = ap.parse_args(argv)
    import pingpong
    from ulel_session.rosenv import reserve_domain_id
    pp = pingpong.run('lockstep', args.pingpong, reserve_domain_id())
    print(f'ping-pong (lockstep, plain rclpy): {json.dumps(pp)}', flush=True)
    with tempfile.TemporaryDirectory(prefix='ulel-bench-bl-') as d:
        for name, bridge in (('bridge', True), ('plant_sim', False)):
            res, o, wall, whole = _session(os.path.join(d, name), args, bridge)
            print(f'{name:9s} lockstep {args.controller} {args.duration:g} s: exit '
                  f'{o["exit_code"]}, {args.duration / wall:.2f}x real time '
                  f'({wall:.1f} s wall from the first step to /session/done; '
                  f'{args.duration / whole:.2f}x to the last exit, {whole:.1f} s, the '
                  f'recorder\'s drain included)', flush=True)
    pp2 = pingpong.run('lockstep', args.pingpong, reserve_domain_id())
    print(f'ping-pong again: {json.dumps(pp2)}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
