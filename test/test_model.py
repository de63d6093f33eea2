"""Rigid-body model of the ULEL (Appendix A.2, typos corrected) and the wearer model.

The checks are the ones any correct rigid-body model passes: M symmetric positive
definite, dM/dt - 2C skew-symmetric, energy conserved without friction or input, gravity the
gradient of the potential. The printed (typo) forms of C12 and F2 are rebuilt here from the
paper's full expressions to show that each check really tells the corrected model from the
printed one.
"""
import math
from dataclasses import replace

import numpy as np
import pytest

from ulel_sim import model as mdl
from ulel_sim.integrate import Plant, rk4_sample
from ulel_sim.model import ModelParams
from ulel_sim.wearer import FOREARM_HAND, UPPER_ARM, Subject, segment, with_wearer

SUBJECT_1 = Subject('subject_1', 70.0, 1.75)      # config/subject_1.yaml
SUBJECT_2 = Subject('subject_2', 95.0, 1.88)      # config/subject_2.yaml
PARAM_SETS = {
    'empty': ModelParams(),
    'subject_1': with_wearer(ModelParams(), SUBJECT_1),
    'subject_2': with_wearer(ModelParams(), SUBJECT_2),
}
# workspace grid: shoulder and elbow over a full turn (M depends on q2 only, but G on both)
GRID = [(q1, q2) for q1 in np.linspace(-math.pi, math.pi, 13)
        for q2 in np.linspace(-math.pi, math.pi, 25)]


# ------------------------------------------------------------------ the paper's full forms

def printed_mass_matrix(P, q):
    """M of Appendix A.2 exactly as printed (no typo in M)."""
    m1, m2, l1, xm1, ym1, xm2, ym2, I1, I2 = (P.m1, P.m2, P.l1, P.x_m1, P.y_m1, P.x_m2,
                                              P.y_m2, P.I1, P.I2)
    S1, C1 = math.sin(q[0]), math.cos(q[0])
    S12, C12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    M11 = (2 * l1 * m2 * (xm2 * C1 + ym2 * S1) * C12 - 2 * l1 * m2 * (ym2 * C1 - xm2 * S1) * S12
           + (l1**2 + xm2**2 + ym2**2) * m2 + m1 * (xm1**2 + ym1**2) + I1 + I2)
    M12 = (l1 * m2 * (xm2 * C1 + ym2 * S1) * C12 + l1 * m2 * (xm2 * S1 - ym2 * C1) * S12
           + m2 * (xm2**2 + ym2**2) + I2)
    M22 = I2 + m2 * (xm2**2 + ym2**2)
    return np.array([[M11, M12], [M12, M22]])


def printed_coriolis(P, q, qd, typo):
    """C of Appendix A.2 in its full trigonometric form; ``typo=True``: C12 as printed."""
    m2, l1, xm2, ym2 = P.m2, P.l1, P.x_m2, P.y_m2
    S1, C1 = math.sin(q[0]), math.cos(q[0])
    S12, C12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    C11 = l1 * qd[1] * ((xm2 * S1 - ym2 * C1) * C12 - S12 * (xm2 * C1 + ym2 * S1)) * m2
    second = (ym2 * C1 + xm2 * S1) if typo else (ym2 * C1 - xm2 * S1)
    C12_ = ((-l1 * m2 * (xm2 * C1 + ym2 * S1) * S12 - l1 * m2 * second * C12) * qd[0]
            + (-l1 * m2 * (xm2 * C1 + ym2 * S1) * S12
               + l1 * m2 * (xm2 * S1 - ym2 * C1) * C12) * qd[1])
    C21 = (2 * l1 * m2 * (ym2 * C1 - xm2 * S1) * C12 + l1 * m2 * (xm2 * S1 - ym2 * C1) * C12
           + l1 * m2 * (xm2 * C1 + ym2 * S1) * S12) * qd[0]
    return np.array([[C11, C12_], [C21, 0.0]])


