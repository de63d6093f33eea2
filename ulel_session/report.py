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

import matplotlib
matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.transforms import blended_transform_factory  # noqa: E402

from ulel_sim.scenarios import PHASES  # noqa: E402

from .cli import CliError as InputError  # noqa: E402,F401 (the name callers catch)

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
    'fig12_error_smoothness.png': 'Fig. 12 - tracking error against torque smoothness',
}
TRACE_FIGURES = tuple(f for f in FIGURES if f not in ('fig11_rms.png',
                                                     'fig12_error_smoothness.png'))
#: At most this many sessions in a time-series figure (else one per group).
MAX_TRACES = 8

#: Fixed colour per controller/start (and the paper-faithful variants), whatever the order.
CONTROLLER_COLORS = {
    'classic': '#1f77b4',
    'adaptive': '#2ca02c',
    'adaptive/good': '#2ca02c',
    'adaptive/bad': '#ff7f0e',
    'shtessel': '#9467bd',
    'shtessel/good': '#9467bd',
    'shtessel/bad': '#e377c2',
    'adaptive_paper/good': '#8c564b',
    'adaptive_paper/bad': '#bcbd22',
    'classic_paper': '#17becf',
    'shtessel_paper': '#7f7f7f',
    'shtessel_paper/good': '#7f7f7f',
}
_SPARE_COLORS = ('#393b79', '#637939', '#8c6d31', '#843c39', '#7b4173', '#3182bd',
                 '#e6550d', '#31a354', '#756bb1', '#636363')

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

def color_key(label: str, summary: dict | None = None) -> str:
    """``controller/start`` of a session (``classic`` alone), ``_paper`` kept for the
    paper-faithful variants; from the summary when it names the controller, else the label."""
    s = summary or {}
    lab = label.lower()
    ctrl = str(s.get('controller_profile') or s.get('controller') or lab.split('/')[0]
               .split(' ')[0])
    if 'paper' in lab.split('/')[0] and 'paper' not in ctrl:
        ctrl = f'{ctrl}_paper'
    from .analysis import start_of
    start = start_of(s) if s.get('controller') else '?'
    if start == '?':                          # not in the summary: from the label
        start = lab.split('/')[1].split(' ')[0] if '/' in lab else '-'
    if ctrl.startswith('classic') or start in ('-', '?', ''):
        return ctrl
    return f'{ctrl}/{start}'


def color_of(label: str, summary: dict | None = None) -> str:
    """The fixed colour of a session: :data:`CONTROLLER_COLORS` by :func:`color_key`, else a
    colour chosen by a stable hash of the key (never by input order)."""
    key = color_key(label, summary)
    if key in CONTROLLER_COLORS:
        return CONTROLLER_COLORS[key]
    import zlib
    return _SPARE_COLORS[zlib.crc32(key.encode()) % len(_SPARE_COLORS)]


def _session_color(sessions, label):
    summ = next((s[2] for s in sessions if s[0] == label), None)
    return color_of(label, summ)


def shade_phases(ax, t_end: float, label: bool = True):
    """Shade the disturbance windows that overlap ``[0, t_end]``; name them at the top.

    On a linear axis the labels sit in a headroom band added above the data (call this after
    the lines are drawn), so they never overlap a trace.
    """
    trans = blended_transform_factory(ax.transData, ax.transAxes)
    if label and ax.get_yscale() == 'linear':
        lo, hi = ax.get_ylim()
        ax.set_ylim(lo, hi + 0.16 * (hi - lo))
    for name, (a, b) in PHASES.items():
        if a >= t_end:
            continue
        ax.axvspan(a, min(b, t_end), color=PHASE_COLORS.get(name, 'grey'), alpha=0.08, lw=0,
                   zorder=0)
        if label:
            ax.text((a + min(b, t_end)) / 2, 0.985, name, transform=trans, ha='center',
                    va='top', fontsize=9, color=PHASE_COLORS.get(name, 'grey'), alpha=0.9,
                    gid='phase-label')


def _t_end(sessions):
    return max([float(tr.t[-1]) for _, tr, _ in sessions if tr is not None and len(tr.t)]
               or [0.0])


#: The Figure objects of the last report, by file name (closed, still inspectable: what
#: each axis plots, for the tests and for callers that post-process a figure).
FIGS: dict = {}


