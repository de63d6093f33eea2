"""The law variants: discretisation of the K1 term, the PSO cost on the same kernel, plant realism.

Pure cores only, except the last test, which runs the in-process lockstep graph of
``test_graph_lockstep`` for every discretisation and prediction mode.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

import law_golden as LG
from ulel_control import st_smc
from ulel_control.st_smc import (EXPLICIT, SEMI_IMPLICIT, SuperTwistingController,
                                 twisting_term)
from ulel_pso import cost
from ulel_sim.integrate import Plant
from ulel_sim.model import ModelParams

H = 0.004
K1S = np.array([1e-3, 0.5, 4.0, 10.0, 40.0, 300.0, 1e4, 1e6])
SS = np.concatenate([-np.logspace(-16, 2, 73), [0.0], np.logspace(-16, 2, 73)])


def nominal_next(s, k1, h, disc):
    """One sample of the nominal reduced dynamics ``S' = -K1 phi(S)`` (``z + d`` left out)."""
    sg = 1.0 if s > 0 else (-1.0 if s < 0 else 0.0)
    return s - h * twisting_term(s, sg, k1, h, disc)


def test_semi_implicit_never_drives_s_through_zero_for_any_k1():
    crossed_explicit = 0
    for k1 in K1S:
        for s in SS:
            nxt = nominal_next(s, k1, H, SEMI_IMPLICIT)
            assert nxt * s >= 0.0, (k1, s, nxt)
            assert abs(nxt) <= abs(s), (k1, s, nxt)
            crossed_explicit += nominal_next(s, k1, H, EXPLICIT) * s < 0.0
    # the explicit term does cross (the test can tell the two apart)
    assert crossed_explicit > 100


def test_semi_implicit_solves_its_implicit_equation():
    """``r = sqrt|S+|`` solves ``r^2 + h K1 r - |S| = 0`` (``S+ = S - h K1 r sign S``)."""
    for k1 in (0.5, 6.0, 40.0, 1e6):
        for s in (-2.0, -1e-5, 3e-8, 0.7):
            r = twisting_term(s, float(np.sign(s)), k1, H, SEMI_IMPLICIT) / k1 / np.sign(s)
            assert r > 0.0
            assert abs(r * r + H * k1 * r - abs(s)) <= 1e-14 * abs(s), (k1, s)


@pytest.mark.parametrize('s', [-0.3, 1e-4, 2.0])
def test_semi_implicit_tends_to_the_explicit_term_as_h_goes_to_zero(s):
    sg = float(np.sign(s))
    k1 = 40.0
    expl = twisting_term(s, sg, k1, H, EXPLICIT)
    errs = [abs(twisting_term(s, sg, k1, h, SEMI_IMPLICIT) - expl) / abs(expl)
            for h in (4e-3, 4e-4, 4e-5, 4e-6, 4e-7)]
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert errs[0] > 1e-3            # at 4 ms they differ
    assert errs[-1] < 1e-4 * max(1.0, 1.0 / math.sqrt(abs(s)))
    # first order in h: K1 r = K1 sqrt|S| (1 - h K1 / (2 sqrt|S|) + ...)
    np.testing.assert_allclose(errs[-1], 4e-7 * k1 / (2 * math.sqrt(abs(s))), rtol=1e-2)


@pytest.mark.parametrize('name', list(LG.CASES))
def test_explicit_results_unchanged_bit_for_bit(name):
    """Against digests recorded from the code before the switch existed (test/law_golden.py)."""
    gold = json.loads(LG.GOLDEN.read_text())[name]
    for sets in (None, {'controller.discretization': 'explicit', 'pso.prediction': 'nominal'}):
        got = LG.trace_digest(LG.run_case(LG.CASES[name], sets))
        assert {f: got[f] for f in LG.FIELDS} == {f: gold[f] for f in LG.FIELDS}, name


def _ctx(disc, pred=0, theta=(40.0, 30.0, 6.0, 4.0), zp=(0.3, -0.2), alpha=1.0, beta=1e-3,
         gamma=1e-4, horizon=0.004):
    p = ModelParams().as_array()
    q, qd = np.array([0.6, 0.9]), np.array([0.2, -0.4])
    ref = np.array([[0.6001, 0.8999], [0.2002, -0.4003], [0.05, 0.2]])
    ctx = cost.context_from_state(p, q, qd, ref, np.array(zp), np.array(theta), lam=5.0, dt=H,
                                  horizon=horizon, torque_limit=(40.0, 20.0), z_max=200.0,
                                  alpha=alpha, beta=beta, gamma=gamma, disc=disc, pred=pred)
    return ctx, (q, qd, ref)


