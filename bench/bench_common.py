"""What the graph benches share: the session flags and the launcher arguments they make."""
from __future__ import annotations


def add_session_flags(ap, duration: float, seed: bool = True) -> None:
    """``--duration`` (default ``duration`` s), ``--controller``, ``--scenario``,
    ``--subject``, (``seed``) ``--seed`` and ``--param NODE:NAME=VALUE`` (repeatable, as
    ``session.sh --param``) of a bench session."""
    ap.add_argument('--duration', type=float, default=duration)
    ap.add_argument('--controller', default='adaptive')
    ap.add_argument('--scenario', default='paper')
    ap.add_argument('--subject', default='none')
    if seed:
        ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--param', action='append', default=[], metavar='NODE:NAME=VALUE',
                    help='a node option, as session.sh --param')


def session_args(a, realtime: bool = False) -> list[str]:
    """The launcher's settings (``plan.settings_parser``) of those flags."""
    out = ['--controller', a.controller, '--scenario', a.scenario, '--subject', a.subject,
           '--duration', repr(float(a.duration))]
    if getattr(a, 'seed', None) is not None:
        out += ['--seed', str(a.seed)]
    return out + (['--realtime'] if realtime else [])


def node_params(a) -> dict:
    """``launch.session(node_params=...)`` of the ``--param`` flags, as session.sh makes them
    (``launch.node_params_of``: a bad one raises ``UsageError`` with its reason)."""
    from ulel_session.launch import node_params_of
    return node_params_of(getattr(a, 'param', ()))
