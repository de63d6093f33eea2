"""Session figures from time series: RMS errors, torque figures, phases, gain convergence.

Works on plain arrays so that the batch loop, the node graph's summary and the offline
analysis of a recorded bag all compute the same numbers with the same code.
"""
from __future__ import annotations

import json
import math

import numpy as np

from ulel_sim.scenarios import phase_masks

JOINTS = ('shoulder', 'elbow')


def _rms(x):
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else float('nan')


def gain_convergence_time(t, gains, rel_tol=0.05, abs_tol=0.05):
    """Earliest time (s) after which every gain stays within tolerance of its final value.

    The band is ``max(rel_tol |final|, abs_tol)`` per gain; ``None`` for an empty series.
    """
    t = np.asarray(t, dtype=float)
    g = np.asarray(gains, dtype=float).reshape(-1, 4)
    if len(g) == 0:
        return None
    band = np.maximum(rel_tol * np.abs(g[-1]), abs_tol)
    outside = np.any(np.abs(g - g[-1]) > band, axis=1)
    idx = np.nonzero(outside)[0]
    if idx.size == 0:
        return float(t[0])
    last = int(idx[-1])
    return float(t[last + 1]) if last + 1 < len(t) else float(t[-1])


#: Samples per accumulation chunk. Chunks are aligned to sample 0, so a streamed session
#: and the same series summarised at once add the same numbers in the same order.
CHUNK = 2500
#: The gain history kept for the convergence time: every 10th sample (25 Hz) and the last.
GAIN_DECIMATION = 10
SCOPES = ('overall', 'passive', 'resistive', 'assistive')


