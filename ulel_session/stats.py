"""Run-time figures kept in numpy rings: :class:`RingStats` (one figure: period jitter,
latency, compute time of a node) and :class:`CycleStats` (the hardware bridge's cycle period,
jitter, SYNC->TPDO latency and tick time, three RingStats). Pure numpy, layer 0 (README,
Design); :mod:`ulel_session.wire` re-exports :class:`RingStats` for the nodes.
"""
from __future__ import annotations

import math

import numpy as np


def quantiles(v: np.ndarray, qs) -> list[float]:
    """``np.percentile(v, 100 * qs)`` (linear interpolation) of a 1-D array, by one
    ``partition`` on the indices it needs: a fraction of ``np.percentile``'s fixed cost,
    which was most of a periodic report's time beside the loop."""
    n = v.size
    pos = [q * (n - 1) for q in qs]
    lo = [int(math.floor(p)) for p in pos]
    need = sorted({i for j in lo for i in (j, min(j + 1, n - 1))})
    part = np.partition(v, need)
    return [float(part[j] + (p - j) * (part[min(j + 1, n - 1)] - part[j]))
            for p, j in zip(pos, lo)]


class RingStats:
    """The last ``size`` samples of one figure (period jitter, latency, compute time)."""

    def __init__(self, size: int = 1 << 16):
        self.buf = np.zeros(size)
        self.n = 0
        self.total = 0.0
        self.max = 0.0
        self.max_tag = None              # what the caller tagged the largest sample with

    def add(self, x: float, tag=None):
        self.buf[self.n % self.buf.size] = x
        self.n += 1
        self.total += x
        if x > self.max:
            self.max = x
            self.max_tag = tag

    def values(self) -> np.ndarray:
        return self.buf[:min(self.n, self.buf.size)]

    def summary(self, recent: int | None = None) -> dict:
        """count, mean, max over everything; p50/p99 over the ring (or its ``recent``
        newest samples: cheap enough for a periodic report in a 250 Hz loop)."""
        if not self.n:
            return {'count': 0}
        v = self.values()
        if recent is not None and v.size > recent:
            # the newest ``recent`` by index: copying the whole ring into time order first
            # cost more than the percentiles, in a report that runs beside a 250 Hz loop
            end = self.n % self.buf.size if self.n > self.buf.size else v.size
            v = v[end - recent:end] if end >= recent else \
                np.concatenate([v[end - recent:], v[:end]])
        p50, p99 = quantiles(v, (0.5, 0.99))
        return {'count': self.n, 'mean': self.total / self.n, 'p50': float(p50),
                'p99': float(p99), 'max': float(self.max)}


class CycleStats:
    """Cycle period, jitter and SYNC->TPDO latency of the bridge's ticks.

    Periods are differences of tick start times (``clock``); latency is wall time from
    SYNC sent to the last TPDO in; ``tick`` is the time spent inside ``Bridge.tick``.
    The last ``keep`` samples of each are kept in :class:`RingStats` rings (no per-sample
    objects for the garbage collector to walk), plus the count and maximum over the run.
    """

    def __init__(self, period: float, keep: int = 1 << 16):
        self.nominal = period
        self.rings = {k: RingStats(keep) for k in ('period', 'latency', 'tick')}
        self._min_period = math.inf
        self._jitter_total = 0.0

    def add(self, period: float | None, latency: float | None, compute: float) -> None:
        if period is not None:
            self.rings['period'].add(period)
            self._min_period = min(self._min_period, period)
            self._jitter_total += abs(period - self.nominal)
        if latency is not None:
            self.rings['latency'].add(latency)
        self.rings['tick'].add(compute)

    def values(self, key: str) -> np.ndarray:
        """The kept samples of ``'period'``, ``'latency'`` or ``'tick'`` (s)."""
        return self.rings[key].values()

    @staticmethod
    def _fig(a, n, mx) -> dict:
        if not n:
            return {'n': 0}
        a = np.asarray(a) * 1e3
        return {'n': n, 'mean': float(a.mean()), 'std': float(a.std()),
                'min': float(a.min()), 'p50': float(np.percentile(a, 50)),
                'p99': float(np.percentile(a, 99)), 'max': mx * 1e3}

    def jitter_max(self) -> float:
        """Largest |period - nominal| of the run (s)."""
        per = self.rings['period']
        return max(per.max - self.nominal, self.nominal - self._min_period) if per.n else 0.0

    def brief(self) -> dict:
        """``{figure: (mean, max)}`` in milliseconds over the whole run, for ``period``,
        ``jitter``, ``latency`` and ``tick`` (figures without a sample left out): running
        totals only, no pass over the rings. The periodic /diagnostics uses it: the full
        :meth:`summary` of four 65536-sample rings took about 1 ms of the plant side's
        executor, where it pushed the next SYNC late."""
        out = {}
        for k in ('period', 'latency', 'tick'):
            r = self.rings[k]
            if r.n:
                out[k] = (r.total / r.n * 1e3, r.max * 1e3)
        per = self.rings['period']
        if per.n:
            out['jitter'] = (self._jitter_total / per.n * 1e3, self.jitter_max() * 1e3)
        return out

    def summary(self) -> dict:
        """Figures in milliseconds: ``period``, ``jitter`` (|period - nominal|),
        ``latency`` (SYNC -> all TPDOs), ``tick``; max over the whole run, the others
        over the kept samples."""
        per, lat, tick = (self.rings[k] for k in ('period', 'latency', 'tick'))
        jit = np.abs(per.values() - self.nominal)
        return {'nominal_ms': self.nominal * 1e3,
                'period': self._fig(per.values(), per.n, per.max),
                'jitter': self._fig(jit, per.n, self.jitter_max()),
                'latency': self._fig(lat.values(), lat.n, lat.max),
                'tick': self._fig(tick.values(), tick.n, tick.max)}
