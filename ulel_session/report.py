"""``ulel-report``: the paper's figures (Figs. 4-11), tables, ``report.md`` and ``index.html``.

Sessions are ``(label, trace, summary)`` triples: ``trace`` is a :class:`ulel_session.trace.Trace`
(from a recorded bag via ``ulel_session.bag_trace.trace_from_bag`` or from an in-process batch
run), ``summary`` the dict of :func:`ulel_session.trace.summary_of` / ``summary.json``.

Figures (PNG, Agg backend)::

    fig04_cost.png               PSO cost J over time (adaptive sessions)
    fig05_gains.png              K1, K2 per joint (good / bad start; constant gains dashed)
    fig06_position_shoulder.png  reference and tracked position, position error
    fig07_position_elbow.png
    fig08_velocity_shoulder.png  reference and tracked velocity, velocity error
    fig09_velocity_elbow.png
    fig10_torques.png            applied joint torques (min/max envelope: chattering stays visible)
    fig11_rms.png                RMS position and velocity error per joint and controller
    fig12_error_smoothness.png   RMS e against TV(u), both joints, every session (+ group mean)

Many sessions (session folders, a sweep JSON of ``ulel-batch --sweep``): mean +- std per
controller/start in ``summary_table.csv`` / ``summary_table.tex``; time-series figures draw
one session per group when there are more than :data:`MAX_TRACES`. Colours are fixed per
controller/start (:func:`color_of`), whatever the input order. A ``quality`` table (and a
warning for an incomplete or degraded session) heads every report.

The disturbance windows of :data:`ulel_sim.scenarios.PHASES` are shaded in every time plot.
"""
from __future__ import annotations

import html
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from ulel_sim.scenarios import PHASES

from .cli import CliError as InputError  # noqa: F401 (the name callers catch)
# the figures (constants, colours, downsampling, one function per figure) are report_figures;
# every name of it is re-exported here (report.FIGURES, report.fig_gains, report.color_of, ...)
from .report_figures import *  # noqa: F401,F403  (re-export: report.X keeps working)
from .report_figures import (FIGS, FIGURES, GAIN_NAMES, JOINTS, MAX_TRACES, TRACE_FIGURES,
                             fig_cost, fig_error_smoothness, fig_gains, fig_rms,
                             fig_torques, fig_tracking, plt)
from .report_figures import _fmt, _groups  # noqa: F401

# ------------------------------------------------------------------------ tables

OVERALL_COLS = ('rms_e', 'rms_e_dot', 'max_abs_e', 'rms_u', 'tv_u')
OVERALL_HEAD = ('RMS e (rad)', "RMS e' (rad/s)", 'max |e| (rad)', 'RMS u (N m)',
                'TV u (N m)')
PHASE_COLS = ('rms_e', 'rms_e_dot', 'max_abs_e')
PHASE_NAMES = ('passive', 'resistive', 'assistive')


def tables(sessions):
    """``[(title, header, rows)]`` of the summary figures."""
    out = []
    head = ('session', 'joint') + OVERALL_HEAD
    rows = []
    for label, _, s in sessions:
        for j, jn in enumerate(JOINTS):
            rows.append((label, jn) + tuple(_fmt((s.get(c) or [None, None])[j])
                                            for c in OVERALL_COLS))
    out.append(('Overall (whole session)', head, rows))
    head = ('session', 'phase', 'steps', 'joint') + OVERALL_HEAD[:3]
    rows = []
    for label, _, s in sessions:
        for ph in PHASE_NAMES:
            p = (s.get('phases') or {}).get(ph)
            if not p or not p.get('steps'):
                continue
            for j, jn in enumerate(JOINTS):
                rows.append((label, ph, str(p.get('steps')), jn)
                            + tuple(_fmt((p.get(c) or [None, None])[j]) for c in PHASE_COLS))
    out.append(('Per phase (resistive [%g, %g] s, assistive [%g, %g] s)'
                % (*PHASES['resistive'], *PHASES['assistive']), head, rows))
    head = ('session', 'controller', 'steps', 'K1_1', 'K1_2', 'K2_1', 'K2_2',
            'gain convergence (s)', 'PSO J mean', 'PSO J final', 'wall (s)')
    rows = []
    for label, _, s in sessions:
        g = s.get('gains_final') or {}
        pc = s.get('pso_cost') or {}
        rows.append((label, str(s.get('controller', '')), str(s.get('steps', '')))
                    + tuple(_fmt(g.get(k)) for k in GAIN_NAMES)
                    + (_fmt(s.get('gain_convergence_time_s')), _fmt(pc.get('mean')),
                       _fmt(pc.get('final')), _fmt(s.get('wall_time_s'), 3)))
    out.append(('Gains and PSO', head, rows))
    return out


