"""Sampled plant: RK4 substeps under a zero-order hold, dry friction, limits, encoder chain."""
import inspect
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ulel_session import config as C
from ulel_sim import model as mdl
from ulel_sim.integrate import RK4_STABILITY_LIMIT, Plant, rk4_sample
from ulel_sim.model import ModelParams, friction_stiffness

DT = 0.004


def test_rk4_converges_with_order_four():
    # frictionless: a smooth, non-stiff right-hand side, so the asymptotic order shows
    p = ModelParams().without_friction().as_array()
    x0 = (1.0, -0.5, 0.8, 2.0)
    tau, dacc = (3.0, -1.0), (0.5, -0.2)
    T = 0.4                                    # long interval so the error is measurable

    def run(n):
        return np.array(rk4_sample(p, *x0, *tau, *dacc, T, n))

    ref = run(8192)
    ns = np.array([8, 16, 32, 64])
    err = np.array([np.max(np.abs(run(n) - ref)) for n in ns])
    assert np.all(err > 1e-11)                 # still well above round-off
    slopes = np.log2(err[:-1] / err[1:])       # error(h) / error(h/2) = 2^order
    np.testing.assert_allclose(slopes, 4.0, atol=0.25)


def _ivp_reference(P, x0, tau, dacc, T):
    p = P.as_array()

    def f(_t, y):
        a1, a2 = mdl.accel(p, y[0], y[1], y[2], y[3], tau[0], tau[1], dacc[0], dacc[1])
        return [y[2], y[3], a1, a2]

    sol = solve_ivp(f, (0.0, T), x0, method='DOP853', rtol=1e-13, atol=1e-13)
    assert sol.success
    return sol.y[:, -1]


@pytest.mark.parametrize('kind', ['acceleration', 'torque'])
def test_step_holds_torque_and_disturbance_over_the_sample(kind):
    # Zero-order hold: one Plant.step equals the exact flow of the ODE with u and d held
    # constant over [t_k, t_k + dt] (reference: scipy DOP853 at 1e-13), full friction model.
    P = ModelParams()
    x0 = [0.7, 0.4, 0.6, -0.9]
    u, d = np.array([5.0, -2.0]), np.array([1.5, -0.7])
    if kind == 'acceleration':
        want = _ivp_reference(P, x0, u, d, DT)
    else:
        want = _ivp_reference(P, x0, u + d, (0.0, 0.0), DT)
    # the default 8 substeps (0.5 ms; Plant's and config/ulel.yaml's): RK4 error 6-7e-9 here
    # (position and velocity, rad and rad/s, over one 4 ms sample); 256 substeps: 32^4 smaller
    assert inspect.signature(Plant).parameters['substeps'].default == 8
    assert C.defaults()['plant']['substeps'] == 8
    for substeps, atol in ((8, 1.5e-8), (256, 1e-13)):
        plant = Plant(P, dt=DT, substeps=substeps, q0=x0[:2], qd0=x0[2:])
        applied = plant.step(u, d, kind)
        np.testing.assert_array_equal(applied, u)
        np.testing.assert_allclose(np.concatenate([plant.q, plant.qd]), want, rtol=0,
                                   atol=atol)
        assert plant.k == 1
        np.testing.assert_allclose(plant.t, DT, rtol=1e-15)


def test_unknown_disturbance_kind_is_refused():
    plant = Plant(ModelParams())
    with pytest.raises(ValueError, match=r"disturbance kind must be one of .*'sideways'"):
        plant.step((0.0, 0.0), (0.0, 0.0), 'sideways')


# ------------------------------------------------------------------------ dry friction

def _substep_velocities(p, x0, h, seconds):
    q1, q2, v1, v2 = x0
    out = []
    for _ in range(int(round(seconds / h))):
        q1, q2, v1, v2 = rk4_sample(p, q1, q2, v1, v2, 0.0, 0.0, 0.0, 0.0, h, 1)
        out.append((v1, v2))
    return np.array(out)


def _crossings(v):
    """Indices where the sign of ``v`` changes (exact zeros skipped)."""
    idx = np.nonzero(v)[0]
    s = np.sign(v[idx])
    return idx[1:][s[1:] != s[:-1]]


