"""Online PSO (Eq. 8-10) and its predictive cost (Eq. 11-14)."""
import math

import numpy as np
import pytest
from numba import njit

from ulel_pso import cost
from ulel_pso.pso import PSOConfig, make_search, search_gain_increment
from ulel_session import batch
from ulel_sim import model as mdl
from ulel_sim.model import ModelParams


# ------------------------------------------------------------------ test costs (compiled once)

@njit(cache=False)
def shifted_quadratic(ctx, x0, x1, x2, x3):
    """sum_i w_i (x_i - c_i)^2 + 1, minimiser c = ctx[0:4], weights ctx[4:8], minimum 1."""
    return (ctx[4] * (x0 - ctx[0]) ** 2 + ctx[5] * (x1 - ctx[1]) ** 2
            + ctx[6] * (x2 - ctx[2]) ** 2 + ctx[7] * (x3 - ctx[3]) ** 2 + 1.0)


quad_search = make_search(shifted_quadratic)


def swarm_arrays(rng, n, it, box, vmax, stochastic=False):
    lo, hi = -np.asarray(box, float), np.asarray(box, float)
    x = lo + (hi - lo) * rng.random((n, 4))
    v = (rng.random((n, 4)) - 0.5) * vmax
    rc3 = rng.random((it, n, 4))
    r12 = rng.random((it, 2, n, 4)) if stochastic else np.empty((0, 2, n, 4))
    return x, v, rc3, r12, lo, hi


def py_search(cost_fn, ctx, x, v, rc3, r12, lo, hi, vmax, c1, c2, c3, w_min, w_max, v_floor,
              stochastic, n_iter):
    """Eq. 8-10 written out in plain Python, the c3 term floored, for comparison."""
    x, v = x.copy(), v.copy()
    n = len(x)
    pbest = x.copy()
    pcost = np.array([cost_fn(ctx, *xi) for xi in x])
    gi = int(np.argmin(pcost))
    g, gcost = x[gi].copy(), pcost[gi]
    for j in range(n_iter):
        w = w_max - (w_max - w_min) * j / n_iter                   # Eq. 10
        for i in range(n):
            nv2 = max(float(v[i] @ v[i]), v_floor ** 2)
            a = c1 * r12[j, 0, i] if stochastic else c1
            b = c2 * r12[j, 1, i] if stochastic else c2
            v[i] = w * v[i] + a * (pbest[i] - x[i]) + b * (g - x[i]) + c3 * rc3[j, i] / nv2
            v[i] = np.clip(v[i], -vmax, vmax)                     # Eq. 8, clamped
            x[i] = np.clip(x[i] + v[i], lo, hi)                   # Eq. 9, in the box
            jc = cost_fn(ctx, *x[i])
            if jc < pcost[i]:
                pcost[i], pbest[i] = jc, x[i].copy()
                if jc < gcost:
                    gcost, g = jc, x[i].copy()
    return g, gcost, x, v


COEFS = dict(c1=0.6, c2=0.8, c3=1e-6, w_min=0.3, w_max=0.9, v_floor=1e-3)


def _call(search, ctx, arrays, vmax, it, stochastic=False, **coefs):
    k = dict(COEFS, **coefs)
    x, v, rc3, r12, lo, hi = arrays
    return search(ctx, x, v, rc3, r12, lo, hi, vmax, k['c1'], k['c2'], k['c3'], k['w_min'],
                  k['w_max'], k['v_floor'], stochastic, it)


# ------------------------------------------------------------------ the compiled swarm

