"""The command line of the launcher (``scripts/session.sh``: ``python -m
ulel_session.launch_cli``): its flags -> a session of :mod:`ulel_session.launch`, its
printout and exit code."""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from .launch import EXIT_FAILED, EXIT_USAGE, session
from .plan import LIVE_PORT, PROG, UsageError, node_params_of


def _miss_rate(text: str) -> float:
    t = text.strip()
    try:
        return float(t[:-1]) / 100.0 if t.endswith('%') else float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a fraction or a percentage, got '{text}'")


def parser(prog: str = PROG) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description='One session of the node graph, each '
                                 'node its own process, recorded; prints its summary.')
    ap.error = lambda m: ap.exit(EXIT_USAGE, f'{prog}: error: {m}\n')     # one line
    ap.add_argument('--controller', default='adaptive', help='classic, adaptive or shtessel')
    ap.add_argument('--scenario', default='paper')
    ap.add_argument('--subject', default='none')
    ap.add_argument('--duration', help='simulated seconds')
    ap.add_argument('--seed')
    ap.add_argument('--initial-gains', help='good, bad or K1,K1,K2,K2')
    ap.add_argument('--realtime', action='store_true', help='250 Hz wall clock')
    ap.add_argument('--out', help='session directory (default out/session_<time>_<pid>)')
    ap.add_argument('--no-record', action='store_true', help='no recorder, no summary')
    ap.add_argument('--no-compose', action='store_true',
                    help='lockstep: one process per node (default: the controller with the '
                    'PSO server, the plant with the reference generator, two containers)')
    ap.add_argument('--bridge', help="'virtual': hardware_bridge on virtual drives")
    ap.add_argument('--set', action='append', default=[], metavar='section.key=value')
    ap.add_argument('--param', action='append', default=[], metavar='NODE:NAME=VALUE',
                    help='a node option of one node (or * for all), e.g. '
                    'plant_sim:rt.thread=true')
    ap.add_argument('--quiet', action='store_true', help='no progress, no closing line')
    ap.add_argument('--subject-id', help='stored in the recording (session info)')
    ap.add_argument('--operator', help='stored in the recording (session info)')
    ap.add_argument('--notes', help='stored in the recording (session info)')
    ap.add_argument('--live', nargs='?', type=int, const=LIVE_PORT, metavar='PORT',
                    help=f'start the live view (Foxglove WebSocket, default {LIVE_PORT})')
    ap.add_argument('--max-miss-rate', type=_miss_rate, default=0.01, metavar='R',
                    help='real time: exit 3 above this deadline-miss fraction '
                    '(0.01 or 1%%; default 1%%)')
    return ap


def prep_args_of(a) -> list[str]:
    """The settings (:func:`ulel_session.plan.settings_parser`) of parsed command-line flags."""
    out = ['--controller', a.controller, '--scenario', a.scenario, '--subject', a.subject]
    for flag, v in (('--duration', a.duration), ('--seed', a.seed),
                    ('--initial-gains', a.initial_gains)):
        if v is not None:
            out += [flag, v]
    if a.realtime:
        out.append('--realtime')
    for s in a.set:
        out += ['--set', s]
    return out


def default_out() -> Path:
    root = Path(__file__).resolve().parent.parent
    return root / 'out' / f'session_{time.strftime("%Y%m%d_%H%M%S")}_{os.getpid()}'


def main(argv=None) -> int:
    """``session.sh``: parse the flags, run one session, print, exit code."""
    a = parser().parse_args(argv)
    try:
        s = session(Path(a.out).absolute() if a.out else default_out(), prep_args_of(a),
                    node_params=node_params_of(a.param), compose=not a.no_compose,
                    record=not a.no_record, bridge=a.bridge, live_port=a.live,
                    info={'subject_id': a.subject_id, 'operator': a.operator,
                          'notes': a.notes},
                    max_miss_rate=a.max_miss_rate, quiet=a.quiet, handle_signals=True)
        res = s.run()
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return EXIT_USAGE
    except RuntimeError as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return EXIT_FAILED
    if res.exit_code >= 128:
        return res.exit_code
    s.report(res)
    return res.exit_code


if __name__ == '__main__':
    sys.exit(main())
