"""scripts/session.sh: a multi-process lockstep session equals ulel-batch exactly, is
recorded, stops on Ctrl-C, names a failing node and never leaves a process behind."""
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import alive

from ulel_session import batch
from ulel_session.analysis import to_json

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / 'scripts' / 'session.sh'
FIGURES = ('steps', 'rms_e', 'rms_e_dot', 'max_abs_e', 'rms_u', 'tv_u', 'gains_final',
           'gain_convergence_time_s', 'phases')


def _env(offset=None):
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    # session.sh reserves a free domain of its own (the locks of scripts/env.sh), apart
    # from this test session's, which conftest holds
    env.pop('ROS_DOMAIN_ID', None)
    return env


def _pids(out):
    return [int(line.split()[1]) for line in (out / 'pids').read_text().split('\n') if line]


def _run(args, out, offset, timeout=240):
    return subprocess.run(['bash', str(SCRIPT), *args, '--out', str(out), '--quiet'],
                          env=_env(offset), capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize('mode,start', [('adaptive', 'bad'), ('classic', 'good')])
def test_session_equals_batch_and_leaves_nothing(tmp_path, mode, start):
    out = tmp_path / 's'
    r = _run(['--controller', mode, '--initial-gains', start, '--duration', '1.5',
              '--seed', '4'], out, 1 if mode == 'adaptive' else 2)
    assert r.returncode == 0, r.stderr
    got = json.loads((out / 'summary.json').read_text())
    assert json.loads(r.stdout) == got
    cfg = batch.session_config('paper', mode, 'none', 1.5, 4, start)
    tr, wall = batch.run(cfg)
    want = json.loads(to_json(batch.summary_of(cfg, tr, wall)))   # NaN as null, as on disk
    for k in FIGURES:
        assert json.dumps(got[k]) == json.dumps(want[k]), k
    pids = _pids(out)
    assert len(pids) == (5 if mode == 'adaptive' else 4)
    assert not [p for p in pids if alive(p)]
    assert (out / 'bag' / 'metadata.yaml').is_file()


def test_ctrl_c_stops_every_node(tmp_path):
    out = tmp_path / 's'
    p = subprocess.Popen(['bash', str(SCRIPT), '--controller', 'adaptive', '--duration', '600',
                          '--out', str(out), '--quiet'], env=_env(3),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        # wait until the plant is stepping
        while time.monotonic() < deadline:
            log = out / 'logs' / 'plant_sim.log'
            if log.exists() and 'start:' in log.read_text():
                break
            time.sleep(0.2)
        else:
            pytest.fail('the session did not start')
        pids = _pids(out)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
        assert p.returncode == 130, err
        assert 'interrupted' in err
        assert not [q for q in pids if alive(q)]
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_bad_argument_and_bad_setting_fail_before_any_node(tmp_path):
    r = _run(['--controller', 'nonsense'], tmp_path / 'a', 4)
    assert r.returncode == 2 and "unknown controller 'nonsense'" in r.stderr
    r = _run(['--set', 'pso.particles=0'], tmp_path / 'b', 4)
    assert r.returncode == 2 and 'pso.particles' in r.stderr
    assert not (tmp_path / 'b' / 'pids').exists()


def test_failing_node_is_named(tmp_path):
    out = tmp_path / 's'
    out.mkdir()
    (out / 'bag').mkdir()          # the recorder refuses to overwrite: it fails at start
    (out / 'bag' / 'metadata.yaml').write_text('x')
    r = _run(['--controller', 'classic', '--duration', '1'], out, 5)
    assert r.returncode != 0
    assert 'session_recorder' in r.stderr
    assert not [q for q in _pids(out) if alive(q)]


@pytest.mark.realtime
def test_session_through_virtual_drives_tracks_like_the_plant(tmp_path):
    # the whole graph through hardware_bridge + virtual CANopen drives, lockstep (one SYNC
    # per step): deterministic, so a good run is the only acceptable outcome
    out = tmp_path / 'bridge'
    # the launcher resolves controller.delay_samples from the plant side: the bridge's SYNC
    r = _run(['--controller', 'classic', '--bridge', 'virtual', '--duration', '3'], out, 6)
    assert r.returncode == 0, r.stderr
    outcome = json.loads((out / 'outcome.json').read_text())
    assert outcome['exit_code'] == 0
    assert not [p for p in _pids(out) if alive(p)]
    got = json.loads((out / 'summary.json').read_text())
    assert got['steps'] == 750
    cfg = batch.session_config('paper', 'classic', 'none', 3.0, 0,
                               sets={'plant.command_delay_samples': 1})
    want = batch.summary_of(cfg, *batch.run(cfg))
    # stated bound (test_bridge_lockstep's tolerance): the RMS position error within
    # 0.2 mrad of the batch loop with the bridge's one sample of delay; the integer scaling
    # of the drives is the difference
    for j in range(2):
        assert abs(got['rms_e'][j] - want['rms_e'][j]) < 2e-4, (got['rms_e'], want['rms_e'])
