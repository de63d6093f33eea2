"""Session configuration (config/*.yaml, --set) and the ulel-batch command line."""
import itertools
import json

import numpy as np
import pytest

from ulel_session import batch
from ulel_session import config as C
from ulel_session import factory
from ulel_session.config import ConfigError

SCENARIOS = ('paper', 'paper_torque', 'none', 'reaching', 'multisine', 'excitation')
SUBJECTS = ('none', 'subject_1', 'subject_2')
CONTROLLERS = ('classic', 'adaptive', 'adaptive_paper', 'shtessel')


def files(scenario='paper', subject='none', controller='classic'):
    return C.profile_files(scenario, subject, controller)


def load(sets=None, **kw):
    return factory.load_config(files(**kw), sets)


# --------------------------------------------------------------------------- the profiles

def test_every_profile_combination_loads():
    for sc, sub, ctrl in itertools.product(SCENARIOS, SUBJECTS, CONTROLLERS):
        cfg = load(scenario=sc, subject=sub, controller=ctrl)
        assert cfg['scenario']['name'] == sc
        assert cfg['subject']['profile'] == sub
        assert cfg['subject']['present'] == (sub != 'none')
        assert cfg['controller']['mode'] == ctrl.split('_')[0]   # adaptive_paper: adaptive


def test_paper_facts_in_the_default_config():
    # values the paper gives (Appendix A.2, Section 4.1, the classic baseline): not tunable
    cfg = load()
    m = cfg['model']
    np.testing.assert_array_equal(
        [m[k] for k in ('m1', 'm2', 'l1', 'x_m1', 'y_m1', 'x_m2', 'y_m2', 'I1', 'I2', 'fv1',
                        'fv2', 'fd1', 'fd2', 'g')],
        [5.5058, 5.2909, 0.2999, 0.1050, 0.0, 0.0945, -0.0500, 0.1142, 0.1221, 10.4, 5.2, 3.9,
         1.6193, 9.81])
    assert cfg['session']['dt'] == 0.004
    assert cfg['session']['duration'] >= 100.0
    assert cfg['controller']['classic_gains'] == [6.0, 4.0, 6.0, 4.0]
    assert cfg['scenario']['disturbance_amplitude'] == [5.0, 2.0]
    # subjects: present, of different size and weight
    s1, s2 = load(subject='subject_1')['subject'], load(subject='subject_2')['subject']
    assert s1['present'] and s2['present']
    assert (s1['mass_kg'], s1['height_m']) != (s2['mass_kg'], s2['height_m'])


def test_node_sections_exist():
    for node, secs in C.NODE_SECTIONS.items():
        assert set(secs) <= set(C.SCHEMA), node


def test_later_files_and_sets_override(tmp_path):
    extra = tmp_path / 'extra.yaml'
    extra.write_text('pso_gain_server:\n  ros__parameters:\n    pso:\n      particles: 17\n'
                     '      c1: 1\n')
    cfg = factory.load_config(files() + [extra])
    assert cfg['pso']['particles'] == 17
    assert cfg['pso']['c1'] == 1.0 and isinstance(cfg['pso']['c1'], float)
    cfg = factory.load_config(files() + [extra], {'pso.particles': 12})
    assert cfg['pso']['particles'] == 12


# --------------------------------------------------------------------------- errors

@pytest.mark.parametrize('sets, match', [
    ({'pso.swarm': 3}, r"--set pso\.swarm: unknown key 'swarm' in section 'pso' \(known: "
                       r"particles,"),
    ({'foo.bar': 1}, r"--set foo\.bar: unknown section 'foo' \(known: session, model,"),
    ({'nosection': 1}, r'--set nosection: settings are section\.key'),
    ({'model.m1': -1.0}, r'--set model\.m1: must be >= 0, got -1'),
    ({'model.m2': 0.0}, r'model\.m2: must be > 0'),
    ({'model.I1': float('nan')}, r'--set model\.I1: must be finite, got nan'),
    ({'model.fv1': float('inf')}, r'--set model\.fv1: must be finite'),
    ({'plant.torque_limit': [1.0, 2.0, 3.0]},
     r'plant\.torque_limit: expected 2 values \(shoulder, elbow\), got 3'),
    ({'gains.rate_limit': [0.1, 0.1]}, r'gains\.rate_limit: expected 4 values'),
    ({'plant.q0': [0.1]}, r'plant\.q0: expected 2 values'),
    ({'controller.classic_gains': [6.0, 4.0, 6.0]}, r'controller\.classic_gains: expected 4'),
    ({'controller.mode': 'adaptive', 'controller.initial_gains': '1,2,3'},
     r"controller\.initial_gains: expected 'good', 'bad' or four positive numbers"),
    ({'controller.mode': 'adaptive', 'controller.initial_gains': '1,2,-3,4'},
     r'controller\.initial_gains'),
    ({'controller.mode': 'shtessel', 'controller.initial_gains': 'great'},
     r"controller\.initial_gains: .*got 'great'"),
    ({'controller.mode': 'fuzzy'}, r"--set controller\.mode: 'fuzzy' is not one of classic"),
    ({'scenario.name': 'storm'}, r"--set scenario\.name: 'storm' is not one of paper"),
    ({'scenario.reference': 'spiral'}, r"scenario\.reference: unknown reference 'spiral'"),
    ({'session.seed': True}, r'--set session\.seed: expected a number, got True'),
    ({'session.realtime': 1}, r'--set session\.realtime: expected true or false'),
    ({'plant.substeps': 2.5}, r'--set plant\.substeps: expected an integer, got 2\.5'),
    ({'plant.substeps': 2}, r'plant\.substeps: 2 substeps .* use at least'),
    ({'pso.particles': 0}, r'pso\.particles: must be >= 1, got 0'),
    ({'gains.margin': 1.5}, r'--set gains\.margin: must be <= 0\.99'),
    ({'subject.present': True, 'subject.mass_kg': 5.0}, r'--set subject\.mass_kg: must be >= 10'),
    ({'shtessel.mu': 0.0}, r'shtessel\.mu: must be (>= 1e-09|a positive finite)'),
    ({'model.x_m2': 'far'}, r'--set model\.x_m2: expected a number'),
    ({'plant.torque_limit': 'big'}, r'--set plant\.torque_limit: expected a list of numbers'),
])
def test_bad_settings_give_config_errors_naming_the_key(sets, match):
    with pytest.raises(ConfigError, match=match):
        load(sets)


