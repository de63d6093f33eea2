"""ulel-batch: one session of the pure cores in a plain loop, its summary, and --sweep."""
import json
import math

import numpy as np
import pytest

from ulel_session import analysis, batch
from ulel_session import config as C
from ulel_session import factory
from ulel_sim.scenarios import phase_masks

JOINT_FIGURES = ('rms_e', 'rms_e_dot', 'max_abs_e', 'rms_u', 'tv_u')
PHASE_FIGURES = ('rms_e', 'rms_e_dot', 'max_abs_e')


def run_main(tmp_path, capsys, name, argv):
    path = tmp_path / f'{name}.json'
    assert batch.main(argv + ['--json', str(path)]) == 0
    capsys.readouterr()
    return json.loads(path.read_text())


def strip_wall(d):
    return {k: v for k, v in d.items() if k != 'wall_time_s'}


# --------------------------------------------------------------------------- one session

@pytest.fixture(scope='module')
def adaptive_2s(tmp_path_factory):
    cfg = batch.session_config('paper', 'adaptive', 'none', duration=2.0, seed=4)
    tr, wall = batch.run(cfg)
    return cfg, tr, wall


def test_summary_has_the_promised_keys(tmp_path, capsys):
    s = run_main(tmp_path, capsys, 'a', ['--controller', 'adaptive', '--duration', '2',
                                         '--seed', '1'])
    assert s['steps'] == 500
    assert isinstance(s['wall_time_s'], float) and s['wall_time_s'] > 0
    assert s['joints'] == ['shoulder', 'elbow']
    for f in JOINT_FIGURES:
        assert len(s[f]) == 2 and all(isinstance(x, float) and math.isfinite(x) for x in s[f]), f
    assert set(s['gains_final']) == {'K1_1', 'K1_2', 'K2_1', 'K2_2'}
    assert set(s['phases']) == {'passive', 'resistive', 'assistive'}
    for ph in s['phases'].values():
        for f in PHASE_FIGURES:
            assert len(ph[f]) == 2
    # 2 s lie in the passive phase only; empty phases are null, not NaN, in the JSON
    assert s['phases']['passive']['steps'] == 500
    assert s['phases']['resistive']['steps'] == 0
    assert s['phases']['resistive']['rms_e'] == [None, None]
    np.testing.assert_allclose(s['phases']['passive']['rms_e'], s['rms_e'], rtol=1e-15)
    assert (s['controller'], s['scenario'], s['subject'], s['seed']) == \
        ('adaptive', 'paper', 'none', 1)


def test_same_seed_same_json_bit_for_bit(tmp_path, capsys):
    argv = ['--controller', 'adaptive', '--duration', '1', '--subject', 'subject_1']
    a = run_main(tmp_path, capsys, 'a', argv + ['--seed', '3'])
    b = run_main(tmp_path, capsys, 'b', argv + ['--seed', '3'])
    c = run_main(tmp_path, capsys, 'c', argv + ['--seed', '4'])
    assert json.dumps(strip_wall(a), sort_keys=True) == json.dumps(strip_wall(b), sort_keys=True)
    assert strip_wall(a) != strip_wall(c)
    assert a['gains_final'] != c['gains_final']


def test_trace_is_consistent(adaptive_2s):
    cfg, tr, _ = adaptive_2s
    n = 500
    assert tr.q.shape == (n, 2) and tr.ref.shape == (n, 3, 2) and tr.gains.shape == (n, 4)
    np.testing.assert_allclose(tr.t, np.arange(n) * 0.004, rtol=1e-15)
    np.testing.assert_array_equal(tr.e, tr.ref[:, 0] - tr.q)
    np.testing.assert_array_equal(tr.e_dot, tr.ref[:, 1] - tr.qd)
    lam = cfg['controller']['lambda']
    np.testing.assert_allclose(tr.s, tr.e_dot + lam * tr.e, rtol=1e-12, atol=1e-15)
    lim = np.array(cfg['plant']['torque_limit'])
    assert np.all(np.abs(tr.u_applied) <= lim)
    # starts on the reference (q0 empty), at rest
    np.testing.assert_array_equal(tr.q[0], tr.ref[0, 0])
    # every applied gain vector is feasible and within the rate limit of the one before
    b = factory.gain_bounds(cfg)
    for k in range(n):
        assert b.violation(tr.gains[k]) is None
    for k in range(1, n):
        assert b.rate_violation(tr.gains[k - 1], tr.gains[k]) is None
    # gains(k+1) = project(gains(k) + G(k)): the PSO's output is what the controller applies
    assert np.all(np.isfinite(tr.cost))
    for k in range(n - 1):
        np.testing.assert_array_equal(
            tr.gains[k + 1], b.project(tr.gains[k] + tr.increment[k], previous=tr.gains[k]))
    # summary figures by hand from the trace
    s = batch.summary_of(cfg, tr, 0.0)
    np.testing.assert_allclose(s['rms_e'], np.sqrt(np.mean(tr.e ** 2, axis=0)), rtol=1e-14)
    np.testing.assert_allclose(s['tv_u'], np.abs(np.diff(tr.u_applied, axis=0)).sum(axis=0),
                               rtol=1e-14)
    np.testing.assert_allclose(list(s['gains_final'].values()), tr.gains[-1], rtol=0)