def test_dry_friction_velocity_reversal_crosses_zero_once():
    # Arm thrown upward from 0.6 rad: gravity and friction stop the shoulder within 0.1 s,
    # gravity (> dry friction there) brings it back; the elbow, dragged along, later creeps
    # through zero in the tanh band. Every RK4 substep of the plant is inspected over 6 s.
    p = ModelParams().as_array()
    x0 = (0.6, 0.3, 1.5, 0.0)
    h = DT / Plant(ModelParams()).substeps     # the default plant substep
    v = _substep_velocities(p, x0, h, 6.0)
    assert v[0, 0] > 1.0 and v[-1, 0] < -0.002   # the shoulder really reverses
    assert len(_crossings(v[:, 0])) == 1
    el = _crossings(v[:, 1])
    assert 1 <= len(el) <= 2
    assert np.all(np.diff(el) * h > 0.5)       # elbow crossings are motion, not chatter
    # The same arm at a substep the plant refuses (2 ms: h * stiffness beyond the RK4
    # limit) chatters once the elbow reaches the friction band.
    v_bad = _substep_velocities(p, x0, DT / 2, 6.0)
    assert len(_crossings(v_bad[:, 1])) > 20


def test_too_coarse_substeps_refused_with_the_setting_named():
    P = ModelParams()
    stiff = friction_stiffness(P.as_array())
    need = math.ceil(DT * stiff / RK4_STABILITY_LIMIT)
    assert need > 1
    with pytest.raises(ValueError, match=rf'plant\.substeps: {need - 1} substeps .*unstable'
                                         rf'.*use at least {need}'):
        Plant(P, dt=DT, substeps=need - 1)
    Plant(P, dt=DT, substeps=need)             # the suggested count is accepted
    # a softer regularisation makes one substep enough
    Plant(replace(P, v_eps=1.0), dt=DT, substeps=1)
    with pytest.raises(ValueError, match=r'plant\.substeps: must be an integer >= 1'):
        Plant(P, substeps=0)


def test_friction_stiffness_bounded_below_by_the_shoulder_band():
    # Rayleigh quotient with x = e1: lambda_max(M^-1 D) >= D11 / M11 at every elbow angle,
    # D11 = fv1 + fd1 / v_eps the friction slope at zero shoulder velocity
    P = ModelParams()
    p = P.as_array()
    d1 = P.fv1 + P.fd1 / P.v_eps
    m11_max = max(mdl.mass_matrix(p, np.array([0.0, q2]))[0, 0]
                  for q2 in np.linspace(-math.pi, math.pi, 37))
    assert friction_stiffness(p) >= d1 / m11_max


# ------------------------------------------------------------------------ torque limits

def test_non_finite_torque_gives_zero_and_over_limit_is_clipped():
    P = ModelParams()
    x0 = dict(q0=(0.5, 0.5), qd0=(0.1, -0.2))
    a = Plant(P, torque_limit=(40.0, 20.0), **x0)
    b = Plant(P, torque_limit=(40.0, 20.0), **x0)
    np.testing.assert_array_equal(a.step((np.nan, np.inf)), [0.0, 0.0])
    b.step((0.0, 0.0))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.qd, b.qd)
    np.testing.assert_array_equal(a.step((1e9, -np.inf)), [40.0, 0.0])
    np.testing.assert_array_equal(a.step((-100.0, 100.0)), [-40.0, 20.0])
    b.step((40.0, 0.0))
    b.step((-40.0, 20.0))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.qd, b.qd)
    # a non-finite disturbance is dropped too
    a.step((1.0, 1.0), (np.nan, 2.0))
    b.step((1.0, 1.0), (0.0, 2.0))
    np.testing.assert_array_equal(a.qd, b.qd)


def test_torque_disturbance_adds_after_the_motor_limit():
    P = ModelParams()
    a = Plant(P, q0=(0.3, 0.2), torque_limit=(40.0, 20.0))
    b = Plant(P, q0=(0.3, 0.2), torque_limit=(40.0, 25.0))
    np.testing.assert_array_equal(a.step((10.0, 20.0), (1.0, 3.0), 'torque'), [10.0, 20.0])
    b.step((11.0, 23.0))
    np.testing.assert_allclose(a.qd, b.qd, rtol=1e-15)


@pytest.mark.parametrize('kw, match', [
    (dict(dt=4), r'plant\.dt: must be a positive finite float'),
    (dict(dt=-0.004), r'plant\.dt'),
    (dict(torque_limit=(40.0, -1.0)), r'plant\.torque_limit: must be two positive'),
    (dict(torque_limit=(40.0, np.nan)), r'plant\.torque_limit'),
    (dict(encoder_counts=-1), r'plant\.encoder_counts: must be an integer >= 0'),
    (dict(velocity_noise_std=-0.1), r'plant\.velocity_noise_std: must be >= 0'),
    (dict(q0=(np.nan, 0.0)), r'plant\.q0/qd0: initial state must be finite'),
])
def test_bad_plant_settings_name_the_setting(kw, match):
    with pytest.raises(ValueError, match=match):
        Plant(ModelParams(), **kw)