def test_pso_cost_and_law_call_the_same_kernel():
    # structurally: both compiled functions resolve the one law_torque object
    assert cost.predicted_command.py_func.__globals__['law_torque'] is st_smc.law_torque
    assert st_smc.st_smc_law.py_func.__globals__['law_torque'] is st_smc.law_torque
    X = np.array([0.1, -0.2, 0.05, 0.15])
    for disc_name in st_smc.DISCRETIZATIONS:
        disc = st_smc.discretization_code(disc_name)
        ctx, (q, qd, ref) = _ctx(disc)
        ctrl = SuperTwistingController(ModelParams(), mode='adaptive',
                                       gains=np.array([40.0, 30.0, 6.0, 4.0]) + X,
                                       dt=H, discretization=disc_name)
        ctrl.z[:] = (0.3, -0.2)
        u = ctrl.step(q, qd, ref).u
        np.testing.assert_array_equal(np.array(cost.predicted_command(ctx, *X)), u)
        # with alpha = gamma = 0 the cost is beta ||u|| of the law's own torque
        ctx_u, _ = _ctx(disc, alpha=0.0, beta=1.0, gamma=0.0)
        assert cost.cost(ctx_u, *X) == math.sqrt(u[0] ** 2 + u[1] ** 2)


def test_a_changed_law_changes_the_cost():
    """The semi-implicit law gives another torque, hence another J, than the explicit one."""
    X = np.zeros(4)
    je = cost.cost(_ctx(EXPLICIT)[0], *X)
    js = cost.cost(_ctx(SEMI_IMPLICIT)[0], *X)
    assert abs(je - js) > 1e-3 * je
    ue = np.array(cost.predicted_command(_ctx(EXPLICIT)[0], *X))
    us = np.array(cost.predicted_command(_ctx(SEMI_IMPLICIT)[0], *X))
    assert np.all(np.abs(us - ue) > 1e-3)


def test_disturbance_aware_prediction_subtracts_z_prev():
    """q''(t) = M^-1 (u - H) - z_prev: S(t+T) moves by (T + lambda T^2 / 2) z_prev."""
    T, lam = 0.02, 5.0
    for disc in (EXPLICIT, SEMI_IMPLICIT):
        kw = dict(alpha=1.0, beta=0.0, gamma=0.0, horizon=T)
        c_nom, _ = _ctx(disc, 0, **kw)
        c_aw, _ = _ctx(disc, 1, **kw)

        def s_t(c):   # S(t+T) per joint: alpha = 1 and the others 0 give only its norm
            return cost.cost(c, 0.0, 0.0, 0.0, 0.0)
        zp = np.array([0.3, -0.2])
        # rebuild S(t+T) by hand from the nominal one
        u = np.array(cost.predicted_command(c_nom, 0, 0, 0, 0))
        from ulel_sim import model as mdl
        p = ModelParams().as_array()
        q, qd = np.array([0.6, 0.9]), np.array([0.2, -0.4])
        ref = np.array([[0.6001, 0.8999], [0.2002, -0.4003], [0.05, 0.2]])
        M = mdl.mass_matrix(p, q)
        Hb = np.array(mdl.bias_terms(p, q[0], q[1], qd[0], qd[1]))
        qdd = np.linalg.solve(M, u - Hb)
        rT, rdT = ref[0] + ref[1] * T + ref[2] * T ** 2 / 2, ref[1] + ref[2] * T
        for pred_qdd, c in ((qdd, c_nom), (qdd - zp, c_aw)):
            sT = (rdT - (qd + pred_qdd * T)) + lam * (rT - (q + qd * T + pred_qdd * T ** 2 / 2))
            np.testing.assert_allclose(s_t(c), np.linalg.norm(sT), rtol=1e-9)
        assert abs(s_t(c_nom) - s_t(c_aw)) > 1e-4


def test_bad_names_are_refused():
    with pytest.raises(ValueError, match='controller.discretization'):
        SuperTwistingController(ModelParams(), discretization='implicit')
    with pytest.raises(ValueError, match='pso.prediction'):
        cost.prediction_code('oracle')
    from ulel_session import config as C
    from ulel_session import factory
    with pytest.raises(C.ConfigError, match='pso.prediction'):
        factory.load_config([C.config_dir() / 'ulel.yaml'], {'pso.prediction': 'oracle'})
    with pytest.raises(C.ConfigError, match='plant.command_delay_samples'):
        factory.load_config([C.config_dir() / 'ulel.yaml'], {'plant.command_delay_samples': 3})


