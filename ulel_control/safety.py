"""Range-of-motion safety shared by the controller and the plant/bridge side (no rclpy).

The paper's Table III (field of motion of ULEL) is an image; the defaults in
``config/ulel.yaml`` are conservative choices of ours, inside the human range of motion.

Controller side, :func:`soft_zone_torque`: within ``soft_zone`` rad of a hard limit, the
commanded torque may not push further outward than what holds the arm against gravity::

    near q_max:  u <- min(u, G(q))          near q_min:  u <- max(u, G(q))

so the arm can be held or moved back into the range, never driven out of it. Plant/bridge
side, :func:`outside_hard_limits`: beyond a hard limit the last line goes to its safe state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ulel_sim.model import bias_terms


@dataclass(frozen=True)
class JointLimits:
    """Hard joint limits (rad) per joint and the width of the soft zone inside them (rad)."""

    q_min: tuple = (-0.35, 0.0)
    q_max: tuple = (2.1, 2.1)
    soft_zone: float = 0.1

    def __post_init__(self):
        lo = np.asarray(self.q_min, dtype=float)
        hi = np.asarray(self.q_max, dtype=float)
        if lo.shape != (2,) or hi.shape != (2,) or not np.all(np.isfinite(lo)) \
                or not np.all(np.isfinite(hi)):
            raise ValueError('limits.q_min/q_max: two finite values each (shoulder, elbow)')
        if np.any(hi - lo <= 2 * self.soft_zone):
            raise ValueError('limits.q_max: must exceed q_min by more than twice soft_zone')
        if not (math.isfinite(self.soft_zone) and self.soft_zone >= 0):
            raise ValueError(f'limits.soft_zone: must be >= 0, got {self.soft_zone!r}')


def soft_zone_torque(p, q, u, limits: JointLimits):
    """Torque with its outward push removed near the limits.

    Parameters
    ----------
    p : ndarray
        Nominal model parameter vector (for the gravity torque).
    q : array_like, shape (2,)
        Measured position (rad).
    u : array_like, shape (2,)
        Commanded torque (N m).

    Returns
    -------
    u_safe : ndarray, shape (2,)
    limited : ndarray of bool, shape (2,)
        Where the torque was changed.
    """
    q = np.asarray(q, dtype=float)
    u = np.asarray(u, dtype=float).copy()
    g1, g2 = bias_terms(p, float(q[0]), float(q[1]), 0.0, 0.0)
    grav = (g1, g2)
    limited = np.zeros(2, dtype=bool)
    for j in range(2):
        if q[j] >= limits.q_max[j] - limits.soft_zone and u[j] > grav[j]:
            u[j] = grav[j]
            limited[j] = True
        elif q[j] <= limits.q_min[j] + limits.soft_zone and u[j] < grav[j]:
            u[j] = grav[j]
            limited[j] = True
    return u, limited


def outside_hard_limits(q, limits: JointLimits) -> np.ndarray:
    """Per joint, whether ``q`` (rad) is beyond a hard limit (or not finite)."""
    q = np.asarray(q, dtype=float)
    return ~np.isfinite(q) | (q < np.asarray(limits.q_min)) | (q > np.asarray(limits.q_max))


#: plausibility bounds of measured and reference signals (far outside anything physical for
#: this arm; a value beyond them is refused as ``out_of_range`` before it reaches the law)
Q_ABS_MAX = 2.0 * math.pi          # rad
QD_ABS_MAX = 100.0                 # rad/s
QDD_ABS_MAX = 1.0e4                # rad/s^2
DISTURBANCE_ABS_MAX = 1.0e4        # rad/s^2 or N m


def state_out_of_range(q, qd) -> str | None:
    """Why a (finite) measured state is implausible, or ``None``."""
    if abs(q[0]) > Q_ABS_MAX or abs(q[1]) > Q_ABS_MAX:
        return f'|q| > {Q_ABS_MAX:.3g} rad'
    if abs(qd[0]) > QD_ABS_MAX or abs(qd[1]) > QD_ABS_MAX:
        return f'|q_dot| > {QD_ABS_MAX:g} rad/s'
    return None


def reference_out_of_range(ref) -> str | None:
    """Why a (finite) reference ``(3, 2)`` is implausible, or ``None``."""
    for row, bound, what in ((0, Q_ABS_MAX, 'q_d'), (1, QD_ABS_MAX, 'q_d_dot'),
                             (2, QDD_ABS_MAX, 'q_d_ddot')):
        if abs(ref[row][0]) > bound or abs(ref[row][1]) > bound:
            return f'|{what}| > {bound:.3g}'
    return None


def safe_torque(qd, damping: float, torque_limit) -> np.ndarray:
    """The safe state's torque: zero, or ``-damping q_dot`` (clipped; non-finite -> 0)."""
    if damping <= 0.0:
        return np.zeros(2)
    u = -damping * np.asarray(qd, dtype=float)
    u = np.where(np.isfinite(u), u, 0.0)
    lim = np.asarray(torque_limit, dtype=float)
    return np.clip(u, -lim, lim)
