"""The excitation scenario: its Fourier reference and the design in config/scenario_excitation.yaml."""
import math

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose

from ulel_ident import excitation as E
from ulel_session import config as C
from ulel_session import factory
from ulel_session.batch import session_config
from ulel_sim.model import ModelParams
from ulel_sim.scenarios import Fourier, fourier, make_scenario, paper_reference
from ulel_sim.wearer import Subject, with_wearer

YAML = C.config_dir() / 'scenario_excitation.yaml'


def yaml_series():
    f = yaml.safe_load(YAML.read_text())['reference_generator']['ros__parameters'][
        'scenario']['fourier']
    return f, Fourier(period=f['period'], ramp_time=f['ramp_time'], offset=tuple(f['offset']),
                      sin=(tuple(f['sin_shoulder']), tuple(f['sin_elbow'])),
                      cos=(tuple(f['cos_shoulder']), tuple(f['cos_elbow'])))


@pytest.mark.parametrize('ramp', [0.0, 3.0])
def test_fourier_derivatives_are_consistent(ramp):
    rng = np.random.default_rng(4)
    sc, cc = rng.normal(0, 0.1, (2, 4)), rng.normal(0, 0.1, (2, 4))
    t = np.linspace(0.01, 12.0, 2000)
    h = 1e-5
    q, qd, qdd = fourier(t, (0.3, 1.0), sc, cc, 7.0, ramp)
    qp, qdp, _ = fourier(t + h, (0.3, 1.0), sc, cc, 7.0, ramp)
    qm, qdm, _ = fourier(t - h, (0.3, 1.0), sc, cc, 7.0, ramp)
    assert_allclose((qp - qm) / (2 * h), qd, atol=1e-7)
    assert_allclose((qdp - qdm) / (2 * h), qdd, atol=1e-6)
    # periodic once the ramp is over, and at rest on the offset at t = 0 with a ramp
    late = t[t > ramp]
    assert_allclose(fourier(late, (0.3, 1.0), sc, cc, 7.0, ramp)[0],
                    fourier(late + 7.0, (0.3, 1.0), sc, cc, 7.0, ramp)[0], atol=1e-12)
    q0, qd0, _ = fourier(0.0, (0.3, 1.0), sc, cc, 7.0, ramp)
    if ramp:
        assert_allclose(q0, [0.3, 1.0], atol=0)
        assert_allclose(qd0, [0.0, 0.0], atol=0)


def test_the_excitation_profile_runs_the_yaml_series():
    cfg = session_config('excitation', 'classic', 'none')
    scn = factory.scenario(cfg)
    _, series = yaml_series()
    assert scn.name == 'excitation' and scn.disturbance_profile == 'none'
    for t in (0.0, 2.5, 7.3, 31.0):
        assert_allclose(scn.reference_rows(t), np.array(series(t)), rtol=0, atol=1e-15)
    assert not np.any(scn.disturbance(np.linspace(0, 60, 100)))


def test_yaml_design_meets_its_constraints_and_beats_a_plain_sinusoid():
    f, series = yaml_series()
    exo = ModelParams()
    heavy = with_wearer(exo, Subject('subject_2', 95.0, 1.88))
    d = E.FourierDesign()
    x = np.concatenate([f['offset'], f['sin_shoulder'], f['sin_elbow'], f['cos_shoulder'],
                        f['cos_elbow']])
    # active constraints sit on their bound; the file rounds the coefficients to 1e-6 rad
    assert np.min(E.violations(x, d, [exo, heavy])) >= -1e-4
    t = np.linspace(0.0, f['period'], 500, endpoint=False)
    cond = E.condition_of(*fourier(t, f['offset'], series.sin, series.cos, f['period']), exo)
    q = fourier(t, f['offset'], series.sin, series.cos, f['period'])[0]
    amp = 0.5 * (q.max(axis=1) - q.min(axis=1))
    plain = E.plain_sinusoid_condition(0.5 * (q.max(axis=1) + q.min(axis=1)), amp,
                                       f['period'], exo)
    paper = E.condition_of(*paper_reference(np.linspace(0, 100, 2500)), exo)
    assert cond < 10.0 < 100 * cond < min(plain, paper)
    # the figures the file's header states
    assert f'condition number over one period: {cond:.3g}' in YAML.read_text()


def test_optimise_improves_a_start_within_the_constraints():
    exo = ModelParams()
    d = E.FourierDesign(harmonics=2, samples=200)
    res = E.optimise(d, [exo], seed=1, starts=1, maxiter=30)
    x = np.concatenate([res['offset'], np.ravel(res['sin']), np.ravel(res['cos'])])
    assert np.min(E.violations(x, d, [exo])) >= -1e-6
    assert math.isfinite(res['condition']) and res['condition'] < 100.0


def test_bad_series_are_refused():
    with pytest.raises(ValueError, match='common length'):
        make_scenario('excitation', {'fourier': {'sin': [[0.1], [0.1, 0.2]]}})
    with pytest.raises(ValueError, match='period'):
        make_scenario('excitation', {'fourier': {'period': 0.0}})
