"""``ulel-report``: the paper's figures (Figs. 4-11), tables, ``report.md`` and ``index.html``.

Sessions are ``(label, trace, summary)`` triples: ``trace`` is a :class:`ulel_session.batch.Trace`
(from a recorded bag via ``ulel_session.bag_trace.trace_from_bag`` or from an in-process batch
run), ``summary`` the dict of :func:`ulel_session.batch.summary_of` / ``summary.json``.

Figures (PNG, Agg backend)::

    fig04_cost.png               PSO cost J over time (adaptive sessions)
    fig05_gains.png              K1, K2 per joint (good / bad start; constant gains dashed)
    fig06_position_shoulder.png  reference and tracked position, position error
    fig07_position_elbow.png
    fig08_velocity_shoulder.png  reference and tracked velocity, velocity error
    fig09_velocity_elbow.png
    fig10_torques.png            applied joint torques (min/max envelope: chattering stays visible)
    fig11_rms.png                RMS position and velocity error per joint and controller

The disturbance windows of :data:`ulel_sim.scenarios.PHASES` are shaded in every time plot.
"""
from __future__ import annotations

import argparse
import html
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

import matplotlib
matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.transforms import blended_transform_factory  # noqa: E402

from ulel_sim.scenarios import PHASES  # noqa: E402

JOINTS = ('shoulder', 'elbow')
GAIN_NAMES = ('K1_1', 'K1_2', 'K2_1', 'K2_2')
FIGSIZE = (10, 6)
DPI = 110
MAX_POINTS = 5000

FIGURES = {
    'fig04_cost.png': 'Fig. 4 - PSO cost J over time',
    'fig05_gains.png': 'Fig. 5 - super-twisting gains K1, K2 per joint',
    'fig06_position_shoulder.png': 'Fig. 6 - shoulder position tracking and error',
    'fig07_position_elbow.png': 'Fig. 7 - elbow position tracking and error',
    'fig08_velocity_shoulder.png': 'Fig. 8 - shoulder velocity tracking and error',
    'fig09_velocity_elbow.png': 'Fig. 9 - elbow velocity tracking and error',
    'fig10_torques.png': 'Fig. 10 - applied joint torques',
    'fig11_rms.png': 'Fig. 11 - RMS position and velocity errors',
}

PHASE_COLORS = {'resistive': '#d62728', 'assistive': '#2ca02c'}


# ------------------------------------------------------------------------ downsampling

def stride_indices(n: int, max_points: int = MAX_POINTS) -> np.ndarray:
    """Evenly strided sample indices (first and last kept), at most ``max_points``."""
    if n <= max_points:
        return np.arange(n)
    idx = np.linspace(0, n - 1, max_points).round().astype(int)
    return np.unique(idx)


def decimate(t, y, max_points: int = MAX_POINTS):
    """Strided ``(t, y)`` for smooth signals (positions, velocities, gains)."""
    t = np.asarray(t)
    idx = stride_indices(len(t), max_points)
    return t[idx], np.asarray(y)[idx]


def envelope(t, y, max_points: int = MAX_POINTS):
    """Min/max envelope of ``y`` in ``max_points // 2`` bins, as one line of <= max_points.

    Each bin contributes its minimum and its maximum (in time order), so a chattering signal
    keeps its full band while the line has a bounded number of vertices.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(t)
    if n <= max_points:
        return t, y
    nb = max_points // 2
    m = -(-n // nb)                        # samples per bin (last bin padded)
    nb = -(-n // m)
    pad = nb * m - n
    idx = np.arange(nb * m).reshape(nb, m)
    yp = np.concatenate([y, np.full(pad, np.nan)]).reshape(nb, m)
    fin = np.isfinite(yp)
    i_min = np.argmin(np.where(fin, yp, np.inf), axis=1)
    i_max = np.argmax(np.where(fin, yp, -np.inf), axis=1)
    rows = np.arange(nb)
    lo = idx[rows, np.minimum(i_min, i_max)]
    hi = idx[rows, np.maximum(i_min, i_max)]
    hi = np.minimum(hi, n - 1)
    lo = np.minimum(lo, n - 1)
    tt = np.column_stack([t[lo], t[hi]]).ravel()
    yy = np.column_stack([y[lo], y[hi]]).ravel()
    empty = ~fin.any(axis=1)
    if empty.any():
        yy.reshape(nb, 2)[empty] = np.nan
    return tt, yy


def binned_mean(t, y, n_bins: int = 500):
    """Mean of the finite values of ``y`` per time bin (for a readable trend line)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(t)
    n_bins = max(1, min(n_bins, n))
    edges = np.linspace(0, n, n_bins + 1).astype(int)
    tc, yc = [], []
    for b in range(n_bins):
        seg = y[edges[b]:edges[b + 1]]
        seg = seg[np.isfinite(seg)]
        if seg.size:
            tc.append(float(np.mean(t[edges[b]:edges[b + 1]])))
            yc.append(float(np.mean(seg)))
    return np.array(tc), np.array(yc)


