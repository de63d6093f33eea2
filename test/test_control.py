"""Super-twisting law (Eq. 4), its gain policies, and the feasible set of the gains."""
import math
import re
from dataclasses import astuple

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ulel_control.gains import GAIN_LABELS, GainBounds
from ulel_control.st_smc import (ShtesselParams, SuperTwistingController, shtessel_update,
                                 st_smc_law)
from ulel_sim import model as mdl
from ulel_sim.integrate import Plant
from ulel_sim.model import ModelParams
from ulel_sim.scenarios import make_scenario

DT = 0.004
CLASSIC = (6.0, 4.0, 6.0, 4.0)


def closed_loop(plant_params, nominal, scenario, t0, seconds, q_offset=(0.0, 0.0),
                gains=CLASSIC, mode='classic', lam=5.0, torque_limit=(40.0, 20.0),
                shtessel=None):
    """The batch loop in miniature, starting at any sample time ``t0`` (s)."""
    sc = make_scenario(scenario)
    k0 = int(round(t0 / DT))
    q, qd, _ = sc.reference(k0 * DT)
    plant = Plant(plant_params, dt=DT, q0=np.asarray(q) + q_offset, qd0=qd,
                  torque_limit=torque_limit)
    plant.k = k0
    ctrl = SuperTwistingController(nominal, mode=mode, gains=gains, lam=lam, dt=DT,
                                   torque_limit=torque_limit, shtessel=shtessel)
    rec = {k: [] for k in ('t', 's', 'e', 'u', 'gains', 'sat')}
    for k in range(k0, k0 + int(round(seconds / DT))):
        qm, qdm = plant.measure()
        ref = np.array(sc.reference(k * DT))
        out = ctrl.step(qm, qdm, ref)
        plant.step(out.u, np.asarray(sc.disturbance(k * DT)).reshape(2), sc.disturbance_kind)
        for key, val in (('t', k * DT), ('s', out.s), ('e', out.e), ('u', out.u),
                         ('gains', out.gains), ('sat', out.saturated)):
            rec[key].append(val)
    return {k: np.array(v) for k, v in rec.items()}, ctrl


def last_time_above(t, x, threshold):
    """Time after which ``x`` stays at or below ``threshold`` (t[0] if always below)."""
    idx = np.nonzero(x > threshold)[0]
    if idx.size == 0:
        return float(t[0])
    assert idx[-1] + 1 < len(t), 'never settled'
    return float(t[idx[-1] + 1])


# ----------------------------------------------------------------------------- the law

def test_law_is_eq4_by_hand():
    P = ModelParams()
    p = P.as_array()
    q, qd = np.array([0.6, 0.9]), np.array([0.2, -0.4])
    ref = np.array([[0.65, 0.8], [0.1, -0.3], [0.05, 0.2]])
    zp = np.array([0.3, -0.2])
    K1, K2, lam = np.array([6.0, 4.0]), np.array([5.0, 3.0]), 5.0
    e = ref[0] - q
    ed = ref[1] - qd
    S = ed + lam * e
    z = zp + K2 * np.sign(S) * DT
    v = ref[2] + lam * ed + K1 * np.sqrt(np.abs(S)) * np.sign(S) + z
    H = np.array(mdl.bias_terms(p, q[0], q[1], qd[0], qd[1]))
    u = mdl.mass_matrix(p, q) @ v + H
    ctrl = SuperTwistingController(P, gains=(6.0, 4.0, 5.0, 3.0), lam=lam, dt=DT,
                                   torque_limit=(100.0, 100.0))
    ctrl.z[:] = zp
    out = ctrl.step(q, qd, ref)
    np.testing.assert_allclose(out.u, u, rtol=1e-13)
    np.testing.assert_allclose(out.s, S, rtol=1e-15)
    np.testing.assert_allclose(out.e, e, rtol=1e-15)
    np.testing.assert_allclose(out.e_dot, ed, rtol=1e-15)
    np.testing.assert_allclose(out.z, z, rtol=1e-15)
    np.testing.assert_array_equal(out.z_prev, zp)
    np.testing.assert_array_equal(out.saturated, [0.0, 0.0])
    np.testing.assert_array_equal(out.gains, [6.0, 4.0, 5.0, 3.0])
    # the nominal closed loop: q'' = M^-1 (u - H) makes S' = -K1 sqrt|S| sgn S - z exactly
    qdd = np.linalg.solve(mdl.mass_matrix(p, q), out.u - H)
    np.testing.assert_allclose(ref[2] - qdd + lam * ed,
                               -K1 * np.sqrt(np.abs(S)) * np.sign(S) - z, rtol=1e-12)
    ctrl.reset()
    np.testing.assert_array_equal(ctrl.z, [0.0, 0.0])