QUALITY_HEAD = ('session', 'complete', 'missing samples', 'deadline misses', 'miss rate',
                'latency p99 (ms)', 'time in safe state (s)', 'watchdog trips',
                'rejected inputs', 'applied torque from')


def quality_table(sessions):
    """``(title, header, rows)`` of the data quality per session (n/a: not recorded)."""
    rows = []
    for label, _, s in sessions:
        q = s.get('quality') or {}
        c = q.get('complete')
        lat = q.get('latency_p99_s')
        rate = q.get('miss_rate')
        rows.append((label, 'unknown' if c is None else ('yes' if c else 'NO'),
                     _fmt(q.get('missing_samples')), _fmt(q.get('deadline_misses')),
                     'n/a' if rate is None else f'{100 * rate:.3g} %',
                     'n/a' if lat is None else _fmt(1e3 * lat, 3),
                     _fmt(q.get('safe_time_s'), 3), _fmt(q.get('watchdog_trips')),
                     _fmt(q.get('rejected_inputs')),
                     (s.get('sources') or {}).get('torque_applied', 'n/a')))
    return ('Data quality (from the recording and the plant\'s /diagnostics)', QUALITY_HEAD,
            rows)


def warnings_of(sessions) -> list[str]:
    """One warning line per session whose recording is incomplete or degraded."""
    from .analysis import quality_warnings
    out = []
    for label, _, s in sessions:
        w = quality_warnings(s.get('quality') or {})
        if s.get('truncated'):
            w.insert(0, 'read from a truncated bag')
        if w:
            out.append(f'{label}: ' + '; '.join(w))
    return out


#: (figure key, title, unit, scale to the table's unit, table unit)
AGG_COLS = (('rms_e', 'RMS e', 'rad', 1e3, 'mrad'),
            ('rms_e_dot', "RMS e'", 'rad/s', 1e3, 'mrad/s'),
            ('max_abs_e', 'max |e|', 'rad', 1e3, 'mrad'),
            ('tv_u', 'TV(u)', 'N m', 1.0, 'N m'))


def _pm(m, sd, scale, n):
    if m is None:
        return 'n/a'
    return f'{m * scale:.4g}' + (f' ± {sd * scale:.2g}' if n > 1 and sd is not None else '')


def aggregate_table(sessions):
    """``(title, header, rows)``: mean ± std per controller/start (overall and per phase)."""
    head = ('controller / start', 'n', 'scope') + tuple(
        f'{t} {jn[:2]} ({u})' for _, t, _, _, u in AGG_COLS for jn in JOINTS)
    rows = []
    for g in _groups(sessions):
        for scope in ('overall',) + PHASE_NAMES:
            if scope == 'overall':
                src_m, src_s = g['mean'], g['std']
            else:
                src_m, src_s = g['phases'][scope]['mean'], g['phases'][scope]['std']
            cells = []
            for key, _, _, scale, _ in AGG_COLS:
                for j in range(2):
                    m = (src_m.get(key) or [None, None])[j]
                    sd = (src_s.get(key) or [None, None])[j]
                    cells.append(_pm(m, sd, scale, g['n']))
            if scope != 'overall' and all(c == 'n/a' for c in cells):
                continue
            rows.append((g['group'], str(g['n']), scope) + tuple(cells))
    return ('Mean ± std per controller/start (errors in mrad, mrad/s; torque in N m)', head,
            rows)


