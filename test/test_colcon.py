"""``colcon build`` puts every executable where ``ros2 run ulel <name>`` looks, and the ament
index resolves the package (there is no ros2 CLI here: this is what ``ros2 run`` does)."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NODES = ('plant_sim', 'reference_generator', 'st_smc_controller', 'pso_gain_server',
         'session_recorder', 'hardware_bridge')


@pytest.fixture(scope='module')
def install(tmp_path_factory):
    colcon = Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        colcon = shutil.which('colcon')
    assert colcon, 'colcon is a test dependency (setup.py extras "test")'
    work = tmp_path_factory.mktemp('colcon')
    r = subprocess.run([str(colcon), 'build', '--base-paths', str(ROOT), '--build-base',
                        'build', '--install-base', 'install', '--event-handlers',
                        'console_direct-'], cwd=work, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return work / 'install'


def test_every_node_is_in_lib_ulel(install):
    lib = install / 'ulel' / 'lib' / 'ulel'
    for name in NODES + ('ulel_container', 'ulel-batch', 'ulel-bag', 'ulel-analyze',
                         'ulel-report'):
        exe = lib / name
        assert exe.is_file(), name
        assert os.access(exe, os.X_OK), name
        assert exe.read_text().startswith('#!'), name


def test_ament_index_resolves_ulel(install):
    from ament_index_python.packages import get_package_prefix, get_package_share_directory
    env_before = os.environ.get('AMENT_PREFIX_PATH')
    os.environ['AMENT_PREFIX_PATH'] = str(install / 'ulel')
    try:
        prefix = Path(get_package_prefix('ulel'))
        share = Path(get_package_share_directory('ulel'))
    finally:
        if env_before is None:
            os.environ.pop('AMENT_PREFIX_PATH')
        else:
            os.environ['AMENT_PREFIX_PATH'] = env_before
    assert prefix == install / 'ulel'
    # ros2 run: <prefix>/lib/<package>/<executable>
    assert (prefix / 'lib' / 'ulel' / 'plant_sim').is_file()
    assert (share / 'package.xml').is_file()
    for f in ('ulel.yaml', 'scenario_paper.yaml', 'subject_1.yaml', 'controller_adaptive.yaml'):
        assert (share / 'config' / f).is_file(), f


def test_installed_batch_tool_runs(install):
    exe = install / 'ulel' / 'lib' / 'ulel' / 'ulel-batch'
    r = subprocess.run([str(exe), '--controller', 'classic', '--duration', '0.04'],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert '"steps": 10' in r.stdout


def test_installed_package_carries_its_fast_dds_profile(install):
    """The nodes of a colcon install load the profile from their own package (package
    data), not from the source tree."""
    found = list((install / 'ulel').rglob('ulel_session/data/fastdds.xml'))
    assert found, 'fastdds.xml not installed (setup.py package_data)'
    assert found[0].read_text() == (ROOT / 'ulel_session' / 'data' / 'fastdds.xml').read_text()