def test_integral_anti_windup():
    p = ModelParams().as_array()
    res = st_smc_law(p, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 9.9, -9.9,
                     6.0, 4.0, 100.0, 100.0, 5.0, DT, 1e3, 1e3, 10.0)
    np.testing.assert_allclose(res[8:10], [10.0, -10.0], rtol=0)


def test_saturation_respected():
    P = ModelParams()
    limit = (3.0, 1.5)
    rec, _ = closed_loop(P, P, 'none', 0.0, 0.4, q_offset=(0.5, -0.5),
                         torque_limit=limit)
    assert np.all(np.abs(rec['u']) <= np.array(limit))
    assert np.all(rec['sat'].sum(axis=0) >= 5)     # large error: both joints limited
    flagged = np.abs(np.abs(rec['u']) - limit) < 1e-12
    np.testing.assert_array_equal(rec['sat'] == 1.0, flagged)
    # one sample by hand: the limited torque is the clipped unlimited one
    ref = np.array([[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    wide = SuperTwistingController(P, torque_limit=(1e3, 1e3)).step([0.0, 0.0], [0.0, 0.0],
                                                                   ref)
    tight = SuperTwistingController(P, torque_limit=limit).step([0.0, 0.0], [0.0, 0.0], ref)
    np.testing.assert_allclose(tight.u, np.clip(wide.u, -np.array(limit), limit), rtol=0)
    assert np.all(np.abs(wide.u) > limit)


def test_finite_time_convergence_of_s_on_the_nominal_plant():
    # nominal = plant, no disturbance, start 0.1 rad off the reference on both joints
    P = ModelParams()
    rec, _ = closed_loop(P, P, 'none', 0.0, 4.0, q_offset=(0.1, -0.1))
    t, s = rec['t'], np.max(np.abs(rec['s']), axis=1)
    assert s[0] > 0.4                              # |S(0)| = lambda * 0.1 = 0.5
    t_coarse = last_time_above(t, s, 1e-2)
    t_fine = last_time_above(t, s, 3e-4)           # the O(dt^2) band of sampled ST
    assert t_fine < 1.5                            # reached in finite time, stays below
    # finite time, not exponential: from 1e-2 to 3e-4 (a factor 33) takes a small fraction
    # of the time from 0.5 to 1e-2 (a factor 50); exponentially it would take about as long
    assert t_fine - t_coarse < 0.25 * t_coarse
    # and the position error follows S = e' + lambda e to the same band
    assert np.max(np.abs(rec['e'][t > 3.0])) < 1e-4


def test_classic_gains_keep_the_error_bounded_under_the_paper_disturbance():
    # the resistive window [20, 40] s, d(t) of Eq. 15 as acceleration (scenario paper)
    P = ModelParams()
    dist, _ = closed_loop(P, P, 'paper', 19.0, 23.0)
    calm, _ = closed_loop(P, P, 'none', 19.0, 23.0)
    e_dist = np.max(np.abs(dist['e']), axis=0)
    e_calm = np.max(np.abs(calm['e']), axis=0)
    assert np.all(e_dist < [0.05, 0.05])           # rad: bounded, a few hundredths at most
    assert np.all(np.isfinite(dist['u']))
    assert e_dist[0] > 10 * e_calm[0]              # the disturbance really acts
    # the peaks come from the jumps of d at 20 s and 40 s; K2 = (6, 4) > |d'| = (2.5, 1.4),
    # so between them and after them the smooth part of d is rejected again
    t = dist['t']
    steady = np.max(np.abs(dist['e'][(t >= 25) & (t <= 40)]), axis=0)
    after = np.max(np.abs(dist['e'][t >= 41.5]), axis=0)
    assert np.all(steady < 5e-3) and np.all(after < 2e-3), (steady, after)


def test_classic_gains_stay_fixed_and_adaptive_takes_them_from_outside():
    P = ModelParams()
    rec, ctrl = closed_loop(P, P, 'none', 0.0, 0.2, q_offset=(0.2, 0.2))
    np.testing.assert_array_equal(rec['gains'], np.tile(CLASSIC, (50, 1)))
    ad = SuperTwistingController(P, mode='adaptive', gains=(2.0, 2.0, 1.0, 1.0))
    ref = np.array([[0.1, 0.1], [0.0, 0.0], [0.0, 0.0]])
    a = ad.step([0.0, 0.0], [0.0, 0.0], ref)
    ad.set_gains([3.0, 3.0, 2.0, 2.0])
    b = ad.step([0.0, 0.0], [0.0, 0.0], ref)
    np.testing.assert_array_equal(a.gains, [2.0, 2.0, 1.0, 1.0])
    np.testing.assert_array_equal(b.gains, [3.0, 3.0, 2.0, 2.0])
    assert np.all(b.u > a.u)                        # larger gains, larger push toward S = 0


# ----------------------------------------------------------------------------- Shtessel

# explicit tuning (the config's is being tuned); field order = shtessel_update's arguments
SHTESSEL = ShtesselParams(omega1=20.0, gamma1=2.0, mu=0.01, alpha_m=1.0, eta=5.0,
                          epsilon=0.5, alpha_max=40.0)


def test_shtessel_update_rises_above_mu_and_falls_below():
    sp = SHTESSEL
    rate = sp.omega1 * math.sqrt(sp.gamma1 / 2)
    args = (DT,) + astuple(sp)
    k1, k2 = shtessel_update(5.0, 10 * sp.mu, *args)
    np.testing.assert_allclose([k1, k2], [5.0 + DT * rate, 2 * sp.epsilon * (5.0 + DT * rate)],
                               rtol=1e-15)
    k1, k2 = shtessel_update(5.0, 0.1 * sp.mu, *args)
    np.testing.assert_allclose([k1, k2], [5.0 - DT * rate, 2 * sp.epsilon * (5.0 - DT * rate)],
                               rtol=1e-15)
    k1, _ = shtessel_update(0.5 * sp.alpha_m, 0.0, *args)     # below alpha_m: eta pushes up
    np.testing.assert_allclose(k1, 0.5 * sp.alpha_m + DT * sp.eta, rtol=1e-15)
    k1, k2 = shtessel_update(sp.alpha_max, 1.0, *args)         # capped at alpha_max
    np.testing.assert_allclose([k1, k2], [sp.alpha_max, 2 * sp.epsilon * sp.alpha_max],
                               rtol=1e-15)


def test_shtessel_controller_gains_follow_s():
    P = ModelParams()
    # far from the reference: |S| >> mu, gains rise every sample
    rec, ctrl = closed_loop(P, P, 'none', 0.0, 0.2, q_offset=(0.3, -0.3),
                            gains=(5.0, 5.0, 5.0, 5.0), mode='shtessel', shtessel=SHTESSEL)
    g = rec['gains']
    assert np.all(np.diff(g[:, :2], axis=0) > 0)
    np.testing.assert_allclose(g[1:, 2:], 2 * SHTESSEL.epsilon * g[1:, :2], rtol=1e-15)
    # started 0.01 rad off: the gains fall exactly on the samples where |S| <= mu
    rec, _ = closed_loop(P, P, 'none', 0.0, 0.3, q_offset=(0.01, 0.01),
                         gains=(20.0, 20.0, 20.0, 20.0), mode='shtessel', shtessel=SHTESSEL)
    s = np.abs(rec['s'])
    g = rec['gains']
    assert np.all(g[:, :2] > SHTESSEL.alpha_m)
    falling = np.diff(g[:, :2], axis=0) < 0
    np.testing.assert_array_equal(falling, s[:-1] <= SHTESSEL.mu)
    assert falling.any() and (~falling).any()


def test_the_rate_limit_grows_with_the_command_delay():
    """``rate(d) = rate_limit (1 + delay_rate_scale d)``, exactly the limit at d = 0; the
    check and the projection take it at the delay they are given."""
    rate = (0.2, 0.1, 0.3, 0.2)
    b = GainBounds(rate_limit=rate)
    assert b.rate(0).tobytes() == np.asarray(rate).tobytes()
    np.testing.assert_allclose(b.rate(2), 3.0 * np.asarray(rate), rtol=1e-15, atol=0.0)
    np.testing.assert_allclose(GainBounds(rate_limit=rate, delay_rate_scale=0.5).rate(1),
                               1.5 * np.asarray(rate), rtol=1e-15, atol=0.0)
    flat = GainBounds(rate_limit=rate, delay_rate_scale=0.0)
    assert np.array_equal(flat.rate(2), flat.rate(0))
    old = np.array([10.0, 8.0, 12.0, 9.0])
    new = old + np.array([0.5, 0.0, 0.0, 0.0])
    assert b.rate_violation(old, new) == 'K1_1 changed by 0.5 > rate limit 0.2'
    assert b.rate_violation(old, new, 2) is None
    assert flat.rate_violation(old, new, 2) is not None
    np.testing.assert_allclose(b.project(old + 5.0, old, delay=2) - old, [0.6, 0.3, 0.9, 0.6],
                               rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(b.project(old + 5.0, old) - old, rate, rtol=0.0, atol=1e-12)
    assert GainBounds.from_mapping({'delay_rate_scale': 2}).delay_factor(1) == 3.0


@pytest.mark.parametrize('kw, match', [
    (dict(mode='fuzzy'), r"controller\.mode: must be one of .*'fuzzy'"),
    (dict(lam=0.0), r'controller\.lambda: must be > 0'),
    (dict(gains=(1.0, 1.0, -1.0, 1.0)), r'controller\.gains: must be 4 positive finite'),
    (dict(gains=(1.0, 1.0, np.nan, 1.0)), r'controller\.gains'),
])
def test_bad_controller_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        SuperTwistingController(ModelParams(), **kw)
    with pytest.raises(ValueError, match=r'shtessel\.mu: must be a positive finite'):
        ShtesselParams(mu=0.0)


# ----------------------------------------------------------------------------- GainBounds

CONFIG_BOUNDS = GainBounds(delta=(2.5, 1.4), margin=0.05, k1_min=(0.5, 0.5),
                           k1_max=(40.0, 30.0), k2_max=(60.0, 40.0),
                           rate_limit=(0.05, 0.05, 0.05, 0.05))   # config/ulel.yaml

wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                 st.floats(-1e3, 1e3), st.sampled_from([0.0, -0.0, 1e308, -1e308]))


@st.composite
def bounds_strategy(draw):
    """Random valid GainBounds whose K2 range fits under the K1 range (see
    test_project_first_step_feasible_when_k2_max_exceeds_the_k1_cap for the region beyond).
    k2_max >= 1e-6: GainBounds floors K2's lower bound at 1e-9 but checks k2_max against the
    unfloored delta (1 + margin), so delta = 0 with k2_max <= 1e-9 is accepted and infeasible."""
    margin = draw(st.floats(0.0, 0.5))
    delta = [draw(st.floats(0.0, 20.0)) for _ in range(2)]
    k1_min = [draw(st.floats(0.01, 5.0)) for _ in range(2)]
    k1_max = [draw(st.floats(k1_min[i] + 0.1, 100.0)) for i in range(2)]
    k2_max = [draw(st.floats(1e-6, 200.0)) for _ in range(2)]
    rate = [draw(st.floats(1e-3, 2.0)) for _ in range(4)]
    for i in range(2):
        assume(k2_max[i] <= k1_max[i] ** 2 / (4 * (1 + margin)))
    try:
        return GainBounds(delta=tuple(delta), margin=margin, k1_min=tuple(k1_min),
                          k1_max=tuple(k1_max), k2_max=tuple(k2_max), rate_limit=tuple(rate))
    except ValueError:
        assume(False)


@st.composite
def feasible_point(draw, b):
    _, k1_max, k2_max, _ = b._arr
    k2 = np.array([draw(st.floats(float(b.k2_lo[i]),
                                  float(min(k2_max[i], k1_max[i] ** 2 / (4 * (1 + b.margin))))))
                   for i in range(2)])
    lo = b.k1_lo(k2)
    k1 = np.array([draw(st.floats(float(min(lo[i], k1_max[i])), float(k1_max[i])))
                   for i in range(2)])
    theta = np.concatenate([k1, k2])
    assume(b.violation(theta) is None)
    return theta


@settings(max_examples=300, deadline=None)
@given(data=st.data(), cand=st.lists(wild, min_size=4, max_size=4),
       which=st.sampled_from(['default', 'config', 'random']))
def test_project_feasible_and_rate_limited(data, cand, which):
    b = {'default': GainBounds(), 'config': CONFIG_BOUNDS,
         'random': None}[which] or data.draw(bounds_strategy())
    first = b.project(cand)
    assert b.violation(first) is None, (b, cand, first, b.violation(first))
    prev = data.draw(feasible_point(b))
    new = b.project(cand, previous=prev)
    assert np.all(np.isfinite(new))
    assert b.violation(new) is None, (b, prev, cand, new, b.violation(new))
    assert b.rate_violation(prev, new) is None, (b, prev, cand, new)
    # projection is idempotent on feasible points inside the rate limit
    np.testing.assert_array_equal(b.project(prev, previous=prev), prev)


def test_project_keeps_a_feasible_candidate_and_clips_to_the_rate():
    b = CONFIG_BOUNDS
    prev = np.array([6.0, 4.0, 6.0, 3.0])
    assert b.violation(prev) is None
    np.testing.assert_array_equal(b.project(prev + 0.01, previous=prev), prev + 0.01)
    np.testing.assert_allclose(b.project(prev + 1.0, previous=prev), prev + 0.05, rtol=1e-15)
    np.testing.assert_allclose(b.project(prev - 1.0, previous=prev), prev - 0.05, rtol=1e-15)
    np.testing.assert_array_equal(b.project([np.nan] * 4, previous=prev), prev)
    # first step: a NaN goes to the lower bounds
    np.testing.assert_allclose(b.project([np.nan] * 4),
                               np.concatenate([b.k1_lo(b.k2_lo), b.k2_lo]), rtol=1e-15)


def test_project_first_step_feasible_when_k2_max_exceeds_the_k1_cap():
    # k1_max = 10 allows K2 < 10^2 / (4 * 1.05) = 23.8 only, but k2_max = 60 / 40 is
    # accepted by GainBounds; a huge first-step candidate must still come out feasible.
    # (project() with `previous` caps K2 by what K1 can reach; without it, it does not.)
    b = GainBounds(delta=(2.5, 1.4), margin=0.05, k1_min=(0.5, 0.5), k1_max=(10.0, 10.0),
                   k2_max=(60.0, 40.0), rate_limit=(0.2, 0.2, 0.2, 0.2))
    theta = b.project([1e6, 1e6, 1e6, 1e6])
    assert b.violation(theta) is None, (theta, b.violation(theta))


def test_violation_reasons():
    b = GainBounds(delta=(2.5, 1.4), margin=0.05, k1_min=(0.5, 0.5), k1_max=(40.0, 30.0),
                   k2_max=(60.0, 40.0), rate_limit=(0.5, 0.5, 0.5, 0.5))
    assert b.violation([6.0, 4.0, 6.0, 3.0]) is None
    cases = [
        ([6.0, 4.0, 2.0, 3.0], r'K2_1=2 below delta\*\(1\+margin\)=2\.625'),
        ([6.0, 4.0, 6.0, 41.0], r'K2_2=41 above k2_max=40'),
        ([4.0, 4.0, 6.0, 3.0], r'K1_1=4 below max\(k1_min, sqrt\(4 K2 \(1\+margin\)\)\)=5\.01'),
        ([41.0, 4.0, 6.0, 3.0], r'K1_1=41 above k1_max=40'),
        ([6.0, np.inf, 6.0, 3.0], r'non-finite gain'),
        ([6.0, 4.0, 6.0], r'expected 4 gains, got 3'),
    ]
    for theta, pattern in cases:
        reason = b.violation(theta)
        assert reason is not None and re.search(pattern, reason), (theta, reason)
    assert b.rate_violation([1, 1, 1, 1], [1.4, 0.6, 1.5, 1.0]) is None
    assert b.rate_violation([1, 1, 1, 1], [1.0, 1.0, 1.0, 1.6]) == \
        'K2_2 changed by 0.6 > rate limit 0.5'
    assert GAIN_LABELS == ('K1_1', 'K1_2', 'K2_1', 'K2_2')


@pytest.mark.parametrize('kw, match', [
    (dict(delta=(-1.0, 1.0)), r'gains\.delta: must be >= 0'),
    (dict(delta=(1.0, 2.0, 3.0)), r'gains\.delta: expected 2 finite numbers'),
    (dict(margin=1.0), r'gains\.margin: must be in \[0, 1\)'),
    (dict(rate_limit=(0.1, 0.1, 0.0, 0.1)), r'gains\.rate_limit: must be > 0'),
    (dict(k1_min=(5.0, 5.0), k1_max=(4.0, 40.0)), r'gains\.k1_min/k1_max'),
    (dict(k2_max=(2.0, 40.0)), r'gains\.k2_max: must exceed delta'),
    (dict(k1_max=(3.0, 30.0)), r'gains\.k1_max: too small'),
    (dict(delay_rate_scale=-0.5), r'gains\.delay_rate_scale: must be a finite number >= 0'),
    (dict(delay_rate_scale=float('nan')), r'gains\.delay_rate_scale: must be a finite'),
    (dict(delay_rate_scale=True), r'gains\.delay_rate_scale: must be a finite'),
])
def test_bad_bounds_name_the_setting(kw, match):
    with pytest.raises(ValueError, match=match):
        GainBounds(**kw)
    with pytest.raises(ValueError, match=r'gains\.gamma: unknown gain setting'):
        GainBounds.from_mapping({'gamma': 1.0})