def write_aggregate_csv(sessions, out_dir) -> Path:
    """``summary_table.csv``: per group and scope, mean and std of every figure per joint,
    units in the header (SI: rad, rad/s, N m)."""
    import csv as _csv
    head = ['group', 'controller', 'start', 'subject', 'scenario', 'n', 'scope']
    for key, _, unit, _, _ in AGG_COLS:
        for jn in JOINTS:
            head += [f'{key}_{jn}_mean[{unit}]', f'{key}_{jn}_std[{unit}]']
    path = Path(out_dir) / 'summary_table.csv'
    with open(path, 'w', newline='') as fh:
        w = _csv.writer(fh)
        w.writerow(head)
        for g in _groups(sessions):
            for scope in ('overall',) + PHASE_NAMES:
                src = g if scope == 'overall' else g['phases'][scope]
                row = [g['group'], g['controller'], g['start'], g['subject'], g['scenario'],
                       g['n'], scope]
                for key, *_ in AGG_COLS:
                    for j in range(2):
                        for part in ('mean', 'std'):
                            v = (src[part].get(key) or [None, None])[j]
                            row.append('' if v is None else repr(float(v)))
                w.writerow(row)
    return path


def _tex(s: str) -> str:
    return (s.replace('\\', r'\textbackslash{}').replace('_', r'\_').replace('&', r'\&')
            .replace('%', r'\%').replace('#', r'\#'))


def write_aggregate_tex(sessions, out_dir) -> Path:
    """``summary_table.tex``: the paper's Table-style figures (whole session), a booktabs
    ``tabular`` with mean $\\pm$ std per controller/start."""
    cols = AGG_COLS
    lines = [r'% ulel-report: mean $\pm$ std over the sessions of each controller/start',
             r'\begin{tabular}{l r ' + ' '.join('r r' for _ in cols) + '}', r'\toprule',
             r'controller / start & $n$ & ' + ' & '.join(
                 rf'\multicolumn{{2}}{{c}}{{{_tex(t)} ({u})}}' for _, t, _, _, u in cols)
             + r' \\',
             r' & & ' + ' & '.join('shoulder & elbow' for _ in cols) + r' \\', r'\midrule']
    for g in _groups(sessions):
        cells = []
        for key, _, _, scale, _ in cols:
            for j in range(2):
                m, sd = g['mean'][key][j], g['std'][key][j]
                if m is None:
                    cells.append('--')
                elif g['n'] > 1:
                    cells.append(f'${m * scale:.3f} \\pm {sd * scale:.3f}$')
                else:
                    cells.append(f'${m * scale:.3f}$')
        lines.append(f'{_tex(g["group"])} & {g["n"]} & ' + ' & '.join(cells) + r' \\')
    lines += [r'\bottomrule', r'\end{tabular}', '']
    path = Path(out_dir) / 'summary_table.tex'
    path.write_text('\n'.join(lines))
    return path


def _md_table(head, rows):
    def row(cells):
        return '| ' + ' | '.join(str(c).replace('|', '\\|') for c in cells) + ' |'
    lines = [row(head), '|' + '|'.join(['---'] * len(head)) + '|']
    lines += [row(r) for r in rows]
    return '\n'.join(lines)


def all_tables(sessions):
    """Every table of the report, in order: quality, mean ± std, overall, phases, gains."""
    return [quality_table(sessions), aggregate_table(sessions)] + tables(sessions)


def write_markdown(sessions, out_dir, figures, elapsed=None):
    parts = ['# ULEL session report', '',
             'Adaptive super-twisting control of a 2-DOF upper-limb exoskeleton '
             '(Tiaiba, Daachi, Madani, Robotica 2024): sessions '
             + ', '.join(f'`{s[0]}`' for s in sessions) + '.', '']
    for w in warnings_of(sessions):
        parts += [f'> **WARNING** {w}', '']
    for title, head, rows in all_tables(sessions):
        parts += [f'## {title}', '', _md_table(head, rows), '']
    parts += ['## Figures', '']
    for f in figures:
        parts += [f'### {FIGURES[f]}', '', f'![{FIGURES[f]}]({f})', '']
    path = Path(out_dir) / 'report.md'
    path.write_text('\n'.join(parts))
    return path