class SummaryAccumulator:
    """Session figures accumulated chunk by chunk, in memory independent of the length.

    Feed it with :meth:`add` (any split of the series; it re-chunks at :data:`CHUNK`
    boundaries) and read :meth:`result`. :func:`summarize` is this on whole arrays.
    """

    def __init__(self):
        self.n = 0
        self._buf = []                      # pending rows of the current chunk
        self._pending = 0
        self.cnt = {s: 0 for s in SCOPES}
        self.sq_e = {s: np.zeros(2) for s in SCOPES}
        self.sq_ed = {s: np.zeros(2) for s in SCOPES}
        self.max_e = {s: np.full(2, -np.inf) for s in SCOPES}
        self.missing = 0
        self.n_u = {s: 0 for s in SCOPES}
        self.sq_u = {s: np.zeros(2) for s in SCOPES}
        self.tv_u = {s: np.zeros(2) for s in SCOPES}
        self.u_last = None
        self.u_last_in = {s: False for s in SCOPES}    # was the last finite u in the scope
        self.g_t: list = []
        self.g_v: list = []
        self.last_t = None
        self.last_g = None

    def add(self, t, e, e_dot, u, gains):
        """Append samples: ``t`` (N,), ``e``, ``e_dot``, ``u`` (N, 2), ``gains`` (N, 4)."""
        t = np.asarray(t, dtype=float).reshape(-1)
        parts = (t, np.asarray(e, dtype=float).reshape(-1, 2),
                 np.asarray(e_dot, dtype=float).reshape(-1, 2),
                 np.asarray(u, dtype=float).reshape(-1, 2),
                 np.asarray(gains, dtype=float).reshape(-1, 4))
        i = 0
        while i < len(t):
            take = min(CHUNK - self._pending, len(t) - i)
            self._buf.append(tuple(p[i:i + take] for p in parts))
            self._pending += take
            i += take
            if self._pending == CHUNK:
                self._flush()

    def _flush(self):
        if not self._buf:
            return
        t, e, ed, u, g = (np.concatenate([b[j] for b in self._buf]) for j in range(5))
        self._buf, self._pending = [], 0
        k0 = self.n
        self.n += len(t)
        masks = phase_masks(t)
        masks['overall'] = np.ones(len(t), dtype=bool)
        # a real-time recording may miss samples (NaN rows): figures are over the others
        ok = np.isfinite(e).all(axis=1) & np.isfinite(ed).all(axis=1)
        self.missing += int((~ok).sum())
        for scope in SCOPES:
            m = masks[scope] & ok
            if not m.any():
                continue
            em, edm = e[m], ed[m]
            self.cnt[scope] += int(m.sum())
            self.sq_e[scope] += np.sum(em * em, axis=0)
            self.sq_ed[scope] += np.sum(edm * edm, axis=0)
            self.max_e[scope] = np.maximum(self.max_e[scope], np.max(np.abs(em), axis=0))
        ufin = np.isfinite(u).all(axis=1)
        u = u[ufin]
        if len(u):
            uu = u if self.u_last is None else np.vstack([self.u_last[None, :], u])
            du = np.abs(np.diff(uu, axis=0))
            for scope in SCOPES:
                m = masks[scope][ufin]
                if m.any():
                    um = u[m]
                    self.n_u[scope] += len(um)
                    self.sq_u[scope] += np.sum(um * um, axis=0)
                # TV(u) of a scope: the steps between consecutive samples both inside it
                inside = m if self.u_last is None else np.concatenate(
                    [[self.u_last_in[scope]], m])
                both = inside[1:] & inside[:-1]
                self.tv_u[scope] += np.sum(du[both], axis=0)
                self.u_last_in[scope] = bool(m[-1])
            self.u_last = u[-1].copy()
        gok = np.isfinite(g).all(axis=1)
        keep = ((np.arange(k0, k0 + len(t)) % GAIN_DECIMATION) == 0) & gok
        self.g_t.append(t[keep])
        self.g_v.append(g[keep])
        if gok.any():
            last = int(np.nonzero(gok)[0][-1])
            self.last_t, self.last_g = float(t[last]), g[last].copy()

    def _figures(self, scope):
        c = self.cnt[scope]
        if c == 0:
            nan = [float('nan')] * 2
            out = {'rms_e': nan, 'rms_e_dot': nan, 'max_abs_e': nan}
        else:
            out = {'rms_e': np.sqrt(self.sq_e[scope] / c).tolist(),
                   'rms_e_dot': np.sqrt(self.sq_ed[scope] / c).tolist(),
                   'max_abs_e': self.max_e[scope].tolist()}
        return out | self._effort(scope)

    def _effort(self, scope):
        """RMS u and TV(u) (sum of |u_k - u_(k-1)| over consecutive samples) of a scope."""
        n = self.n_u[scope]
        return {'rms_u': (np.sqrt(self.sq_u[scope] / n).tolist() if n
                          else [float('nan')] * 2),
                'tv_u': self.tv_u[scope].tolist()}

    def result(self, *, wall_time_s=None, extra=None) -> dict:
        """The summary dict (the JSON of ``ulel-batch``)."""
        self._flush()
        out = {'steps': int(self.n), 'wall_time_s': wall_time_s, 'joints': list(JOINTS)}
        out.update(self._figures('overall'))
        if self.last_g is not None:
            gt = np.concatenate(self.g_t + [[self.last_t]])
            gv = np.vstack(self.g_v + [self.last_g[None, :]])
            out['gains_final'] = dict(zip(('K1_1', 'K1_2', 'K2_1', 'K2_2'),
                                          self.last_g.tolist()))
            out['gain_convergence_time_s'] = gain_convergence_time(gt, gv)
        else:
            out['gains_final'] = dict.fromkeys(('K1_1', 'K1_2', 'K2_1', 'K2_2'), math.nan)
            out['gain_convergence_time_s'] = None
        out['missing_samples'] = self.missing
        out['phases'] = {s: self._figures(s) | {'steps': self.cnt[s]} for s in SCOPES[1:]}
        if extra:
            out.update(extra)
        return out


def summarize(t, e, e_dot, u, gains, *, wall_time_s=None, extra=None):
    """The session summary (the JSON of ``ulel-batch``) of whole series.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times (s).
    e, e_dot : ndarray, shape (N, 2)
        Position (rad) and velocity (rad/s) errors.
    u : ndarray, shape (N, 2)
        Applied joint torques (N m).
    gains : ndarray, shape (N, 4)
        Gains applied at each sample.

    The gain convergence time is computed on the gains every :data:`GAIN_DECIMATION`
    samples (and the last one), as the streamed version must.
    """
    acc = SummaryAccumulator()
    acc.add(t, e, e_dot, u, gains)
    return acc.result(wall_time_s=wall_time_s, extra=extra)


