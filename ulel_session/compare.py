"""``python -m ulel_session.compare INPUT ...``: session summaries side by side.

``INPUT`` is a summary JSON (``ulel-batch --out``, ``DIR/summary.json``), a sweep JSON of
``ulel-batch --sweep`` (one column per controller/start group: mean over its runs, with
``± std`` when a group has several), a session folder, a bag folder or a ``.mcap`` (its
``summary.json``, else analysed from the bag). Bad input: one line, exit 2.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from . import cli

ROWS = (('rms_e', 'RMS e [rad]'), ('rms_e_dot', 'RMS e\' [rad/s]'), ('max_abs_e', 'max |e| [rad]'),
        ('rms_u', 'RMS u [N m]'), ('tv_u', 'TV(u) [N m]'))
SCOPES = ('overall', 'passive', 'resistive', 'assistive')


def label(s: dict, path: str) -> str:
    """``controller/start``; a session's ``DIR/summary.json`` is named by its directory."""
    p = Path(path)
    if p.name == 'summary.json':
        return p.parent.name.replace('_', '/', 1)
    ctrl = s.get('controller', '?')
    start = s.get('initial_gains_spec') or p.stem.split('_')[-1]
    return ctrl if ctrl == 'classic' else f'{ctrl}/{start}'


def _column_of_group(g: dict) -> dict:
    """A sweep group as one column: ``{scope: {figure: (mean [2], std [2])}}`` + gains."""
    col = {'overall': {k: (g['mean'].get(k), g['std'].get(k)) for k, _ in ROWS}}
    for ph in SCOPES[1:]:
        p = (g.get('phases') or {}).get(ph) or {}
        col[ph] = {k: ((p.get('mean') or {}).get(k), (p.get('std') or {}).get(k))
                   for k, _ in ROWS}
    col['n'] = g.get('n', 1)
    return col


def _column_of_summary(s: dict) -> dict:
    col = {'overall': {k: (s.get(k), None) for k, _ in ROWS}, 'n': 1,
           'gains_final': s.get('gains_final') or {},
           'gain_convergence_time_s': s.get('gain_convergence_time_s')}
    for ph in SCOPES[1:]:
        p = (s.get('phases') or {}).get(ph) or {}
        col[ph] = {k: (p.get(k), None) for k, _ in ROWS}
    return col


def columns(path) -> list[tuple[str, dict]]:
    """``[(name, column)]`` of one input (several for a sweep JSON)."""
    from .analysis import aggregate
    p = Path(path)
    if p.is_file() and p.suffix == '.json':
        try:
            doc = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise cli.CliError(f'{p}: cannot read summary ({cli.one_line(exc)})') from None
        if isinstance(doc, dict) and isinstance(doc.get('runs'), list):
            groups = doc.get('groups') or aggregate(doc['runs'])
            return [(g['group'] + (f' n={g["n"]}' if g.get('n', 1) > 1 else ''),
                     _column_of_group(g)) for g in groups]
        if not isinstance(doc, dict) or 'rms_e' not in doc:
            raise cli.CliError(f'{p}: neither a session summary nor a sweep JSON')
        return [(label(doc, str(p)), _column_of_summary(doc))]
    bag = cli.find_bag(p, 'INPUT')
    summ_file = cli.session_dir_of(bag) / 'summary.json'
    if summ_file.is_file():
        return columns(summ_file)
    from .analyze_cli import analyze
    return [(cli.session_dir_of(bag).name, _column_of_summary(analyze(bag)))]


def _cell(v, sd, j, w):
    if not v or v[j] is None:
        return f'{"-":>{w}}'
    if sd and sd[j] is not None:
        return f'{f"{v[j]:.4g}±{sd[j]:.2g}":>{w}}'
    return f'{v[j]:>{w}.4g}'


def table(summaries: list[tuple[str, dict]]) -> str:
    """The side-by-side text table of ``[(path, summary dict)]`` (single summaries)."""
    return table_of_columns([(label(s, p), _column_of_summary(s)) for p, s in summaries])


def table_of_columns(cols: list[tuple[str, dict]]) -> str:
    names = [n for n, _ in cols]
    w = max(16, *(len(n) + 2 for n in names))
    out = [f'{"figure":<24}{"joint":<10}' + ''.join(f'{n:>{w}}' for n in names)]
    for scope in SCOPES:
        out.append(f'-- {scope}')
        for key, title in ROWS:
            for j, joint in enumerate(('shoulder', 'elbow')):
                cells = [_cell(*c[scope].get(key, (None, None)), j, w) for _, c in cols]
                out.append(f'{title:<24}{joint:<10}' + ''.join(cells))
    if any('gains_final' in c for _, c in cols):
        out.append('-- gains')
        for g in ('K1_1', 'K1_2', 'K2_1', 'K2_2'):
            out.append(f'{g + " final":<34}' + ''.join(
                f'{(c.get("gains_final") or {}).get(g, float("nan")) or float("nan"):>{w}.4g}'
                for _, c in cols))
        out.append(f'{"convergence time [s]":<34}' + ''.join(
            f'{(c.get("gain_convergence_time_s") or 0):>{w}.4g}' for _, c in cols))
    return '\n'.join(out)


def main(argv=None):
    ap = cli.Parser(prog='compare', description=__doc__.split('\n')[0])
    ap.add_argument('inputs', nargs='+', metavar='INPUT',
                    help='summary JSON, sweep JSON, session folder, bag folder or .mcap')
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        cols = [c for p in args.inputs for c in columns(p)]
    except cli.CliError as exc:
        return cli.fail('compare', exc)
    print(table_of_columns(cols))
    return 0


if __name__ == '__main__':
    sys.exit(main())