_CSS = """body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;
max-width:1150px;color:#222;padding:0 1em}table{border-collapse:collapse;margin:0.5em 0 1.5em;
font-size:0.9em}th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f0f0f0}td:first-child,td:nth-child(2){text-align:left}
tr:nth-child(even){background:#fafafa}img{max-width:100%;border:1px solid #eee}
figure{margin:1em 0 2em}figcaption{color:#555;font-size:0.9em}
.warning{background:#fff3cd;border:1px solid #e0b000;padding:6px 10px;color:#6b4e00}"""


def write_html(sessions, out_dir, figures):
    e = html.escape
    parts = ['<!DOCTYPE html>', '<html lang="en"><head><meta charset="utf-8">',
             '<title>ULEL session report</title>', f'<style>{_CSS}</style></head><body>',
             '<h1>ULEL session report</h1>',
             '<p>Adaptive super-twisting control of a 2-DOF upper-limb exoskeleton (Tiaiba, '
             'Daachi, Madani, Robotica 2024): sessions '
             + ', '.join(f'<code>{e(s[0])}</code>' for s in sessions) + '.</p>']
    for w in warnings_of(sessions):
        parts.append(f'<p class="warning"><strong>WARNING</strong> {e(w)}</p>')
    for title, head, rows in all_tables(sessions):
        parts.append(f'<h2>{e(title)}</h2><table><thead><tr>'
                     + ''.join(f'<th>{e(h)}</th>' for h in head) + '</tr></thead><tbody>')
        parts += ['<tr>' + ''.join(f'<td>{e(c)}</td>' for c in r) + '</tr>' for r in rows]
        parts.append('</tbody></table>')
    parts.append('<h2>Figures</h2>')
    for f in figures:
        parts.append(f'<figure><img src="{e(f)}" alt="{e(FIGURES[f])}">'
                     f'<figcaption>{e(FIGURES[f])}</figcaption></figure>')
    parts.append('</body></html>')
    path = Path(out_dir) / 'index.html'
    path.write_text('\n'.join(parts) + '\n')
    return path


# ------------------------------------------------------------------------ CSV

def disturbance_unit(summary: dict | None) -> str:
    """Unit of the disturbance series: N m for a torque scenario, else rad/s^2."""
    sc = str((summary or {}).get('scenario') or '')
    return 'N m' if 'torque' in sc else 'rad/s^2'


def series(tr, summary=None):
    """``[(name, unit, array)]``: every Trace series under one naming for CSV and MAT.

    ``q`` measured position, ``qdot`` measured velocity, ``qref``/``qdref``/``qddref`` the
    reference position/velocity/acceleration, ``e`` = qref - q, ``edot``, ``s`` sliding
    variable, ``z`` integral state, ``u`` commanded and ``u_applied`` applied torque,
    ``d`` disturbance; arrays (N, 2) per joint, ``gains`` (N, 4), ``cost`` (N,).
    """
    ref = np.asarray(tr.ref)
    return [('time', 's', np.asarray(tr.t)),
            ('q', 'rad', np.asarray(tr.q)), ('qdot', 'rad/s', np.asarray(tr.qd)),
            ('qref', 'rad', ref[:, 0]), ('qdref', 'rad/s', ref[:, 1]),
            ('qddref', 'rad/s^2', ref[:, 2]),
            ('e', 'rad', np.asarray(tr.e)), ('edot', 'rad/s', np.asarray(tr.e_dot)),
            ('s', 'rad/s', np.asarray(tr.s)), ('z', 'rad/s^2', np.asarray(tr.z)),
            ('u', 'N m', np.asarray(tr.u)), ('u_applied', 'N m', np.asarray(tr.u_applied)),
            ('d', disturbance_unit(summary), np.asarray(tr.d)),
            ('gains', '-', np.asarray(tr.gains)), ('cost', '-', np.asarray(tr.cost)),
            ('increment', '-', np.asarray(tr.increment))]


