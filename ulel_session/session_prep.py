"""Helper of ``scripts/session.sh``: check a session's settings before any node starts.

``python -m ulel_session.session_prep --scenario S --subject S --controller C --duration D
--seed N --initial-gains G [--realtime] [--set k=v ...]`` loads the session's config exactly
as ``ulel-batch`` would (same files, same checks) and prints, one per line: the parameter
files, then ``--`` and the ``-p name:=value`` overrides for the nodes, then ``--`` and the
session-info JSON for the recorder. A bad setting prints one line naming it, exit 2.
"""
from __future__ import annotations

import argparse
import json
import sys

from . import config as C
from .batch import check_start, session_config


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='session.sh')
    ap.error = lambda m: ap.exit(2, f'session.sh: error: {m}\n')   # one line
    ap.add_argument('--scenario', default='paper')
    ap.add_argument('--subject', default='none')
    ap.add_argument('--controller', default='adaptive')
    ap.add_argument('--duration', type=float, default=None)
    ap.add_argument('--seed', type=int, default=None)
    ap.add_argument('--initial-gains', default=None)
    ap.add_argument('--realtime', action='store_true')
    ap.add_argument('--bridge', action='store_true', help='the plant side is the bridge')
    ap.add_argument('--set', action='append', default=[])
    args = ap.parse_args(argv)
    try:
        sets = C.parse_set(args.set)
        if args.realtime:
            sets['session.realtime'] = True
        if args.duration is not None and not args.duration > 0:
            raise C.ConfigError(f'--duration: must be a positive number, got {args.duration}')
        cfg = session_config(args.scenario, args.controller, args.subject, args.duration,
                             args.seed, args.initial_gains, sets, bridge=args.bridge)
        check_start(cfg)
        files = C.profile_files(args.scenario, args.subject, args.controller)
    except C.ConfigError as exc:
        print(f'session.sh: error: {exc}', file=sys.stderr)
        return 2
    for f in files:
        print(f)
    print('--')
    over = dict(sets)
    over['session.duration'] = cfg['session']['duration']
    over['session.seed'] = cfg['session']['seed']
    over['controller.initial_gains'] = cfg['controller']['initial_gains']
    over['session.realtime'] = cfg['session']['realtime']
    over['controller.delay_samples'] = cfg['controller']['delay_samples']   # resolved
    for k, v in over.items():
        print(f'{k}:={_ros_value(v)}')
    print('--')
    print(json.dumps(C.session_info(cfg, 'graph')))
    return 0


def _ros_value(v) -> str:
    """A value as the ROS command line parses it (YAML)."""
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return '[' + ','.join(_ros_value(float(x) if isinstance(x, int) else x) for x in v) + ']'
    if isinstance(v, str):
        return v if v and ',' not in v else f"'{v}'"
    return str(v)


if __name__ == '__main__':
    sys.exit(main())