@pytest.mark.parametrize('stochastic', [False, True])
def test_compiled_swarm_is_eq_8_to_10(stochastic):
    rng = np.random.default_rng(11)
    ctx = np.array([0.05, -0.1, 0.2, 0.0, 1.0, 2.0, 0.5, 3.0])
    vmax = np.full(4, 0.1)
    arrays = swarm_arrays(rng, 10, 10, [0.3] * 4, vmax, stochastic)
    x, v, rc3, r12, lo, hi = arrays
    g_py, j_py, x_py, v_py = py_search(shifted_quadratic.py_func, ctx, x, v, rc3, r12, lo, hi,
                                       vmax, stochastic=stochastic, n_iter=10,
                                       **dict(COEFS, c3=1e-4))
    g, j = _call(quad_search, ctx, arrays, vmax, 10, stochastic, c3=1e-4)
    np.testing.assert_allclose(g, g_py, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(j, j_py, rtol=1e-12)
    np.testing.assert_allclose(x, x_py, rtol=1e-12, atol=1e-15)    # search moves x in place
    np.testing.assert_allclose(v, v_py, rtol=1e-12, atol=1e-15)


def test_c3_term_is_floored_by_hand():
    # one particle at rest: Eq. 8 leaves only w V + c3 r / ||V||^2 = c3 r / v_floor^2
    ctx = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0])
    vmax = np.full(4, 0.5)
    r = np.array([[[0.2, 0.4, 0.6, 0.8]]])
    for c3, v_floor in ((1e-9, 1e-3), (1e-7, 1e-2), (4e-7, 1e-3)):
        x = np.array([[0.1, 0.1, 0.1, 0.1]])
        v = np.zeros((1, 4))
        quad_search(ctx, x, v, r, np.empty((0, 2, 1, 4)), -np.ones(4), np.ones(4), vmax,
                    0.6, 0.8, c3, 0.3, 0.9, v_floor, False, 1)
        want = np.minimum(c3 * r[0, 0] / v_floor ** 2, vmax)
        np.testing.assert_allclose(v[0], want, rtol=1e-14)
        np.testing.assert_allclose(x[0], 0.1 + want, rtol=1e-14)


def test_swarm_never_leaves_its_box():
    # minimiser far outside the box, violent exploration term: every final position and the
    # best stay inside the box, velocities inside the clamp
    rng = np.random.default_rng(12)
    box = np.array([0.2, 0.1, 0.3, 0.05])
    vmax = np.array([0.08, 0.5, 0.02, 1.0])
    ctx = np.array([5.0, -5.0, 0.29, -1.0, 1.0, 1.0, 1.0, 1.0])
    for c3 in (0.0, 1e-6, 1.0, 1e6):
        arrays = swarm_arrays(rng, 12, 25, box, vmax)
        g, j = _call(quad_search, ctx, arrays, vmax, 25, c3=c3, c1=1.5, c2=2.0)
        x, v = arrays[0], arrays[1]
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(g)) and math.isfinite(j)
        assert np.all((x >= -box) & (x <= box)), c3
        assert np.all(np.abs(v) <= vmax), c3
        assert np.all((g >= -box) & (g <= box)), c3
    # and with a gentle c3 it ends on the box corner nearest the minimiser
    arrays = swarm_arrays(rng, 12, 60, box, vmax)
    g, _ = _call(quad_search, ctx, arrays, vmax, 60)
    np.testing.assert_allclose(g, [0.2, -0.1, 0.29, -0.05], atol=2e-3)


@pytest.mark.parametrize('stochastic', [False, True])
@pytest.mark.parametrize('c3, tol', [(0.0, 1e-6), (1e-6, 5e-3)])
def test_swarm_finds_the_known_minimum(stochastic, c3, tol):
    # Without the Dang-Hoshino term the swarm converges to round-off; with it (config value
    # 1e-6, floor 1e-3: a kick of up to c3 / v_floor^2 = 1, clamped to v_max, whenever a
    # particle slows down) it keeps exploring and stops within a small fraction of the box.
    rng = np.random.default_rng(13)
    c = np.array([0.13, -0.27, 0.05, 0.31])
    ctx = np.concatenate([c, [1.0, 4.0, 0.5, 2.0]])
    vmax = np.full(4, 0.2)
    errs = []
    for _ in range(5):
        arrays = swarm_arrays(rng, 20, 80, [0.5] * 4, vmax, stochastic)
        g, j = _call(quad_search, ctx, arrays, vmax, 80, stochastic, c3=c3)
        errs.append(np.max(np.abs(g - c)))
        np.testing.assert_allclose(j, shifted_quadratic(ctx, *g), rtol=1e-15)
        assert 1.0 <= j < 1.0 + 10 * tol ** 2
    assert max(errs) < tol, errs


def test_zero_iterations_returns_the_best_initial_particle():
    rng = np.random.default_rng(14)
    ctx = np.array([0.1, 0.1, 0.1, 0.1, 1.0, 1.0, 1.0, 1.0])
    vmax = np.full(4, 0.1)
    arrays = swarm_arrays(rng, 7, 0, [0.5] * 4, vmax)
    x0 = arrays[0].copy()
    g, j = _call(quad_search, ctx, arrays, vmax, 0)
    costs = [shifted_quadratic(ctx, *xi) for xi in x0]
    np.testing.assert_array_equal(g, x0[int(np.argmin(costs))])
    assert j == min(costs)


