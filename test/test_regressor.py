"""The base-parameter regressor against the model core: symbolically (sympy) and numerically.

Symbolic: the model core's own kernels (``mass_terms``, ``bias_terms``, run as plain Python
on sympy symbols) and an independent Lagrangian derivation from the CoM kinematics both
equal ``Y theta`` identically. Numeric: ``Y theta = M q'' + H`` to 1e-12 with the empty
exoskeleton and each subject, and the links :func:`realise` builds from ``theta`` have the
same ``M`` and ``H``.
"""
import math
import types

import numpy as np
import pytest
import sympy as sp
from numpy.testing import assert_allclose

from ulel_ident import regressor as reg
from ulel_sim import model as mdl
from ulel_sim.model import PARAM_NAMES, ModelParams
from ulel_sim.wearer import Subject, with_wearer

PARAM_SETS = {
    'empty': ModelParams(),
    'subject_1': with_wearer(ModelParams(), Subject('subject_1', 70.0, 1.75)),
    'subject_2': with_wearer(ModelParams(), Subject('subject_2', 95.0, 1.88)),
}

q1, q2, v1, v2, a1, a2 = sp.symbols('q1 q2 v1 v2 a1 a2', real=True)
SYM = {n: sp.Symbol(n, real=True) for n in PARAM_NAMES}


def sym_theta():
    s = SYM
    return [s['I1'] + s['m1'] * (s['x_m1'] ** 2 + s['y_m1'] ** 2) + s['m2'] * s['l1'] ** 2,
            s['I2'] + s['m2'] * (s['x_m2'] ** 2 + s['y_m2'] ** 2),
            s['m1'] * s['x_m1'] + s['m2'] * s['l1'], s['m1'] * s['y_m1'],
            s['m2'] * s['x_m2'], s['m2'] * s['y_m2'], s['fv1'], s['fv2'], s['fd1'], s['fd2']]


def sym_regressor():
    """The hand-derived regressor of ulel_ident.regressor, transcribed on symbols (the same
    formulas as the numpy code, checked here against two independent forms)."""
    s = SYM
    l1, g, ve = s['l1'], s['g'], s['v_eps']
    cor = 2 * v1 * v2 + v2 ** 2
    row1 = [a1, a1 + a2, g * sp.sin(q1), g * sp.cos(q1),
            l1 * sp.cos(q2) * (2 * a1 + a2) - l1 * sp.sin(q2) * cor + g * sp.sin(q1 + q2),
            -l1 * sp.sin(q2) * (2 * a1 + a2) - l1 * sp.cos(q2) * cor + g * sp.cos(q1 + q2),
            v1, 0, sp.tanh(v1 / ve), 0]
    row2 = [0, a1 + a2, 0, 0,
            l1 * sp.cos(q2) * a1 + l1 * sp.sin(q2) * v1 ** 2 + g * sp.sin(q1 + q2),
            -l1 * sp.sin(q2) * a1 + l1 * sp.cos(q2) * v1 ** 2 + g * sp.cos(q1 + q2),
            0, v2, 0, sp.tanh(v2 / ve)]
    return sp.Matrix([row1, row2])


def test_symbolic_regressor_is_numeric_regressor():
    # the transcription used below is the numpy code's: same values at a random state
    rng = np.random.default_rng(3)
    y = sym_regressor()
    p = ModelParams()
    for _ in range(5):
        st = rng.uniform(-2, 2, 6)
        sub = dict(zip((q1, q2, v1, v2, a1, a2), st))
        sub.update({SYM['l1']: p.l1, SYM['g']: p.g, SYM['v_eps']: p.v_eps})
        want = np.array(y.subs(sub).evalf(), dtype=float)
        got = reg.regressor(st[:2], st[2:4], st[4:], p.l1, p.g, p.v_eps)
        assert_allclose(got, want, rtol=1e-13, atol=1e-13)


def test_regressor_equals_model_core_symbolically(monkeypatch):
    # the model core's kernels as plain Python on sympy symbols: math -> sympy functions
    shim = types.SimpleNamespace(cos=sp.cos, sin=sp.sin, tanh=sp.tanh)
    monkeypatch.setattr(mdl, 'math', shim)
    p = [SYM[n] for n in PARAM_NAMES]
    m11, m12, m22 = mdl.mass_terms.py_func(p, q2)
    h1, h2 = mdl.bias_terms.py_func(p, q1, q2, v1, v2)
    tau = sp.Matrix([m11 * a1 + m12 * a2 + h1, m12 * a1 + m22 * a2 + h2])
    diff = sym_regressor() * sp.Matrix(sym_theta()) - tau
    assert [sp.simplify(sp.expand(d)) for d in diff] == [0, 0]


