"""Goal table of the law variants from ``ulel-batch --sweep --json`` files (one file per condition).

Usage: ``python scripts/law_goal_table.py NAME=FILE.json ...`` (NAME: base, delay1,
subject_1, mismatch_..., ...), or ``--figures FILE.json`` for the mean figures of one sweep.
A condition named ``mismatch*`` (assumed delay != the plant's) is held to: stable, RMS e
<= 1x classic, TV(u) <= 1.5x; a sweep without shtessel shows n/a in its column. Runs are
grouped by variant (classic, shtessel, and the adaptive product /
paper variants told apart by their ``discretization`` and ``prediction``) and start; each
figure is the mean over seeds; a ratio is product / baseline, the worst (largest) over joints,
windows, edges and starts. The product must be <= 0.5x classic (0.7x for the conditions
named ``subject_*`` or ``mass_*``, where only these and TV are the goal), TV(u) <= classic,
K1 at its bound < 1 %, RMS e < shtessel.
"""
from __future__ import annotations

import json
import sys

import numpy as np

WINDOWS = ('passive', 'resistive', 'assistive')


def variant(r) -> str:
    if r['controller'] != 'adaptive':
        return r['controller']
    if (r.get('discretization'), r.get('prediction')) == ('explicit', 'nominal'):
        return 'adaptive_paper'
    return 'adaptive'


def means(runs):
    """Mean figures over the runs of one group."""
    m = lambda f: np.mean([f(r) for r in runs], axis=0)      # noqa: E731
    out = {'rms_e': m(lambda r: r['rms_e']), 'tv_u': m(lambda r: r['tv_u']),
           'k1_at_bound': m(lambda r: r['k1_at_bound_fraction']),
           'k1_at_bound_max': np.max([r['k1_at_bound_fraction'] for r in runs], axis=0)}
    for w in WINDOWS:
        out[w] = m(lambda r: r['phases'][w]['rms_e'])
    edges = sorted(runs[0]['edge_peak_abs_e'], key=float)
    out['edge_peak'] = {e: m(lambda r: r['edge_peak_abs_e'][e]) for e in edges}
    return out


def table(files: dict) -> list[str]:
    rows = ['| condition | variant | start | RMS e / classic (overall; worst window) | '
            'TV(u) / classic | peak after edges / classic | K1 at bound (mean; max run) | '
            'RMS e / shtessel | verdict |', '|' + '---|' * 9]
    for name, path in files.items():
        runs = json.load(open(path))['runs']
        groups: dict = {}
        for r in runs:
            groups.setdefault((variant(r), r['initial_gains_spec']), []).append(r)
        cl = means(groups[('classic', '-')])
        limit = 0.7 if name.startswith(('subject', 'mass')) else 0.5
        tv_limit = 1.0
        if name.startswith('mismatch'):      # assumed delay != the plant's: bounded only
            limit, tv_limit = 1.0, 1.5
        for var in ('adaptive', 'adaptive_paper'):
            for start in ('good', 'bad'):
                if (var, start) not in groups:
                    continue
                a = means(groups[(var, start)])
                sh = means(groups[('shtessel', start)]) if ('shtessel', start) in groups \
                    else None
                r_all = float(np.max(a['rms_e'] / cl['rms_e']))
                r_win = float(max(np.max(a[w] / cl[w]) for w in WINDOWS))
                r_tv = float(np.max(a['tv_u'] / cl['tv_u']))
                r_pk = float(max(np.max(a['edge_peak'][e] / cl['edge_peak'][e])
                                 for e in a['edge_peak']))
                atb = float(np.max(a['k1_at_bound']))
                atb_max = float(np.max(a['k1_at_bound_max']))
                r_sh = float(np.max(a['rms_e'] / sh['rms_e'])) if sh else float('nan')
                stable = all(np.all(np.isfinite(r['rms_e'])) and np.all(np.isfinite(r['tv_u']))
                             for r in groups[(var, start)])
                checks = (('stable', not stable),
                          ('rms', max(r_all, r_win) > limit), ('tv', r_tv > tv_limit),
                          ('peak', r_pk > limit), ('K1 bound', atb >= 0.01),
                          ('shtessel', r_sh >= 1.0))
                # subjects and mass error: the goal is <= 0.7x classic; mismatch: stable,
                # <= 1x classic and TV <= 1.5x; the rest is shown
                n_goal = (3 if name.startswith('mismatch')
                          else 4 if limit == 0.7 else len(checks))
                fails = [n for n, bad in checks[:n_goal] if bad]
                info = [n for n, bad in checks[n_goal:] if bad]
                verdict = 'met' if not fails else 'NOT met: ' + ', '.join(fails)
                if info:
                    verdict += ' (also: ' + ', '.join(info) + ')'
                rows.append(f'| {name} | {var} | {start} | {r_all:.2f}; {r_win:.2f} | '
                            f'{r_tv:.2f} | {r_pk:.2f} | {100 * atb:.1f} %; '
                            f'{100 * atb_max:.1f} % | {r_sh:.2f} | {verdict} |')
    return rows


def figures(path) -> list[str]:
    """Mean figures per variant and start of one sweep file (errors in mrad, TV in N m)."""
    runs = json.load(open(path))['runs']
    groups: dict = {}
    for r in runs:
        groups.setdefault((variant(r), r['initial_gains_spec']), []).append(r)
    rows = ['| variant / start | n | RMS e overall | passive | resistive | assistive | '
            'peak after 20 / 40 / 60 / 80 s | TV(u) | K1 at bound |', '|' + '---|' * 9]
    order = ('classic', 'adaptive', 'adaptive_paper', 'shtessel')
    for key in sorted(groups, key=lambda k: (order.index(k[0]), k[1] != 'good')):
        a = means(groups[key])
        f = lambda v: f'{1e3 * v[0]:.3f}, {1e3 * v[1]:.3f}'            # noqa: E731
        pk = ' / '.join(f'{1e3 * v[0]:.1f}' for v in a['edge_peak'].values())
        rows.append(f'| {key[0]} / {key[1]} | {len(groups[key])} | {f(a["rms_e"])} | '
                    + ' | '.join(f(a[w]) for w in WINDOWS)
                    + f' | {pk} (shoulder) | {a["tv_u"][0]:.0f}, {a["tv_u"][1]:.0f} | '
                    f'{100 * a["k1_at_bound"][0]:.1f}, {100 * a["k1_at_bound"][1]:.1f} % |')
    return rows


def main(argv):
    if argv[1:2] == ['--figures'] and len(argv) == 3:
        print('\n'.join(figures(argv[2])))
        return 0
    files = dict(a.split('=', 1) for a in argv[1:])
    if not files:
        print(__doc__, file=sys.stderr)
        return 2
    print('\n'.join(table(files)))
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv))