def _finish(fig, path):
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    FIGS[Path(path).name] = fig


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


def error_linthresh(sessions, attr: str, joint: int) -> float:
    """Linear range of the symlog error axis: the smallest steady-state error level.

    The 90th percentile of |error| in the passive window (outside the disturbance windows)
    of each session, the smallest of them: every session's steady-state error lies in (or
    just above) the linear band, while disturbance-edge spikes are compressed on the log
    part, so both are readable on one axis.
    """
    from ulel_sim.scenarios import phase_masks
    levels = []
    for _, tr, _ in sessions:
        if tr is None or not len(tr.t):
            continue
        y = np.abs(np.asarray(getattr(tr, attr), dtype=float)[:, joint])
        m = phase_masks(tr.t)['passive'] & np.isfinite(y)
        if not m.any():
            m = np.isfinite(y)
        if m.any():
            levels.append(float(np.percentile(y[m], 90)))
    levels = [v for v in levels if v > 0]
    return min(levels) if levels else 1e-6


def fig_tracking(sessions, path, joint: int, kind: str, fignum: int):
    """Position (``kind='position'``) or velocity tracking of one joint, plus its error.

    The reference is drawn last, on top, dashed black (``gid='reference'``); the error
    panel is symlog with :func:`error_linthresh` as its linear range.
    """
    row, err_attr, meas_attr = (0, 'e', 'q') if kind == 'position' else (1, 'e_dot', 'qd')
    unit = 'rad' if kind == 'position' else 'rad/s'
    sym = 'q' if kind == 'position' else "q'"
    fig, (ax, ax_e) = plt.subplots(2, 1, figsize=FIGSIZE, sharex=True,
                                   gridspec_kw={'height_ratios': (3, 2)})
    t_end = _t_end(sessions)
    ref = None
    for label, tr, _ in _widest_first(sessions, err_attr, joint):
        col = _session_color(sessions, label)
        if ref is None:
            ref = decimate(tr.t, tr.ref[:, row, joint])
        tt, yy = decimate(tr.t, getattr(tr, meas_attr)[:, joint])
        ax.plot(tt, yy, color=col, lw=1.2, label=label, zorder=2)
        te, ee = envelope(tr.t, getattr(tr, err_attr)[:, joint])
        ax_e.plot(te, ee, color=col, lw=0.8, label=label, zorder=2)
    if ref is not None:
        ax.plot(ref[0], ref[1], color='k', lw=1.3, ls=(0, (4, 3)), label=f'reference {sym}_d',
                zorder=10, gid='reference')
    lt = error_linthresh(sessions, err_attr, joint)
    ax_e.set_yscale('symlog', linthresh=lt, linscale=1.0)
    ax_e.axhline(0.0, color='k', lw=0.6, alpha=0.5)
    ax_e.axhspan(-lt, lt, color='grey', alpha=0.06, lw=0, zorder=0)
    for a in (ax, ax_e):
        shade_phases(a, t_end, label=(a is ax))
        a.grid(True, alpha=0.3)
        a.set_xlim(0, t_end)
    ax.set_ylabel(f'{kind} {sym} ({unit})')
    ax_e.set_ylabel(f'error {"e" if row == 0 else "e_dot"} ({unit}),\nsymlog, linear '
                    f'within +-{lt:.2g}', fontsize=8)
    ax_e.set_xlabel('time (s)')
    h, lab = ax.get_legend_handles_labels()
    names = [s[0] for s in sessions]
    order = sorted(range(len(lab)), key=lambda i: names.index(lab[i]) if lab[i] in names
                   else -1)
    fig.legend([h[i] for i in order], [lab[i] for i in order], loc='lower center',
               ncol=min(5, max(1, len(lab))), fontsize=9)
    fig.suptitle(f'Fig. {fignum} - {JOINTS[joint]} {kind}: reference (dashed, on top), '
                 'tracked, and error')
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


def _groups(sessions):
    """:func:`analysis.aggregate` of the sessions' summaries, each group with its colour."""
    from .analysis import aggregate, group_key, group_name
    groups = aggregate([s for _, _, s in sessions])
    first = {}
    for label, _, summ in sessions:
        first.setdefault(group_name(group_key(summ)), (label, summ))
    for g in groups:
        g['color'] = color_of(*first[g['group']])
    return groups