# ------------------------------------------------------------------------ plotting helpers

def _style(i: int):
    cycle = plt.rcParams['axes.prop_cycle'].by_key()['color']
    return cycle[i % len(cycle)]


def _session_color(sessions, label):
    return _style([s[0] for s in sessions].index(label))


def shade_phases(ax, t_end: float, label: bool = True):
    """Shade the disturbance windows that overlap ``[0, t_end]``; name them at the top."""
    trans = blended_transform_factory(ax.transData, ax.transAxes)
    for name, (a, b) in PHASES.items():
        if a >= t_end:
            continue
        ax.axvspan(a, min(b, t_end), color=PHASE_COLORS.get(name, 'grey'), alpha=0.08, lw=0,
                   zorder=0)
        if label:
            ax.text((a + min(b, t_end)) / 2, 0.98, name, transform=trans, ha='center',
                    va='top', fontsize=9, color=PHASE_COLORS.get(name, 'grey'), alpha=0.9)


def _t_end(sessions):
    return max((float(tr.t[-1]) if len(tr.t) else 0.0) for _, tr, _ in sessions)


def _finish(fig, path):
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _empty(ax, text):
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha='center', va='center', fontsize=11,
            color='grey')


def _widest_first(sessions, attr, joint):
    """Non-empty sessions, the most chattering / largest error first (drawn at the back)."""
    def width(item):
        y = np.asarray(getattr(item[1], attr), dtype=float)[:, joint]
        return float(np.nanmean(np.abs(np.diff(y)))) if len(y) > 1 else 0.0
    return sorted((s for s in sessions if len(s[1].t)), key=width, reverse=True)


def _changing_gains(tr) -> bool:
    g = np.asarray(tr.gains, dtype=float)
    return len(g) > 1 and bool(np.any(np.nanmax(g, axis=0) - np.nanmin(g, axis=0) > 0))


# ------------------------------------------------------------------------ figures

def fig_cost(sessions, path):
    fig, ax = plt.subplots(figsize=FIGSIZE)
    t_end = _t_end(sessions)
    any_cost = False
    all_pos = True
    span = []
    for label, tr, _ in sessions:
        c = np.asarray(tr.cost, dtype=float)
        if not np.any(np.isfinite(c)):
            continue
        any_cost = True
        col = _session_color(sessions, label)
        fin = c[np.isfinite(c)]
        all_pos &= bool(np.all(fin > 0))
        span.append((float(np.min(fin)), float(np.max(fin))))
        te, ye = envelope(tr.t, c)
        ax.plot(te, ye, color=col, lw=0.5, alpha=0.35)
        tm, ym = binned_mean(tr.t, c)
        ax.plot(tm, ym, color=col, lw=1.8, label=f'{label} (bin mean)')
    if any_cost:
        lo = min(s[0] for s in span)
        hi = max(s[1] for s in span)
        if all_pos and lo > 0 and hi / lo > 30:
            ax.set_yscale('log')
        ax.legend(loc='upper right', fontsize=9)
    else:
        _empty(ax, 'no PSO cost (no adaptive session)')
    shade_phases(ax, t_end)
    ax.set_xlim(0, t_end)
    ax.set_xlabel('time (s)')
    ax.set_ylabel('PSO cost J (-)')
    ax.set_title('Fig. 4 - online PSO cost J (thin: min/max envelope)')
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    _finish(fig, path)