def csv_columns(tr, summary=None):
    """``[(header, 1-D array)]``: ``time[s]``, then ``NAME_JOINT[UNIT]`` per joint series
    (``q_shoulder[rad]``, ``qdot_elbow[rad/s]``, ``qref_shoulder[rad]``...), the gains
    ``K1_1[-]``...``K2_2[-]``, ``cost[-]``, ``increment_K1_1[-]``..."""
    cols = []
    for name, unit, a in series(tr, summary):
        if a.ndim == 1:
            cols.append((f'{name}[{unit}]', a))
        elif name in ('gains', 'increment'):
            pre = '' if name == 'gains' else 'increment_'
            cols += [(f'{pre}{g}[{unit}]', a[:, k]) for k, g in enumerate(GAIN_NAMES)]
        else:
            cols += [(f'{name}_{jn}[{unit}]', a[:, j]) for j, jn in enumerate(JOINTS)]
    return cols


def write_mat(label, tr, summ, out_dir) -> Path:
    """``<label>.mat`` (MATLAB v5, ``scipy.io.savemat``): every :func:`series` as a
    variable (N x 2 per joint: shoulder, elbow), ``units`` and ``info`` structs."""
    from scipy.io import savemat
    data = {name: np.asarray(a, dtype=float) for name, _, a in series(tr, summ)}
    data['units'] = {name: unit for name, unit, _ in series(tr, summ)}
    info = {'label': label, 'joints': list(JOINTS), 'gain_names': list(GAIN_NAMES)}
    for k in ('controller', 'scenario', 'subject', 'seed', 'initial_gains_spec', 'dt'):
        v = summ.get(k)
        if v is not None:
            info[k] = v
    data['info'] = info
    path = Path(out_dir) / (csv_name(label)[:-4] + '.mat')
    savemat(str(path), data, do_compression=True, oned_as='column')
    return path


def csv_name(label: str) -> str:
    return re.sub(r'[^A-Za-z0-9_.+-]', '_', label.replace('/', '_')) + '.csv'


def write_csv(label, tr, out_dir, summary=None):
    cols = csv_columns(tr, summary)
    data = np.column_stack([np.asarray(c, dtype=float) for _, c in cols]) if len(tr.t) else \
        np.empty((0, len(cols)))
    path = Path(out_dir) / csv_name(label)
    np.savetxt(path, data, delimiter=',', fmt='%.10g', comments='',
               header=','.join(n for n, _ in cols))
    return path


# ------------------------------------------------------------------------ report

def trace_sessions(sessions):
    """The sessions drawn in the time-series figures: those with a trace; more than
    :data:`MAX_TRACES` of them -> the first of each controller/start group."""
    from .analysis import group_key
    live = [x for x in sessions if x[1] is not None and len(x[1].t)]
    if len(live) <= MAX_TRACES:
        return live
    seen, out = set(), []
    for x in live:
        k = group_key(x[2])
        if k not in seen:
            seen.add(k)
            out.append(x)
    return out


def make_report(sessions, out_dir, csv=False, mat=False, progress=None):
    """Write figures, tables (``summary_table.csv``/``.tex``), ``report.md``,
    ``index.html`` (and per-session CSV / MAT files) to ``out_dir``.

    ``sessions`` are ``(label, trace or None, summary)``; a session without a trace (a run
    of a sweep JSON) appears in the tables and Figs. 11-12 only. Returns the path of
    ``index.html``.
    """
    if not sessions:
        raise ValueError('no sessions to report')
    labels = [s[0] for s in sessions]
    if len(set(labels)) != len(labels):
        raise ValueError(f'session labels must be distinct: {labels}')
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    FIGS.clear()
    live = trace_sessions(sessions)
    figures = []
    with plt.rc_context({'font.size': 10, 'axes.titlesize': 11, 'axes.labelsize': 10}):
        if live:
            fig_cost(live, out / 'fig04_cost.png')
            fig_gains(live, out / 'fig05_gains.png')
            for j, jn in enumerate(JOINTS):
                fig_tracking(live, out / f'fig0{6 + j}_position_{jn}.png', j, 'position',
                             6 + j)
                fig_tracking(live, out / f'fig0{8 + j}_velocity_{jn}.png', j, 'velocity',
                             8 + j)
            fig_torques(live, out / 'fig10_torques.png')
            figures += list(TRACE_FIGURES)
            if progress:
                progress('time-series figures drawn')
        fig_rms(sessions, out / 'fig11_rms.png')
        fig_error_smoothness(sessions, out / 'fig12_error_smoothness.png')
        figures += ['fig11_rms.png', 'fig12_error_smoothness.png']
    write_aggregate_csv(sessions, out)
    write_aggregate_tex(sessions, out)
    write_markdown(sessions, out, figures)
    for label, tr, summ in sessions:
        if tr is None:
            continue
        if csv:
            write_csv(label, tr, out, summ)
        if mat:
            write_mat(label, tr, summ, out)
    return write_html(sessions, out, figures)