# ------------------------------------------------------------------ the real cost

def test_cost_is_eq_11_to_14_by_hand():
    P = ModelParams()
    p = P.as_array()
    q, qd = np.array([0.6, 0.9]), np.array([0.2, -0.4])
    ref = np.array([[0.65, 0.8], [0.1, -0.3], [0.05, 0.2]])
    zp = np.array([0.3, -0.2])
    theta = np.array([6.0, 4.0, 5.0, 3.0])
    X = np.array([0.1, -0.2, 0.05, 0.3])
    lam, dt, T, a, b, g = 5.0, 0.004, 0.02, 1.0, 1e-3, 1e-2
    ctx = cost.context_from_state(p, q, qd, ref, zp, theta, lam=lam, dt=dt, horizon=T,
                                  torque_limit=(40.0, 20.0), z_max=200.0, alpha=a, beta=b,
                                  gamma=g)
    # Eq. 4 with theta + X (same sample), on the nominal model
    K1, K2 = theta[:2] + X[:2], theta[2:] + X[2:]
    e, ed = ref[0] - q, ref[1] - qd
    S = ed + lam * e
    z = zp + K2 * np.sign(S) * dt
    v = ref[2] + lam * ed + K1 * np.sqrt(np.abs(S)) * np.sign(S) + z
    M = mdl.mass_matrix(p, q)
    H = np.array(mdl.bias_terms(p, q[0], q[1], qd[0], qd[1]))
    u = np.clip(M @ v + H, [-40.0, -20.0], [40.0, 20.0])
    qdd = np.linalg.solve(M, u - H)
    qd_T = qdd * T + qd                                   # Eq. 11
    q_T = qdd * T ** 2 / 2 + qd * T + q                   # Eq. 12
    r_T = ref[0] + ref[1] * T + ref[2] * T ** 2 / 2
    rd_T = ref[1] + ref[2] * T
    S_T = (rd_T - qd_T) + lam * (r_T - q_T)               # Eq. 14
    J = a * np.linalg.norm(S_T) + b * np.linalg.norm(u) + g * np.linalg.norm(X)   # Eq. 13
    np.testing.assert_allclose(cost.cost(ctx, *X), J, rtol=1e-12)
    np.testing.assert_allclose(cost.cost_many(ctx, np.array([X, np.zeros(4)])),
                               [J, cost.cost(ctx, 0.0, 0.0, 0.0, 0.0)], rtol=1e-15)
    # the u in the cost is the controller's u (same law, same model)
    from ulel_control.st_smc import SuperTwistingController
    ctrl = SuperTwistingController(P, mode='adaptive', gains=theta + X, lam=lam, dt=dt)
    ctrl.z[:] = zp
    np.testing.assert_allclose(ctrl.step(q, qd, ref).u, u, rtol=1e-13)


# ------------------------------------------------------------------ OnlinePSO on real states

@pytest.fixture(scope='module')
def run_states():
    """Controller states of a short adaptive paper session (first second: the gains move
    most while they leave their initial values)."""
    cfg = batch.session_config('paper', 'adaptive', 'none', duration=1.0, seed=3)
    tr, _ = batch.run(cfg)
    z_prev = np.vstack([np.zeros((1, 2)), tr.z[:-1]])
    states = [(tr.gains[k], tr.q[k], tr.qd[k], tr.ref[k], z_prev[k]) for k in range(len(tr.t))]
    return cfg, states


def _pso(cfg, seed):
    pso = batch.make_pso(cfg)
    pso.rng = np.random.Generator(np.random.PCG64(seed))
    return pso