def test_progress_callback_every_2500_steps():
    cfg = batch.session_config('paper', 'classic', 'none', duration=21.0, seed=0)
    calls = []
    tr, _ = batch.run(cfg, progress=lambda k, n: calls.append((k, n)))
    assert calls == [(0, 5250), (2500, 5250), (5000, 5250)]
    # the resistive window has begun: the disturbance is in the trace from t = 20 s
    k20 = 5000
    np.testing.assert_array_equal(tr.d[:k20], 0.0)
    assert np.all(np.abs(tr.d[k20:]).max(axis=0) > 0)


@pytest.mark.parametrize('controller', ['classic', 'shtessel'])
def test_other_controllers_run_and_track(controller):
    cfg = batch.session_config('paper', controller, 'none', duration=2.0, seed=0)
    tr, _ = batch.run(cfg)
    assert np.all(np.isfinite(tr.q))
    assert np.max(np.abs(tr.e)) < 0.05
    assert np.all(np.isnan(tr.cost))              # no PSO outside adaptive mode
    if controller == 'classic':
        np.testing.assert_array_equal(tr.gains, np.tile([6.0, 4.0, 6.0, 4.0], (500, 1)))


# --------------------------------------------------------------------------- analysis

def test_phase_figures_by_hand():
    dt = 0.004
    t = np.arange(25000) * dt
    m = phase_masks(t)
    e = np.zeros((len(t), 2))
    e[m['passive']] = [0.5, -0.25]
    e[m['resistive']] = [1.0, 2.0]
    e[m['assistive']] = [-3.0, 4.0]
    ed = 2 * e
    u = np.zeros((len(t), 2))
    u[::2] = [1.0, -1.0]                           # alternating: tv = (N - 1) * 1
    g = np.tile([1.0, 2.0, 3.0, 4.0], (len(t), 1))
    s = analysis.summarize(t, e, ed, u, g, wall_time_s=1.5)
    p = s['phases']
    np.testing.assert_allclose(p['passive']['rms_e'], [0.5, 0.25], rtol=1e-14)
    np.testing.assert_allclose(p['resistive']['rms_e'], [1.0, 2.0], rtol=1e-14)
    np.testing.assert_allclose(p['assistive']['max_abs_e'], [3.0, 4.0], rtol=1e-14)
    np.testing.assert_allclose(p['assistive']['rms_e_dot'], [6.0, 8.0], rtol=1e-14)
    assert p['resistive']['steps'] == 5001 and p['assistive']['steps'] == 5001
    assert p['passive']['steps'] == 25000 - 10002
    np.testing.assert_allclose(s['tv_u'], [len(t) - 1, len(t) - 1], rtol=1e-14)
    np.testing.assert_allclose(s['rms_u'], [math.sqrt(0.5)] * 2, rtol=1e-14)
    n_p, n_r, n_a = 25000 - 10002, 5001, 5001
    want = math.sqrt((n_p * 0.25 + n_r * 1.0 + n_a * 9.0) / 25000)
    np.testing.assert_allclose(s['rms_e'][0], want, rtol=1e-13)
    assert s['gains_final'] == {'K1_1': 1.0, 'K1_2': 2.0, 'K2_1': 3.0, 'K2_2': 4.0}
    assert s['gain_convergence_time_s'] == 0.0
    assert s['wall_time_s'] == 1.5
    text = analysis.to_json({'x': float('nan'), 'y': [np.float64(1.0), float('inf')]})
    assert json.loads(text) == {'x': None, 'y': [1.0, None]}


