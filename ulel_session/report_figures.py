"""The figures of ``ulel-report`` (Figs. 4-12 of the module docstring of
:mod:`ulel_session.report`): constants, colours, downsampling, plotting helpers and one
function per figure. :mod:`ulel_session.report` re-exports every name here; the tables,
CSV/MAT, HTML and the CLI stay there. Split out of report.py by concern (it was 1052 lines).
"""
from __future__ import annotations

import math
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
    from .analysis import delay_tag
    tag = f' [{delay_tag(s)}]' if delay_tag(s) else ''   # a delayed run: its own colour
    if ctrl.startswith('classic') or start in ('-', '?', ''):
        return ctrl + tag
    return f'{ctrl}/{start}{tag}'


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