def friction(P, qd, typo=False):
    """F(q') from the model's bias terms (H at q' minus H of the frictionless model)."""
    p = P.as_array()
    p0 = P.without_friction().as_array()
    q = (0.3, 0.7)
    h = np.array(mdl.bias_terms(p, q[0], q[1], qd[0], qd[1]))
    h0 = np.array(mdl.bias_terms(p0, q[0], q[1], qd[0], qd[1]))
    f = h - h0
    if typo:   # F2 = v_f2 q1' + d_f2 sign(q2'), as printed
        f[1] = P.fv2 * qd[0] + P.fd2 * math.tanh(qd[1] / P.v_eps)
    return f


def mdot(P, q, qd, eps=1e-6):
    """dM/dt along q' by a central finite difference of the model's M."""
    p = P.as_array()
    qp = np.asarray(q) + eps * np.asarray(qd)
    qm = np.asarray(q) - eps * np.asarray(qd)
    return (mdl.mass_matrix(p, qp) - mdl.mass_matrix(p, qm)) / (2 * eps)


def energy(P, q, qd):
    p = P.as_array()
    return mdl.kinetic_energy(p, q, qd) + mdl.potential_energy(p, q)


# ------------------------------------------------------------------------------ M

@pytest.mark.parametrize('name', list(PARAM_SETS))
def test_mass_matrix_symmetric_positive_definite_over_workspace(name):
    p = PARAM_SETS[name].as_array()
    for q in GRID:
        M = mdl.mass_matrix(p, np.array(q))
        np.testing.assert_array_equal(M, M.T)
        ev = np.linalg.eigvalsh(M)
        assert ev.min() > 1e-3, (q, ev)        # kg m^2; well away from singular
        assert np.all(np.isfinite(ev))


def test_mass_matrix_matches_printed_full_form():
    P = ModelParams()
    for q in GRID:
        np.testing.assert_allclose(mdl.mass_matrix(P.as_array(), np.array(q)),
                                   printed_mass_matrix(P, q), rtol=1e-12, atol=1e-14)


def test_mass_matrix_hand_values_at_q2_zero():
    P = ModelParams()
    a = P.m2 * (P.x_m2**2 + P.y_m2**2) + P.I2
    b = P.l1 * P.m2 * P.x_m2
    m11 = 2 * b + P.l1**2 * P.m2 + a + P.m1 * P.x_m1**2 + P.I1
    np.testing.assert_allclose(mdl.mass_matrix(P.as_array(), np.array([0.4, 0.0])),
                               [[m11, a + b], [a + b, a]], rtol=1e-14)


# ------------------------------------------------------------------------------ C

def test_coriolis_matches_corrected_full_form():
    P = ModelParams()
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, 2)
        qd = rng.uniform(-3, 3, 2)
        np.testing.assert_allclose(mdl.coriolis_matrix(P.as_array(), q, qd),
                                   printed_coriolis(P, q, qd, typo=False),
                                   rtol=1e-10, atol=1e-12)


def _skew_residual(P, c_of):
    """max |(dM/dt - 2C) + (dM/dt - 2C)^T| over random states, dM/dt by finite differences."""
    rng = np.random.default_rng(2)
    worst = 0.0
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, 2)
        qd = rng.uniform(-3, 3, 2)
        N = mdot(P, q, qd) - 2 * c_of(P, q, qd)
        worst = max(worst, float(np.max(np.abs(N + N.T))))
    return worst


@pytest.mark.parametrize('name', list(PARAM_SETS))
def test_mdot_minus_2c_is_skew_symmetric(name):
    P = PARAM_SETS[name]
    res = _skew_residual(P, lambda P, q, qd: mdl.coriolis_matrix(P.as_array(), q, qd))
    assert res < 1e-7     # finite-difference error of dM/dt only