def test_online_pso_reproducible_by_seed_bit_for_bit(run_states):
    cfg, states = run_states
    a, b, c = _pso(cfg, 42), _pso(cfg, 42), _pso(cfg, 43)
    diff = 0.0
    for st in states[:120]:
        ra, rb, rc = a.update(*st), b.update(*st), c.update(*st)
        np.testing.assert_array_equal(ra.gains, rb.gains)
        np.testing.assert_array_equal(ra.increment, rb.increment)
        assert ra.cost == rb.cost
        diff = max(diff, float(np.max(np.abs(ra.increment - rc.increment))))
    assert diff > 0.0
    # batch.make_pso seeds from the session seed: same config, same gains; other seed, other
    cfg2 = dict(cfg, session=dict(cfg['session'], seed=cfg['session']['seed'] + 1))
    d, e, f = batch.make_pso(cfg), batch.make_pso(cfg), batch.make_pso(cfg2)
    rd = [d.update(*st).increment for st in states[:20]]
    re_ = [e.update(*st).increment for st in states[:20]]
    rf = [f.update(*st).increment for st in states[:20]]
    np.testing.assert_array_equal(rd, re_)
    assert not np.array_equal(rd, rf)


def test_online_pso_output_feasible_within_rate_and_no_worse_than_zero(run_states):
    cfg, states = run_states
    pso = _pso(cfg, 7)
    bounds, pc = pso.bounds, pso.config
    assert pc.include_zero                     # the property below relies on it
    g_prev = None
    for st in states:
        theta = st[0]
        assert bounds.violation(theta) is None
        res = pso.update(*st)
        assert bounds.violation(res.gains) is None, (theta, res)
        assert bounds.rate_violation(theta, res.gains) is None, (theta, res)
        assert np.all(np.abs(res.increment) <= pso.hi)
        ctx = cost.context_from_state(pso.p, st[1], st[2], st[3], st[4], theta, lam=pso.lam,
                                      dt=pso.dt, horizon=pc.horizon,
                                      torque_limit=pso.torque_limit, z_max=pso.z_max,
                                      alpha=pc.alpha, beta=pc.beta, gamma=pc.gamma,
                                      disc=pso.disc, pred=pso.pred)
        assert res.cost == cost.cost(ctx, *res.increment)
        assert res.cost <= cost.cost(ctx, 0.0, 0.0, 0.0, 0.0)          # include_zero
        if g_prev is not None and pc.warm_start:                      # warm start
            assert res.cost <= cost.cost(ctx, *np.clip(g_prev, pso.lo, pso.hi))
        g_prev = res.increment
        assert res.evaluations == pc.particles * (pc.iterations + 1)


@pytest.mark.parametrize('bad', [np.nan, np.inf, 1e300])
def test_online_pso_with_hostile_state_stays_feasible(run_states, bad):
    cfg, states = run_states
    pso = _pso(cfg, 8)
    theta, q, qd, ref, zp = states[10]
    res = pso.update(theta, q, np.array([bad, 0.0]), ref, zp)
    assert pso.bounds.violation(res.gains) is None
    assert pso.bounds.rate_violation(theta, res.gains) is None