# ----------------------------------------------------------------------- plant realism

def _plants(delay):
    p = ModelParams()
    return Plant(p, q0=(0.5, 0.6), command_delay=delay)


def test_command_delay_delays_by_exactly_one_sample():
    rng = np.random.Generator(np.random.PCG64(4))
    us = rng.uniform(-15.0, 15.0, (60, 2))
    ds = rng.uniform(-3.0, 3.0, (60, 2))
    delayed, direct = _plants(1), _plants(0)
    shifted = np.vstack([np.zeros((1, 2)), us[:-1]])
    for k in range(60):
        a = delayed.step(us[k], ds[k])
        b = direct.step(shifted[k], ds[k])
        np.testing.assert_array_equal(a, shifted[k])
        np.testing.assert_array_equal(b, shifted[k])
        np.testing.assert_array_equal(delayed.q, direct.q)
        np.testing.assert_array_equal(delayed.qd, direct.qd)
    # and it is not a no-op: the undelayed plant fed with us ends elsewhere
    undelayed = _plants(0)
    for k in range(60):
        undelayed.step(us[k], ds[k])
    assert np.max(np.abs(undelayed.q - delayed.q)) > 1e-4
    with pytest.raises(ValueError, match='command_delay_samples'):
        _plants(3)


def test_model_error_moves_the_plant_off_the_nominal_model():
    from ulel_session import batch
    cfg = batch.session_config('paper', 'classic', 'none', 1.0, 0,
                               sets={'plant.model_error.mass': 0.2,
                                     'plant.model_error.inertia': -0.2})
    pl = batch.make_plant(cfg).params
    nom = ModelParams()
    np.testing.assert_allclose([pl.m1, pl.m2, pl.I1, pl.I2],
                               [nom.m1 * 1.2, nom.m2 * 1.2, nom.I1 * 0.8, nom.I2 * 0.8],
                               rtol=1e-15)
    assert pl.l1 == nom.l1 and pl.fv1 == nom.fv1
    np.testing.assert_array_equal(batch.make_controller(cfg).p, nom.as_array())
    with pytest.raises(ValueError, match='model_error.mass'):
        nom.with_error(mass=-1.0)


# ------------------------------------------------------------ lockstep graph == batch

LOCKSTEP = [
    ('classic', 'good', 'semi_implicit', 'nominal', 0),
    ('shtessel', 'good', 'semi_implicit', 'nominal', 0),
    ('adaptive', 'good', 'explicit', 'nominal', 0),          # the paper variant
    ('adaptive', 'good', 'explicit', 'disturbance_aware', 0),
    ('adaptive', 'bad', 'semi_implicit', 'nominal', 0),
    ('adaptive', 'good', 'semi_implicit', 'disturbance_aware', 1),
]


@pytest.mark.parametrize('controller, initial, disc, pred, delay', LOCKSTEP)
def test_lockstep_graph_equals_batch_for_every_law_variant(ros_context, executor, tmp_path,
                                                            monkeypatch, controller, initial,
                                                            disc, pred, delay):
    """The in-process graph of ``test_graph_lockstep`` with the variant in an extra params
    file (which both the nodes and the batch config read). The controller's assumed delay
    is given as the launcher gives it (resolved from the plant side: nodes without the
    ``plant`` section cannot take it from there)."""
    import test_graph_lockstep as TGL
    extra = tmp_path / 'variant.yaml'
    extra.write_text(
        '/**:\n  ros__parameters:\n'
        f'    controller:\n      discretization: {disc}\n      delay_samples: {delay}\n'
        'pso_gain_server:\n  ros__parameters:\n'
        f'    pso:\n      prediction: {pred}\n'
        'plant_sim:\n  ros__parameters:\n'
        f'    plant:\n      command_delay_samples: {delay}\n'
        f'      model_error:\n        mass: {0.1 * delay}\n')
    orig = TGL.profile_cli
    monkeypatch.setattr(TGL, 'profile_cli',
                        lambda sc, su, co, sets: orig(sc, su, co, sets, extra_files=(extra,)))
    seen = {}
    run_batch = TGL.batch.run

    def spy(cfg, *a, **kw):
        seen['cfg'] = cfg
        return run_batch(cfg, *a, **kw)
    monkeypatch.setattr(TGL.batch, 'run', spy)
    TGL.test_lockstep_graph_equals_batch(ros_context, executor, controller, initial)
    c = seen['cfg']
    assert (c['controller']['discretization'], c['pso']['prediction'],
            c['plant']['command_delay_samples']) == (disc, pred, delay)