def test_mdot_analytic_from_q2_dot():
    # M depends on q2 only: dM/dt = dM/dq2 q2', with dM11/dq2 = -2h, dM12/dq2 = -h.
    P = ModelParams()
    for q1, q2 in GRID[::7]:
        qd = np.array([0.8, -1.3])
        h = P.l1 * P.m2 * (P.x_m2 * math.sin(q2) + P.y_m2 * math.cos(q2))
        want = np.array([[-2 * h, -h], [-h, 0.0]]) * qd[1]
        np.testing.assert_allclose(mdot(P, (q1, q2), qd), want, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize('name', list(PARAM_SETS))
def test_compiled_bias_terms_are_c_qdot_plus_g_plus_f(name):
    # the plant and the controller use the compiled bias_terms; the checks above use the
    # numpy coriolis_matrix / gravity_vector: tie them together
    P = PARAM_SETS[name]
    p = P.as_array()
    rng = np.random.default_rng(4)
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, 2)
        qd = rng.uniform(-3, 3, 2)
        H = np.array(mdl.bias_terms(p, q[0], q[1], qd[0], qd[1]))
        F = np.array([P.fv1 * qd[0] + P.fd1 * math.tanh(qd[0] / P.v_eps),
                      P.fv2 * qd[1] + P.fd2 * math.tanh(qd[1] / P.v_eps)])
        want = mdl.coriolis_matrix(p, q, qd) @ qd + mdl.gravity_vector(p, q) + F
        np.testing.assert_allclose(H, want, rtol=1e-12, atol=1e-12)
        # and accel is M^-1 (tau - H) + d
        tau, d = rng.uniform(-10, 10, 2), rng.uniform(-2, 2, 2)
        acc = np.array(mdl.accel(p, q[0], q[1], qd[0], qd[1], tau[0], tau[1], d[0], d[1]))
        np.testing.assert_allclose(acc, np.linalg.solve(mdl.mass_matrix(p, q), tau - H) + d,
                                   rtol=1e-10, atol=1e-10)


def test_printed_c12_typo_breaks_skew_symmetry():
    # The corrected C passes (test above); C12 as printed does not, by a wide margin.
    P = ModelParams()
    res = _skew_residual(P, lambda P, q, qd: printed_coriolis(P, q, qd, typo=True))
    assert res > 0.1


# ------------------------------------------------------------------------------ G

@pytest.mark.parametrize('name', list(PARAM_SETS))
def test_gravity_is_gradient_of_potential(name):
    p = PARAM_SETS[name].as_array()
    eps = 1e-6
    for q in GRID[::3]:
        q = np.array(q)
        V = lambda x: mdl.potential_energy(p, x)   # noqa: E731
        grad = np.array([(V(q + eps * e) - V(q - eps * e)) / (2 * eps) for e in np.eye(2)])
        np.testing.assert_allclose(mdl.gravity_vector(p, q), grad, rtol=1e-6, atol=1e-7)


def test_gravity_zero_hanging_and_hand_value():
    P = ModelParams()
    p = P.as_array()
    # hanging (q = 0) only the y offset of the forearm CoM gives a torque
    np.testing.assert_allclose(mdl.gravity_vector(p, np.zeros(2)),
                               [P.m2 * P.g * P.y_m2, P.m2 * P.g * P.y_m2], rtol=1e-14)
    # shoulder horizontal, elbow straight: G1 = g (m1 x_m1 + m2 (l1 + x_m2))
    g1 = P.g * (P.m1 * P.x_m1 + P.m2 * (P.l1 + P.x_m2))
    np.testing.assert_allclose(mdl.gravity_vector(p, np.array([math.pi / 2, 0.0]))[0], g1,
                               rtol=1e-12)


# ------------------------------------------------------------------------------ energy

@pytest.mark.parametrize('name', ['empty', 'subject_2'])
def test_energy_conserved_without_friction_and_input(name):
    P = PARAM_SETS[name].without_friction()
    plant = Plant(P, dt=0.004, substeps=16, q0=(1.2, -0.6), qd0=(0.5, 2.0))
    e0 = energy(P, plant.q, plant.qd)
    ke_max = 0.0
    drift = 0.0
    for _ in range(1000):                       # 4 s of free swinging
        plant.step((0.0, 0.0), (0.0, 0.0))
        ke_max = max(ke_max, mdl.kinetic_energy(P.as_array(), plant.q, plant.qd))
        drift = max(drift, abs(energy(P, plant.q, plant.qd) - e0))
    assert ke_max > 1.0                         # it really swings (J)
    assert drift / ke_max < 1e-10