def to_json(summary, path=None):
    """JSON text of a summary (NaN written as null); also written to ``path`` if given."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, np.generic):
            return clean(x.item())
        return x
    text = json.dumps(clean(summary), indent=2)
    if path:
        with open(path, 'w') as fh:
            fh.write(text + '\n')
    return text


# ------------------------------------------------------------------------ data quality

#: Status names of the plant side in /diagnostics (the node name).
PLANT_STATUS_NAMES = ('plant_sim', 'hardware_bridge')

#: The keys of the summary's ``quality`` block, in order.
QUALITY_KEYS = ('complete', 'missing_samples', 'steps', 'deadline_misses', 'miss_rate',
                'latency_p99_s', 'latency_max_s', 'jitter_p99_s', 'safe_steps',
                'safe_steps_estop', 'safe_time_s', 'watchdog_trips', 'rejected_inputs')


def diagnostics_last(diags) -> dict:
    """``{status name: {key: value}}``: the last value of every key per status name.

    ``diags`` are DiagnosticArray messages (any object with ``status[].name`` and
    ``status[].values[].key/.value``) in time order; numeric values become floats (the
    counters are cumulative, so the last one is the session's total).
    """
    out: dict = {}
    for arr in diags or ():
        for st in arr.status:
            d = out.setdefault(str(st.name).lstrip('/').rsplit('/', 1)[-1], {})
            for kv in st.values:
                try:
                    d[kv.key] = float(kv.value)
                except (TypeError, ValueError):
                    d[kv.key] = kv.value
    return out


def _num(d: dict, key: str):
    v = d.get(key)
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    return None


def _int(v):
    return None if v is None else int(round(v))


def quality(diag: dict, *, complete=None, missing_samples=None, dt=None) -> dict:
    """The ``quality`` block of a session summary; a missing figure is None.

    Parameters
    ----------
    diag : dict
        :func:`diagnostics_last` of the session's /diagnostics; the plant side is the status
        named ``plant_sim`` or ``hardware_bridge``.
    complete : bool or None
        The recording's completeness flag (``None``: unknown, e.g. an older bag).
    missing_samples : int or None
        Samples absent from the recording (NaN rows of the trace).
    dt : float or None
        Sample period (s), for ``safe_time_s``.
    """
    plant = next((diag[n] for n in PLANT_STATUS_NAMES if n in diag), {})
    # contract-1 names first, then what bags recorded before them (``step``: the last step
    # index, ``safe_samples``: samples in the safe state)
    steps = _int(_num(plant, 'steps') if 'steps' in plant else _num(plant, 'step'))
    misses = _int(_num(plant, 'deadline_misses'))
    safe = _int(_num(plant, 'safe_steps') if 'safe_steps' in plant
                else _num(plant, 'safe_samples'))
    rejected = [_num(d, 'rejected') for d in diag.values()]
    rejected = [r for r in rejected if r is not None]
    return {
        'complete': None if complete is None else bool(complete),
        'missing_samples': None if missing_samples is None else int(missing_samples),
        'steps': steps,
        'deadline_misses': misses,
        'miss_rate': (misses / steps) if (misses is not None and steps) else None,
        'latency_p99_s': _num(plant, 'latency_s.p99'),
        'latency_max_s': _num(plant, 'latency_s.max'),
        'jitter_p99_s': _num(plant, 'period_jitter_s.p99'),
        'safe_steps': safe,
        'safe_steps_estop': _int(_num(plant, 'safe_steps_estop')),
        'safe_time_s': (safe * dt) if (safe is not None and dt) else None,
        'watchdog_trips': _int(_num(plant, 'watchdog_trips')),
        'rejected_inputs': _int(sum(rejected)) if rejected else None,
    }


def quality_warnings(q: dict) -> list[str]:
    """Human-readable warnings of a ``quality`` block (empty for a clean session)."""
    out = []
    if not q:
        return out
    if q.get('complete') is False:
        out.append('recording incomplete (the recorder did not close it cleanly)')
    for key, text in (('missing_samples', 'samples missing from the recording'),
                      ('deadline_misses', 'deadline misses'),
                      ('watchdog_trips', 'watchdog trips'),
                      ('safe_steps', 'samples in the safe state'),
                      ('rejected_inputs', 'rejected inputs')):
        v = q.get(key)
        if v:
            out.append(f'{v} {text}')
    return out


# ------------------------------------------------------------------------ many sessions

#: Per-joint figures aggregated over the runs of a group (mean and std per joint).
AGG_FIGURES = ('rms_e', 'rms_e_dot', 'max_abs_e', 'rms_u', 'tv_u')
AGG_PHASES = ('passive', 'resistive', 'assistive')


def start_of(s: dict) -> str:
    """The start (``good``, ``bad``, or the gains) of a summary; ``-`` for fixed gains."""
    if s.get('controller') == 'classic':
        return '-'
    spec = s.get('initial_gains_spec')
    if isinstance(spec, (list, tuple)):
        spec = ','.join(f'{float(x):g}' for x in spec)
    return str(spec) if spec not in (None, '') else '?'


def delay_tag(s: dict) -> str:
    """The command delay of a summary for its group: ``''`` without one, ``'delay 1'``,
    or ``'assumes 1, plant 0'`` when the law predicts over another delay than the plant's."""
    plant = s.get('command_delay_samples') or 0
    assumed = s.get('delay_samples')
    assumed = plant if assumed is None or assumed < 0 else assumed
    if assumed != plant:
        return f'assumes {assumed}, plant {plant}'
    return f'delay {plant}' if plant else ''


def group_key(s: dict) -> tuple:
    """``(controller profile, start, subject, scenario, delay)`` of a summary: what a group
    shares (``adaptive`` and ``adaptive_paper`` are two groups although both run mode
    adaptive; a command delay, :func:`delay_tag`, makes its own group)."""
    return (str(s.get('controller_profile') or s.get('controller') or '?'), start_of(s),
            str(s.get('subject') or '?'), str(s.get('scenario') or '?'), delay_tag(s))


def group_name(key: tuple) -> str:
    """``controller/start`` (``classic`` alone: its gains are fixed); subject appended
    when it is not ``none``, then the delay (``[delay 1]``) when there is one."""
    ctrl, start, subj, _, delay = key
    name = ctrl if start == '-' else f'{ctrl}/{start}'
    name = name if subj in ('none', '?') else f'{name} ({subj})'
    return f'{name} [{delay}]' if delay else name


def _mean_std(vals):
    """Mean and population std per joint of a list of [sh, el] (None/NaN left out)."""
    a = np.array([[np.nan if x is None else float(x) for x in v] for v in vals
                  if v is not None], dtype=float).reshape(-1, 2)
    mean, std = [], []
    for j in range(2):
        col = a[:, j][np.isfinite(a[:, j])]
        mean.append(float(np.mean(col)) if col.size else None)
        std.append(float(np.std(col)) if col.size else None)
    return mean, std


def aggregate(runs) -> list[dict]:
    """Mean and std per group (:func:`group_key`) of run summaries, in a stable order.

    Returns a list of ``{'group', 'controller', 'start', 'subject', 'scenario', 'n',
    'seeds', 'mean': {figure: [sh, el]}, 'std': {...}, 'phases': {phase: {'mean', 'std'}}}``
    sorted by controller, start, subject.
    """
    groups: dict = {}
    for r in runs:
        groups.setdefault(group_key(r), []).append(r)
    out = []
    for key in sorted(groups):
        rs = groups[key]
        g = {'group': group_name(key), 'controller': key[0], 'start': key[1],
             'subject': key[2], 'scenario': key[3], 'delay': key[4], 'n': len(rs),
             'seeds': [r.get('seed') for r in rs], 'mean': {}, 'std': {}, 'phases': {}}
        for f in AGG_FIGURES:
            g['mean'][f], g['std'][f] = _mean_std([r.get(f) for r in rs])
        for ph in AGG_PHASES:
            pm, ps = {}, {}
            for f in ('rms_e', 'rms_e_dot', 'max_abs_e', 'rms_u', 'tv_u'):
                pm[f], ps[f] = _mean_std([((r.get('phases') or {}).get(ph) or {}).get(f)
                                          for r in rs])
            g['phases'][ph] = {'mean': pm, 'std': ps}
        out.append(g)
    return out
