"""Side-by-side table of session summaries (JSON files of ulel-batch / session.sh)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

ROWS = (('rms_e', 'RMS e [rad]'), ('rms_e_dot', 'RMS e\' [rad/s]'), ('max_abs_e', 'max |e| [rad]'),
        ('rms_u', 'RMS u [N m]'), ('tv_u', 'TV(u) [N m]'))


def label(s: dict, path: str) -> str:
    """``controller/start``; a session's ``DIR/summary.json`` is named by its directory."""
    p = Path(path)
    if p.name == 'summary.json':
        return p.parent.name.replace('_', '/', 1)
    ctrl = s.get('controller', '?')
    start = s.get('initial_gains_spec') or p.stem.split('_')[-1]
    return ctrl if ctrl == 'classic' else f'{ctrl}/{start}'


def table(summaries: list[tuple[str, dict]]) -> str:
    names = [label(s, p) for p, s in summaries]
    w = max(16, *(len(n) + 2 for n in names))
    out = [f'{"figure":<24}{"joint":<10}' + ''.join(f'{n:>{w}}' for n in names)]
    for scope in ('overall', 'passive', 'resistive', 'assistive'):
        out.append(f'-- {scope}')
        for key, title in ROWS:
            for j, joint in enumerate(('shoulder', 'elbow')):
                cells = []
                for _, s in summaries:
                    src = s if scope == 'overall' else s.get('phases', {}).get(scope, {})
                    v = src.get(key)
                    cells.append(f'{v[j]:>{w}.4g}' if v else f'{"-":>{w}}')
                out.append(f'{title:<24}{joint:<10}' + ''.join(cells))
    out.append('-- gains')
    for g in ('K1_1', 'K1_2', 'K2_1', 'K2_2'):
        out.append(f'{g + " final":<34}' + ''.join(
            f'{s["gains_final"][g]:>{w}.4g}' for _, s in summaries))
    out.append(f'{"convergence time [s]":<34}' + ''.join(
        f'{(s.get("gain_convergence_time_s") or 0):>{w}.4g}' for _, s in summaries))
    return '\n'.join(out)


def main(argv=None):
    paths = list(sys.argv[1:] if argv is None else argv)
    if not paths:
        print('usage: python -m ulel_session.compare SUMMARY.json ...', file=sys.stderr)
        return 2
    items = []
    for p in paths:
        try:
            items.append((p, json.loads(Path(p).read_text())))
        except (OSError, ValueError) as exc:
            print(f'compare: {p}: cannot read summary ({exc})', file=sys.stderr)
            return 2
    print(table(items))
    return 0


if __name__ == '__main__':
    sys.exit(main())