def test_gain_convergence_time():
    t = np.arange(10) * 1.0
    g = np.tile([10.0, 10.0, 10.0, 10.0], (10, 1))
    g[:4, 2] = [1.0, 5.0, 9.0, 9.4]                # inside 5 % of 10 from t = 4 on
    assert analysis.gain_convergence_time(t, g) == 4.0
    assert analysis.gain_convergence_time(t, np.empty((0, 4))) is None


# --------------------------------------------------------------------------- sweep

def test_sweep_workers_are_not_forks_of_the_caller(monkeypatch):
    """The local pool's workers come from a fork server, so a caller with other threads
    (a test process with rclpy's, a node) is never forked mid-state: each worker's parent
    is that server, not the caller, and the runs still give their summaries."""
    import concurrent.futures as cf
    import os
    import threading
    parents = []

    class Recording(cf.ProcessPoolExecutor):
        def shutdown(self, *a, **kw):
            for pid in list(self._processes or ()):
                with open(f'/proc/{pid}/stat') as f:        # field 4: the parent's pid
                    parents.append(int(f.read().rsplit(')', 1)[1].split()[1]))
            return super().shutdown(*a, **kw)

    monkeypatch.setattr(cf, 'ProcessPoolExecutor', Recording)
    stop = threading.Event()
    t = threading.Thread(target=stop.wait, daemon=True)      # the caller has a thread
    t.start()
    try:
        jobs = [dict(controller='classic', subject='none', seed=s, scenario='paper',
                     duration=0.2) for s in (0, 1)]
        out = batch.run_pool(jobs, jobs_n=2)
    finally:
        stop.set()
    assert len(out) == 2 and all(o is not None and 'rms_e' in o for o in out), out
    assert parents and os.getpid() not in parents, parents


def test_sweep_prints_a_table_and_writes_all_runs(tmp_path, capsys):
    path = tmp_path / 'sweep.json'
    rc = batch.main(['--sweep', '--controller', 'classic,adaptive', '--seed', '0,1',
                     '--duration', '1', '--jobs', '2', '--json', str(path)])
    assert rc == 0
    out = capsys.readouterr().out
    runs = json.loads(path.read_text())['runs']
    assert len(runs) == 4
    assert sorted((r['controller'], r['seed']) for r in runs) == \
        [('adaptive', 0), ('adaptive', 1), ('classic', 0), ('classic', 1)]
    for r in runs:
        assert r['steps'] == 250
        for f in JOINT_FIGURES:
            assert len(r[f]) == 2
    lines = [ln for ln in out.splitlines() if ln.strip()]
    header = lines[0]
    for f in JOINT_FIGURES:
        assert f in header
    rows = [ln for ln in lines[1:] if ln.split()[0] in ('classic', 'adaptive')]
    assert len(rows) == 2                          # one row per group, n = 2 each
    assert all(ln.split()[3] == '2' for ln in rows)
    # each run of the sweep is the same session as a single run with that seed
    single = run_main(tmp_path, capsys, 'single', ['--controller', 'adaptive', '--seed', '1',
                                                   '--duration', '1'])
    swept = next(r for r in runs if r['controller'] == 'adaptive' and r['seed'] == 1)
    assert single['rms_e'] == swept['rms_e'] and single['gains_final'] == swept['gains_final']
    # the table's mean is the mean of the runs
    classic_rms = [r['rms_e'][0] for r in runs if r['controller'] == 'classic']
    row = next(ln for ln in rows if ln.startswith('classic'))
    assert f'{np.mean(classic_rms):.4g}' in row


@pytest.mark.parametrize('mode', ['classic', 'adaptive'])
def test_streaming_run_gives_the_trace_summary_exactly(mode):
    # 12 s = 3000 samples: more than one accumulation chunk, and a partial last one
    cfg = batch.session_config('paper', mode, 'none', duration=12.0, seed=3)
    streamed, _ = batch.run_streaming(cfg)
    tr, wall = batch.run(cfg)
    whole = batch.summary_of(cfg, tr, wall)
    streamed.pop('wall_time_s')
    whole.pop('wall_time_s')
    assert json.dumps(streamed, sort_keys=True) == json.dumps(whole, sort_keys=True)


