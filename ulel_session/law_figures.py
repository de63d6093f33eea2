"""Law figures the summary lacked (they tell the law variants apart): the peak error after
each disturbance edge and how often ``K1`` sits at its upper bound.

Both are accumulated chunk by chunk (the streamed ``ulel-batch`` and a whole trace give the
same numbers) and end up in the summary as ``edge_peak_abs_e`` and ``k1_at_bound_fraction``.
"""
from __future__ import annotations

import numpy as np

from ulel_sim.scenarios import PHASES

#: Disturbance edges (s): start and end of the resistive and assistive windows.
EDGES = tuple(sorted(x for w in PHASES.values() for x in w))
#: Length (s) of the window after each edge in which the peak |e| is taken.
EDGE_WINDOW = 2.0


class LawFigures:
    """Accumulator of the edge peaks and the K1-at-bound count.

    Parameters
    ----------
    k1_max : array_like, shape (2,), or None
        Upper bound of ``K1`` per joint (``gains.k1_max``); ``None`` (a bag without it):
        the fraction is ``None``.
    """

    def __init__(self, k1_max):
        self.k1_max = None if k1_max is None else np.asarray(k1_max, dtype=float).reshape(2)
        self.peak = np.full((len(EDGES), 2), np.nan)
        self.n = 0
        self.at_bound = np.zeros(2, dtype=np.int64)

    def add(self, t, e, gains):
        """Samples ``t`` (N,) s, ``e`` (N, 2) rad, ``gains`` (N, 4) applied at each sample."""
        t = np.asarray(t, dtype=float).reshape(-1)
        e = np.abs(np.asarray(e, dtype=float).reshape(-1, 2))
        g = np.asarray(gains, dtype=float).reshape(-1, 4)
        for i, edge in enumerate(EDGES):
            m = (t >= edge) & (t < edge + EDGE_WINDOW) & np.isfinite(e).all(axis=1)
            if m.any():
                self.peak[i] = np.fmax(self.peak[i], e[m].max(axis=0))
        self.n += len(t)
        if self.k1_max is not None:
            self.at_bound += np.sum(g[:, :2] >= self.k1_max * (1.0 - 1e-12), axis=0)

    def result(self) -> dict:
        """``edge_peak_abs_e``: ``{'<edge>': [shoulder, elbow]}`` rad (edges reached only);
        ``k1_at_bound_fraction``: per joint, fraction of samples with ``K1 >= k1_max``."""
        peaks = {f'{edge:g}': self.peak[i].tolist() for i, edge in enumerate(EDGES)
                 if np.isfinite(self.peak[i]).all()}
        if self.k1_max is None:
            frac = None
        else:
            frac = (self.at_bound / self.n).tolist() if self.n else [float('nan')] * 2
        return {'edge_peak_abs_e': peaks, 'k1_at_bound_fraction': frac,
                'edge_window_s': EDGE_WINDOW}


def law_figures(cfg, t, e, gains) -> dict:
    """:class:`LawFigures` of whole series (see there)."""
    acc = LawFigures(cfg.get('gains', {}).get('k1_max'))
    acc.add(t, e, gains)
    return acc.result()
