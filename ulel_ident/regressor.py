"""Base-parameter regressor of the two-link vertical-plane arm: ``Y(q, q', q'') theta = tau``.

Derived by hand from the model of :mod:`ulel_sim.model` (Appendix A.2 with its typos
corrected). The link length ``l1``, gravity ``g`` and the dry-friction band ``v_eps`` are
known geometry/constants; the inertial parameters enter the dynamics only through six
combinations (the base parameters of Gautier and Khalil for a planar 2R arm), and friction
adds four:

==========  ===========================================  ===========
name        definition                                   unit
==========  ===========================================  ===========
``ZZ1R``    ``I1 + m1 (x_m1^2 + y_m1^2) + m2 l1^2``      kg m^2
``ZZ2R``    ``I2 + m2 (x_m2^2 + y_m2^2)``                kg m^2
``MX1R``    ``m1 x_m1 + m2 l1``                          kg m
``MY1``     ``m1 y_m1``                                  kg m
``MX2``     ``m2 x_m2``                                  kg m
``MY2``     ``m2 y_m2``                                  kg m
``fv1``     viscous friction, shoulder                   N m s/rad
``fv2``     viscous friction, elbow                      N m s/rad
``fd1``     dry friction, shoulder (``tanh(q'/v_eps)``)  N m
``fd2``     dry friction, elbow                          N m
==========  ===========================================  ===========

With ``b = l1 (MX2 c2 - MY2 s2)`` and ``h = l1 (MX2 s2 + MY2 c2)`` the model reads
``M11 = ZZ1R + ZZ2R + 2 b``, ``M12 = ZZ2R + b``, ``M22 = ZZ2R``,
``C q' = (-h (2 q1' q2' + q2'^2), h q1'^2)``,
``G1 = g (MX1R S1 + MY1 C1) + G2``, ``G2 = g (MX2 S12 + MY2 C12)``, so each torque is linear
in the ten parameters; :func:`regressor` gives the coefficients.

Physical consistency: a parameter vector comes from real links (masses > 0, inertias about
the centres of mass > 0) exactly when ``ZZ2R > 0`` and ``ZZ1R ZZ2R > l1^2 (MX2^2 + MY2^2)``,
i.e. when ``M(q)`` is positive definite for every elbow angle (``det M = ZZ1R ZZ2R - b^2``
and ``max b^2 = l1^2 (MX2^2 + MY2^2)``); :func:`realise` then builds such links.
Pure numpy, no ROS.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ulel_sim.model import ModelParams

#: order of the base parameters (columns of the regressor)
BASE_NAMES = ('ZZ1R', 'ZZ2R', 'MX1R', 'MY1', 'MX2', 'MY2', 'fv1', 'fv2', 'fd1', 'fd2')
BASE_UNITS = ('kg m^2', 'kg m^2', 'kg m', 'kg m', 'kg m', 'kg m', 'N m s/rad', 'N m s/rad',
              'N m', 'N m')
N_BASE = len(BASE_NAMES)
#: the inertial and gravity parameters (the rest is friction)
INERTIAL = (0, 1, 2, 3, 4, 5)
FRICTION = (6, 7, 8, 9)


def base_parameters(p: ModelParams) -> np.ndarray:
    """The base parameters of a set of links, shape (10,), in :data:`BASE_NAMES` order."""
    return np.array([
        p.I1 + p.m1 * (p.x_m1 ** 2 + p.y_m1 ** 2) + p.m2 * p.l1 ** 2,
        p.I2 + p.m2 * (p.x_m2 ** 2 + p.y_m2 ** 2),
        p.m1 * p.x_m1 + p.m2 * p.l1,
        p.m1 * p.y_m1,
        p.m2 * p.x_m2,
        p.m2 * p.y_m2,
        p.fv1, p.fv2, p.fd1, p.fd2])


def regressor(q, qd, qdd, l1: float, g: float, v_eps: float) -> np.ndarray:
    """``Y(q, q', q'')`` with ``Y @ theta = tau``.

    Parameters
    ----------
    q, qd, qdd : array_like, shape (N, 2) or (2,)
        Joint positions (rad), velocities (rad/s), accelerations (rad/s^2).
    l1 : float
        Link 1 length (m).
    g : float
        Gravity (m/s^2).
    v_eps : float
        Dry-friction band (rad/s): ``tanh(q' / v_eps)``, as the plant.

    Returns
    -------
    ndarray, shape (N, 2, 10) (or (2, 10) for one sample)
        Row ``j`` of sample ``n`` multiplies the base parameters into joint ``j``'s torque
        (N m).
    """
    q = np.asarray(q, dtype=float)
    one = q.ndim == 1
    q = np.atleast_2d(q)
    qd = np.atleast_2d(np.asarray(qd, dtype=float))
    qdd = np.atleast_2d(np.asarray(qdd, dtype=float))
    n = q.shape[0]
    q1, q2 = q[:, 0], q[:, 1]
    v1, v2 = qd[:, 0], qd[:, 1]
    a1, a2 = qdd[:, 0], qdd[:, 1]
    c2, s2 = np.cos(q2), np.sin(q2)
    s1, c1 = np.sin(q1), np.cos(q1)
    s12, c12 = np.sin(q1 + q2), np.cos(q1 + q2)
    cor1 = 2.0 * v1 * v2 + v2 * v2           # -C q' row 1 is h times this (with a minus)
    y = np.zeros((n, 2, N_BASE))
    y[:, 0, 0] = a1
    y[:, 0, 1] = a1 + a2
    y[:, 0, 2] = g * s1
    y[:, 0, 3] = g * c1
    y[:, 0, 4] = l1 * c2 * (2.0 * a1 + a2) - l1 * s2 * cor1 + g * s12
    y[:, 0, 5] = -l1 * s2 * (2.0 * a1 + a2) - l1 * c2 * cor1 + g * c12
    y[:, 0, 6] = v1
    y[:, 0, 8] = np.tanh(v1 / v_eps)
    y[:, 1, 1] = a1 + a2
    y[:, 1, 4] = l1 * c2 * a1 + l1 * s2 * v1 * v1 + g * s12
    y[:, 1, 5] = -l1 * s2 * a1 + l1 * c2 * v1 * v1 + g * c12
    y[:, 1, 7] = v2
    y[:, 1, 9] = np.tanh(v2 / v_eps)
    return y[0] if one else y


def momentum_regressor(q, qd, l1: float) -> np.ndarray:
    """``Y_M(q, q')`` with ``Y_M @ theta = M(q) q'`` (generalised momentum, N m s).

    Shapes as :func:`regressor` (``(N, 2, 10)``); friction and gravity columns are zero.
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    qd = np.atleast_2d(np.asarray(qd, dtype=float))
    c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    v1, v2 = qd[:, 0], qd[:, 1]
    y = np.zeros((len(q), 2, N_BASE))
    y[:, 0, 0] = v1
    y[:, 0, 1] = v1 + v2
    y[:, 0, 4] = l1 * c2 * (2.0 * v1 + v2)
    y[:, 0, 5] = -l1 * s2 * (2.0 * v1 + v2)
    y[:, 1, 1] = v1 + v2
    y[:, 1, 4] = l1 * c2 * v1
    y[:, 1, 5] = -l1 * s2 * v1
    return y


def momentum_rate_regressor(q, qd, l1: float, g: float, v_eps: float) -> np.ndarray:
    """``Y_g(q, q')`` with ``d/dt (M q') = tau - Y_g theta``: ``Y_g theta = G + F - C^T q'``
    (``dM/dt = C + C^T``), so ``-C^T q' = (0, h q1' (q1' + q2'))``. Shapes as
    :func:`regressor`; needs no acceleration."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    qd = np.atleast_2d(np.asarray(qd, dtype=float))
    q1, q2 = q[:, 0], q[:, 1]
    v1, v2 = qd[:, 0], qd[:, 1]
    s12, c12 = np.sin(q1 + q2), np.cos(q1 + q2)
    w = v1 * (v1 + v2)
    y = np.zeros((len(q), 2, N_BASE))
    y[:, 0, 2] = g * np.sin(q1)
    y[:, 0, 3] = g * np.cos(q1)
    y[:, 0, 4] = g * s12
    y[:, 0, 5] = g * c12
    y[:, 0, 6] = v1
    y[:, 0, 8] = np.tanh(v1 / v_eps)
    y[:, 1, 4] = g * s12 + l1 * np.sin(q2) * w
    y[:, 1, 5] = g * c12 + l1 * np.cos(q2) * w
    y[:, 1, 7] = v2
    y[:, 1, 9] = np.tanh(v2 / v_eps)
    return y


def min_det_mass(theta, l1: float) -> float:
    """Smallest ``det M(q)`` over every elbow angle (kg^2 m^4): ``ZZ1R ZZ2R - l1^2 |MX2, MY2|^2``."""
    t = np.asarray(theta, dtype=float)
    return float(t[0] * t[1] - l1 * l1 * (t[4] ** 2 + t[5] ** 2))


def consistency_violations(theta, l1: float) -> list[str]:
    """What makes ``theta`` physically impossible (empty: consistent).

    Consistent means ``M(q)`` positive definite for every ``q`` (``ZZ2R > 0`` and
    :func:`min_det_mass` > 0, equivalent to links of positive mass and inertia) and every
    friction coefficient >= 0.
    """
    t = np.asarray(theta, dtype=float)
    out = []
    if not t[1] > 0.0:
        out.append(f'ZZ2R = {t[1]:.6g} <= 0 (M22 not positive)')
    if not min_det_mass(t, l1) > 0.0:
        out.append(f'min det M = {min_det_mass(t, l1):.6g} <= 0 (M(q) not positive definite '
                   f'at every elbow angle)')
    for i in FRICTION:
        if t[i] < 0.0:
            out.append(f'{BASE_NAMES[i]} = {t[i]:.6g} < 0 (friction must not push)')
    return out


def realise(theta, like: ModelParams) -> ModelParams:
    """Links with the base parameters ``theta`` and ``like``'s ``l1``, ``g``, ``v_eps``.

    The dynamics (``M``, ``H``) depend on ``theta`` only, so any links with these base
    parameters give the same nominal model; we keep ``like``'s masses where that is
    possible (so the CoMs and inertias stay near the physical ones) and otherwise move each
    mass just inside its feasible interval.

    Parameters
    ----------
    theta : array_like, shape (10,)
        Base parameters (:data:`BASE_NAMES`), physically consistent.
    like : ModelParams
        Source of ``l1``, ``g``, ``v_eps`` and of the preferred masses.

    Raises
    ------
    ValueError
        ``theta`` is not physically consistent (no links have it).
    """
    t = np.asarray(theta, dtype=float).reshape(N_BASE)
    bad = consistency_violations(t, like.l1)
    if bad or not np.all(np.isfinite(t)):
        raise ValueError('identified model: not physically consistent: '
                         + ('; '.join(bad) or 'non-finite values'))
    zz1, zz2, mx1, my1, mx2, my2 = (float(x) for x in t[:6])
    l1 = like.l1
    # link 2: I2 = ZZ2R - |MX2, MY2|^2 / m2 > 0 and link 1 needs ZZ1R - m2 l1^2 > 0
    lo = (mx2 * mx2 + my2 * my2) / zz2
    hi = zz1 / (l1 * l1)
    m2 = like.m2
    if not lo * 1.01 < m2 < hi * 0.99:
        m2 = math.sqrt(max(lo, 1e-9 * hi) * hi) if lo > 0.0 else 0.5 * hi
    rest = zz1 - m2 * l1 * l1
    need = ((mx1 - m2 * l1) ** 2 + my1 * my1) / rest
    m1 = like.m1 if like.m1 > 1.01 * need else max(2.0 * need, 1e-6)
    x1, y1 = (mx1 - m2 * l1) / m1, my1 / m1
    x2, y2 = mx2 / m2, my2 / m2
    i1 = rest - m1 * (x1 * x1 + y1 * y1)
    i2 = zz2 - m2 * (x2 * x2 + y2 * y2)
    return replace(like, m1=m1, m2=m2, x_m1=x1, y_m1=y1, x_m2=x2, y_m2=y2, I1=i1, I2=i2,
                   fv1=float(t[6]), fv2=float(t[7]), fd1=float(t[8]), fd2=float(t[9]))


def stacked(y: np.ndarray) -> np.ndarray:
    """``(N, 2, 10)`` -> ``(2N, 10)`` with joint-major blocks: rows ``0..N-1`` the shoulder,
    ``N..2N-1`` the elbow (so a per-joint weight is one block)."""
    return np.concatenate([y[:, 0, :], y[:, 1, :]], axis=0)


def condition_number(y_stacked: np.ndarray) -> float:
    """Condition number of the column-scaled regressor (each column to unit 2-norm): the
    measure of excitation that does not depend on the parameters' units."""
    norms = np.linalg.norm(y_stacked, axis=0)
    if np.any(norms == 0.0):
        return math.inf
    s = np.linalg.svd(y_stacked / norms, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else math.inf
