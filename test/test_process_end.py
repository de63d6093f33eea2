"""How node processes end: acknowledged last samples, stacks of a stuck process, the
launcher's timeline, and the warm-up that is skipped when numba's cache is fresh.

Nothing here asserts a wall-clock time: the acknowledgement test asserts that the wait
*succeeds* within its budget (with Fast DDS's default 3 s heartbeat it times out).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ET

import pytest

from ulel_session import rosenv
from ulel_session import warmup
from ulel_session.procs import Children

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------ Fast DDS profile

def test_profile_is_ours_unless_the_user_named_one(tmp_path):
    env = {}
    assert rosenv.set_fastdds_profile(env)
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == rosenv.FASTDDS_PROFILE
    for var in rosenv.PROFILE_VARS:            # a user's own profile file wins
        mine = {var: str(tmp_path / 'mine.xml')}
        assert not rosenv.set_fastdds_profile(mine)
        assert mine == {var: str(tmp_path / 'mine.xml')}
    child = rosenv.ros_env(7, base={})
    assert child['FASTRTPS_DEFAULT_PROFILES_FILE'] == rosenv.FASTDDS_PROFILE


def test_profile_sets_a_short_heartbeat_on_the_default_writer():
    ns = {'d': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(rosenv.FASTDDS_PROFILE).getroot()
    writers = root.findall('d:profiles/d:data_writer', ns)
    assert [w.get('is_default_profile') for w in writers] == ['true']
    hb = writers[0].find('d:times/d:heartbeatPeriod', ns)
    period = int(hb.find('d:sec', ns).text) + int(hb.find('d:nanosec', ns).text) * 1e-9
    assert 0 < period <= 0.2, period        # well inside the 1 s budget of finish()


SUBSCRIBER = textwrap.dedent('''
    import sys, time
    from ulel_session.rosenv import StopSignals, ensure_ros_env
    stop = StopSignals()
    ensure_ros_env()
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float64MultiArray
    from ulel_session import graph as G
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('ack_reader')
    got = []
    node.create_subscription(Float64MultiArray, '/ack_test', got.append, G.LOCKSTEP_QOS)
    end = time.monotonic() + 60
    while not stop.signum and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()
''')


def test_last_samples_are_acknowledged_within_the_finish_budget(tmp_path, ros_context):
    """What a node's finish() waits for: every matched reliable reader acknowledged; with
    the project's profile that happens within the 1 s budget (Fast DDS's default heartbeat,
    3 s, made every node wait out its whole budget at the end of every session)."""
    import rclpy
    from rclpy.duration import Duration
    from std_msgs.msg import Float64MultiArray

    from ulel_session import graph as G
    ch = Children(tmp_path, rosenv.ros_env(int(os.environ['ROS_DOMAIN_ID'])))
    node = rclpy.create_node('ack_writer', context=ros_context)
    try:
        ch.spawn('reader', [sys.executable, '-c', SUBSCRIBER])
        pub = node.create_publisher(Float64MultiArray, '/ack_test', G.LOCKSTEP_QOS)
        end = time.monotonic() + 30
        while pub.get_subscription_count() < 1 and time.monotonic() < end:
            time.sleep(0.05)
        assert pub.get_subscription_count() == 1, ch.tail('reader')
        time.sleep(0.5)                        # past the reader's own discovery of us
        results = []
        for k in range(5):
            for _ in range(20):
                pub.publish(Float64MultiArray(data=[float(k)]))
            results.append(pub.wait_for_all_acked(Duration(seconds=1.0)))
        assert results == [True] * 5
    finally:
        node.destroy_node()
        ch.stop(['reader'])
    assert ch.poll('reader') in (0, 130)


# ------------------------------------------------------------------------ stuck processes

STUCK = textwrap.dedent('''
    import signal, time
    from ulel_session.rosenv import dump_stacks_on
    dump_stacks_on()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    def stuck_in_teardown():
        while True:
            time.sleep(0.05)
    print('ready', flush=True)
    stuck_in_teardown()
''')


def test_a_child_that_ignores_stop_signals_leaves_its_stacks_in_its_log(tmp_path):
    ch = Children(tmp_path, dict(os.environ))
    ch.spawn('stuck', [sys.executable, '-c', STUCK], block_signals=False)
    end = time.monotonic() + 30
    while 'ready' not in ch.tail('stuck') and time.monotonic() < end:
        time.sleep(0.05)
    said = []
    ch.stop(['stuck'], grace_int=0.3, grace_term=0.3, say=said.append)
    assert ch.poll('stuck') == 137                       # killed, after the dump
    log = (tmp_path / 'stuck.log').read_text()
    assert 'most recent call first' in log and 'stuck_in_teardown' in log, log
    assert said and 'stacks' in said[0] and 'killing it' in said[0]


def test_a_hung_teardown_writes_its_stacks_by_itself(tmp_path):
    code = textwrap.dedent('''
        import time
        from ulel_session.rosenv import dump_stacks_later
        dump_stacks_later(0.2)
        def hung_teardown():
            time.sleep(1.5)
        hung_teardown()
    ''')
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert r.returncode == 0
    assert 'hung_teardown' in r.stderr and 'most recent call first' in r.stderr, r.stderr


# ------------------------------------------------------------------------ warm-up stamp

def test_kernel_modules_are_the_files_with_numba_kernels():
    found = set()
    for pkg in ('ulel_sim', 'ulel_control', 'ulel_pso', 'ulel_session'):
        for dirpath, _, names in os.walk(os.path.join(ROOT, pkg)):
            for n in names:
                if n.endswith('.py'):
                    path = os.path.join(dirpath, n)
                    with open(path) as f:
                        if any(line.startswith('@njit') or 'njit(cache=True)(' in line
                               for line in f):
                            found.add(os.path.relpath(path, ROOT))
    assert found == set(warmup.KERNEL_MODULES)


@pytest.fixture
def fake_tree(tmp_path, monkeypatch):
    """A copy of the kernel modules with a fake cache beside each, as warmup sees them."""
    for rel in warmup.KERNEL_MODULES:
        src = tmp_path / rel
        src.parent.mkdir(parents=True, exist_ok=True)
        src.write_text('# kernel\n')
        cache = src.parent / '__pycache__'
        cache.mkdir(exist_ok=True)
        (cache / f'{src.stem}.kernel-10.py311.nbi').write_bytes(b'index')
    monkeypatch.setattr(warmup, 'ROOT', str(tmp_path))
    monkeypatch.setattr(warmup, 'STAMP', str(tmp_path / 'ulel_sim' / '__pycache__' / 'stamp'))
    return tmp_path


def test_warm_up_is_skipped_only_while_the_cache_is_unchanged(fake_tree):
    assert not warmup.is_fresh()                     # no stamp yet
    assert warmup.warm() > 0.0                       # runs (the real kernels), then stamps
    assert warmup.is_fresh()
    assert warmup.warm() == 0.0                      # skipped
    nbi = fake_tree / 'ulel_pso' / '__pycache__' / 'pso.kernel-10.py311.nbi'
    st = os.stat(nbi)
    os.utime(nbi, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))   # cache rewritten
    assert not warmup.is_fresh()
    assert warmup.warm() > 0.0 and warmup.is_fresh()
    (fake_tree / 'ulel_sim' / 'model.py').write_text('# kernel, edited\n')
    assert not warmup.is_fresh()
    warmup.warm()
    nbi.unlink()                                # cache deleted
    assert not warmup.is_fresh()
    warmup.warm()
    os.unlink(warmup.STAMP)
    assert not warmup.is_fresh()
    assert warmup.warm(force=False) > 0.0


def test_warm_up_stamp_names_versions_and_files(fake_tree):
    warmup.warm(force=True)
    with open(warmup.STAMP) as f:
        st = json.load(f)
    assert st['python'] == sys.version and st['numba']
    assert {os.path.relpath(p, fake_tree) for p in st['files']} >= set(warmup.KERNEL_MODULES)


# ------------------------------------------------------------------------ the container

@pytest.mark.parametrize('argv, why', [
    ([], 'give the nodes'),
    (['--nodes', 'plant_sim,nobody'], "unknown node 'nobody'"),
    (['--nodes', 'plant_sim,plant_sim'], 'named twice'),
    (['--what'], 'unexpected argument'),
])
def test_container_refuses_bad_arguments_in_one_line(argv, why):
    exe = os.path.join(os.path.dirname(sys.executable), 'ulel_container')
    r = subprocess.run([exe, *argv], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('ulel_container: error:') and why in lines[0]


def test_container_parses_its_nodes_and_leaves_ros_args():
    from ulel_session.container import parse_nodes
    names, rest = parse_nodes(['--nodes', 'st_smc_controller, pso_gain_server', '--ros-args',
                               '-p', 'st_smc_controller:rt.priority:=40'])
    assert names == ['st_smc_controller', 'pso_gain_server']
    assert rest == ['--ros-args', '-p', 'st_smc_controller:rt.priority:=40']


def test_a_node_program_ends_without_the_interpreter_finalization(tmp_path):
    """After its teardown a node process exits at once (rosenv.end_process): no final
    garbage collection of its whole heap, which kept a plant busy long after its session
    (py-spy: gc_collect_main, no Python frame left); its buffered output still arrives."""
    prog = tmp_path / 'plant_sim.py'          # named as a node program
    prog.write_text(textwrap.dedent('''
        import atexit, sys
        from ulel_session.rosenv import end_process, is_node_program
        atexit.register(lambda: print('finalized', flush=True))
        print('node program', is_node_program())      # buffered: a pipe, no flush
        sys.stderr.write('last words\\n')
        end_process(3)
        print('not reached', flush=True)
    '''))
    other = tmp_path / 'some_tool.py'
    other.write_text('from ulel_session.rosenv import is_node_program\n'
                     'print(is_node_program())\n')
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, str(prog)], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 3, r.stderr
    assert r.stdout.splitlines() == ['node program True'], r.stdout
    assert 'last words' in r.stderr
    r = subprocess.run([sys.executable, str(other)], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.stdout.strip() == 'False'
    assert not rosenv.is_node_program()        # a test process keeps its finalization
