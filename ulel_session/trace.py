"""The per-sample trace of a session and its summary (pure numpy, no rclpy).

A :class:`Trace` is what the batch loop records and what :mod:`ulel_session.bag_trace`
rebuilds from a recorded bag; :func:`summary_of` turns either into the same summary.
Layer 0 (see README, Design).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .analysis import summarize


@dataclass
class Trace:
    """Per-sample series of a session (row k = sample k)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    ref: np.ndarray          # (N, 3, 2)
    e: np.ndarray
    e_dot: np.ndarray
    s: np.ndarray
    z: np.ndarray
    u: np.ndarray            # commanded (controller output)
    u_applied: np.ndarray    # after the plant's last-line limit
    d: np.ndarray
    gains: np.ndarray        # (N, 4) applied at sample k
    cost: np.ndarray         # (N,) PSO cost J of the search done at sample k (nan if none)
    increment: np.ndarray    # (N, 4)
    extra: dict = field(default_factory=dict)


def empty_trace(n: int, dt: float, k0: int = 0) -> Trace:
    return Trace(t=np.arange(k0, k0 + n) * dt, q=np.empty((n, 2)), qd=np.empty((n, 2)),
                 ref=np.empty((n, 3, 2)), e=np.empty((n, 2)), e_dot=np.empty((n, 2)),
                 s=np.empty((n, 2)), z=np.empty((n, 2)), u=np.empty((n, 2)),
                 u_applied=np.empty((n, 2)), d=np.empty((n, 2)), gains=np.empty((n, 4)),
                 cost=np.full(n, np.nan), increment=np.zeros((n, 4)))


class CostStats:
    """Mean, median (of all samples) and final PSO cost; the median needs the values, which
    are kept as float32 (100 kB per simulated 100 s)."""

    def __init__(self):
        self.parts = []

    def add(self, c):
        c = np.asarray(c, dtype=float)
        c = c[np.isfinite(c)]
        if c.size:
            self.parts.append(c.astype(np.float32))

    def result(self):
        if not self.parts:
            return None
        c = np.concatenate(self.parts).astype(np.float64)
        return {'mean': float(np.mean(c)), 'median': float(np.median(c)),
                'final': float(c[-1])}


def summary_extra(cfg, initial_gains, costs: CostStats) -> dict:
    extra = {
        'controller': cfg['controller']['mode'],
        'controller_profile': (cfg['controller'].get('profile')
                               or cfg['controller']['mode']),
        'scenario': cfg['scenario']['name'],
        'subject': cfg['subject']['profile'],
        'seed': cfg['session']['seed'],
        'initial_gains': None if initial_gains is None else list(map(float, initial_gains)),
        # the law variant and plant realism (None where a bag's session info lacks them)
        'discretization': cfg['controller'].get('discretization'),
        'prediction': (cfg.get('pso', {}).get('prediction')
                       if cfg['controller']['mode'] == 'adaptive' else None),
        'command_delay_samples': cfg.get('plant', {}).get('command_delay_samples'),
        'delay_samples': cfg['controller'].get('delay_samples'),
        'model_error': {'mass': cfg.get('plant', {}).get('model_error.mass'),
                        'inertia': cfg.get('plant', {}).get('model_error.inertia')},
    }
    pc = costs.result()
    if pc is not None:
        extra['pso_cost'] = pc
    return extra


def summary_of(cfg, tr: Trace, wall: float | None) -> dict:
    """The summary of a finished session from its trace."""
    costs = CostStats()
    costs.add(tr.cost)
    from .law_figures import law_figures
    extra = (summary_extra(cfg, tr.gains[0] if len(tr.gains) else None, costs)
             | law_figures(cfg, tr.t, tr.e, tr.gains))
    return summarize(tr.t, tr.e, tr.e_dot, tr.u_applied, tr.gains, wall_time_s=wall,
                     extra=extra)




_empty_trace = empty_trace      # the name the batch loop used