def test_missing_samples_are_left_out_not_propagated():
    # a real-time recording can miss samples: NaN rows must not turn the figures into NaN
    rng = np.random.default_rng(0)
    n = 3000
    t = np.arange(n) * 0.004
    e, ed, u = rng.normal(size=(n, 2)), rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    g = np.tile([6.0, 4.0, 6.0, 4.0], (n, 1))
    full = analysis.summarize(t, e, ed, u, g)
    gap = [5, 2600, n - 1]
    e2, ed2, u2, g2 = e.copy(), ed.copy(), u.copy(), g.copy()
    for a in (e2, ed2, u2, g2):
        a[gap] = np.nan
    s = analysis.summarize(t, e2, ed2, u2, g2)
    keep = np.setdiff1d(np.arange(n), gap)
    ref = analysis.summarize(t[keep], e[keep], ed[keep], u[keep], g[keep])
    assert s['missing_samples'] == 3 and full['missing_samples'] == 0
    for k in ('rms_e', 'rms_e_dot', 'max_abs_e', 'rms_u'):
        np.testing.assert_allclose(s[k], ref[k], rtol=1e-12, atol=0)
    assert np.all(np.isfinite(s['tv_u']))
    assert s['gains_final'] == full['gains_final']


# --------------------------------------------------------------------------- CLI rough edges

def _err(capsys):
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and err.startswith('ulel-batch: error:'), err
    assert 'Traceback' not in err
    return err


@pytest.fixture
def files(tmp_path):
    f = tmp_path / 'afile'
    f.write_text('x')
    bag = tmp_path / 'oldbag'
    bag.mkdir()
    (bag / 'metadata.yaml').write_text('x: 1\n')
    (tmp_path / 'x.mcap').write_bytes(b'\x89MCAP0\r\n' + bytes(range(256)))
    (tmp_path / 'bad.yaml').write_text('/**:\n  ros__parameters:\n    a: [1,\n')
    return tmp_path


@pytest.mark.parametrize('argv, needle', [
    (['--json', '{d}/afile/x.json'], 'afile is a file, not a folder'),
    (['--json', '{d}'], 'is a directory'),
    (['--out', '{d}/o.txt'], '.json'),
    (['--bag', '{d}/afile'], 'is a file'),
    (['--bag', '{d}/oldbag'], 'not empty'),
    (['--config', '{d}/x.mcap'], 'binary file'),
    (['--config', '{d}/missing.yaml'], 'no such file'),
    (['--config', '{d}/bad.yaml'], 'not valid YAML'),
    (['--initial-gains', '100,100,100,100'], 'not a feasible start'),
    (['--initial-gains', '1,2,3'], 'controller.initial_gains'),
    (['--scheduler', 'tcp://127.0.0.1:1'], 'only with --sweep'),
    (['--sweep', '--jobs', '0'], '--jobs'),
    (['--sweep', '--scheduler', 'tcp://127.0.0.1:1'], 'cannot connect'),
    (['--sweep', '--controller', 'classic', '--bag', '{d}/afile'], 'is a file'),
])
def test_cli_errors_one_line_exit_2_nothing_written(files, capsys, monkeypatch, argv,
                                                    needle):
    monkeypatch.setattr(batch, 'CONNECT_TIMEOUT', 1.0)      # nothing listens on port 1
    before = sorted(p.name for p in files.rglob('*'))
    argv = [a.replace('{d}', str(files)) for a in argv]
    assert batch.main(argv + ['--duration', '0.2']) == 2
    err = _err(capsys)
    assert needle in err, err
    assert sorted(p.name for p in files.rglob('*')) == before     # nothing half-written


def test_initial_gains_refused_names_the_bound_and_the_silent_result(capsys):
    assert batch.main(['--initial-gains', '100,100,100,100', '--duration', '0.1']) == 2
    err = _err(capsys)
    cfg = factory.load_config(C.profile_files('paper', 'none', 'adaptive'))
    fixed = ','.join(f'{x:.4g}' for x in factory.gain_bounds(cfg).project(np.full(4, 100.0)))
    assert fixed != '100,100,100,100'                 # the silent result really differs
    assert 'k2_max' in err and f'silently use {fixed}' in err, err
    # a feasible start is run as given
    assert batch.main(['--initial-gains', '20,20,12,8', '--duration', '0.1']) == 0
    s = json.loads(capsys.readouterr().out)
    assert s['initial_gains'] == [20.0, 20.0, 12.0, 8.0] and s['initial_gains_spec'] == '20,20,12,8'


