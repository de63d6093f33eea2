"""Super-twisting gain vectors, their feasible set and the per-step rate limit.

A gain vector is ``theta = [K1_1, K1_2, K2_1, K2_2]`` (joint 1 = shoulder, 2 = elbow), the
diagonals of ``K1`` and ``K2`` in Eq. 4. The set in which the closed loop of Eq. 7 is proven
stable (Appendix A.1) is, per joint ``i``::

    K2_i > delta_i                    (delta_i bounds |d_i'|)
    K1_i^2 > 4 K2_i

We keep a margin inside it and upper bounds (actuator and chattering limits)::

    K2_i in [k2_min_i, k2_max_i]      with k2_min_i = delta_i * (1 + margin)
    K1_i in [max(k1_min_i, sqrt(4 K2_i (1 + margin))), k1_max_i]

:meth:`GainBounds.project` moves a candidate into the feasible set *and* within
``rate_limit`` of the previous (feasible) gains, in one step that always has a solution.

With a command delay of ``d`` samples the limit is ``rate_limit (1 + delay_rate_scale d)``
(:meth:`GainBounds.rate`). A disturbance then acts for ``1 + d`` samples before the first
command computed after it lands, and the sliding variable grows that much longer; a gain
limited to the undelayed rate reaches the level the reaction needs ``1 + d`` times too late
(the swarm's K1 and K2 rose at the limit for 20 samples after the paper's 60 s edge at
``d = 2``). ``d = 0`` multiplies by exactly 1.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

GAIN_LABELS = ('K1_1', 'K1_2', 'K2_1', 'K2_2')


def _vec(v, n, name):
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, n)
    if a.size != n or not np.all(np.isfinite(a)):
        raise ValueError(f'{name}: expected {n} finite numbers, got {v!r}')
    return a


@dataclass(frozen=True)
class GainBounds:
    """Feasible set and rate limit of the gains.

    Parameters
    ----------
    delta : array_like, shape (2,)
        Bound on |d'| per joint (rad/s^3 for the acceleration disturbance).
    margin : float
        Relative margin inside both inequalities (0.05 = 5 %).
    k1_min, k1_max, k2_max : array_like, shape (2,)
        Absolute bounds.
    rate_limit : array_like, shape (4,)
        Largest change of each gain in one sample without command delay.
    delay_rate_scale : float
        ``rate_limit`` grows by this fraction of itself per sample of command delay
        (:meth:`rate`); 0 keeps it at every delay.
    """

    delta: tuple = (2.5, 1.4)
    margin: float = 0.05
    k1_min: tuple = (0.5, 0.5)
    k1_max: tuple = (40.0, 30.0)
    k2_max: tuple = (60.0, 40.0)
    rate_limit: tuple = (0.2, 0.2, 0.2, 0.2)
    delay_rate_scale: float = 1.0

    def __post_init__(self):
        delta = _vec(self.delta, 2, 'gains.delta')
        if np.any(delta < 0):
            raise ValueError(f'gains.delta: must be >= 0, got {self.delta!r}')
        if not (math.isfinite(self.margin) and 0.0 <= self.margin < 1.0):
            raise ValueError(f'gains.margin: must be in [0, 1), got {self.margin!r}')
        k1_min = _vec(self.k1_min, 2, 'gains.k1_min')
        k1_max = _vec(self.k1_max, 2, 'gains.k1_max')
        k2_max = _vec(self.k2_max, 2, 'gains.k2_max')
        rate = _vec(self.rate_limit, 4, 'gains.rate_limit')
        if np.any(rate <= 0):
            raise ValueError(f'gains.rate_limit: must be > 0, got {self.rate_limit!r}')
        sc = self.delay_rate_scale
        if isinstance(sc, bool) or not isinstance(sc, (int, float)) or not math.isfinite(sc) \
                or sc < 0:
            raise ValueError(f'gains.delay_rate_scale: must be a finite number >= 0, got {sc!r}')
        if np.any(k1_min <= 0) or np.any(k1_max <= k1_min):
            raise ValueError('gains.k1_min/k1_max: need 0 < k1_min < k1_max per joint')
        k2_lo = np.maximum(delta * (1.0 + self.margin), 1e-9)
        if np.any(k2_max <= k2_lo):
            raise ValueError(f'gains.k2_max: must exceed delta * (1 + margin) = {k2_lo.tolist()}')
        # the smallest K2 must leave room for a K1 below k1_max
        if np.any(np.sqrt(4.0 * k2_lo * (1.0 + self.margin)) >= k1_max):
            raise ValueError('gains.k1_max: too small for K1^2 > 4 K2 at the smallest K2')
        object.__setattr__(self, '_k2_lo', k2_lo)
        object.__setattr__(self, '_arr', (k1_min, k1_max, k2_max, rate))

    @property
    def k2_lo(self) -> np.ndarray:
        """Smallest admissible K2 per joint, ``delta (1 + margin)``."""
        return self._k2_lo

    def k1_lo(self, k2) -> np.ndarray:
        """Smallest admissible K1 per joint for the given K2."""
        k1_min = self._arr[0]
        return np.maximum(k1_min, np.sqrt(4.0 * np.asarray(k2) * (1.0 + self.margin)))

    def violation(self, theta) -> str | None:
        """``None`` if ``theta`` is feasible, else the reason (for diagnostics)."""
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.size != 4:
            return f'expected 4 gains, got {theta.size}'
        if not np.all(np.isfinite(theta)):
            return 'non-finite gain'
        k1_min, k1_max, k2_max, _ = self._arr
        k1, k2 = theta[:2], theta[2:]
        tol = 1e-12
        lo_all = self.k1_lo(k2)
        for i in range(2):
            if k2[i] < self._k2_lo[i] - tol:
                return f'K2_{i + 1}={k2[i]:.6g} below delta*(1+margin)={self._k2_lo[i]:.6g}'
            if k2[i] > k2_max[i] + tol:
                return f'K2_{i + 1}={k2[i]:.6g} above k2_max={k2_max[i]:.6g}'
            lo = float(lo_all[i])
            if k1[i] < lo * (1 - 1e-12) - tol:
                return f'K1_{i + 1}={k1[i]:.6g} below max(k1_min, sqrt(4 K2 (1+margin)))={lo:.6g}'
            if k1[i] > k1_max[i] + tol:
                return f'K1_{i + 1}={k1[i]:.6g} above k1_max={k1_max[i]:.6g}'
        return None

    def delay_factor(self, delay: int = 0) -> float:
        """``1 + delay_rate_scale * delay`` (exactly 1 for ``delay`` <= 0)."""
        d = int(delay)
        return 1.0 + float(self.delay_rate_scale) * d if d > 0 else 1.0

    def rate(self, delay: int = 0) -> np.ndarray:
        """Largest change of each gain in one sample at a command delay of ``delay``
        samples, shape (4,): ``rate_limit * delay_factor(delay)``."""
        return self._arr[3] * self.delay_factor(delay)

    def rate_violation(self, old, new, delay: int = 0) -> str | None:
        """``None`` if ``new`` is within the rate limit (at ``delay``, :meth:`rate`) of
        ``old``, else the reason."""
        step = np.abs(np.asarray(new, dtype=float) - np.asarray(old, dtype=float))
        rate = self.rate(delay)
        bad = np.nonzero(step > rate * (1 + 1e-9))[0]
        if bad.size:
            i = int(bad[0])
            return f'{GAIN_LABELS[i]} changed by {step[i]:.6g} > rate limit {rate[i]:.6g}'
        return None

    def project(self, theta, previous=None, delay: int = 0) -> np.ndarray:
        """Nearest feasible gains, within the rate limit (at ``delay``, :meth:`rate`) of
        ``previous`` when given.

        Parameters
        ----------
        theta : array_like, shape (4,)
            Candidate gains (non-finite entries are replaced by ``previous`` or the bound).
        previous : array_like, shape (4,), optional
            Gains of the last step, assumed feasible. Without it (first step) only the set
            constraint is applied.
        delay : int
            Command delay (samples) the rate limit is taken at.

        Returns
        -------
        ndarray, shape (4,)
        """
        k1_min, k1_max, k2_max, _ = self._arr
        rate = self.rate(delay)
        theta = np.asarray(theta, dtype=float).reshape(4)
        if previous is None:
            return _project(theta, theta, False, self._k2_lo, k1_min, k1_max, k2_max, rate,
                            self.margin)
        prev = np.asarray(previous, dtype=float).reshape(4)
        return _project(theta, prev, True, self._k2_lo, k1_min, k1_max, k2_max, rate,
                        self.margin)

    @classmethod
    def from_mapping(cls, values: dict, where: str = 'gains') -> 'GainBounds':
        known = {'delta', 'margin', 'k1_min', 'k1_max', 'k2_max', 'rate_limit',
                 'delay_rate_scale'}
        for k in values:
            if k not in known:
                raise ValueError(f'{where}.{k}: unknown gain setting (known: '
                                 f'{", ".join(sorted(known))})')
        kw = {k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in values.items()}
        if 'margin' in kw:
            kw['margin'] = float(kw['margin'])
        return cls(**kw)


@njit(cache=True)
def _project(theta, prev, has_prev, k2_min, k1_min, k1_max, k2_max, rate, margin):
    """Kernel of :meth:`GainBounds.project` (see there); returns a new (4,) array."""
    out = np.empty(4)
    for i in range(2):
        t1 = theta[i]
        t2 = theta[2 + i]
        if not has_prev:
            if not np.isfinite(t1):
                t1 = 0.0      # -> the lower bound
            if not np.isfinite(t2):
                t2 = 0.0
            k2_cap = k1_max[i] * k1_max[i] / (4.0 * (1.0 + margin))
            k2 = min(max(t2, k2_min[i]), min(k2_max[i], k2_cap))
            lo1 = max(k1_min[i], np.sqrt(4.0 * k2 * (1.0 + margin)))
            out[i] = min(max(t1, lo1), k1_max[i])
            out[2 + i] = k2
            continue
        p1 = prev[i]
        p2 = prev[2 + i]
        if not np.isfinite(t1):
            t1 = p1
        if not np.isfinite(t2):
            t2 = p2
        # K2 within its box and the rate box, and low enough that K1 can still follow
        k1_reach = min(p1 + rate[i], k1_max[i])
        k2_cap = k1_reach * k1_reach / (4.0 * (1.0 + margin))
        k2_hi = min(min(k2_max[i], p2 + rate[2 + i]), k2_cap)
        k2_lo = max(k2_min[i], p2 - rate[2 + i])
        k2_hi = max(k2_hi, k2_lo)
        k2 = min(max(t2, k2_lo), k2_hi)
        k1_lo = max(max(k1_min[i], np.sqrt(4.0 * k2 * (1.0 + margin))), p1 - rate[i])
        k1_hi = max(k1_reach, k1_lo)
        out[i] = min(max(t1, k1_lo), k1_hi)
        out[2 + i] = k2
    return out