def fig_rms(sessions, path):
    """Bars of the RMS errors per group (mean over its sessions, +- std when n > 1)."""
    groups = _groups(sessions)
    fig, axes = plt.subplots(1, 2, figsize=FIGSIZE)
    n = len(groups)
    width = 0.8 / max(n, 1)
    x = np.arange(len(JOINTS))
    for ax, key, unit, title in ((axes[0], 'rms_e', 'rad', 'position error'),
                                 (axes[1], 'rms_e_dot', 'rad/s', 'velocity error')):
        for i, g in enumerate(groups):
            vals = [np.nan if v is None else v for v in g['mean'][key]]
            err = [0.0 if v is None else v for v in g['std'][key]] if g['n'] > 1 else None
            lab = g['group'] + (f' (n={g["n"]})' if g['n'] > 1 else '')
            bars = ax.bar(x - 0.4 + width * (i + 0.5), vals, width, yerr=err, capsize=3,
                          color=g['color'], label=lab, gid=f'rms:{g["group"]}')
            ax.bar_label(bars, labels=[_fmt(v, 3) for v in vals], fontsize=7, padding=2,
                         rotation=90 if n > 3 else 0)
        ax.set_xticks(x, [j for j in JOINTS])
        ax.set_ylabel(f'RMS {title} ({unit})')
        ax.set_title(f'RMS {title}', fontsize=10)
        ax.grid(True, axis='y', alpha=0.3)
        ax.margins(y=0.18)
    axes[0].legend(fontsize=9)
    fig.suptitle('Fig. 11 - RMS errors per joint and controller (whole session'
                 + ('; mean +- std over sessions)' if any(g['n'] > 1 for g in groups) else ')'))
    fig.tight_layout()
    _finish(fig, path)


def fig_error_smoothness(sessions, path):
    """RMS e (rad) against TV(u) (N m) per joint: one dot per session, and per group of
    several sessions its mean with +- std bars (``gid='session:<label>'`` /
    ``'group:<name>'``)."""
    groups = _groups(sessions)
    fig, axes = plt.subplots(1, 2, figsize=FIGSIZE)
    for j, ax in enumerate(axes):
        for label, _, summ in sessions:
            tv, e = (summ.get('tv_u') or [None] * 2)[j], (summ.get('rms_e') or [None] * 2)[j]
            if tv is None or e is None:
                continue
            ax.scatter([tv], [e], s=22, color=color_of(label, summ), alpha=0.7,
                       gid=f'session:{label}', zorder=3)
        for g in groups:
            mx, my = g['mean']['tv_u'][j], g['mean']['rms_e'][j]
            if mx is None or my is None:
                continue
            ax.errorbar([mx], [my], xerr=[g['std']['tv_u'][j] or 0.0] if g['n'] > 1 else None,
                        yerr=[g['std']['rms_e'][j] or 0.0] if g['n'] > 1 else None,
                        fmt='D', ms=7, color=g['color'], mec='k', capsize=3, zorder=4,
                        label=g['group'] + (f' (n={g["n"]})' if g['n'] > 1 else ''),
                        gid=f'group:{g["group"]}')
        ax.set_xscale('log')
        ax.set_yscale('log')
        ax.margins(0.15)
        from matplotlib.ticker import NullFormatter
        for axis, lim in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
            if lim[0] > 0 and lim[1] / lim[0] >= 10:   # decade labels only: minors overlap
                axis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(f'TV(u), {JOINTS[j]} (N m)')
        ax.set_ylabel(f'RMS e, {JOINTS[j]} (rad)')
        ax.set_title(f'{JOINTS[j]}: lower left is better', fontsize=10)
        ax.grid(True, which='both', alpha=0.3)
    h, lab = axes[0].get_legend_handles_labels()
    if lab:
        fig.legend(h, lab, loc='lower center', ncol=min(4, len(lab)), fontsize=9)
    fig.suptitle('Fig. 12 - tracking error against torque smoothness (every session; '
                 'diamonds: group mean)')
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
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


QUALITY_HEAD = ('session', 'complete', 'missing samples', 'deadline misses', 'miss rate',
                'latency p99 (ms)', 'time in safe state (s)', 'watchdog trips',
                'rejected inputs')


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
                     _fmt(q.get('rejected_inputs'))))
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