def fig_gains(sessions, path):
    fig, axes = plt.subplots(2, 2, figsize=FIGSIZE, sharex=True)
    t_end = _t_end(sessions)
    for k, name in enumerate(GAIN_NAMES):
        ax = axes[k // 2, k % 2]
        for label, tr, _ in sessions:
            if not len(tr.t):
                continue
            col = _session_color(sessions, label)
            if _changing_gains(tr):
                tt, gg = envelope(tr.t, tr.gains[:, k])
                ax.plot(tt, gg, color=col, lw=1.4, label=label)
            else:
                ax.plot([tr.t[0], tr.t[-1]], [tr.gains[0, k]] * 2, color=col, lw=1.6,
                        ls='--', label=f'{label} (constant)', zorder=5)
        shade_phases(ax, t_end, label=(k < 2))
        gain = 'K1' if k < 2 else 'K2'
        ax.set_title(f'{gain}, {JOINTS[k % 2]}', fontsize=10)
        ax.set_ylabel(f'{name} (-)')
        ax.grid(True, alpha=0.3)
        ax.set_xlim(0, t_end)
        if k >= 2:
            ax.set_xlabel('time (s)')
    h, lab = axes[0, 0].get_legend_handles_labels()
    fig.suptitle('Fig. 5 - super-twisting gains per joint (solid: re-tuned online; dashed: constant)')
    fig.legend(h, lab, loc='lower center', ncol=min(4, max(1, len(lab))), fontsize=9)
    fig.tight_layout(rect=(0, 0.07, 1, 0.97))
    _finish(fig, path)


def fig_tracking(sessions, path, joint: int, kind: str, fignum: int):
    """Position (``kind='position'``) or velocity tracking of one joint, plus its error."""
    row, err_attr, meas_attr = (0, 'e', 'q') if kind == 'position' else (1, 'e_dot', 'qd')
    unit = 'rad' if kind == 'position' else 'rad/s'
    sym = 'q' if kind == 'position' else "q'"
    fig, (ax, ax_e) = plt.subplots(2, 1, figsize=FIGSIZE, sharex=True,
                                   gridspec_kw={'height_ratios': (3, 2)})
    t_end = _t_end(sessions)
    ref_done = False
    for label, tr, _ in _widest_first(sessions, err_attr, joint):
        col = _session_color(sessions, label)
        if not ref_done:
            tt, rr = decimate(tr.t, tr.ref[:, row, joint])
            ax.plot(tt, rr, color='k', lw=2.2, alpha=0.45, label=f'reference {sym}_d')
            ref_done = True
        tt, yy = decimate(tr.t, getattr(tr, meas_attr)[:, joint])
        ax.plot(tt, yy, color=col, lw=1.0, label=label)
        te, ee = envelope(tr.t, getattr(tr, err_attr)[:, joint])
        ax_e.plot(te, ee, color=col, lw=0.8, label=label)
    ax_e.axhline(0.0, color='k', lw=0.6, alpha=0.5)
    for a in (ax, ax_e):
        shade_phases(a, t_end, label=(a is ax))
        a.grid(True, alpha=0.3)
        a.set_xlim(0, t_end)
    ax.set_ylabel(f'{kind} {sym} ({unit})')
    ax_e.set_ylabel(f'error {"e" if row == 0 else "e_dot"} ({unit})')
    ax_e.set_xlabel('time (s)')
    h, lab = ax.get_legend_handles_labels()
    order = [0] + sorted(range(1, len(lab)), key=lambda i: [s[0] for s in sessions].index(lab[i]))
    fig.legend([h[i] for i in order], [lab[i] for i in order], loc='lower center',
               ncol=min(5, len(lab)), fontsize=9)
    fig.suptitle(f'Fig. {fignum} - {JOINTS[joint]} {kind}: reference, tracked, and error')
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    _finish(fig, path)


def fig_torques(sessions, path):
    """One row per session, one column per joint: overlaid chattering bands would hide."""
    live = [x for x in sessions if len(x[1].t)] or sessions
    n = len(live)
    fig, axes = plt.subplots(n, 2, figsize=(FIGSIZE[0], max(FIGSIZE[1], 1.2 + 1.7 * n)),
                             sharex=True, sharey='col', squeeze=False)
    t_end = _t_end(sessions)
    for i, (label, tr, _) in enumerate(live):
        col = _session_color(sessions, label)
        for j in range(2):
            ax = axes[i, j]
            if len(tr.t):
                tt, uu = envelope(tr.t, tr.u_applied[:, j])
                ax.plot(tt, uu, color=col, lw=0.6, label=label)
            shade_phases(ax, t_end, label=(i == 0))
            ax.grid(True, alpha=0.3)
            ax.set_xlim(0, t_end)
            ax.set_ylabel('torque (N m)')
            ax.set_title(f'{label}, {JOINTS[j]}', fontsize=9, loc='left')
    for j in range(2):
        axes[-1, j].set_xlabel('time (s)')
    fig.suptitle('Fig. 10 - applied joint torques (min/max envelope: chattering band kept)')
    fig.tight_layout()
    _finish(fig, path)


def fig_rms(sessions, path):
    fig, axes = plt.subplots(1, 2, figsize=FIGSIZE)
    n = len(sessions)
    width = 0.8 / max(n, 1)
    x = np.arange(len(JOINTS))
    for ax, key, unit, title in ((axes[0], 'rms_e', 'rad', 'position error'),
                                 (axes[1], 'rms_e_dot', 'rad/s', 'velocity error')):
        for i, (label, _, summ) in enumerate(sessions):
            vals = [float(v) if v is not None else np.nan for v in summ.get(key, [np.nan] * 2)]
            bars = ax.bar(x - 0.4 + width * (i + 0.5), vals, width,
                          color=_session_color(sessions, label), label=label)
            ax.bar_label(bars, labels=[_fmt(v, 3) for v in vals], fontsize=7, padding=2,
                         rotation=90 if n > 3 else 0)
        ax.set_xticks(x, [j for j in JOINTS])
        ax.set_ylabel(f'RMS {title} ({unit})')
        ax.set_title(f'RMS {title}', fontsize=10)
        ax.grid(True, axis='y', alpha=0.3)
        ax.margins(y=0.18)
    axes[0].legend(fontsize=9)
    fig.suptitle('Fig. 11 - RMS errors per joint and controller (whole session)')
    fig.tight_layout()
    _finish(fig, path)


# ------------------------------------------------------------------------ tables

def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return 'n/a'
    try:
        v = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not math.isfinite(v):
        return 'n/a'
    return f'{v:.{digits}g}'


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


def _md_table(head, rows):
    def row(cells):
        return '| ' + ' | '.join(str(c).replace('|', '\\|') for c in cells) + ' |'
    lines = [row(head), '|' + '|'.join(['---'] * len(head)) + '|']
    lines += [row(r) for r in rows]
    return '\n'.join(lines)


def write_markdown(sessions, out_dir, figures, elapsed=None):
    parts = ['# ULEL session report', '',
             'Adaptive super-twisting control of a 2-DOF upper-limb exoskeleton '
             '(Tiaiba, Daachi, Madani, Robotica 2024): sessions '
             + ', '.join(f'`{s[0]}`' for s in sessions) + '.', '']
    for title, head, rows in tables(sessions):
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
figure{margin:1em 0 2em}figcaption{color:#555;font-size:0.9em}"""


def write_html(sessions, out_dir, figures):
    e = html.escape
    parts = ['<!DOCTYPE html>', '<html lang="en"><head><meta charset="utf-8">',
             '<title>ULEL session report</title>', f'<style>{_CSS}</style></head><body>',
             '<h1>ULEL session report</h1>',
             '<p>Adaptive super-twisting control of a 2-DOF upper-limb exoskeleton (Tiaiba, '
             'Daachi, Madani, Robotica 2024): sessions '
             + ', '.join(f'<code>{e(s[0])}</code>' for s in sessions) + '.</p>']
    for title, head, rows in tables(sessions):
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

def csv_columns(tr):
    """``[(name, 1-D array)]``: time in seconds, then every Trace series, one column each."""
    cols = [('time_s', tr.t)]
    for attr in ('q', 'qd'):
        a = np.asarray(getattr(tr, attr))
        cols += [(f'{attr}_{jn}', a[:, j]) for j, jn in enumerate(JOINTS)]
    ref = np.asarray(tr.ref)
    for r, rn in enumerate(('q_d', 'qd_d', 'qdd_d')):
        cols += [(f'{rn}_{jn}', ref[:, r, j]) for j, jn in enumerate(JOINTS)]
    for attr in ('e', 'e_dot', 's', 'z', 'u', 'u_applied', 'd'):
        a = np.asarray(getattr(tr, attr))
        cols += [(f'{attr}_{jn}', a[:, j]) for j, jn in enumerate(JOINTS)]
    g = np.asarray(tr.gains)
    cols += [(n, g[:, k]) for k, n in enumerate(GAIN_NAMES)]
    cols.append(('cost', np.asarray(tr.cost)))
    inc = np.asarray(tr.increment)
    cols += [(f'increment_{n}', inc[:, k]) for k, n in enumerate(GAIN_NAMES)]
    return cols


def csv_name(label: str) -> str:
    return re.sub(r'[^A-Za-z0-9_.+-]', '_', label.replace('/', '_')) + '.csv'


def write_csv(label, tr, out_dir):
    cols = csv_columns(tr)
    data = np.column_stack([np.asarray(c, dtype=float) for _, c in cols]) if len(tr.t) else \
        np.empty((0, len(cols)))
    path = Path(out_dir) / csv_name(label)
    np.savetxt(path, data, delimiter=',', fmt='%.10g', comments='',
               header=','.join(n for n, _ in cols))
    return path


# ------------------------------------------------------------------------ report

def make_report(sessions, out_dir, csv=False):
    """Write figures, ``report.md``, ``index.html`` (and CSVs) to ``out_dir``.

    Returns the path of ``index.html``.
    """
    if not sessions:
        raise ValueError('no sessions to report')
    labels = [s[0] for s in sessions]
    if len(set(labels)) != len(labels):
        raise ValueError(f'session labels must be distinct: {labels}')
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with plt.rc_context({'font.size': 10, 'axes.titlesize': 11, 'axes.labelsize': 10}):
        fig_cost(sessions, out / 'fig04_cost.png')
        fig_gains(sessions, out / 'fig05_gains.png')
        for j, jn in enumerate(JOINTS):
            fig_tracking(sessions, out / f'fig0{6 + j}_position_{jn}.png', j, 'position', 6 + j)
            fig_tracking(sessions, out / f'fig0{8 + j}_velocity_{jn}.png', j, 'velocity', 8 + j)
        fig_torques(sessions, out / 'fig10_torques.png')
        fig_rms(sessions, out / 'fig11_rms.png')
    figures = list(FIGURES)
    write_markdown(sessions, out, figures)
    if csv:
        for label, tr, _ in sessions:
            write_csv(label, tr, out)
    return write_html(sessions, out, figures)


# ------------------------------------------------------------------------ inputs

class InputError(Exception):
    """A bad input: one line for stderr."""


def _is_bag_dir(p: Path) -> bool:
    return (p / 'metadata.yaml').is_file() or any(p.glob('*.mcap'))


def find_bag(path) -> Path:
    """The bag directory of a session directory (itself, or its one bag subdirectory)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f'{p}: no such file or directory')
    if p.is_file():
        if p.suffix == '.mcap':
            return p
        raise InputError(f'{p}: not a bag (expected a session or bag directory)')
    if _is_bag_dir(p):
        return p
    subs = sorted(d for d in p.iterdir() if d.is_dir() and _is_bag_dir(d))
    if len(subs) == 1:
        return subs[0]
    if not subs:
        raise InputError(f'{p}: not a bag (no metadata.yaml or .mcap file in it)')
    raise InputError(f'{p}: several bags in it ({", ".join(d.name for d in subs)}); '
                     'give one')


def _summary_from_trace(tr, info=None) -> dict:
    from .analysis import summarize
    extra = {}
    info = info if isinstance(info, dict) else {}
    for k in ('controller', 'scenario', 'subject', 'seed'):
        if k in info:
            extra[k] = info[k]
    c = np.asarray(tr.cost, dtype=float)
    if np.any(np.isfinite(c)):
        c = c[np.isfinite(c)]
        extra['pso_cost'] = {'mean': float(np.mean(c)), 'median': float(np.median(c)),
                             'final': float(c[-1])}
    if len(tr.gains):
        extra['initial_gains'] = np.asarray(tr.gains[0]).tolist()
    return summarize(tr.t, tr.e, tr.e_dot, tr.u_applied, tr.gains, extra=extra)


def load_session_dir(path):
    """``(default label, trace, summary)`` of a recorded session directory."""
    bag = find_bag(path)
    try:
        from .bag_trace import trace_from_bag
    except ImportError as exc:
        raise InputError(f'{path}: cannot read bags ({exc})') from None
    try:
        tr, info = trace_from_bag(str(bag))
    except Exception as exc:  # noqa: BLE001 - any reader failure is one line for the user
        msg = ' '.join(str(exc).split()) or type(exc).__name__
        raise InputError(f'{bag}: cannot read the bag: {msg}') from None
    if len(tr.t) == 0:
        raise InputError(f'{bag}: the bag has no samples')
    summ = None
    base = Path(path) if Path(path).is_dir() else Path(path).parent
    for cand in (base / 'summary.json', bag / 'summary.json' if bag.is_dir() else None):
        if cand is not None and cand.is_file():
            try:
                summ = json.loads(cand.read_text())
            except (OSError, ValueError) as exc:
                raise InputError(f'{cand}: unreadable summary: {exc}') from None
            break
    if summ is None:
        summ = _summary_from_trace(tr, info)
    label = base.name or str(base)
    return label, tr, summ


def run_batch(spec, duration, scenario='paper', subject='none', seed=0):
    """``(label, trace, summary)`` of an in-process batch session ``CONTROLLER:START``."""
    from . import batch
    from . import config as C
    ctrl, _, start = spec.partition(':')
    ctrl, start = ctrl.strip(), (start.strip() or 'good')
    if ctrl not in ('classic', 'adaptive', 'shtessel'):
        raise InputError(f'--batch {spec}: controller must be classic, adaptive or shtessel')
    try:
        cfg = batch.session_config(scenario, ctrl, subject, duration=duration, seed=seed,
                                   initial_gains=start)
    except C.ConfigError as exc:
        raise InputError(f'--batch {spec}: {exc}') from None
    print(f'ulel-report: running batch {spec} ({duration:g} s simulated)', file=sys.stderr)
    tr, wall = batch.run(cfg)
    label = ctrl if ctrl == 'classic' else f'{ctrl}/{start}'
    return label, tr, batch.summary_of(cfg, tr, wall)


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog='ulel-report',
        description='Paper figures (Figs. 4-11), report.md and index.html from sessions.')
    ap.add_argument('inputs', nargs='*', metavar='INPUT',
                    help='session directory holding a recorded bag (or the bag directory)')
    ap.add_argument('--out', required=True, metavar='REPORT_DIR')
    ap.add_argument('--csv', action='store_true',
                    help='also write <label>.csv per session (time in s, every series)')
    ap.add_argument('--label', action='append', default=[], metavar='NAME',
                    help='session label, repeatable, in input order (INPUTs then --batch)')
    ap.add_argument('--batch', action='append', default=[], metavar='CONTROLLER:START',
                    help='run a batch session in-process, e.g. classic:good, adaptive:bad')
    ap.add_argument('--duration', type=float, default=100.0,
                    help='simulated seconds of --batch sessions')
    ap.add_argument('--scenario', default='paper', help='scenario of --batch sessions')
    ap.add_argument('--subject', default='none', help='subject of --batch sessions')
    ap.add_argument('--seed', type=int, default=0, help='seed of --batch sessions')
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        if not args.inputs and not args.batch:
            raise InputError('no input: give session directories and/or --batch entries')
        if not (args.duration > 0 and math.isfinite(args.duration)):
            raise InputError(f'--duration: must be a positive number, got {args.duration}')
        n_total = len(args.inputs) + len(args.batch)
        if args.label and len(args.label) != n_total:
            raise InputError(f'--label given {len(args.label)} times for {n_total} sessions')
        sessions = []
        for p in args.inputs:
            sessions.append(load_session_dir(p))
        for spec in args.batch:
            sessions.append(run_batch(spec, args.duration, args.scenario, args.subject,
                                      args.seed))
        if args.label:
            sessions = [(lab, tr, s) for lab, (_, tr, s) in zip(args.label, sessions)]
        labels = [s[0] for s in sessions]
        if len(set(labels)) != len(labels):
            raise InputError(f'session labels are not distinct: {labels}; use --label')
        t1 = time.perf_counter()
        index = make_report(sessions, args.out, csv=args.csv)
    except InputError as exc:
        print(f'ulel-report: error: {exc}', file=sys.stderr)
        return 2
    except OSError as exc:
        print(f'ulel-report: error: {exc}', file=sys.stderr)
        return 2
    print(f'ulel-report: {len(sessions)} sessions, rendered in {time.perf_counter() - t1:.2f} s '
          f'(total {time.perf_counter() - t0:.2f} s)', file=sys.stderr)
    print(os.path.abspath(index))
    return 0


if __name__ == '__main__':
    sys.exit(main())
