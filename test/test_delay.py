"""The prediction over the command delay: law, PSO cost, plant side (pure cores, no ROS)."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

import law_golden as LG
from ulel_control import predictor as P
from ulel_control import st_smc
from ulel_control.st_smc import SuperTwistingController
from ulel_pso import cost
from ulel_session import batch, factory
from ulel_sim.integrate import Plant
from ulel_sim.model import ModelParams

H = 0.004


@pytest.mark.parametrize('name', ['classic', 'adaptive_good'])
def test_delay_zero_is_bit_identical_to_the_stored_digests(name):
    """d = 0 given explicitly, or taken from a plant without delay (the default -1), is the
    law without a predictor: the digests recorded before the predictor existed."""
    gold = json.loads(LG.GOLDEN.read_text())[name]
    for sets in ({'controller.delay_samples': 0}, {'controller.delay_samples': -1}):
        got = LG.trace_digest(LG.run_case(LG.CASES[name], sets))
        assert {f: got[f] for f in LG.FIELDS} == {f: gold[f] for f in LG.FIELDS}, (name, sets)
    # and the predictor does change the trace (the comparison can fail)
    got = LG.trace_digest(LG.run_case(LG.CASES[name], {'controller.delay_samples': 1}))
    assert got['u'] != gold['u']


def _loop(delay, k_steps=300, mode='classic', seed=3):
    """Closed loop on a plant with exactly ``delay`` samples of command delay, the nominal
    model, no disturbance and no noise; yields (k, out, plant)."""
    p = ModelParams()
    rng = np.random.Generator(np.random.PCG64(seed))
    plant = Plant(p, q0=(0.5, 0.7), command_delay=delay)
    ctrl = SuperTwistingController(p, mode=mode, gains=(20.0, 15.0, 6.0, 4.0),
                                   discretization='semi_implicit', delay_samples=delay)
    for k in range(k_steps):
        t = k * H
        ref = np.array([[0.5 + 0.2 * np.sin(2 * t), 0.7 + 0.3 * np.sin(3 * t)],
                        [0.4 * np.cos(2 * t), 0.9 * np.cos(3 * t)],
                        [-0.8 * np.sin(2 * t), -2.7 * np.sin(3 * t)]])
        q, qd = plant.measure()
        out = ctrl.step(q, qd, ref + rng.normal(0, 1e-4, (3, 2)) * (k % 7 == 0))
        yield k, out, plant
        plant.step(out.u)


@pytest.mark.parametrize('delay', [1, 2])
def test_prediction_equals_the_delayed_plant_state_to_rounding(delay):
    preds = {}
    seen = 0
    for k, out, plant in _loop(delay):
        if k in preds:          # the state the law acted on d samples ago, now measured
            pq, pqd = preds.pop(k)
            np.testing.assert_allclose(pq, plant.q, rtol=0, atol=1e-13)
            np.testing.assert_allclose(pqd, plant.qd, rtol=0, atol=1e-11)
            seen += 1
        q_pred, qd_pred, _ = out.predicted
        preds[k + delay] = (q_pred.copy(), qd_pred.copy())
    assert seen > 250
    # the measured state is not the predicted one (the test can fail): the loop moves
    moved = 0.0
    for k, out, plant in _loop(delay, 100):
        moved = max(moved, float(np.max(np.abs(out.predicted[1] - plant.qd))))
    assert moved > 1e-3


def test_a_wrong_model_is_what_the_observer_absorbs():
    """With a disturbance the plant's state differs from the nominal one-sample prediction;
    the residual-acceleration observer then carries the disturbance (the estimate converges
    to a held acceleration disturbance)."""
    p = ModelParams()
    plant = Plant(p, q0=(0.5, 0.7), command_delay=1)
    pr = P.DelayPredictor(p.as_array(), 1, H)
    d = np.array([3.0, -2.0])
    u = np.array([1.0, 0.5])
    for _ in range(40):
        q, qd = plant.measure()
        pr.predict(q, qd, np.zeros((3, 2)), np.zeros(2))
        pr.push(u)
        plant.step(u, d)
    np.testing.assert_allclose(pr.disturbance, d, rtol=1e-3)


def test_pso_cost_and_law_call_the_same_kernel_for_every_delay():
    # structurally: one predictor class, one kernel
    assert P.DelayPredictor.predict.__globals__['predict_into'] is P.predict_into
    assert P.predict_into.py_func.__globals__['predict_ahead'] is P.predict_ahead
    cfg0 = batch.session_config('paper', 'adaptive', 'none', 1.0, 0)
    for d in (0, 1, 2):
        cfg = batch.session_config('paper', 'adaptive', 'none', 1.0, 0,
                                   sets={'plant.command_delay_samples': d})
        s = batch.build(cfg)
        assert s.controller.delay_samples == d and s.pso.delay_samples == d
        assert type(s.controller.predictor) is type(s.pso.predictor)   # noqa: E721
        free = factory.make_pso(cfg)        # its own predictor, not handed the law's
        for k, out, plant in _loop(d, 60, mode='adaptive'):
            q, qd = plant.measure()
            ref = np.array([[0.5, 0.7], [0.0, 0.0], [0.0, 0.0]])
            out = s.controller.step(q, qd, ref)
            r_given = s.pso.update(out.gains, q, qd, ref, out.z_prev, out.u, out.predicted)
            r_own = free.update(out.gains, q, qd, ref, out.z_prev, out.u)
            np.testing.assert_array_equal(r_given.gains, r_own.gains)
            assert r_given.cost == r_own.cost
            # the cost's command at X = 0 is the law's at the predicted state
            qp, qdp, rp = out.predicted if d else (q, qd, ref)
            c = cfg['controller']
            ctx = cost.context_from_state(s.pso.p, qp, qdp, rp, out.z_prev, out.gains,
                                          lam=c['lambda'], dt=H, horizon=0.004,
                                          torque_limit=c['torque_limit'], z_max=c['z_max'],
                                          alpha=1.0, beta=0.0, gamma=0.0, disc=1)
            u0 = np.array(cost.predicted_command(ctx, 0.0, 0.0, 0.0, 0.0))
            if out.soft_limited is None:
                np.testing.assert_array_equal(u0, out.u)
    assert cfg0['controller']['delay_samples'] == 0      # resolved from the plant side


def _reduced_loop(predict: bool, n=1000):
    """The one-state loop ``S_{k+1} = S_k - h w(S^)`` per joint, realised by the whole law
    on an exact model without friction or gravity (``u = M v + H`` cancels the dynamics,
    so each joint's ``S`` follows the reduced loop), one sample of plant delay, the product's
    semi-implicit K1 term (gain -> 1/h for small S: deadbeat) and a negligible integral."""
    p = replace(ModelParams().without_friction(), g=1e-9)
    plant = Plant(p, q0=(0.5 - 2e-4, 0.7 + 1e-4), command_delay=1)
    ctrl = SuperTwistingController(p, mode='classic', gains=(40.0, 30.0, 1e-9, 1e-9),
                                   discretization='semi_implicit',
                                   delay_samples=1 if predict else 0)
    ref = np.array([[0.5, 0.7], [0.0, 0.0], [0.0, 0.0]])
    s = np.empty((n, 2))
    for k in range(n):
        q, qd = plant.measure()
        out = ctrl.step(q, qd, ref)
        s[k] = out.s
        plant.step(out.u)
    return s


def test_reduced_loop_rings_without_the_predictor_and_settles_with_it():
    s0 = np.max(np.abs(_reduced_loop(False)[:10]), axis=0)
    ring = _reduced_loop(False)
    flips = np.sum(np.diff(np.sign(ring[-250:]), axis=0) != 0, axis=0)
    late = np.max(np.abs(ring[-50:]), axis=0)
    # without: S still alternates about every three samples (41.7 Hz) after 4 s, and its
    # amplitude is still a good part of the start's
    assert np.all(flips > 60), flips
    assert np.all(late > 0.5 * s0), (late, s0)
    with_pred = _reduced_loop(True)
    late_p = np.max(np.abs(with_pred[-50:]), axis=0)
    assert np.all(late_p < 1e-6 * s0), (late_p, s0)    # rounding of S ~ 1e-12 rad/s


def test_plant_delay_two_delays_by_exactly_two_samples():
    rng = np.random.Generator(np.random.PCG64(5))
    us = rng.uniform(-15.0, 15.0, (40, 2))
    delayed = Plant(ModelParams(), q0=(0.5, 0.6), command_delay=2)
    direct = Plant(ModelParams(), q0=(0.5, 0.6), command_delay=0)
    shifted = np.vstack([np.zeros((2, 2)), us[:-2]])
    for k in range(40):
        np.testing.assert_array_equal(delayed.step(us[k]), shifted[k])
        direct.step(shifted[k])
        np.testing.assert_array_equal(delayed.q, direct.q)


def test_delay_settings_are_checked():
    with pytest.raises(ValueError, match='controller.delay_samples'):
        SuperTwistingController(ModelParams(), delay_samples=3)
    with pytest.raises(ValueError, match='controller.observer_gain'):
        P.DelayPredictor(ModelParams().as_array(), 1, H, gain=0.0)
    with pytest.raises(ValueError, match='controller.disturbance_estimate'):
        P.estimate_code('oracle')
    from ulel_session import config as C
    with pytest.raises(C.ConfigError, match='controller.delay_samples'):
        factory.load_config([C.config_dir() / 'ulel.yaml'], {'controller.delay_samples': 3})


def test_the_assumed_delay_follows_the_plant_side_unless_given():
    for pd in (0, 1, 2):
        cfg = batch.session_config('paper', 'classic', 'none', 1.0, 0,
                                   sets={'plant.command_delay_samples': pd})
        assert factory.assumed_delay(cfg) == pd == cfg['controller']['delay_samples']
        bridged = batch.session_config('paper', 'classic', 'none', 1.0, 0, bridge=True,
                                       sets={'plant.command_delay_samples': pd})
        assert bridged['controller']['delay_samples'] == factory.BRIDGE_DELAY_SAMPLES
        assert batch.build(cfg).controller.delay_samples == pd
        cfg = batch.session_config('paper', 'classic', 'none', 1.0, 0,
                                   sets={'plant.command_delay_samples': pd,
                                         'controller.delay_samples': 1})
        assert factory.assumed_delay(cfg) == 1 and batch.build(cfg).controller.delay_samples == 1
    assert st_smc.SuperTwistingController(ModelParams()).predictor is None


def _mismatch_loop(plant_delay: int, follow: bool, n=1000, quantum=0.0):
    """The reduced loop of :func:`_reduced_loop` with a controller that assumes one sample
    of delay on a plant with ``plant_delay``, given the plant's echo of the torque it
    applied (rounded to ``quantum`` N m, a drive's torque resolution, when > 0)."""
    p = replace(ModelParams().without_friction(), g=1e-9)
    plant = Plant(p, q0=(0.5 - 2e-4, 0.7 + 1e-4), command_delay=plant_delay)
    ctrl = SuperTwistingController(p, mode='classic', gains=(40.0, 30.0, 1e-9, 1e-9),
                                   discretization='semi_implicit', delay_samples=1,
                                   follow_delay=follow)
    ref = np.array([[0.5, 0.7], [0.0, 0.0], [0.0, 0.0]])
    s = np.empty((n, 2))
    echo = None
    for k in range(n):
        q, qd = plant.measure()
        out = ctrl.step(q, qd, ref, echo)
        s[k] = out.s
        echo = plant.step(out.u)
        if quantum:
            echo = np.round(echo / quantum) * quantum
    return s, ctrl


@pytest.mark.parametrize('plant_delay', [0, 2])
def test_a_mismatched_delay_is_measured_from_the_echo_and_followed(plant_delay):
    s0 = np.max(np.abs(_mismatch_loop(1, True)[0][:10]), axis=0)
    # without following: predicting one sample on a plant with 0 or 2 is unstable (a root
    # at -1.62 or of modulus 1.32), held only by the saturation: |S| stays large
    ring, c = _mismatch_loop(plant_delay, False)
    assert c.delay_samples == 1
    assert np.all(np.max(np.abs(ring[-50:]), axis=0) > 0.5 * s0)
    s, c = _mismatch_loop(plant_delay, True)
    assert c.assumed_delay == 1 and c.delay_samples == plant_delay
    assert c.detector.switches == 1
    assert np.all(np.max(np.abs(s[-50:]), axis=0) < 1e-6 * s0)


@pytest.mark.parametrize('plant_delay', [0, 1, 2])
def test_a_matched_or_quantised_echo_never_switches(plant_delay):
    """The echo of the assumed delay scores 0 (or the quantisation floor, the same for every
    hypothesis): the law keeps the delay it was given."""
    p = replace(ModelParams().without_friction(), g=1e-9)
    for quantum in (0.0, 0.01):
        plant = Plant(p, q0=(0.5 - 2e-4, 0.7 + 1e-4), command_delay=plant_delay)
        ctrl = SuperTwistingController(p, mode='classic', gains=(40.0, 30.0, 1e-9, 1e-9),
                                       discretization='semi_implicit',
                                       delay_samples=plant_delay)
        ref = np.array([[0.5, 0.7], [0.0, 0.0], [0.0, 0.0]])
        echo = None
        for k in range(500):
            q, qd = plant.measure()
            ctrl.step(q, qd, ref, echo)
            echo = plant.step(ctrl.detector.hist[0])
            if quantum:
                echo = np.round(echo / quantum) * quantum
        assert ctrl.delay_samples == plant_delay and ctrl.detector.switches == 0


def test_batch_mismatch_follows_the_plant_and_the_pso_with_it():
    """The batch loop hands the echo over: a controller told 1 on a plant with 0 ends on 0,
    and the PSO predicts over the same delay (none)."""
    cfg = batch.session_config('paper', 'adaptive', 'none', 0.4, 0, sets={
        'plant.command_delay_samples': 0, 'controller.delay_samples': 1})
    s = factory.build(cfg)
    batch._simulate(s, 200, lambda tr, rows: None)
    assert s.controller.assumed_delay == 1
    assert s.controller.delay_samples == 0 and s.controller.predictor is None
    assert s.pso.delay_samples == 0 and s.pso.predictor is None


#: cases of test/data/delay_golden.json: (controller, --set overrides), 8 s paper sessions.
#: The adaptive ones were recorded before the gains' rate limit grew with the delay: they run
#: with ``gains.delay_rate_scale`` 0 (the growth itself: test_the_gains_rate_grows_...).
_FLAT = {'gains.delay_rate_scale': 0.0}
DELAY_CASES = {
    'adaptive_delay1': ('adaptive', {'plant.command_delay_samples': 1} | _FLAT),
    'adaptive_delay2': ('adaptive', {'plant.command_delay_samples': 2} | _FLAT),
    'adaptive_assumes1_plant0': ('adaptive', {'plant.command_delay_samples': 0,
                                              'controller.delay_samples': 1} | _FLAT),
    'classic_assumes1_plant2': ('classic', {'plant.command_delay_samples': 2,
                                            'controller.delay_samples': 1}),
    'shtessel_delay1': ('shtessel', {'plant.command_delay_samples': 1}),
}


@pytest.mark.parametrize('name', sorted(DELAY_CASES))
def test_delayed_loop_is_bit_identical_to_its_stored_digests(name):
    """The law with its predictor and detector (matched delays, a mismatch followed from
    the echo), the swarm on the law's prediction: bit for bit the digests recorded from the
    step-by-step code, before the law's, the plant's and the swarm's samples became one
    compiled call each."""
    gold = json.loads((LG.GOLDEN.parent / 'delay_golden.json').read_text())[name]
    ctrl, sets = DELAY_CASES[name]
    cfg = batch.session_config('paper', ctrl, 'none', 8.0, 0, sets=sets)
    got = LG.trace_digest(batch.run(cfg)[0])
    assert {f: got[f] for f in LG.FIELDS} == {f: gold[f] for f in LG.FIELDS}, name


def _told_loop(plant_delay: int, told_at: int | None, follow: bool, n=600):
    """The reduced loop on a plant with ``plant_delay``; the controller is built for 0 and
    told the plant side's delay at step ``told_at`` (None: built with it)."""
    p = replace(ModelParams().without_friction(), g=1e-9)
    plant = Plant(p, q0=(0.5 - 2e-4, 0.7 + 1e-4), command_delay=plant_delay)
    ctrl = SuperTwistingController(p, mode='classic', gains=(40.0, 30.0, 1e-9, 1e-9),
                                   discretization='semi_implicit',
                                   delay_samples=plant_delay if told_at is None else 0,
                                   follow_delay=follow)
    ref = np.array([[0.5, 0.7], [0.0, 0.0], [0.0, 0.0]])
    u = np.empty((n, 2))
    echo = None
    for k in range(n):
        if k == told_at:
            ctrl.assume_delay(plant_delay)
        q, qd = plant.measure()
        u[k] = ctrl.step(q, qd, ref, echo).u
        echo = plant.step(u[k])
    return u, ctrl


@pytest.mark.parametrize('plant_delay', [1, 2])
@pytest.mark.parametrize('follow', [True, False])
def test_a_delay_told_before_the_first_step_is_as_if_built_with_it(plant_delay, follow):
    built, c0 = _told_loop(plant_delay, None, follow)
    told, c1 = _told_loop(plant_delay, 0, follow)
    np.testing.assert_array_equal(told, built)             # bit for bit
    assert c1.assumed_delay == c1.delay_samples == plant_delay
    assert c1.detector is None or c1.detector.switches == 0


@pytest.mark.parametrize('follow', [True, False])
def test_a_delay_told_after_the_start_is_followed_from_there(follow):
    """Told two samples in (the plant side's declaration came after its first state):
    the loop settles as the matched one; never told (and not measuring) it does not."""
    built, _ = _told_loop(1, None, follow)
    told, c = _told_loop(1, 2, follow)
    assert c.assumed_delay == c.delay_samples == 1
    assert c.detector is None or c.detector.switches == 0      # told, not measured
    assert np.abs(told[-50:] - built[-50:]).max() < 1e-6
    if not follow:
        never, _ = _told_loop(1, 10**9, False)
        assert np.abs(never[-50:] - built[-50:]).max() > 1e-3


def test_a_bad_told_delay_is_refused():
    c = SuperTwistingController(ModelParams())
    for bad in (3, -1, True, 1.5):
        with pytest.raises(ValueError, match='delay'):
            c.assume_delay(bad)
    assert c.delay_samples == c.assumed_delay == 0 and c.predictor is None


def test_the_gains_rate_grows_with_the_delay_and_the_swarm_uses_it():
    """Delay 2, across the resistive edge at 20 s: the swarm's steps stay within
    ``rate_limit (1 + delay_rate_scale 2)`` of the last gains; with the default scale (1)
    it takes steps the undelayed limit (0.2) would refuse, with scale 0 it keeps 0.2; the
    edge's peak error falls with the faster gains."""
    peaks = {}
    for scale in (1.0, 0.0):
        cfg = batch.session_config('paper', 'adaptive', 'none', 21.0, 0, sets={
            'plant.command_delay_samples': 2, 'gains.delay_rate_scale': scale})
        tr, _ = batch.run(cfg)
        step = np.abs(np.diff(tr.gains, axis=0)).max(axis=0)
        limit = 0.2 * (1 + 2 * scale)
        assert np.all(step <= limit * (1 + 1e-9)), (scale, step)
        b = factory.gain_bounds(cfg)
        assert all(b.rate_violation(tr.gains[k - 1], tr.gains[k], 2) is None
                   for k in range(1, len(tr.gains)))
        assert (step.max() > 0.2 * (1 + 1e-6)) == bool(scale), (scale, step)
        peaks[scale] = float(np.abs(tr.e[tr.t >= 20.0, 0]).max())
    assert peaks[1.0] < 0.9 * peaks[0.0], peaks