def _python_rk4(P, c_of, q, qd, h, n):
    """Free motion M q'' = -C q' - G with a given C (test-side integrator)."""
    p = P.as_array()

    def f(y):
        q, qd = y[:2], y[2:]
        M = mdl.mass_matrix(p, q)
        acc = np.linalg.solve(M, -c_of(P, q, qd) @ qd - mdl.gravity_vector(p, q))
        return np.concatenate([qd, acc])

    y = np.concatenate([q, qd]).astype(float)
    for _ in range(n):
        k1 = f(y)
        k2 = f(y + 0.5 * h * k1)
        k3 = f(y + 0.5 * h * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y[:2], y[2:]


def test_energy_test_tells_printed_c12_from_corrected():
    P = ModelParams().without_friction()
    q0, qd0 = np.array([1.2, -0.6]), np.array([0.5, 2.0])
    e0 = energy(P, q0, qd0)
    good = _python_rk4(P, lambda P, q, qd: printed_coriolis(P, q, qd, typo=False), q0, qd0,
                       1e-3, 1000)
    bad = _python_rk4(P, lambda P, q, qd: printed_coriolis(P, q, qd, typo=True), q0, qd0,
                      1e-3, 1000)
    assert abs(energy(P, *good) - e0) / abs(e0) < 1e-8
    assert abs(energy(P, *bad) - e0) / abs(e0) > 1e-3


# ------------------------------------------------------------------------------ friction

def test_friction_is_dissipative_and_f2_uses_q2_dot():
    P = ModelParams()
    rng = np.random.default_rng(3)
    for qd in rng.uniform(-3, 3, (300, 2)):
        f = friction(P, qd)
        assert np.all(qd * f >= 0.0)            # each joint's friction dissipates
        np.testing.assert_allclose(
            f, [P.fv1 * qd[0] + P.fd1 * math.tanh(qd[0] / P.v_eps),
                P.fv2 * qd[1] + P.fd2 * math.tanh(qd[1] / P.v_eps)], rtol=1e-9, atol=1e-12)
    # the printed F2 = v_f2 q1' + ... feeds power into the elbow (shoulder fast one way,
    # elbow the other), and into the whole arm when the elbow is fast
    qd = np.array([2.0, -0.5])
    assert qd[1] * friction(P, qd, typo=True)[1] < 0.0
    qd = np.array([0.4, -10.0])
    assert float(qd @ friction(P, qd, typo=True)) < 0.0
    assert float(qd @ friction(P, qd)) > 0.0
    # the elbow friction must not depend on the shoulder velocity
    np.testing.assert_allclose(friction(P, (3.0, 0.2))[1], friction(P, (-3.0, 0.2))[1],
                               rtol=1e-12)


def test_energy_never_increases_with_friction_and_no_input():
    P = ModelParams()
    q, qd = (1.0, 0.5), (2.0, -1.0)
    p = P.as_array()
    e_prev = energy(P, q, qd)
    for _ in range(500):
        q1, q2, v1, v2 = rk4_sample(p, q[0], q[1], qd[0], qd[1], 0.0, 0.0, 0.0, 0.0,
                                    0.004, 16)
        q, qd = (q1, q2), (v1, v2)
        e = energy(P, q, qd)
        assert e <= e_prev + 1e-9
        e_prev = e


# ------------------------------------------------------------------------------ params

def test_model_params_validation_names_the_key():
    with pytest.raises(ValueError, match=r'model\.m1: must be > 0'):
        ModelParams(m1=-1.0)
    with pytest.raises(ValueError, match=r'model\.fd2: must be >= 0'):
        ModelParams(fd2=-0.1)
    with pytest.raises(ValueError, match=r'model\.I2: must be a finite number'):
        ModelParams(I2=float('nan'))
    with pytest.raises(ValueError, match=r'model\.bogus: unknown model parameter'):
        ModelParams.from_mapping({'bogus': 1.0})
    P = ModelParams().without_friction()
    assert (P.fv1, P.fv2, P.fd1, P.fd2) == (0.0, 0.0, 0.0, 0.0)
    assert P.m1 == ModelParams().m1
    assert mdl.PARAM_NAMES[mdl.PARAM_NAMES.index('v_eps')] == 'v_eps'
    np.testing.assert_array_equal(ModelParams().as_array(),
                                  [getattr(ModelParams(), n) for n in mdl.PARAM_NAMES])


# ------------------------------------------------------------------------------ wearer

def test_wearer_follows_winter_fractions_by_hand():
    # subject_1: 70 kg, 1.75 m. Winter (2009) Table 4.1: upper arm 0.028 M, CoM 0.436 L,
    # radius of gyration 0.322 L, L = 0.186 H; forearm+hand 0.022 M, 0.682 L, 0.468 L,
    # L = 0.146 H.
    exo = ModelParams()
    m_ua = 0.028 * 70.0
    L_ua = 0.186 * 1.75
    x_ua = 0.436 * L_ua
    i_ua = m_ua * (0.322 * L_ua) ** 2
    m_fh = 0.022 * 70.0
    L_fh = 0.146 * 1.75
    x_fh = 0.682 * L_fh
    i_fh = m_fh * (0.468 * L_fh) ** 2
    np.testing.assert_allclose(segment(70.0, 1.75, UPPER_ARM), (m_ua, x_ua, i_ua), rtol=1e-14)
    np.testing.assert_allclose(segment(70.0, 1.75, FOREARM_HAND), (m_fh, x_fh, i_fh),
                               rtol=1e-14)

    P = with_wearer(exo, SUBJECT_1)
    m1 = exo.m1 + m_ua
    x1 = (exo.m1 * exo.x_m1 + m_ua * x_ua) / m1
    I1 = exo.I1 + exo.m1 * (exo.x_m1 - x1) ** 2 + i_ua + m_ua * (x_ua - x1) ** 2
    m2 = exo.m2 + m_fh
    x2 = (exo.m2 * exo.x_m2 + m_fh * x_fh) / m2
    y2 = exo.m2 * exo.y_m2 / m2
    I2 = (exo.I2 + exo.m2 * ((exo.x_m2 - x2) ** 2 + (exo.y_m2 - y2) ** 2)
          + i_fh + m_fh * ((x_fh - x2) ** 2 + y2 ** 2))
    np.testing.assert_allclose([P.m1, P.x_m1, P.y_m1, P.I1], [m1, x1, 0.0, I1], rtol=1e-12,
                               atol=1e-15)
    np.testing.assert_allclose([P.m2, P.x_m2, P.y_m2, P.I2], [m2, x2, y2, I2], rtol=1e-12)
    # link length, friction and regularisation are the exoskeleton's
    assert (P.l1, P.fv1, P.fv2, P.fd1, P.fd2, P.g, P.v_eps) == \
        (exo.l1, exo.fv1, exo.fv2, exo.fd1, exo.fd2, exo.g, exo.v_eps)
    # total first moments add up (combined CoM is the mass-weighted one)
    np.testing.assert_allclose(P.m1 * P.x_m1, exo.m1 * exo.x_m1 + m_ua * x_ua, rtol=1e-12)


def test_heavier_wearer_means_more_inertia_and_gravity():
    p0, p1, p2 = (PARAM_SETS[k].as_array() for k in ('empty', 'subject_1', 'subject_2'))
    q = np.array([math.pi / 3, math.pi / 4])
    m = [mdl.mass_matrix(p, q) for p in (p0, p1, p2)]
    g = [mdl.gravity_vector(p, q) for p in (p0, p1, p2)]
    assert m[0][0, 0] < m[1][0, 0] < m[2][0, 0]
    assert m[0][1, 1] < m[1][1, 1] < m[2][1, 1]
    assert g[0][0] < g[1][0] < g[2][0]


def test_with_wearer_none_is_identity():
    exo = replace(ModelParams(), m1=6.0, fd1=1.0)
    assert with_wearer(exo, None) is exo


@pytest.mark.parametrize('kw, key', [
    (dict(mass_kg=5.0, height_m=1.7), 'mass_kg'),
    (dict(mass_kg=float('nan'), height_m=1.7), 'mass_kg'),
    (dict(mass_kg=70.0, height_m=3.0), 'height_m'),
    (dict(mass_kg=70.0, height_m=float('inf')), 'height_m'),
    (dict(mass_kg=70.0, height_m='tall'), 'height_m'),
])
def test_bad_subject_values_raise_naming_the_key(kw, key):
    with pytest.raises(ValueError, match=rf'subject\.{key}: must be a finite number'):
        Subject('x', **kw)
