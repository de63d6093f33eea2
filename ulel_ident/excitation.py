"""Optimised excitation for identification: a periodic Fourier-series reference per joint.

After Swevers, Ganseman, Tukel, De Schutter and Van Brussel (J. Manuf. Sci. Eng. 119, 1997):
each joint follows ``q_j(t) = offset_j + w(t) sum_l (s_jl sin(l w_f t) + c_jl cos(l w_f t))``
with ``w_f = 2 pi / period``; the coefficients minimise the condition number of the
column-scaled base regressor (:func:`ulel_ident.regressor.condition_number`) evaluated on
the reference over one period, subject to the range of motion with a margin, a velocity
limit and the torque limits (the torque the nominal model needs, with the heaviest wearer).
``w(t)`` is a minimum-jerk fade-in over ``ramp_time`` (the arm starts at rest on the
offset, then the series is exactly periodic). Pure numpy/scipy, no ROS.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ulel_sim.model import ModelParams
from ulel_sim.scenarios import fourier

from . import regressor as reg


@dataclass(frozen=True)
class FourierDesign:
    """Constraints of the design (rad, rad/s, N m); our choices where the paper gives none."""

    q_min: tuple = (-0.35, 0.0)        # limits.q_min of config/ulel.yaml
    q_max: tuple = (2.1, 2.1)
    margin: float = 0.15               # rad inside each hard limit (the soft zone is 0.1)
    qd_max: tuple = (1.5, 1.5)         # rad/s: OUR CHOICE, a pace a wearer tolerates
    torque_limit: tuple = (40.0, 20.0)  # plant.torque_limit
    torque_fraction: float = 0.7       # of the limit, left for the controller's corrections
    harmonics: int = 5
    period: float = 10.0               # s: base period (0.1 Hz .. 0.5 Hz with 5 harmonics)
    samples: int = 500                 # over one period, for the condition number


def _torques(m: ModelParams, q, qd, qdd) -> np.ndarray:
    """``M q'' + H`` along a trajectory (N m), shape (2, N) (as ``Y theta``, which
    test_regressor checks against the model core)."""
    y = reg.regressor(q.T, qd.T, qdd.T, m.l1, m.g, m.v_eps)
    return (y @ reg.base_parameters(m)).T


def condition_of(q, qd, qdd, model: ModelParams) -> float:
    """Condition number of the column-scaled base regressor along ``(q, q', q'')``
    (each shape (2, N))."""
    y = reg.regressor(q.T, qd.T, qdd.T, model.l1, model.g, model.v_eps)
    return reg.condition_number(reg.stacked(y))


def _unpack(x, L):
    x = np.asarray(x, dtype=float)
    return x[:2], x[2:2 + 2 * L].reshape(2, L), x[2 + 2 * L:].reshape(2, L)


def violations(x, design: FourierDesign, models) -> np.ndarray:
    """Constraint values ``>= 0`` when satisfied (range with margin, speed, torque)."""
    L = design.harmonics
    off, sc, cc = _unpack(x, L)
    t = np.linspace(0.0, design.period, design.samples, endpoint=False)
    q, qd, qdd = fourier(t, off, sc, cc, design.period)
    lo = np.asarray(design.q_min)[:, None] + design.margin
    hi = np.asarray(design.q_max)[:, None] - design.margin
    g = [(q - lo).min(axis=1), (hi - q).min(axis=1),
         np.asarray(design.qd_max) - np.abs(qd).max(axis=1)]
    lim = design.torque_fraction * np.asarray(design.torque_limit)
    for m in models:
        tau = _torques(m, q, qd, qdd)
        g.append(lim - np.abs(tau).max(axis=1))
    return np.concatenate(g)


def optimise(design: FourierDesign, models, seed: int = 0, starts: int = 6,
             maxiter: int = 200):
    """Fourier coefficients of least condition number within the constraints.

    Parameters
    ----------
    design : FourierDesign
    models : sequence of ModelParams
        The first is the nominal model the condition number is computed with; the torque
        constraint holds for each (e.g. the empty exoskeleton and the heaviest wearer).
    seed, starts, maxiter : int
        Random starts of SLSQP (seeded) and its iteration limit.

    Returns
    -------
    dict
        ``offset`` (2,), ``sin`` and ``cos`` (2, L) lists, ``period``, ``condition``.
    """
    from scipy.optimize import minimize
    L = design.harmonics
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, design.period, design.samples, endpoint=False)
    centre = 0.5 * (np.asarray(design.q_min) + np.asarray(design.q_max))

    def cost(x):
        off, sc, cc = _unpack(x, L)
        c = condition_of(*fourier(t, off, sc, cc, design.period), models[0])
        return math.log(c) if math.isfinite(c) else 50.0

    cons = {'type': 'ineq', 'fun': lambda x: violations(x, design, models)}
    best = None
    for _ in range(starts):
        # sin then cos coefficients of each joint, smaller for the higher harmonics
        amp = (rng.uniform(-0.12, 0.12, (2, 2, L)) / np.arange(1, L + 1)).reshape(-1)
        x0 = np.concatenate([centre + rng.uniform(-0.1, 0.1, 2), amp])
        res = minimize(cost, x0, method='SLSQP', constraints=[cons],
                       options={'maxiter': maxiter, 'ftol': 1e-6})
        if np.min(violations(res.x, design, models)) < -1e-6:
            continue
        if best is None or res.fun < best.fun:
            best = res
    if best is None:
        raise ValueError('excitation: no feasible Fourier series found (loosen the design)')
    off, sc, cc = _unpack(best.x, L)
    return {'offset': off.tolist(), 'sin': sc.tolist(), 'cos': cc.tolist(),
            'period': design.period, 'condition': float(math.exp(best.fun))}


def plain_sinusoid_condition(offset, amplitude, period: float, model: ModelParams,
                             samples: int = 500) -> float:
    """Condition number of the same measure for ``offset + amplitude sin(2 pi t / period)``
    on both joints (the plain sinusoid the optimised series is compared with)."""
    t = np.linspace(0.0, period, samples, endpoint=False)
    w = 2.0 * math.pi / period
    a = np.asarray(amplitude, dtype=float)[:, None]
    q = np.asarray(offset, dtype=float)[:, None] + a * np.sin(w * t)
    qd = a * w * np.cos(w * t)
    qdd = -a * w * w * np.sin(w * t)
    return condition_of(q, qd, qdd, model)