def test_cli_subprocess_bad_yaml_is_one_line(files):
    import subprocess
    import sys
    r = subprocess.run([sys.executable, '-m', 'ulel_session.batch', '--config',
                        str(files / 'bad.yaml'), '--duration', '0.1'],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count('\n') == 1 and 'Traceback' not in r.stderr
    assert 'bad.yaml' in r.stderr and r.stdout == ''


def test_sweep_json_carries_settings_and_groups(tmp_path, capsys):
    path = tmp_path / 'sub' / 'sweep.json'
    assert batch.main(['--sweep', '--controller', 'classic,adaptive', '--seed', '0-2',
                       '--initial-gains', 'good;bad', '--duration', '0.3', '--jobs', '2',
                       '--out', str(path), '--set', 'pso.particles=8']) == 0
    err = capsys.readouterr().err
    assert 'sweep of 9 runs on local pool' in err and '9/9 runs done' in err
    doc = json.loads(path.read_text())
    assert doc['kind'] == 'ulel-sweep'
    assert doc['settings']['seeds'] == [0, 1, 2] and doc['settings']['set'] == {
        'pso.particles': 8}
    assert len(doc['runs']) == 3 + 6
    for r in doc['runs']:
        st = r['settings']
        assert st['duration'] == 0.3 and st['set'] == {'pso.particles': 8}
        assert (st['controller'], st['seed']) == (r['controller'], r['seed'])
    groups = {g['group']: g for g in doc['groups']}
    assert set(groups) == {'classic', 'adaptive/good', 'adaptive/bad'}
    bad = [r for r in doc['runs'] if r['initial_gains_spec'] == 'bad']
    g = groups['adaptive/bad']
    assert g['n'] == 3 and g['seeds'] == [0, 1, 2]
    np.testing.assert_allclose(g['mean']['rms_e'], np.mean([r['rms_e'] for r in bad], axis=0),
                               rtol=1e-12)
    np.testing.assert_allclose(g['std']['tv_u'], np.std([r['tv_u'] for r in bad], axis=0),
                               rtol=1e-12)
    # a run of the sweep is re-run from its stored settings alone, to the same figures
    st = bad[1]['settings']
    again = batch.run_streaming(batch.session_config(
        st['scenario'], st['controller'], st['subject'], st['duration'], st['seed'],
        st['initial_gains'], st['set'], st['config']))[0]
    assert again['rms_e'] == bad[1]['rms_e'] and again['tv_u'] == bad[1]['tv_u']
    # compare reads the sweep JSON (a column per group, mean ± std)
    from ulel_session import compare
    assert compare.main([str(path)]) == 0
    out = capsys.readouterr().out
    assert 'adaptive/bad n=3' in out and 'classic n=3' in out
    m = np.mean([r['rms_e'][0] for r in bad])
    assert f'{m:.4g}±' in out


def test_sweep_with_bag_writes_session_folders_analyze_reads(tmp_path, capsys):
    d = tmp_path / 'runs'
    assert batch.main(['--sweep', '--controller', 'classic,adaptive', '--seed', '0',
                       '--duration', '0.3', '--jobs', '2', '--bag', str(d), '--quiet',
                       '--out', str(tmp_path / 's.json')]) == 0
    capsys.readouterr()
    names = sorted(p.name for p in d.iterdir())
    assert names == ['adaptive_good_none_s0', 'classic_fixed_none_s0']
    runs = json.loads((tmp_path / 's.json').read_text())['runs']
    from ulel_session.analyze_cli import analyze
    for r in runs:
        sess = tmp_path / 'runs' / batch.run_name(r['settings'] | {'extra_files': ()})
        assert r['session_dir'] == str(sess)
        assert analyze(sess)['rms_e'] == r['rms_e']
        assert json.loads((sess / 'summary.json').read_text())['rms_e'] == r['rms_e']
    # the same sweep again refuses to overwrite the recorded runs, before running anything
    assert batch.main(['--sweep', '--controller', 'classic', '--duration', '0.3',
                       '--bag', str(d)]) == 2
    assert 'not empty' in _err(capsys)


def test_progress_estimate_waits_for_the_pool_width():
    import io
    from ulel_session.cli import Progress
    p = Progress('x', 10, workers=4, stream=io.StringIO())
    assert p.estimate(1, 5.0) is None and p.estimate(3, 5.0) is None
    assert p.estimate(4, 8.0) == pytest.approx(12.0)     # 2 s a run, 6 left
    assert '~12 s left' in p.line(4, 8.0) and 'left' not in p.line(2, 8.0)
    assert Progress('x', 2, workers=4).estimate(2, 3.0) == 0.0


def test_the_launchers_plan_refuses_an_infeasible_start_like_ulel_batch(capsys):
    from ulel_session.plan import UsageError, plan
    with pytest.raises(UsageError) as exc:
        plan(['--controller', 'adaptive', '--initial-gains', '100,100,100,100'])
    err = str(exc.value)
    cfg = factory.load_config(C.profile_files('paper', 'none', 'adaptive'))
    fixed = ','.join(f'{x:.4g}' for x in factory.gain_bounds(cfg).project(np.full(4, 100.0)))
    assert '\n' not in err and 'not a feasible start' in err and fixed in err, err
    assert batch.main(['--controller', 'adaptive', '--initial-gains', '100,100,100,100',
                       '--duration', '0.1']) == 2
    assert capsys.readouterr().err == err.replace('session.sh', 'ulel-batch', 1) + '\n'
    assert plan(['--controller', 'adaptive', '--initial-gains', 'bad']).cfg['controller'][
        'initial_gains'] == 'bad'


def test_effort_per_phase_equals_a_direct_computation():
    """RMS u and TV(u) per phase (the compare table's rows): over the phase's samples, TV
    over the consecutive pairs inside it; the same for any split of the stream, and the
    overall figures as before (every pair)."""
    rng = np.random.default_rng(11)
    n = 25000
    t = np.arange(n) * 0.004
    e, ed = rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    u = rng.normal(size=(n, 2)) * [5.0, 2.0]
    u[[17, 9000, 15001]] = np.nan                   # missing samples
    g = np.tile([6.0, 4.0, 6.0, 4.0], (n, 1))
    ok = np.isfinite(u).all(axis=1)
    masks = phase_masks(t)
    masks['overall'] = np.ones(n, dtype=bool)
    want = {}
    for scope, m in masks.items():
        uf, mf = u[ok], m[ok]
        both = mf[1:] & mf[:-1]
        want[scope] = (np.sqrt(np.mean(uf[mf] ** 2, axis=0)),
                       np.sum(np.abs(np.diff(uf, axis=0))[both], axis=0))
    acc = analysis.SummaryAccumulator()
    cuts = np.sort(rng.choice(np.arange(1, n), size=7, replace=False))
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, n]):
        acc.add(t[a:b], e[a:b], ed[a:b], u[a:b], g[a:b])
    s = acc.result()
    whole = analysis.summarize(t, e, ed, u, g)
    for scope in masks:
        got = s if scope == 'overall' else s['phases'][scope]
        np.testing.assert_allclose(got['rms_u'], want[scope][0], rtol=1e-12)
        np.testing.assert_allclose(got['tv_u'], want[scope][1], rtol=1e-12)
        w = whole if scope == 'overall' else whole['phases'][scope]
        np.testing.assert_allclose(w['tv_u'], want[scope][1], rtol=1e-12)
    # the phases' TV sum to the overall TV less the steps across a phase boundary
    tv = sum(np.asarray(s['phases'][p]['tv_u']) for p in ('passive', 'resistive', 'assistive'))
    assert np.all(tv < np.asarray(s['tv_u']))
    from ulel_session import compare
    txt = compare.table([('adaptive_good/summary.json', s)])
    for scope in ('passive', 'resistive', 'assistive'):
        block = txt.split(f'-- {scope}')[1].split('-- ')[0]
        rows = [ln for ln in block.splitlines() if ln.startswith(('RMS u', 'TV(u)'))]
        assert len(rows) == 4 and all(ln.split()[-1] != '-' for ln in rows), block
