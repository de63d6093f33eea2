"""Identification of the base parameters from sessions, ``ulel-identify``, and the identified
model in the controller and the PSO.

Sessions are the batch loop of the excitation scenario (classic controller, 60 s): exact
measurements, and the plant's encoder quantisation (1024 lines x 4 x 100:1) with velocity
noise of 0.01 rad/s for three seeds.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose

from ulel_ident import identify as I
from ulel_ident import regressor as reg
from ulel_session import batch
from ulel_session import config as C
from ulel_session import factory
from ulel_session import identify_cli
from ulel_sim import model as mdl

NOISY = {'plant.encoder_counts': 4096 * 100 * 4, 'plant.velocity_noise_std': 0.01}
SEEDS = (0, 1, 2)
INFO = {'dt': 0.004, 'torque_limit': [40.0, 20.0]}


def _cfg(seed=0, sets=None, duration=60.0, scenario='excitation', extra_files=()):
    return batch.session_config(scenario, 'classic', 'none', duration=duration, seed=seed,
                                sets=sets, extra_files=extra_files)


@pytest.fixture(scope='module')
def runs():
    out = {'exact': (_cfg(), batch.run(_cfg())[0])}
    for s in SEEDS:
        cfg = _cfg(s, NOISY)
        out[s] = (cfg, batch.run(cfg)[0])
    return out


def _samples(trace, name='session'):
    return identify_cli.samples_of(trace, INFO, name)


def _truth(cfg):
    return reg.base_parameters(factory.plant_params(cfg))


def _rel(theta, truth):
    """Relative error, MY1 (0 for these links) relative to MX1R, the first moment of link 1."""
    scale = np.abs(truth).copy()
    scale[3] = abs(truth[2])
    return (np.asarray(theta) - truth) / scale


def _consts(cfg):
    m = factory.model_params(cfg)
    return m.l1, m.g, m.v_eps


def test_noise_free_recovery(runs):
    cfg, tr = runs['exact']
    f, _ = I.identify([_samples(tr)], _consts(cfg), method='momentum', cutoff_hz=None)
    rel = _rel(f.theta, _truth(cfg))
    assert np.max(np.abs(rel)) <= 1e-6, rel
    assert not f.violations and not f.constrained


@pytest.mark.parametrize('seed', SEEDS)
def test_recovery_with_noise_within_the_reported_std(runs, seed):
    cfg, tr = runs[seed]
    s = _samples(tr)
    cut = int(0.75 * len(s.q))
    f, _ = I.identify([s.part(0, cut)], _consts(cfg))
    truth = _truth(cfg)
    z = (f.theta - truth) / f.std
    assert np.all(np.abs(z) <= 3.0), z
    assert np.max(np.abs(_rel(f.theta, truth)[list(reg.INERTIAL)])) <= 0.02
    val = I.validate(I.rows_of(s.part(cut, len(s.q)), _consts(cfg), 'momentum', f.theta),
                     f.theta)
    for j in ('shoulder', 'elbow'):
        assert val[j]['rows'] > 20 and val[j]['percent'] <= 5.0, val


def test_noise_breaks_the_unfiltered_momentum_form(runs):
    # the filter is what makes the noisy case work: without it the velocity noise in the
    # momentum differences biases the inertia terms far beyond their reported spread
    cfg, tr = runs[0]
    f, _ = I.identify([_samples(tr)], _consts(cfg), method='momentum', cutoff_hz=None)
    assert np.max(np.abs((f.theta - _truth(cfg)) / f.std)) > 3.0


def test_derivative_form_on_noisy_data(runs):
    cfg, tr = runs[0]
    f, _ = I.identify([_samples(tr)], _consts(cfg), method='derivative')
    assert np.max(np.abs(_rel(f.theta, _truth(cfg))[list(reg.INERTIAL)])) <= 0.03


@pytest.mark.parametrize('order, wn', [(4, 4.0 / 125.0), (4, 8.0 / 125.0), (2, 0.3)])
def test_the_filters_are_scipys(order, wn):
    import scipy.signal as ss

    from ulel_ident import filters as flt
    b, a = flt.butter(order, wn)
    sb, sa = ss.butter(order, wn)
    assert_allclose(b, sb, rtol=1e-12, atol=0)
    assert_allclose(a, sa, rtol=1e-12, atol=1e-15)
    x = np.random.default_rng(order).normal(size=(2000, 2, 3)).cumsum(axis=0)
    assert_allclose(flt.filtfilt(b, a, x, axis=0), ss.filtfilt(sb, sa, x, axis=0),
                    rtol=0, atol=1e-10 * np.abs(x).max())

def test_constrained_solve_enforces_consistency():
    # a problem whose least-squares answer has negative dry friction and det M < 0
    rng = np.random.default_rng(5)
    y = rng.normal(size=(400, reg.N_BASE))
    bad = reg.base_parameters(mdl.ModelParams())
    bad[0] = 0.01                        # ZZ1R too small for positive definiteness
    bad[8] = -0.5
    tau = y @ bad + rng.normal(0, 1e-3, 400)
    assert reg.consistency_violations(bad, 0.2999)
    th = I.constrained_solve(y, tau, 0.2999, np.linalg.lstsq(y, tau, rcond=None)[0])
    assert reg.consistency_violations(th, 0.2999) == []
    assert th[8] >= 0.0 and reg.min_det_mass(th, 0.2999) > 0.0



def _drop(samples, fraction, seed):
    """``samples`` with runs of 1-20 consecutive samples missing (NaN), about ``fraction``
    of them, as a real-time recording that lost messages."""
    import copy
    out = copy.deepcopy(samples)
    rng = np.random.default_rng(seed)
    n = len(out.q)
    lost = np.zeros(n, dtype=bool)
    while lost.mean() < fraction:
        k = int(rng.integers(0, n - 20))
        lost[k:k + int(rng.integers(1, 21))] = True
    out.q[lost] = np.nan
    out.qd[lost] = np.nan
    out.tau[lost] = np.nan
    return out, lost


@pytest.mark.parametrize('method', ['momentum', 'derivative'])
def test_recovery_from_a_session_with_dropped_samples(runs, method):
    # 1 % of the samples lost in runs of up to 20 (about 15 gaps): an equation or a
    # difference never spans a gap, so the estimate stays within the goal's tolerances for
    # a real-time session (twice those of a complete one)
    cfg, tr = runs[0]
    s, lost = _drop(_samples(tr), 0.01, seed=3)
    f, prep = I.identify([s], _consts(cfg), method=method)
    assert prep.counts['missing'] == int(lost.sum())
    truth = _truth(cfg)
    assert np.all(np.abs((f.theta - truth) / f.std) <= 6.0), (f.theta - truth) / f.std
    assert np.max(np.abs(_rel(f.theta, truth)[list(reg.INERTIAL)])) <= 0.04


def test_gaps_filled_by_zeros_would_break_the_fit(runs):
    # the same session with the lost samples read as zeros (what a reader that does not
    # mark gaps would hand over): the fit is far off, so the test above tests the gaps
    cfg, tr = runs[0]
    s, lost = _drop(_samples(tr), 0.01, seed=3)
    for a in (s.q, s.qd, s.tau):
        a[lost] = 0.0
    f, _ = I.identify([s], _consts(cfg))
    assert np.max(np.abs(_rel(f.theta, _truth(cfg))[list(reg.INERTIAL)])) > 0.04

# ------------------------------------------------------------------ the command line

@pytest.fixture(scope='module')
def exact_bag(runs, tmp_path_factory):
    from ulel_session.batch_bag import write_trace_bag
    cfg, tr = runs['exact']
    d = tmp_path_factory.mktemp('exact') / 'bag'
    write_trace_bag(d, cfg, tr)
    return d


@pytest.fixture(scope='module')
def identified(exact_bag, tmp_path_factory):
    out = tmp_path_factory.mktemp('ident') / 'arm.yaml'
    rc = identify_cli.main([str(exact_bag), '--out', str(out), '--cutoff', '0', '--quiet'])
    assert rc == 0
    return out


def test_cli_writes_a_config_file_the_schema_accepts(identified, runs):
    cfg, _ = runs['exact']
    doc = yaml.safe_load(identified.read_text())['/**']['ros__parameters']
    assert doc['model']['source'] == 'identified'
    sec = doc['identified']
    assert len(sec['theta']) == reg.N_BASE and len(sec['std']) == reg.N_BASE
    assert sec['digests'].startswith('sha256:') and 'rows' in sec['fit']
    loaded = _cfg(extra_files=[identified])
    assert loaded['model']['source'] == 'identified'
    assert loaded['identified']['theta'] == sec['theta']            # round trip
    nominal = factory.nominal_params(loaded)
    assert_allclose(reg.base_parameters(nominal), sec['theta'], rtol=1e-12, atol=1e-15)
    assert np.max(np.abs(_rel(sec['theta'], _truth(cfg)))) <= 1e-6
    report = identified.with_suffix('.md').read_text()
    assert '| ZZ1R |' in report and 'arm.png' in report
    assert identified.with_suffix('.png').stat().st_size > 1000


@pytest.fixture
def heavy_file(identified, tmp_path):
    """The identified file with subject_2's base parameters (far from the empty exoskeleton's,
    so that a consumer still on the physical model fails the checks)."""
    from ulel_sim.wearer import Subject, with_wearer
    doc = yaml.safe_load(identified.read_text())
    theta = reg.base_parameters(with_wearer(mdl.ModelParams(), Subject('s2', 95.0, 1.88)))
    doc['/**']['ros__parameters']['identified']['theta'] = [float(x) for x in theta]
    out = tmp_path / 'heavy.yaml'
    out.write_text(yaml.safe_dump(doc))
    return out, theta


def _torque_of(p, q, qd, qdd):
    m = mdl.mass_matrix(p, q)
    return m @ qdd + np.array(mdl.bias_terms(p, q[0], q[1], qd[0], qd[1]))


def test_the_identified_model_is_the_nominal_model_of_controller_and_pso(heavy_file):
    path, theta = heavy_file
    cfg = _cfg(extra_files=[path])
    cfg_adaptive = batch.session_config('excitation', 'adaptive', 'none', extra_files=[path])
    q, qd, qdd = np.array([0.4, 1.1]), np.array([0.3, -0.7]), np.array([1.5, -2.0])
    want = reg.regressor(q, qd, qdd, 0.2999, 9.81, 0.01) @ theta
    for p in (batch.make_controller(cfg).p, batch.make_pso(cfg_adaptive).p):
        assert_allclose(_torque_of(p, q, qd, qdd), want, rtol=1e-12)
    # the physical model is far from it (so the check above can fail)
    phys = batch.make_controller(_cfg()).p
    assert np.max(np.abs(_torque_of(phys, q, qd, qdd) - want)) > 0.5


def test_a_node_started_with_the_file_uses_it(heavy_file, ros_context):
    from ulel_control.controller_node import StSmcController
    from ulel_pso.gain_server_node import PsoGainServer
    path, theta = heavy_file
    q, qd, qdd = np.array([0.9, 0.2]), np.array([-0.4, 0.8]), np.array([0.5, 3.0])
    want = reg.regressor(q, qd, qdd, 0.2999, 9.81, 0.01) @ theta
    for cls, ctrl, core in ((StSmcController, 'classic', 'ctrl'),
                            (PsoGainServer, 'adaptive', 'pso')):
        files = C.profile_files('excitation', 'none', ctrl) + [path]
        args = ['--ros-args'] + sum((['--params-file', str(f)] for f in files), [])
        node = cls(context=ros_context, cli_args=args)
        try:
            assert node.cfg['model']['source'] == 'identified'
            assert_allclose(_torque_of(getattr(node, core).p, q, qd, qdd), want, rtol=1e-12)
        finally:
            node.destroy_node()


def test_a_session_recorded_with_it_carries_its_provenance(identified, tmp_path):
    from ulel_session.bag import BagReader
    from ulel_session.bag_trace import session_info
    from ulel_session.batch_bag import write_trace_bag
    cfg = _cfg(duration=1.0, extra_files=[identified])
    tr, _ = batch.run(cfg)
    write_trace_bag(tmp_path / 'bag', cfg, tr)
    info = session_info(BagReader(str(tmp_path / 'bag')))
    sec = yaml.safe_load(identified.read_text())['/**']['ros__parameters']['identified']
    nm = info['nominal_model']
    assert nm['source'] == 'identified'
    assert nm['theta'] == sec['theta'] and nm['digests'] == sec['digests']
    assert nm['sessions'] == sec['sessions'] and nm['date'] == sec['date']
    json.dumps(info)


# ------------------------------------------------------------------ refused inputs

def _refused(tmp_path, capsys, bag, why):
    out = tmp_path / 'out' / 'arm.yaml'
    rc = identify_cli.main([str(bag), '--out', str(out), '--quiet'])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith('ulel-identify: error: '), err
    assert why in err, err
    assert not out.exists() and not out.with_suffix('.md').exists()
    return err


def _bag_of(tmp_path, cfg, tr, name='bag'):
    from ulel_session.batch_bag import write_trace_bag
    write_trace_bag(tmp_path / name, cfg, tr)
    return tmp_path / name


def test_too_short_is_refused(runs, tmp_path, capsys):
    cfg, tr = runs['exact']
    short = batch.run(_cfg(duration=4.0))[0]
    _refused(tmp_path, capsys, _bag_of(tmp_path, cfg, short), 'too short')


def test_no_excitation_is_refused(tmp_path, capsys):
    # the paper's reference without disturbance: two sinusoids, no excitation of gravity
    # and inertia apart (rank deficient up to noise)
    cfg = _cfg(duration=40.0, scenario='none')
    tr = batch.run(cfg)[0]
    _refused(tmp_path, capsys, _bag_of(tmp_path, cfg, tr), 'no excitation')


def test_only_safe_states_are_refused(runs, tmp_path, capsys):
    cfg, tr = runs['exact']
    import copy
    safe = copy.deepcopy(tr)
    safe.u_applied[:] = 0.0                 # the plant never applied the command
    _refused(tmp_path, capsys, _bag_of(tmp_path, cfg, safe), 'only safe states')


def test_mostly_saturated_is_refused(runs, tmp_path, capsys):
    cfg, tr = runs['exact']
    import copy
    sat = copy.deepcopy(tr)
    n = len(sat.t)
    sat.u[: int(0.6 * n)] = [40.0, 20.0]
    sat.u_applied[: int(0.6 * n)] = [40.0, 20.0]
    _refused(tmp_path, capsys, _bag_of(tmp_path, cfg, sat), 'mostly saturated')


def test_not_a_session_is_refused(tmp_path, capsys):
    (tmp_path / 'empty').mkdir()
    _refused(tmp_path, capsys, tmp_path / 'empty', 'not a bag')


def test_a_short_bag_is_completed_from_the_plant_record(runs, tmp_path, capsys):
    # the recorder stopped after 12 s of a 60 s session (too short on its own); the plant's
    # record beside the bag has every sample, and 2 s of them in a safe state (zero torque,
    # which the record's mode tells: the controller's command is not in the bag there)
    import dataclasses

    from ulel_sim import plant_record as R
    from ulel_sim.supervisor import Mode
    cfg, tr = runs[0]
    n = len(tr.t)
    cut = 3000
    short = dataclasses.replace(tr, **{f.name: getattr(tr, f.name)[:cut]
                                       for f in dataclasses.fields(tr)
                                       if isinstance(getattr(tr, f.name), np.ndarray)
                                       and getattr(tr, f.name).shape[:1] == (n,)})
    sess = tmp_path / 'sess'
    _bag_of(sess, cfg, short, name='bag')
    rec = R.PlantRecord(sess / R.FILE_NAME, 0.004, n)
    safe = np.zeros(n, dtype=bool)
    safe[9000:9500] = True
    for k in range(n):
        u = np.zeros(2) if safe[k] else tr.u_applied[k]
        rec.add(k, tr.q[k], tr.qd[k], (k, tr.u[k]), u,
                Mode.WATCHDOG_SAFE if safe[k] else Mode.RUNNING)
    rec.close()
    out = tmp_path / 'arm.yaml'
    assert identify_cli.main([str(sess), '--out', str(out), '--quiet']) == 0
    text = capsys.readouterr().out
    assert 'bag + plant record' in text and f'{n - cut} of {n} samples' in text, text
    sec = yaml.safe_load(out.read_text())['/**']['ros__parameters']['identified']
    assert 'plant record' in sec['fit']
    rel = _rel(sec['theta'], _truth(cfg))
    assert np.max(np.abs(rel[list(reg.INERTIAL)])) <= 0.02, rel
    # without the record's modes the zero torque of the safe samples would enter the fit
    s = identify_cli.samples_of(*_merged(sess), 'sess')
    assert not s.safe[9000:9500].any()
    s.tau[safe] = 0.0
    f, _ = I.identify([s], _consts(cfg))
    assert np.max(np.abs(_rel(f.theta, _truth(cfg))[list(reg.INERTIAL)])) > 0.02


def _merged(sess):
    from ulel_session import analyze_cli
    _, tr, info = analyze_cli.load(sess)
    return tr, info