# ------------------------------------------------------------------------ inputs

def find_bag(path) -> Path:
    """The bag of a session folder, bag folder or .mcap (see :func:`cli.find_bag`)."""
    from . import cli
    return cli.find_bag(path, 'INPUT')


def load_session_dir(path, allow_truncated: bool = False):
    """``(default label, trace, summary)`` of a recorded session (folder, bag or .mcap).

    The summary is computed from the bag as ``ulel-analyze`` does (with its ``quality``
    block); the label is the session folder's name.
    """
    from . import cli
    from .analyze_cli import analyze_trace, load
    bag, tr, info = load(path, allow_truncated=allow_truncated, arg='INPUT')
    summ = analyze_trace(tr, info)
    base = cli.session_dir_of(bag)
    if summ.get('wall_time_s') is None and (base / 'summary.json').is_file():
        try:     # a batch session folder: the loop's wall time is in its summary
            wall = json.loads((base / 'summary.json').read_text()).get('wall_time_s')
            if isinstance(wall, (int, float)):
                summ['wall_time_s'] = float(wall)
        except (OSError, ValueError, AttributeError):
            pass
    label = base.name or str(base)
    return label, tr, summ


def load_json_input(path, allow_truncated: bool = False):
    """Sessions of a JSON input: a sweep of ``ulel-batch --sweep`` (every run; its session
    folder's trace when the sweep recorded bags) or one summary JSON (no trace)."""
    from . import cli
    from .analysis import group_key, group_name
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise cli.CliError(f'INPUT {p}: not a readable JSON file ({cli.one_line(exc)})') \
            from None
    if isinstance(doc, dict) and isinstance(doc.get('runs'), list):
        out = []
        for r in doc['runs']:
            if not isinstance(r, dict) or 'rms_e' not in r:
                raise cli.CliError(f'INPUT {p}: a run without figures; not a ulel-batch sweep')
            label = f'{group_name(group_key(r))} s{r.get("seed")}'
            tr = None
            d = r.get('session_dir')
            if d and Path(d).is_dir():
                _, tr, summ = load_session_dir(d, allow_truncated)
                r = {**summ, **{k: v for k, v in r.items() if k not in summ}}
            out.append((label, tr, r))
        return out
    if isinstance(doc, dict) and 'rms_e' in doc:
        from .analysis import group_key as gk
        return [(group_name(gk(doc)) if doc.get('controller') else p.stem, None, doc)]
    raise cli.CliError(f'INPUT {p}: neither a session summary nor a ulel-batch sweep JSON')


def run_batch(spec, duration, scenario='paper', subject='none', seed=0):
    """``(label, trace, summary)`` of an in-process batch session ``CONTROLLER:START``."""
    from . import batch, cli
    from . import config as C
    from .analysis import quality
    ctrl, _, start = spec.partition(':')
    ctrl, start = ctrl.strip(), (start.strip() or 'good')
    if ctrl not in ('classic', 'adaptive', 'shtessel'):
        raise cli.CliError(f'--batch {spec}: controller must be classic, adaptive or shtessel')
    try:
        cfg = batch.session_config(scenario, ctrl, subject, duration=duration, seed=seed,
                                   initial_gains=start)
    except C.ConfigError as exc:
        raise cli.CliError(f'--batch {spec}: {exc}') from None
    print(f'ulel-report: running batch {spec} ({duration:g} s simulated)', file=sys.stderr)
    tr, wall = batch.run(cfg)
    label = ctrl if ctrl == 'classic' else f'{ctrl}/{start}'
    summ = batch.summary_of(cfg, tr, wall)
    summ['initial_gains_spec'] = start
    summ['quality'] = quality({}, complete=True, missing_samples=summ['missing_samples'],
                              dt=cfg['session']['dt'])
    return label, tr, summ