def test_file_errors_name_the_file_and_key(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('plant_sim:\n  ros__parameters:\n    model:\n      m1: -5.0\n')
    with pytest.raises(ConfigError, match=rf'{bad}: model\.m1: must be >= 0'):
        factory.load_config(files() + [bad])
    bad.write_text('/**:\n  ros__parameters:\n    pso:\n      swarm_size: 3\n')
    with pytest.raises(ConfigError, match=rf"{bad}: pso\.swarm_size: unknown key 'swarm_size'"):
        factory.load_config(files() + [bad])
    bad.write_text('/**:\n  ros__parameters:\n    model:\n      I2: .nan\n')
    with pytest.raises(ConfigError, match=r'model\.I2: must be finite'):
        factory.load_config(files() + [bad])
    bad.write_text('a:\n  ros__parameters:\n    pso: {particles: 3}\n'
                   'b:\n  ros__parameters:\n    pso: {particles: 4}\n')
    with pytest.raises(ConfigError, match=r'pso\.particles: given different values for two'):
        factory.load_config(files() + [bad])
    bad.write_text('plant_sim:\n  parameters: {}\n')
    with pytest.raises(ConfigError, match=r'plant_sim: expected a ros__parameters mapping'):
        factory.load_config(files() + [bad])
    bad.write_text('- 1\n- 2\n')
    with pytest.raises(ConfigError, match=r'expected a mapping of node names'):
        factory.load_config(files() + [bad])
    bad.write_text('a: [unclosed\n')
    with pytest.raises(ConfigError, match=r'not valid YAML'):
        factory.load_config(files() + [bad])
    with pytest.raises(ConfigError, match=r'config file not found'):
        factory.load_config(files() + [tmp_path / 'missing.yaml'])


@pytest.mark.parametrize('args, what, names', [
    (('storm', 'none', 'classic'), 'scenario', SCENARIOS),
    (('paper', 'giant', 'classic'), 'subject', SUBJECTS),
    (('paper', 'none', 'pid'), 'controller', CONTROLLERS),
])
def test_unknown_profile_names_list_the_known(args, what, names):
    bad = args[('scenario', 'subject', 'controller').index(what)]
    with pytest.raises(ConfigError, match=rf"^--{what}: unknown {what} '{bad}' ") as exc:
        C.profile_files(*args)
    known = str(exc.value).split('known: ', 1)[1].rstrip(')').split(', ')
    assert set(known) == set(names)


def test_parse_set():
    assert C.parse_set(['pso.particles=20', 'model.I1=.nan', 'plant.q0=[0.1, 0.2]',
                        'controller.initial_gains=1,2,3,4']) == \
        {'pso.particles': 20, 'model.I1': pytest.approx(float('nan'), nan_ok=True),
         'plant.q0': [0.1, 0.2], 'controller.initial_gains': '1,2,3,4'}
    with pytest.raises(ConfigError, match=r'--set pso\.particles: expected section\.key=value'):
        C.parse_set(['pso.particles'])
    with pytest.raises(ConfigError, match=r'--set a\.b=\[1: value is not valid YAML'):
        C.parse_set(['a.b=[1'])


def test_initial_gains():
    cfg = load(controller='adaptive_paper')
    b = factory.gain_bounds(cfg)
    good = factory.initial_gains(cfg)
    assert b.violation(good) is None
    np.testing.assert_array_equal(good, factory.initial_gains(cfg))          # seeded
    other = factory.initial_gains(load({'session.seed': 1}, controller='adaptive_paper'))
    assert not np.array_equal(good, other)
    bad = factory.initial_gains(load({'controller.initial_gains': 'bad'},
                               controller='adaptive_paper'))
    np.testing.assert_array_equal(bad, b.project(cfg['controller']['bad_gains']))
    given = factory.initial_gains(load({'controller.initial_gains': '7,5,6,3'},
                                 controller='adaptive_paper'))
    np.testing.assert_array_equal(given, [7.0, 5.0, 6.0, 3.0])
    np.testing.assert_array_equal(factory.initial_gains(load()), [6.0, 4.0, 6.0, 4.0])


# --------------------------------------------------------------------------- the CLI

def _one_error_line(capsys):
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert 'Traceback' not in err
    return lines


@pytest.mark.parametrize('argv, match', [
    (['--scenario', 'storm'], "--scenario: unknown scenario 'storm'"),
    (['--controller', 'pid'], "--controller: unknown controller 'pid'"),
    (['--set', 'model.m1=-1'], '--set model.m1: must be >= 0'),
    (['--set', 'model.I1=.nan'], '--set model.I1: must be finite'),
    (['--set', 'pso.swarm=3'], "--set pso.swarm: unknown key 'swarm'"),
    (['--set', 'pso.particles'], 'expected section.key=value'),
    (['--set', 'plant.torque_limit=[1, 2, 3]'], 'plant.torque_limit: expected 2 values'),
    (['--seed', 'abc'], "--seed: 'abc' is not an integer"),
    (['--seed', '1,2'], '--seed: one integer expected without --sweep'),
    (['--duration', '-1'], '--duration: must be a positive number'),
    (['--duration', 'nan'], '--duration: must be a positive number'),
    (['--controller', 'adaptive', '--initial-gains', '1,2,x,4'], 'controller.initial_gains'),
    (['--sweep', '--controller', 'classic,pid', '--duration', '0.1'],
     "--controller: unknown controller 'pid'"),
])
def test_cli_bad_args_one_line_no_traceback(capsys, argv, match):
    rc = batch.main(argv + ['--duration', '0.1'] if '--duration' not in argv else argv)
    assert rc != 0
    lines = _one_error_line(capsys)
    assert len(lines) == 1, lines
    assert lines[0].startswith('ulel-batch: error: ') and match in lines[0], lines[0]
    assert capsys.readouterr().out == ''


@pytest.mark.parametrize('argv', [['--duration', 'abc'], ['--no-such-flag'],
                                  ['--jobs', 'many']])
def test_cli_argparse_errors_exit_nonzero_without_traceback(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        batch.main(argv)
    assert exc.value.code != 0
    lines = _one_error_line(capsys)
    errors = [ln for ln in lines if 'error' in ln]
    assert len(errors) == 1 and errors[0].startswith('ulel-batch: error: '), lines


def _summary(tmp_path, name, argv, capsys):
    path = tmp_path / f'{name}.json'
    assert batch.main(argv + ['--json', str(path)]) == 0
    out = capsys.readouterr().out
    data = json.loads(path.read_text())
    assert json.loads(out) == data                  # stdout carries the same summary
    return data


def test_cli_set_changes_the_result(tmp_path, capsys):
    base = ['--controller', 'classic', '--duration', '0.5', '--set', 'plant.q0=[0.4, 0.9]']
    a = _summary(tmp_path, 'a', base, capsys)
    b = _summary(tmp_path, 'b', base + ['--set', 'controller.lambda=12'], capsys)
    c = _summary(tmp_path, 'c', base + ['--set', 'controller.classic_gains=[12, 8, 12, 8]'],
                 capsys)
    assert a['steps'] == b['steps'] == c['steps'] == 125
    assert a['rms_e'] != b['rms_e'] and a['rms_e'] != c['rms_e']
    assert c['gains_final'] == {'K1_1': 12.0, 'K1_2': 8.0, 'K2_1': 12.0, 'K2_2': 8.0}
    assert a['gains_final'] == {'K1_1': 6.0, 'K1_2': 4.0, 'K2_1': 6.0, 'K2_2': 4.0}


def test_cli_set_overrides_session_settings_without_the_flag(tmp_path, capsys):
    # "--set section.key=value: override any config value": also the session settings that
    # have their own flag, when that flag is not given
    s = _summary(tmp_path, 's', ['--controller', 'adaptive', '--duration', '0.2',
                                 '--set', 'session.seed=5'], capsys)
    assert s['seed'] == 5
    g = _summary(tmp_path, 'g', ['--controller', 'adaptive_paper', '--duration', '0.2',
                                 '--set', 'controller.initial_gains=7,5,6,3'], capsys)
    assert g['initial_gains'] == [7.0, 5.0, 6.0, 3.0]
    d = _summary(tmp_path, 'd', ['--controller', 'classic', '--set', 'session.duration=0.2'],
                 capsys)
    assert d['steps'] == 50
