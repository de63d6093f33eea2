"""Rigid-body dynamics of the 2-DOF ULEL exoskeleton, with an optional wearer.

The model is the one of Appendix A.2 of Tiaiba, Daachi and Madani (Robotica, 2024), with its
two typos corrected (the printed forms fail the skew-symmetry of dM/dt - 2C;
``test/test_model.py`` rebuilds them and shows it):

* in ``C12`` the first bracket's second term is ``(y_m2 C1 - x_m2 S1) C12``;
* the elbow friction is ``F2 = v_f2 q2' + d_f2 sign(q2')`` (the paper prints ``q1'``).

In simplified form, with ``c2 = cos q2``, ``s2 = sin q2``::

    a = m2 (x_m2^2 + y_m2^2) + I2
    b = l1 m2 (x_m2 c2 - y_m2 s2)
    h = l1 m2 (x_m2 s2 + y_m2 c2)
    M = [[2b + l1^2 m2 + a + m1 (x_m1^2 + y_m1^2) + I1, b + a], [b + a, a]]
    C = [[-h q2', -h (q1' + q2')], [h q1', 0]]
    G1 = m1 g (x_m1 S1 + y_m1 C1) + m2 g (x_m2 S12 + y_m2 C12 + l1 S1)
    G2 = m2 g (x_m2 S12 + y_m2 C12)
    F_i = v_fi q_i' + d_fi sgn_eps(q_i')

``q = 0`` is the arm hanging down; ``I1``, ``I2`` are about each link's centre of mass.

Dry friction
------------
A true ``sign`` makes the ODE discontinuous: a fixed-step integrator then chatters around
zero velocity (the velocity flips sign every substep while the arm should stick). We use the
regularised ``sgn_eps(v) = tanh(v / v_eps)`` with ``v_eps`` (rad/s) from config, default
0.01 rad/s: below that speed dry friction acts like a stiff viscous term, which is the
classic Karnopp-style "stiction band" expressed smoothly. The stiffness it adds,
``max eig(M^-1) d_f / v_eps`` (1/s), must stay inside the stability region of the
integrator; :func:`friction_stiffness` gives the figure and ``integrate.Plant`` refuses a
substep count that is too coarse for it.

All functions here are compiled with numba (``cache=True``) and work on a flat parameter
vector ``p`` (see :data:`PARAM_NAMES`) so that the batch loop, the nodes and the PSO cost
call exactly the same machine code: same inputs, same bits.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
from numba import njit

#: Order of the entries of the flat parameter vector used by the compiled functions.
PARAM_NAMES = ('m1', 'm2', 'l1', 'x_m1', 'y_m1', 'x_m2', 'y_m2', 'I1', 'I2',
               'fv1', 'fv2', 'fd1', 'fd2', 'g', 'v_eps')
N_PARAMS = len(PARAM_NAMES)


@dataclass(frozen=True)
class ModelParams:
    """Mechanical parameters of the two links (SI units).

    Defaults are the empty ULEL of Appendix A.2. ``v_eps`` is the regularisation speed of
    dry friction (rad/s), our choice (the paper's model uses a plain ``sign``).
    """

    m1: float = 5.5058      # kg, link 1 (shoulder to elbow)
    m2: float = 5.2909      # kg, link 2 (forearm)
    l1: float = 0.2999      # m, link 1 length
    x_m1: float = 0.1050    # m, CoM of link 1 along the link
    y_m1: float = 0.0       # m, CoM of link 1 across the link
    x_m2: float = 0.0945    # m
    y_m2: float = -0.0500   # m
    I1: float = 0.1142      # kg m^2, about the CoM of link 1
    I2: float = 0.1221      # kg m^2
    fv1: float = 10.4       # N m s/rad, viscous friction
    fv2: float = 5.2
    fd1: float = 3.9        # N m, dry friction
    fd2: float = 1.6193
    g: float = 9.81         # m/s^2
    v_eps: float = 0.01     # rad/s, dry-friction regularisation (our choice)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(float(v)):
                raise ValueError(f'model.{f.name}: must be a finite number, got {v!r}')
        for name in ('m1', 'm2', 'l1', 'I1', 'I2', 'g', 'v_eps'):
            if getattr(self, name) <= 0.0:
                raise ValueError(f'model.{name}: must be > 0, got {getattr(self, name)!r}')
        for name in ('fv1', 'fv2', 'fd1', 'fd2'):
            if getattr(self, name) < 0.0:
                raise ValueError(f'model.{name}: must be >= 0, got {getattr(self, name)!r}')

    def as_array(self) -> np.ndarray:
        """Flat float64 vector in :data:`PARAM_NAMES` order, shape (N_PARAMS,)."""
        return np.array([float(getattr(self, n)) for n in PARAM_NAMES], dtype=np.float64)

    def without_friction(self) -> 'ModelParams':
        """The same links with viscous and dry friction set to zero."""
        return replace(self, fv1=0.0, fv2=0.0, fd1=0.0, fd2=0.0)

    def with_error(self, mass: float = 0.0, inertia: float = 0.0) -> 'ModelParams':
        """The same links with masses ``m1, m2`` scaled by ``1 + mass`` and inertias
        ``I1, I2`` by ``1 + inertia`` (fractions, e.g. 0.2 = 20 % heavier): a plant off the
        controller's nominal model (``plant.model_error.*``)."""
        for name, f in (('mass', mass), ('inertia', inertia)):
            if not (math.isfinite(f) and f > -1.0):
                raise ValueError(f'plant.model_error.{name}: must be a finite fraction > -1, '
                                 f'got {f!r}')
        return replace(self, m1=self.m1 * (1.0 + mass), m2=self.m2 * (1.0 + mass),
                       I1=self.I1 * (1.0 + inertia), I2=self.I2 * (1.0 + inertia))

    @classmethod
    def from_mapping(cls, values: dict, where: str = 'model') -> 'ModelParams':
        """Build from a mapping, refusing unknown keys with a message naming them."""
        known = {f.name for f in fields(cls)}
        for k in values:
            if k not in known:
                raise ValueError(f'{where}.{k}: unknown model parameter '
                                 f'(known: {", ".join(sorted(known))})')
        return cls(**{k: float(v) if isinstance(v, (int, float)) and not isinstance(v, bool)
                      else v for k, v in values.items()})


# --------------------------------------------------------------------------------------
# compiled kernels (scalars in, tuples out: no allocation in the hot path)
# --------------------------------------------------------------------------------------

@njit(cache=True)
def mass_terms(p, q2):
    """Entries ``(M11, M12, M22)`` of the inertia matrix at elbow angle ``q2`` (rad)."""
    m1, m2, l1 = p[0], p[1], p[2]
    xm1, ym1, xm2, ym2 = p[3], p[4], p[5], p[6]
    I1, I2 = p[7], p[8]
    c2 = math.cos(q2)
    s2 = math.sin(q2)
    a = m2 * (xm2 * xm2 + ym2 * ym2) + I2
    b = l1 * m2 * (xm2 * c2 - ym2 * s2)
    m11 = 2.0 * b + l1 * l1 * m2 + a + m1 * (xm1 * xm1 + ym1 * ym1) + I1
    return m11, b + a, a


@njit(cache=True)
def bias_terms(p, q1, q2, qd1, qd2):
    """``H = C(q, q') q' + G(q) + F(q')`` (N m), returned as ``(H1, H2)``."""
    m1, m2, l1 = p[0], p[1], p[2]
    xm1, ym1, xm2, ym2 = p[3], p[4], p[5], p[6]
    fv1, fv2, fd1, fd2, g, veps = p[9], p[10], p[11], p[12], p[13], p[14]
    c2 = math.cos(q2)
    s2 = math.sin(q2)
    h = l1 * m2 * (xm2 * s2 + ym2 * c2)
    # C q'
    cq1 = -h * qd2 * qd1 - h * (qd1 + qd2) * qd2
    cq2 = h * qd1 * qd1
    s1 = math.sin(q1)
    c1 = math.cos(q1)
    s12 = math.sin(q1 + q2)
    c12 = math.cos(q1 + q2)
    g2 = m2 * g * (xm2 * s12 + ym2 * c12)
    g1 = m1 * g * (xm1 * s1 + ym1 * c1) + g2 + m2 * g * l1 * s1
    f1 = fv1 * qd1 + fd1 * math.tanh(qd1 / veps)
    f2 = fv2 * qd2 + fd2 * math.tanh(qd2 / veps)
    return cq1 + g1 + f1, cq2 + g2 + f2


@njit(cache=True)
def accel(p, q1, q2, qd1, qd2, tau1, tau2, dacc1, dacc2):
    """Joint accelerations ``q'' = M^-1 (tau - H) + d`` (rad/s^2).

    ``tau`` is the total joint torque (N m: motor plus any torque disturbance), ``d`` an
    acceleration disturbance as the ``d(t)`` of Eq. 2 (rad/s^2).
    """
    m11, m12, m22 = mass_terms(p, q2)
    h1, h2 = bias_terms(p, q1, q2, qd1, qd2)
    r1 = tau1 - h1
    r2 = tau2 - h2
    det = m11 * m22 - m12 * m12
    return (m22 * r1 - m12 * r2) / det + dacc1, (m11 * r2 - m12 * r1) / det + dacc2


# --------------------------------------------------------------------------------------
# numpy conveniences (tests, analysis; not the hot path)
# --------------------------------------------------------------------------------------

def mass_matrix(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Inertia matrix ``M(q)``, shape (2, 2), kg m^2."""
    m11, m12, m22 = mass_terms(p, float(q[1]))
    return np.array([[m11, m12], [m12, m22]])


def coriolis_matrix(p: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Coriolis/centrifugal matrix ``C(q, q')``, shape (2, 2), N m s/rad."""
    m2, l1, xm2, ym2 = p[1], p[2], p[5], p[6]
    h = l1 * m2 * (xm2 * math.sin(q[1]) + ym2 * math.cos(q[1]))
    return np.array([[-h * qd[1], -h * (qd[0] + qd[1])], [h * qd[0], 0.0]])


def gravity_vector(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Gravity torques ``G(q)``, shape (2,), N m."""
    # at zero velocity C q' and both friction terms vanish, leaving G
    h1, h2 = bias_terms(p, float(q[0]), float(q[1]), 0.0, 0.0)
    return np.array([h1, h2])


def potential_energy(p: np.ndarray, q: np.ndarray) -> float:
    """Gravitational potential energy (J), zero with every CoM at the height of the shoulder axis."""
    m1, m2, l1 = p[0], p[1], p[2]
    xm1, ym1, xm2, ym2, g = p[3], p[4], p[5], p[6], p[13]
    q1, q2 = float(q[0]), float(q[1])
    v1 = m1 * g * (-xm1 * math.cos(q1) + ym1 * math.sin(q1))
    v2 = m2 * g * (-xm2 * math.cos(q1 + q2) + ym2 * math.sin(q1 + q2) - l1 * math.cos(q1))
    return v1 + v2


def kinetic_energy(p: np.ndarray, q: np.ndarray, qd: np.ndarray) -> float:
    """Kinetic energy ``0.5 q'^T M(q) q'`` (J)."""
    qd = np.asarray(qd, dtype=float)
    return 0.5 * float(qd @ mass_matrix(p, q) @ qd)


def friction_stiffness(p: np.ndarray, q2_samples: int = 37) -> float:
    """Largest eigenvalue (1/s) of ``M^-1 D`` over the elbow range, ``D`` the friction slope.

    ``D = diag(fv_i + fd_i / v_eps)`` is the derivative of ``F`` at zero velocity, the stiffest
    point of the regularised friction. An explicit integrator of step ``h`` needs
    ``h * stiffness`` inside its stability region (about 2.78 for classic RK4).
    """
    d = np.diag([p[9] + p[11] / p[14], p[10] + p[12] / p[14]])
    worst = 0.0
    # a one-off check: the plain-Python kernel (a settings check, e.g. in the launcher, then
    # needs no numba dispatch: about 0.5 s of CPU on first use)
    terms = getattr(mass_terms, 'py_func', mass_terms)
    for q2 in np.linspace(-math.pi, math.pi, q2_samples):
        m11, m12, m22 = terms(p, float(q2))
        m = np.array([[m11, m12], [m12, m22]])
        ev = np.linalg.eigvals(np.linalg.solve(m, d))
        worst = max(worst, float(np.max(np.abs(ev))))
    return worst