def main(argv=None):
    from . import cli
    ap = cli.Parser(
        prog='ulel-report',
        description='Paper figures (Figs. 4-12), tables, report.md and index.html from '
                    'sessions, sweeps and in-process batch runs.')
    ap.add_argument('inputs', nargs='*', metavar='INPUT',
                    help='session folder, bag folder or .mcap; or a sweep JSON of '
                         'ulel-batch --sweep (or a summary JSON)')
    ap.add_argument('--out', required=True, metavar='REPORT_DIR')
    ap.add_argument('--csv', action='store_true',
                    help='also write <label>.csv per session (time[s], every series, units)')
    ap.add_argument('--mat', action='store_true',
                    help='also write <label>.mat per session (MATLAB, scipy.io.savemat)')
    ap.add_argument('--label', action='append', default=[], metavar='NAME',
                    help='session label, repeatable, in input order (INPUTs then --batch)')
    ap.add_argument('--batch', action='append', default=[], metavar='CONTROLLER:START',
                    help='run a batch session in-process, e.g. classic:good, adaptive:bad')
    ap.add_argument('--duration', type=float, default=100.0,
                    help='simulated seconds of --batch sessions')
    ap.add_argument('--scenario', default='paper', help='scenario of --batch sessions')
    ap.add_argument('--subject', default='none', help='subject of --batch sessions')
    ap.add_argument('--seed', type=int, default=0, help='seed of --batch sessions')
    ap.add_argument('--allow-truncated', action='store_true',
                    help='read killed recordings up to their last complete chunk')
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        if not args.inputs and not args.batch:
            raise cli.CliError('no input: give session folders, a sweep JSON and/or --batch')
        if not (args.duration > 0 and math.isfinite(args.duration)):
            raise cli.CliError(f'--duration: must be a positive number, got {args.duration}')
        out = cli.check_out_dir('--out', args.out)
        for p in args.inputs:
            if not Path(p).exists():
                raise cli.CliError(f'INPUT {p}: no such file or directory')
        n_fixed = len(args.inputs) + len(args.batch)
        if args.label and len(args.label) != n_fixed and not any(
                str(p).endswith('.json') for p in args.inputs):
            raise cli.CliError(f'--label given {len(args.label)} times for {n_fixed} sessions')
        prog = cli.Progress('ulel-report', len(args.inputs), 'inputs read', every=5.0)
        sessions = []
        for p in args.inputs:
            if Path(p).is_file() and Path(p).suffix == '.json':
                sessions += load_json_input(p, args.allow_truncated)
            else:
                sessions.append(load_session_dir(p, args.allow_truncated))
            prog.step()
        for spec in args.batch:
            sessions.append(run_batch(spec, args.duration, args.scenario, args.subject,
                                      args.seed))
        if args.label:
            if len(args.label) != len(sessions):
                raise cli.CliError(f'--label given {len(args.label)} times for '
                                   f'{len(sessions)} sessions')
            sessions = [(lab, tr, s) for lab, (_, tr, s) in zip(args.label, sessions)]
        labels = [s[0] for s in sessions]
        if len(set(labels)) != len(labels):
            raise cli.CliError(f'session labels are not distinct: {labels}; use --label')
        t1 = time.perf_counter()
        with cli.OutDir(out):
            index = make_report(sessions, out, csv=args.csv, mat=args.mat,
                                progress=lambda m: print(f'ulel-report: {m}', file=sys.stderr))
    except cli.CliError as exc:
        return cli.fail('ulel-report', exc)
    except OSError as exc:
        return cli.fail('ulel-report', f'--out {args.out}: {exc}')
    for w in warnings_of(sessions):
        print(f'ulel-report: warning: {w}', file=sys.stderr)
    print(f'ulel-report: {len(sessions)} sessions, rendered in {time.perf_counter() - t1:.2f} s '
          f'(total {time.perf_counter() - t0:.2f} s)', file=sys.stderr)
    print(os.path.abspath(index))
    return 0


if __name__ == '__main__':
    sys.exit(main())
