"""``ulel-rig check`` and ``ulel-rig home`` on the virtual rig of config/rig_virtual.yaml."""
from pathlib import Path

import pytest

from ulel_session import rig_cli

RIG = Path(__file__).resolve().parents[1] / 'config' / 'rig_virtual.yaml'


def check(capsys, *sets):
    argv = ['check', '--rig', str(RIG), '--virtual']
    for s in sets:
        argv += ['--set', s]
    rc = rig_cli.main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_check_passes_on_the_virtual_rig(capsys):
    rc, out, err = check(capsys)
    assert rc == 0, out + err
    assert '[FAIL]' not in out and 'every item holds' in out
    for item in ('bus up', 'shoulder drive answers', 'elbow identity',
                 'shoulder object dictionary and PDO mapping', 'elbow heartbeat',
                 'shoulder homing done', 'elbow limits', 'Operation enabled',
                 'shoulder encoder direction', 'e-stop wired'):
        assert f'[ok  ] {item}: found ' in out, item


@pytest.mark.parametrize('fault,item', [
    ('elbow.node_id=5', 'elbow drive answers'),
    ('shoulder.direction=-1', 'shoulder encoder direction'),
    ('elbow.homed=false', 'elbow homing done'),
    ('shoulder.heartbeat=false', 'shoulder heartbeat'),
    ('elbow.refuse_enable=true', 'Operation enabled'),
])
def test_each_injected_fault_fails_its_item(capsys, fault, item):
    rc, out, err = check(capsys, fault)
    assert rc == 1, out
    fails = [line for line in out.splitlines() if line.startswith('[FAIL]')]
    # (a reversed encoder also reads the arm's fall under gravity mirrored: its limits
    # item may fail beside it)
    mine = [f for f in fails if f.startswith(f'[FAIL] {item}: found ')]
    assert mine and 'expected' in mine[0], out
    assert item in err


@pytest.mark.parametrize('arg', ['elbow.colour=red', 'knee.homed=false', 'elbow.node_id=x',
                                 'shoulder.direction=2'])
def test_a_bad_set_is_one_line_and_exit_2(capsys, arg):
    rc, out, err = check(capsys, arg)
    assert rc == 2 and err.startswith('ulel-rig: error: --set ') and err.count('\n') == 1


def test_home_writes_the_offset_back_and_keeps_the_old_file(tmp_path, capsys):
    f = tmp_path / 'rig_test.yaml'
    old = RIG.read_text().replace('reference_angle: -0.40', 'reference_angle: -0.42')
    f.write_text(old)
    rc = rig_cli.main(['check', '--rig', str(f), '--virtual'])
    err = capsys.readouterr().err
    assert rc == 2 and 'position_offset: 41722 counts disagrees with the homing' in err
    rc = rig_cli.main(['home', '--rig', str(f), '--virtual', '--joint', 'shoulder'])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert 'shoulder: homed' in out and 'position_offset 41722 -> 43808' in out
    assert (tmp_path / 'rig_test.yaml.bak').read_text() == old
    assert 'position_offset: 43808' in f.read_text()
    assert rig_cli.main(['check', '--rig', str(f), '--virtual']) == 0
