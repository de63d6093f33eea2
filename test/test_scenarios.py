"""Exercises: Eq. 16 reference, Eq. 15 disturbance, reaching, multisine, by name."""
import math

import numpy as np
import pytest

from ulel_sim import scenarios as sc
from ulel_sim.scenarios import (MultiSine, Reaching, make_scenario, paper_disturbance,
                                paper_reference, phase_masks)

PI = math.pi
TIMES = [0.0, 20.0, 25.004, 40.0, 59.996, 60.0, 79.996, 80.0, 90.0]


def eq16(t):
    return (PI / 10 * math.sin(0.5 * t - PI / 2) + PI / 6,
            PI / 10 * math.sin(0.7 * t + PI / 2) + PI / 6)


def eq15(t):
    if 20.0 <= t <= 40.0:
        return (-5 * math.sin(0.5 * t - PI / 2), -2 * math.sin(0.7 * t + PI / 2))
    if 60.0 <= t <= 80.0:
        return (5 * math.sin(0.5 * t - PI / 2), 2 * math.sin(0.7 * t + PI / 2))
    return (0.0, 0.0)


@pytest.mark.parametrize('t', TIMES)
def test_eq16_reference_at_sample_times(t):
    q, _, _ = paper_reference(t)
    np.testing.assert_allclose(q, eq16(t), rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize('t', TIMES)
def test_eq15_disturbance_at_sample_times(t):
    np.testing.assert_allclose(paper_disturbance(t), eq15(t), rtol=1e-14, atol=1e-15)


def test_eq15_eq16_on_the_sample_grid_and_known_values():
    # the batch loop asks at t_k = k dt: the same numbers as the formulas, vectorised
    dt = 0.004
    k = np.array([0, 5000, 6251, 10000, 14999, 15000, 19999, 20000, 22500])
    t = k * dt
    np.testing.assert_allclose(t, TIMES, rtol=1e-15)
    q, _, _ = paper_reference(t)
    d = paper_disturbance(t)
    np.testing.assert_allclose(q.T, [eq16(x) for x in t], rtol=1e-14)
    np.testing.assert_allclose(d.T, [eq15(x) for x in t], rtol=1e-14, atol=1e-15)
    # hand values: t = 0 gives q_d = (pi/6 - pi/10, pi/6 + pi/10), no disturbance
    np.testing.assert_allclose(q[:, 0], [PI / 6 - PI / 10, PI / 6 + PI / 10], rtol=1e-15)
    # t = 20: d1 = -5 sin(10 - pi/2) = 5 cos 10, d2 = -2 sin(14 + pi/2) = -2 cos 14
    np.testing.assert_allclose(d[:, 1], [5 * math.cos(10.0), -2 * math.cos(14.0)],
                               rtol=1e-13)
    # 59.996 and 90 are outside both windows, 60 and 80 inside the assistive one
    np.testing.assert_array_equal(d[:, 4], [0.0, 0.0])
    np.testing.assert_array_equal(d[:, 8], [0.0, 0.0])
    np.testing.assert_allclose(d[:, 5], [5 * math.sin(30 - PI / 2), 2 * math.sin(42 + PI / 2)],
                               rtol=1e-13)


def test_disturbance_amplitudes_and_phase_masks():
    t = np.array([10.0, 30.0, 70.0])
    np.testing.assert_allclose(paper_disturbance(t, (1.0, 3.0)),
                               np.array(paper_disturbance(t)) * [[0.2], [1.5]], rtol=1e-14)
    m = phase_masks(np.array([19.996, 20.0, 40.0, 40.004, 60.0, 80.0, 80.004]))
    np.testing.assert_array_equal(m['resistive'], [0, 1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(m['assistive'], [0, 0, 0, 0, 1, 1, 0])
    np.testing.assert_array_equal(m['passive'], [1, 0, 0, 1, 0, 0, 1])


def _check_derivatives(ref, times, h=1e-5, rtol=1e-6, atol=1e-7):
    t = np.asarray(times, dtype=float)
    q, qd, qdd = ref(t)
    qp, qdp, _ = ref(t + h)
    qm, qdm, _ = ref(t - h)
    np.testing.assert_allclose(qd, (qp - qm) / (2 * h), rtol=rtol, atol=atol)
    np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), rtol=rtol, atol=atol)
    assert q.shape == qd.shape == qdd.shape == (2,) + t.shape


def test_paper_reference_derivatives_by_finite_differences():
    _check_derivatives(paper_reference, np.linspace(0.1, 99.9, 97))
    _, qd, qdd = paper_reference(3.0)
    np.testing.assert_allclose(qd, [PI / 20 * math.cos(1.5 - PI / 2),
                                    0.07 * PI * math.cos(2.1 + PI / 2)], rtol=1e-14)
    np.testing.assert_allclose(qdd, [-PI / 40 * math.sin(1.5 - PI / 2),
                                     -0.049 * PI * math.sin(2.1 + PI / 2)], rtol=1e-14)


def test_reaching_minimum_jerk():
    r = Reaching(start=(0.2, 0.5), goal=(1.0, 1.5), move_time=2.0, hold_time=1.0)
    # derivatives away from the kinks at the ends of each move
    _check_derivatives(r, np.concatenate([np.linspace(0.05, 1.95, 20),
                                          np.linspace(3.05, 4.95, 20)]))
    # endpoints: at rest, zero acceleration, at start / goal
    for t, where in ((0.0, r.start), (2.0, r.goal), (2.5, r.goal), (3.0, r.goal),
                     (5.0, r.start), (6.0, r.start)):
        q, qd, qdd = r(t)
        np.testing.assert_allclose(q, where, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(qd, 0.0, atol=1e-12)
        np.testing.assert_allclose(qdd, 0.0, atol=1e-12)
    # mid-move: half way, peak speed 15/8 * distance / move_time, no acceleration
    q, qd, qdd = r(1.0)
    np.testing.assert_allclose(q, [0.6, 1.0], rtol=1e-12)
    np.testing.assert_allclose(qd, [15 / 8 * 0.8 / 2.0, 15 / 8 * 1.0 / 2.0], rtol=1e-12)
    np.testing.assert_allclose(qdd, 0.0, atol=1e-12)
    # the way back mirrors the way out; the whole thing repeats with period 6 s
    np.testing.assert_allclose(r(4.0)[0], [0.6, 1.0], rtol=1e-12)
    np.testing.assert_allclose(r(4.0)[1], -r(1.0)[1], rtol=1e-12)
    np.testing.assert_allclose(r(np.array([0.7, 6.7, 12.7]))[0],
                               np.repeat(np.asarray(r(0.7)[0])[:, None], 3, axis=1),
                               rtol=1e-12)
    with pytest.raises(ValueError, match=r'scenario\.reaching\.move_time must be > 0'):
        Reaching(move_time=0.0)


def test_multisine_values_and_derivatives():
    m = MultiSine()
    _check_derivatives(m, np.linspace(0.0, 30.0, 61))
    t = 1.3
    want = [m.offset[j] + sum(a * math.sin(2 * PI * f * t + ph) for a, f, ph in
                              zip(m.amplitudes[j], m.frequencies[j], m.phases[j]))
            for j in range(2)]
    np.testing.assert_allclose(m(t)[0], want, rtol=1e-14)


def test_paper_and_paper_torque_same_numbers_different_units():
    a = make_scenario('paper')
    b = make_scenario('paper_torque')
    assert (a.disturbance_kind, a.disturbance_unit) == ('acceleration', 'rad/s^2')
    assert (b.disturbance_kind, b.disturbance_unit) == ('torque', 'N m')
    t = np.linspace(0, 100, 2001)
    np.testing.assert_array_equal(a.disturbance(t), b.disturbance(t))
    np.testing.assert_array_equal(a.reference(t)[0], b.reference(t)[0])


def test_named_scenarios():
    t = np.linspace(0, 100, 501)
    none = make_scenario('none')
    np.testing.assert_array_equal(none.disturbance(t), np.zeros((2, 501)))
    np.testing.assert_array_equal(none.reference(t)[0], paper_reference(t)[0])
    reach = make_scenario('reaching', {'reaching': {'goal': [1.0, 1.2], 'move_time': 1.5}})
    np.testing.assert_allclose(reach.reference(1.5)[0], [1.0, 1.2], rtol=1e-12)
    np.testing.assert_array_equal(reach.disturbance(t), np.zeros((2, 501)))
    ms = make_scenario('multisine', {'disturbance': 'paper'})
    np.testing.assert_array_equal(ms.disturbance(t), paper_disturbance(t))
    np.testing.assert_allclose(ms.reference(2.0)[0], MultiSine()(2.0)[0], rtol=1e-15)
    amp = make_scenario('paper', {'disturbance_amplitude': [1.0, 0.5]})
    np.testing.assert_allclose(amp.disturbance(30.0), paper_disturbance(30.0, (1.0, 0.5)))
    assert set(sc.SCENARIOS) == {'paper', 'paper_torque', 'none', 'reaching', 'multisine',
                                 'excitation'}


def test_unknown_scenario_names_raise_with_the_known_list():
    with pytest.raises(ValueError, match=r"scenario: unknown scenario 'papr' \(known: paper, "
                                         r"paper_torque, none, reaching, multisine, excitation\)"):
        make_scenario('papr')
    with pytest.raises(ValueError, match=r"scenario\.reference: unknown reference 'spiral' "
                                         r"\(known: paper, reaching, multisine, fourier\)"):
        make_scenario('paper', {'reference': 'spiral'})
    with pytest.raises(ValueError, match=r"scenario\.disturbance: unknown profile 'storm' "
                                         r"\(known: paper, none\)"):
        make_scenario('paper', {'disturbance': 'storm'})
    with pytest.raises(ValueError, match=r"scenario\.disturbance_kind: must be 'acceleration'"):
        make_scenario('paper', {'disturbance_kind': 'force'})
    with pytest.raises(ValueError, match=r'scenario\.disturbance_amplitude: two finite'):
        make_scenario('paper', {'disturbance_amplitude': [1.0, float('nan')]})
    with pytest.raises(ValueError, match=r'scenario\.colour: unknown scenario setting'):
        make_scenario('paper', {'colour': 'red'})