# ------------------------------------------------------------------------ encoder chain

def test_encoder_quantisation():
    counts = 4096
    res = 2 * math.pi / counts
    plant = Plant(ModelParams(), q0=(0.5234, -1.0001), qd0=(0.3, -0.4), encoder_counts=counts)
    for _ in range(50):
        q, qd = plant.measure()
        np.testing.assert_allclose(q / res, np.round(q / res), rtol=0, atol=1e-9)
        assert np.all(np.abs(q - plant.q) <= res / 2 + 1e-15)
        np.testing.assert_array_equal(qd, plant.qd)      # no noise configured
        plant.step((1.0, 0.5))
    exact = Plant(ModelParams(), q0=(0.5234, -1.0001))
    np.testing.assert_array_equal(exact.measure()[0], exact.q)


def _noise_series(seed, std=0.02, n=3000):
    plant = Plant(ModelParams(), q0=(0.4, 0.4), velocity_noise_std=std, seed=seed)
    return np.array([plant.measure()[1] - plant.qd for _ in range(n)]), plant


def test_velocity_noise_reproducible_by_seed_and_of_the_given_size():
    a, pa = _noise_series(5)
    b, _ = _noise_series(5)
    c, _ = _noise_series(6)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-3
    np.testing.assert_allclose(a.std(axis=0), 0.02, rtol=0.06)
    np.testing.assert_allclose(a.mean(axis=0), 0.0, atol=0.02 * 4 / math.sqrt(len(a)))
    # measuring does not disturb the true state
    np.testing.assert_array_equal(pa.qd, [0.0, 0.0])
    np.testing.assert_array_equal(pa.q, [0.4, 0.4])


# ------------------------------------------------------------------ a torque cut inside a sample

def split_plant(q0=(0.5, 0.8), qd0=(0.3, -0.2)):
    return Plant(ModelParams(), dt=0.004, substeps=8, q0=q0, qd0=qd0)


@pytest.mark.parametrize('kind, dist', [('acceleration', (0.7, -1.1)), ('torque', (1.5, -0.5))])
def test_resample_split_at_its_ends_is_the_sample_of_either_torque(kind, dist):
    before, after = np.array([12.0, 6.0]), np.array([12.0, 0.0])
    ref = {}
    for name, tau in (('before', before), ('after', after)):
        p = split_plant()
        p.step(tau, dist, kind)
        ref[name] = np.r_[p.q, p.qd]
    for frac, name in ((1.0, 'before'), (0.0, 'after')):
        p = split_plant()
        p.resample_split((0.5, 0.8), (0.3, -0.2), before, after, frac, dist, kind)
        np.testing.assert_allclose(np.r_[p.q, p.qd], ref[name], rtol=1e-12, atol=1e-15)
    # a cut half way: the same torque on both sides is the plain sample (4 + 4 substeps of
    # the same length as its 8)
    p = split_plant()
    p.resample_split((0.5, 0.8), (0.3, -0.2), before, before, 0.5, dist, kind)
    np.testing.assert_allclose(np.r_[p.q, p.qd], ref['before'], rtol=1e-12, atol=1e-15)


def test_resample_split_lies_between_the_two_torques():
    before, after = np.array([12.0, 6.0]), np.array([12.0, 0.0])
    v = []
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        p = split_plant()
        p.resample_split((0.5, 0.8), (0.3, -0.2), before, after, frac)
        v.append(p.qd[1])
    assert np.all(np.diff(v) > 0.0), v           # more of the elbow's torque, more speed
    p = split_plant()
    with pytest.raises(ValueError, match='disturbance kind'):
        p.resample_split((0, 0), (0, 0), before, after, 0.5, (0, 0), 'force')


def test_torque_cut_pieces_in_time_order():
    from ulel_sim.integrate import torque_cut_pieces
    got = torque_cut_pieces([12.0, 6.0], [0.75, 0.25])
    assert [part for _, part in got] == [0.25, 0.5, 0.25]
    np.testing.assert_array_equal([tau for tau, _ in got],
                                  [[12.0, 6.0], [12.0, 0.0], [0.0, 0.0]])
    assert [part for _, part in torque_cut_pieces([1.0, 2.0], [1.0, 1.0])] == [1.0]
    p, q = split_plant(), split_plant()     # one cut: the two-part split
    p.resample_pieces((0.5, 0.8), (0.3, -0.2), torque_cut_pieces([12.0, 6.0], [1.0, 0.4]))
    q.resample_split((0.5, 0.8), (0.3, -0.2), [12.0, 6.0], [12.0, 0.0], 0.4)
    np.testing.assert_array_equal(np.r_[p.q, p.qd], np.r_[q.q, q.qd])
