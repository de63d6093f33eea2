"""Predictive cost of the online PSO (Eq. 11-14), on the nominal model.

For a candidate gain increment ``X = [dK1_1, dK1_2, dK2_1, dK2_2]`` at sample ``t``:

1. the control ``u(t)`` that Eq. 4 would give with gains ``theta + X``: the law's own kernel
   :func:`ulel_control.st_smc.law_torque` (the same discretisation of the ``K1`` term as the
   controller, ``controller.discretization``; saturation included), so the cost sees the
   sample-to-sample behaviour a gain would cause and a changed law changes the cost;
2. ``q''(t) = M^-1 (u - H)`` on the nominal model (``pso.prediction: nominal``, Eq. 11-12 as
   printed: the disturbance is unknown), or ``q''(t) = M^-1 (u - H) - z_prev``
   (``disturbance_aware``): the integral state before this sample, ``z_prev``, is the law's
   own estimate of ``-d`` (in the closed loop of Eq. 7 ``z -> -d``), so the prediction no
   longer asks the ``K1`` term to cancel a drift the integral already cancels;
3. Eq. 11-12 with ``u`` and ``q''`` held over the horizon ``T``:
   ``q'(t+T) = q' + q'' T``, ``q(t+T) = q + q' T + q'' T^2 / 2``;
4. the reference at ``t + T`` by its second-order Taylor expansion from ``(q_d, q_d', q_d'')``
   (exact for the terms the controller is given, and it keeps the gain server independent of
   the scenario, as a real-time stream of references requires);
5. Eq. 14 ``S(t+T)`` and Eq. 13 ``J = alpha ||S(t+T)|| + beta ||u|| + gamma ||X||``
   (Euclidean norms), plus, only if ``kappa > 0`` (our extension, off by default),
   ``kappa ||u - u_k||`` with ``u_k`` the torque of this sample: a price on torque variation,
   which Eq. 13 does not have.

Everything that does not depend on ``X`` is computed once per sample by :func:`make_context`
into a flat vector, so one cost evaluation is a few dozen flops.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ulel_control.st_smc import law_torque, sliding_terms
from ulel_sim.model import bias_terms, mass_terms

#: ``pso.prediction`` names; the index is the code stored in the context.
PREDICTIONS = ('nominal', 'disturbance_aware')

# layout of the context vector
CTX_SIZE = 40


def prediction_code(name: str) -> int:
    """Context code of a ``pso.prediction`` name (``ValueError`` if unknown)."""
    if name not in PREDICTIONS:
        raise ValueError(f'pso.prediction: must be one of {PREDICTIONS}, got {name!r}')
    return PREDICTIONS.index(name)


@njit(cache=True)
def make_context(p, q1, q2, qd1, qd2, r1, r2, rd1, rd2, rdd1, rdd2, zp1, zp2,
                 k11, k12, k21, k22, lam, dt, horizon, umax1, umax2, zmax,
                 alpha, beta, gamma, up1, up2, kappa, disc=0, pred=0):
    """Per-sample constants of the cost; returns a float64 vector of length ``CTX_SIZE``.

    ``up`` is the torque commanded at this sample with the current gains and ``kappa`` the
    weight of the smoothness term ``kappa ||u - up||`` (our extension; 0 is Eq. 13);
    ``disc`` the law's discretisation code, ``pred`` the prediction code
    (:data:`PREDICTIONS`).
    """
    c = np.empty(CTX_SIZE)
    e1, e2, ed1, ed2, s1, s2, sg1, sg2 = sliding_terms(q1, q2, qd1, qd2, r1, r2, rd1, rd2, lam)
    m11, m12, m22 = mass_terms(p, q2)
    h1, h2 = bias_terms(p, q1, q2, qd1, qd2)
    T = horizon
    c[0], c[1], c[2], c[3] = q1, q2, qd1, qd2
    c[4] = r1 + rd1 * T + 0.5 * rdd1 * T * T          # q_d(t+T)
    c[5] = r2 + rd2 * T + 0.5 * rdd2 * T * T
    c[6] = rd1 + rdd1 * T                               # q_d'(t+T)
    c[7] = rd2 + rdd2 * T
    c[8] = rdd1 + lam * ed1                             # v without the gain terms and z
    c[9] = rdd2 + lam * ed2
    c[10], c[11] = s1, s2
    c[12], c[13] = sg1, sg2
    c[14], c[15], c[16], c[17] = k11, k12, k21, k22
    c[18], c[19], c[20] = m11, m12, m22
    c[21], c[22] = h1, h2
    c[23], c[24] = umax1, umax2
    c[25], c[26] = lam, T
    c[27], c[28], c[29] = alpha, beta, gamma
    c[30] = zmax
    c[31], c[32] = zp1, zp2
    c[33] = m11 * m22 - m12 * m12
    c[34], c[35], c[36] = up1, up2, kappa
    c[37] = dt
    c[38] = float(disc)
    c[39] = float(pred)
    return c


@njit(cache=True)
def predicted_command(c, x0, x1, x2, x3):
    """Torque ``u`` (N m) of the law with gains ``theta + X``: ``(u1, u2)``."""
    u1, u2, _, _, _, _ = law_torque(c[18], c[19], c[20], c[21], c[22], c[8], c[9],
                                    c[10], c[11], c[12], c[13], c[31], c[32],
                                    c[14] + x0, c[15] + x1, c[16] + x2, c[17] + x3,
                                    c[37], c[23], c[24], c[30], int(c[38]))
    return u1, u2


@njit(cache=True)
def cost(c, x0, x1, x2, x3):
    """Eq. 13 for one candidate increment ``X = (x0, x1, x2, x3)``."""
    u1, u2 = predicted_command(c, x0, x1, x2, x3)
    m11, m12, m22 = c[18], c[19], c[20]
    r1 = u1 - c[21]
    r2 = u2 - c[22]
    det = c[33]
    a1 = (m22 * r1 - m12 * r2) / det
    a2 = (m11 * r2 - m12 * r1) / det
    if c[39] == 1.0:                   # disturbance-aware: d ~ -z_prev
        a1 = a1 - c[31]
        a2 = a2 - c[32]
    T = c[26]
    qd1 = c[2] + a1 * T
    qd2 = c[3] + a2 * T
    q1 = c[0] + c[2] * T + 0.5 * a1 * T * T
    q2 = c[1] + c[3] * T + 0.5 * a2 * T * T
    lam = c[25]
    s1 = (c[6] - qd1) + lam * (c[4] - q1)
    s2 = (c[7] - qd2) + lam * (c[5] - q2)
    j = (c[27] * math.sqrt(s1 * s1 + s2 * s2)
         + c[28] * math.sqrt(u1 * u1 + u2 * u2)
         + c[29] * math.sqrt(x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3))
    if c[36] > 0.0:
        du1 = u1 - c[34]
        du2 = u2 - c[35]
        j += c[36] * math.sqrt(du1 * du1 + du2 * du2)
    return j


@njit(cache=True)
def cost_many(c, xs):
    """Eq. 13 for each row of ``xs`` (shape (n, 4)); returns shape (n,)."""
    n = xs.shape[0]
    out = np.empty(n)
    for i in range(n):
        out[i] = cost(c, xs[i, 0], xs[i, 1], xs[i, 2], xs[i, 3])
    return out


def context_from_state(p, q, qd, ref, z_prev, theta, *, lam, dt, horizon, torque_limit,
                       z_max, alpha, beta, gamma, u_now=None, kappa=0.0, disc=0,
                       pred=0) -> np.ndarray:
    """:func:`make_context` from arrays: ``q``, ``qd``, ``z_prev`` shape (2,), ``ref`` (3, 2);
    ``disc``/``pred`` the discretisation and prediction codes (0: explicit, nominal)."""
    return make_context(p, float(q[0]), float(q[1]), float(qd[0]), float(qd[1]),
                        float(ref[0][0]), float(ref[0][1]), float(ref[1][0]), float(ref[1][1]),
                        float(ref[2][0]), float(ref[2][1]), float(z_prev[0]), float(z_prev[1]),
                        float(theta[0]), float(theta[1]), float(theta[2]), float(theta[3]),
                        lam, dt, horizon, float(torque_limit[0]), float(torque_limit[1]),
                        z_max, alpha, beta, gamma,
                        0.0 if u_now is None else float(u_now[0]),
                        0.0 if u_now is None else float(u_now[1]), float(kappa),
                        int(disc), int(pred))