def test_online_pso_real_search_matches_python_reference(run_states):
    # search_gain_increment on the real cost = the plain-Python Eq. 8-10 on the same cost
    cfg, states = run_states
    pc = PSOConfig(particles=10, iterations=10, c3=1e-5)
    rng = np.random.default_rng(15)
    vmax = np.full(4, 0.08)
    arrays = swarm_arrays(rng, 10, 10, [0.2] * 4, vmax)
    x, v, rc3, r12, lo, hi = arrays
    theta, q, qd, ref, zp = states[60]
    ctx = cost.context_from_state(ModelParams().as_array(), q, qd, ref, zp, theta, lam=5.0,
                                  dt=0.004, horizon=0.004, torque_limit=(40.0, 20.0),
                                  z_max=200.0, alpha=1.0, beta=1e-3, gamma=3e-4)
    g_py, j_py, _, _ = py_search(cost.cost.py_func, ctx, x, v, rc3, r12, lo, hi, vmax,
                                 pc.c1, pc.c2, pc.c3, pc.w_min, pc.w_max, pc.v_floor, False,
                                 10)
    g, j = search_gain_increment(ctx, x, v, rc3, r12, lo, hi, vmax, pc.c1, pc.c2, pc.c3,
                                 pc.w_min, pc.w_max, pc.v_floor, False, 10)
    np.testing.assert_allclose(g, g_py, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(j, j_py, rtol=1e-12)


@pytest.mark.parametrize('kw, match', [
    (dict(particles=0), r'pso\.particles: integer in \[1, 1000\]'),
    (dict(iterations=-1), r'pso\.iterations'),
    (dict(c1=-0.1), r'pso\.c1: must be a finite number >= 0'),
    (dict(c3=float('nan')), r'pso\.c3'),
    (dict(w_min=0.95), r'pso\.w_min: must be <= w_max'),
    (dict(horizon=0.0), r'pso\.horizon: must be a finite number > 0'),
    (dict(search_box=(0.1, 0.1, 0.1)), r'pso\.search_box: expected 4 positive'),
    (dict(v_max=(0.1, 0.1, -0.1, 0.1)), r'pso\.v_max'),
])
def test_bad_pso_settings_name_the_setting(kw, match):
    with pytest.raises(ValueError, match=match):
        PSOConfig(**kw)
    with pytest.raises(ValueError, match=r'pso\.swarm: unknown PSO setting'):
        PSOConfig.from_mapping({'swarm': 3})


def _update_step_by_step(pso, theta, q, qd, ref, z_prev, u_now):
    """``OnlinePSO.update`` written out as separate calls (random block, particles, context,
    compiled swarm, projection), as it was before the sample became one compiled call."""
    c = pso.config
    n, it = c.particles, c.iterations
    block = pso.rng.random(8 * n + 4 * n * it * (3 if c.stochastic_coefficients else 1))
    x = pso.lo + (pso.hi - pso.lo) * block[:4 * n].reshape(n, 4)
    v = (block[4 * n:8 * n].reshape(n, 4) - 0.5) * pso.vmax
    rc3 = block[8 * n:8 * n + 4 * n * it].reshape(it, n, 4)
    r12 = (block[8 * n + 4 * n * it:].reshape(it, 2, n, 4) if c.stochastic_coefficients
           else np.empty((0, 2, n, 4)))
    if c.include_zero:
        x[0] = 0.0
    if c.warm_start and n > 1:
        x[1] = np.clip(pso.last_g, pso.lo, pso.hi)
    ctx = cost.context_from_state(pso.p, q, qd, ref, z_prev, theta, lam=pso.lam, dt=pso.dt,
                                  horizon=c.horizon, torque_limit=pso.torque_limit,
                                  z_max=pso.z_max, alpha=c.alpha, beta=c.beta,
                                  gamma=c.gamma, u_now=u_now, kappa=c.smoothness,
                                  disc=pso.disc, pred=pso.pred)
    g, j = search_gain_increment(ctx, x, v, rc3, r12, pso.lo, pso.hi, pso.vmax, c.c1, c.c2,
                                 c.c3, c.w_min, c.w_max, c.v_floor, c.stochastic_coefficients,
                                 it)
    pso.last_g = g.copy()
    return g, j, pso.bounds.project(np.asarray(theta) + g, previous=theta)


@pytest.mark.parametrize('sets', [{}, {'pso.stochastic_coefficients': True,
                                       'pso.smoothness': 0.01, 'pso.particles': 7}])
def test_online_pso_sample_in_one_call_equals_the_steps_one_by_one(run_states, sets):
    cfg0, states = run_states
    cfg = batch.session_config('paper', 'adaptive', 'none', duration=1.0, seed=3, sets=sets)
    a, b = _pso(cfg, 5), _pso(cfg, 5)
    moved = 0.0
    for k, (theta, q, qd, ref, zp) in enumerate(states[:150]):
        u = np.array([np.sin(k), np.cos(k)]) if k % 2 else None
        r = a.update(theta, q, qd, ref, zp, u)
        g, j, new = _update_step_by_step(b, theta, q, qd, ref, zp, u)
        np.testing.assert_array_equal(r.increment, g)
        np.testing.assert_array_equal(r.gains, new)
        assert r.cost == j
        np.testing.assert_array_equal(a.last_g, b.last_g)
        moved = max(moved, float(np.max(np.abs(g))))
    assert moved > 0.0             # the swarm moved the gains: the comparison is not empty
    # a reconfigured swarm packs its new settings
    a.reconfigure(lam=7.0, z_max=50.0)
    b.reconfigure(lam=7.0, z_max=50.0)
    for theta, q, qd, ref, zp in states[150:170]:
        r = a.update(theta, q, qd, ref, zp)
        g, j, new = _update_step_by_step(b, theta, q, qd, ref, zp, None)
        np.testing.assert_array_equal(r.gains, new)
        assert r.cost == j
