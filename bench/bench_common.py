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


class Steal:
    """The share of the machine's CPU time its hypervisor gave to others (``/proc/stat``
    steal) between :meth:`start` and :meth:`pct`: a real-time figure is only comparable
    with the steal beside it (13.5 % during one 30 s session here: 17 % deadline misses with
    any version of the code; about 1 % on average over the evening before)."""

    def __init__(self):
        self.start()

    @staticmethod
    def _read():
        try:
            with open('/proc/stat') as f:
                v = [int(x) for x in f.readline().split()[1:9]]
        except (OSError, ValueError):
            return None
        return v[7], sum(v)

    def start(self):
        self.t0 = self._read()

    def pct(self) -> float:
        """Steal since :meth:`start`, % of all CPU time (NaN where /proc/stat is missing)."""
        t1 = self._read()
        if self.t0 is None or t1 is None or t1[1] == self.t0[1]:
            return float('nan')
        return 100.0 * (t1[0] - self.t0[0]) / (t1[1] - self.t0[1])

