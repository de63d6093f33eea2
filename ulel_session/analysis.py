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


def error_figures(e, e_dot):
    """Per-joint ``rms_e``, ``rms_e_dot``, ``max_abs_e`` for ``e``, ``e_dot`` of shape (N, 2)."""
    e = np.asarray(e, dtype=float).reshape(-1, 2)
    ed = np.asarray(e_dot, dtype=float).reshape(-1, 2)
    return {
        'rms_e': [_rms(e[:, j]) for j in range(2)],
        'rms_e_dot': [_rms(ed[:, j]) for j in range(2)],
        'max_abs_e': [float(np.max(np.abs(e[:, j]))) if len(e) else float('nan')
                      for j in range(2)],
    }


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


def summarize(t, e, e_dot, u, gains, *, wall_time_s=None, extra=None):
    """The session summary (the JSON of ``ulel-batch``).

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
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float).reshape(-1, 2)
    out = {'steps': int(len(t)), 'wall_time_s': wall_time_s, 'joints': list(JOINTS)}
    out.update(error_figures(e, e_dot))
    out['rms_u'] = [_rms(u[:, j]) for j in range(2)]
    out['tv_u'] = [float(np.sum(np.abs(np.diff(u[:, j])))) for j in range(2)]
    g = np.asarray(gains, dtype=float).reshape(-1, 4)
    out['gains_final'] = dict(zip(('K1_1', 'K1_2', 'K2_1', 'K2_2'),
                                  (g[-1].tolist() if len(g) else [math.nan] * 4)))
    out['gain_convergence_time_s'] = gain_convergence_time(t, g)
    masks = phase_masks(t)
    e = np.asarray(e, dtype=float).reshape(-1, 2)
    ed = np.asarray(e_dot, dtype=float).reshape(-1, 2)
    out['phases'] = {name: (error_figures(e[m], ed[m]) | {'steps': int(m.sum())})
                     for name, m in masks.items()}
    if extra:
        out.update(extra)
    return out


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