def test_regressor_equals_lagrangian_derivation():
    # independent of the model core: Lagrange's equations from the CoM kinematics (q = 0
    # hanging down) plus the friction of the plant
    s = SYM
    t = sp.Symbol('t')
    Q1, Q2 = sp.Function('Q1')(t), sp.Function('Q2')(t)
    l1, g = s['l1'], s['g']

    def com(x, y, ang):
        return sp.Matrix([x * sp.sin(ang) + y * sp.cos(ang), -x * sp.cos(ang) + y * sp.sin(ang)])

    p1 = com(s['x_m1'], s['y_m1'], Q1)
    p2 = sp.Matrix([l1 * sp.sin(Q1), -l1 * sp.cos(Q1)]) + com(s['x_m2'], s['y_m2'], Q1 + Q2)
    d1, d2 = p1.diff(t), p2.diff(t)
    T = (s['m1'] * d1.dot(d1) + s['m2'] * d2.dot(d2) + s['I1'] * Q1.diff(t) ** 2
         + s['I2'] * (Q1.diff(t) + Q2.diff(t)) ** 2) / 2
    V = g * (s['m1'] * p1[1] + s['m2'] * p2[1])
    L = T - V
    taus = []
    for Q, v, fv, fd in ((Q1, v1, s['fv1'], s['fd1']), (Q2, v2, s['fv2'], s['fd2'])):
        e = L.diff(Q.diff(t)).diff(t) - L.diff(Q) + fv * Q.diff(t) + fd * sp.tanh(
            Q.diff(t) / s['v_eps'])
        taus.append(e)
    rep = {Q1.diff(t, 2): a1, Q2.diff(t, 2): a2}
    rep2 = {Q1.diff(t): v1, Q2.diff(t): v2}
    rep3 = {Q1: q1, Q2: q2}
    tau = sp.Matrix([e.subs(rep).subs(rep2).subs(rep3) for e in taus])
    diff = sym_regressor() * sp.Matrix(sym_theta()) - tau
    assert [sp.simplify(sp.expand(sp.expand_trig(d))) for d in diff] == [0, 0]


@pytest.mark.parametrize('name', sorted(PARAM_SETS))
def test_regressor_times_theta_is_model_torque(name):
    p = PARAM_SETS[name]
    arr = p.as_array()
    theta = reg.base_parameters(p)
    rng = np.random.default_rng(11)
    n = 400
    q = rng.uniform(-math.pi, math.pi, (n, 2))
    qd = rng.uniform(-3, 3, (n, 2))
    qd[:20] *= 1e-3                      # inside the dry-friction band too
    qdd = rng.uniform(-20, 20, (n, 2))
    y = reg.regressor(q, qd, qdd, p.l1, p.g, p.v_eps)
    got = y @ theta
    want = np.empty((n, 2))
    for i in range(n):
        m = mdl.mass_matrix(arr, q[i])
        h = np.array(mdl.bias_terms(arr, q[i, 0], q[i, 1], qd[i, 0], qd[i, 1]))
        want[i] = m @ qdd[i] + h
    scale = np.max(np.abs(want))
    assert_allclose(got, want, rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize('name', sorted(PARAM_SETS))
def test_realised_links_have_the_same_dynamics(name):
    p = PARAM_SETS[name]
    theta = reg.base_parameters(p)
    # start from other masses: realise must move them, keep the dynamics
    like = ModelParams(m1=1.0, m2=50.0)
    r = reg.realise(theta, like)
    assert_allclose(reg.base_parameters(r), theta, rtol=1e-12, atol=1e-14)
    assert r.l1 == like.l1 and r.v_eps == like.v_eps
    a, b = p.as_array(), r.as_array()
    for q in ((0.3, -1.2), (2.0, 0.4), (-1.0, 2.9)):
        assert_allclose(mdl.mass_matrix(b, q), mdl.mass_matrix(a, q), rtol=1e-12)
        assert_allclose(mdl.bias_terms(b, q[0], q[1], 0.7, -0.2),
                        mdl.bias_terms(a, q[0], q[1], 0.7, -0.2), rtol=1e-12, atol=1e-12)


def test_consistency_is_positive_definiteness_over_the_elbow_range():
    theta = reg.base_parameters(ModelParams())
    assert reg.consistency_violations(theta, 0.2999) == []
    # shrink ZZ1R until det M reaches zero somewhere: then no links have these parameters
    bad = theta.copy()
    bad[0] = 0.2999 ** 2 * (theta[4] ** 2 + theta[5] ** 2) / theta[1] * 0.99
    msg = reg.consistency_violations(bad, 0.2999)
    assert len(msg) == 1 and 'positive definite' in msg[0]
    q2 = np.linspace(-math.pi, math.pi, 3601)
    dets = []
    for x in q2:
        b = 0.2999 * (bad[4] * math.cos(x) - bad[5] * math.sin(x))
        dets.append((bad[0] + bad[1] + 2 * b) * bad[1] - (bad[1] + b) ** 2)
    assert min(dets) < 0 < max(dets)
    neg = theta.copy()
    neg[8] = -0.1
    assert any('fd1' in m for m in reg.consistency_violations(neg, 0.2999))
    with pytest.raises(ValueError, match='not physically consistent'):
        reg.realise(bad, ModelParams())


def test_condition_number_sees_missing_excitation():
    p = ModelParams()
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 1.5, (500, 2))
    qd = rng.uniform(-1, 1, (500, 2))
    qdd = rng.uniform(-5, 5, (500, 2))
    good = reg.condition_number(reg.stacked(reg.regressor(q, qd, qdd, p.l1, p.g, p.v_eps)))
    qd[:, 1] = 0.0                       # elbow never moves: fv2 column vanishes
    qdd[:, 1] = 0.0
    assert good < 1e3
    assert reg.condition_number(reg.stacked(reg.regressor(q, qd, qdd, p.l1, p.g, p.v_eps))) \
        == math.inf
