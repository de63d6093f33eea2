"""Recovery of truncated bags, the ``ulel-bag`` CLI (info, recover, reindex, play) and the
CDR fast path, on bags the writer of :mod:`ulel_session.bag` made (the helpers of
test_bag.py)."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import yaml

from ulel_session import bag as B
from ulel_session.bag_cli import main as cli_main, play
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from test_bag import (CLK, DATA, DT, FMA, JS, REPO, SEP, T0, TYPES, as_records,  # noqa: F401
                      make_session, mcap_summary, share, write_bag)


# ---------------------------------------------------------------------------------------------

def cut_in_middle(path):
    """Truncate inside a chunk in the middle; return the log time of the last complete chunk."""
    _, summary, _ = mcap_summary(path)
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    middle = chunks[len(chunks) // 2]
    cut = middle.chunk_start_offset + middle.chunk_length // 2
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    assert complete and len(complete) < len(chunks)
    with open(path, 'r+b') as f:
        f.truncate(cut)
    return max(c.message_end_time for c in complete)


def test_truncated_file_errors_then_reads_and_recovers(tmp_path):
    from rosbags.rosbag2 import Reader

    msgs = make_session(400)
    bagdir = write_bag(tmp_path / 'bag', msgs, chunk_size=4096)
    mcap = bagdir / 'session_0.mcap'
    last_time = cut_in_middle(mcap)
    expected = [r for r in as_records(msgs) if r[3] <= last_time]
    assert 0 < len(expected) < len(msgs)

    with pytest.raises(B.BagTruncatedError) as err:
        B.BagReader(bagdir)
    text = str(err.value)
    assert str(mcap) in text and 'truncated' in text and 'ulel-bag recover' in text

    reader = B.BagReader(bagdir, allow_truncated=True)
    assert reader.truncated
    assert list(reader.messages()) == expected
    assert sum(c for _, c in reader.topics().values()) == len(expected)

    res = B.recover(bagdir, tmp_path / 'fixed', salvage_partial=False)
    assert res['messages'] == len(expected)
    assert res['files'][0]['truncated'] and res['files'][0]['dropped_bytes'] > 0
    fixed = B.BagReader(tmp_path / 'fixed')
    assert not fixed.truncated
    assert list(fixed.messages()) == expected
    meta = yaml.safe_load((tmp_path / 'fixed' / 'metadata.yaml').read_text())
    assert meta['rosbag2_bagfile_information']['message_count'] == len(expected)
    with Reader(tmp_path / 'fixed') as rb:
        assert rb.message_count == len(expected)
        assert [(c.topic, t, bytes(d)) for c, t, d in rb.messages()] == [
            (r[0], r[3], r[2]) for r in expected]
        assert {c.topic: c.msgtype for c in rb.connections} == TYPES

    # In place, salvaging the complete messages of the cut chunk; original kept aside.
    (bagdir / 'metadata.yaml').unlink()  # a killed recorder leaves none
    res = B.recover(bagdir)
    assert (bagdir / 'session_0.mcap.truncated').exists()
    got = list(B.BagReader(bagdir).messages())
    assert len(got) == res['messages'] >= len(expected)
    assert got == as_records(msgs)[:len(got)]
    with Reader(bagdir) as rb:
        assert rb.message_count == len(got)


def test_recover_after_kill_9(tmp_path):
    """A recorder process killed with SIGKILL leaves a file that recover() repairs."""
    script = textwrap.dedent(f'''
        import sys, time
        from ulel_session.bag import BagWriter
        w = BagWriter(sys.argv[1], chunk_size=4096)
        w.add_topic('/controller_state', 'std_msgs/msg/Float64MultiArray')
        k = 0
        while True:
            w.write('/controller_state', b'\\x00\\x01\\x00\\x00' + k.to_bytes(8, 'little') * 10,
                    {T0} + k * 1000)
            k += 1
            if k == 3000:
                print('ready', flush=True)
            if k > 3000:
                time.sleep(0.0005)
    ''')
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, '-c', script, str(tmp_path / 'bag')],
                            stdout=subprocess.PIPE, env=env, cwd=REPO)
    try:
        assert proc.stdout.readline().strip() == b'ready'
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert not (tmp_path / 'bag' / 'metadata.yaml').exists()
    with pytest.raises(B.BagTruncatedError):
        B.BagReader(tmp_path / 'bag')
    res = B.recover(tmp_path / 'bag')
    assert res['messages'] >= 3000 - 4096 // 100
    got = list(B.BagReader(tmp_path / 'bag').messages())
    assert len(got) == res['messages']
    assert [m.log_time_ns for m in got] == [T0 + k * 1000 for k in range(len(got))]
    assert got[7].data == b'\x00\x01\x00\x00' + (7).to_bytes(8, 'little') * 10


def test_bad_inputs_raise_clear_errors(tmp_path):
    cases = {}
    cases['missing'] = tmp_path / 'does_not_exist'
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    cases['empty'] = empty
    text = tmp_path / 'notes.mcap'
    text.write_text('hello, this is not a bag\n' * 10)
    cases['not MCAP'] = text
    nobag = tmp_path / 'nobag'
    nobag.mkdir()
    (nobag / 'readme.txt').write_text('x')
    cases['not a bag'] = nobag
    stub = tmp_path / 'stub.mcap'
    stub.write_bytes(B.MCAP_MAGIC[:5])
    cases['truncated'] = stub
    badmeta = tmp_path / 'badmeta'
    badmeta.mkdir()
    (badmeta / 'metadata.yaml').write_text('just: [unclosed')
    cases['metadata'] = badmeta
    for why, path in cases.items():
        with pytest.raises(B.BagError) as err:
            B.BagReader(path)
        msg = str(err.value)
        assert str(path) in msg, (why, msg)
        assert '\n' not in msg
    assert 'empty' in str(pytest.raises(B.BagError, B.BagReader, empty).value)
    assert 'not an MCAP' in str(pytest.raises(B.BagError, B.BagReader, text).value)
    assert 'no such file' in str(pytest.raises(B.BagError, B.BagReader, cases['missing']).value)


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

def test_cli_info(tmp_path, capsys):
    bagdir = write_bag(tmp_path / 'bag', make_session(50), split_duration_s=0.1)
    assert cli_main(['info', str(bagdir)]) == 0
    out = capsys.readouterr().out
    for topic, type_name in TYPES.items():
        assert (f'Topic: {topic} | Type: {type_name} | Count: 50 | '
                f'Serialization Format: cdr') in out
    assert 'Storage id:        mcap' in out
    assert 'Messages:          150' in out
    assert 'ROS Distro:        jazzy' in out
    assert 'session_0.mcap' in out and 'session_1.mcap' in out
    assert 'Duration:          0.196s' in out
    assert 'Compression:       zstd' in out


def test_cli_errors_exit_2_without_traceback(tmp_path, capsys):
    nothing = tmp_path / 'nothing'
    notbag = tmp_path / 'notbag.mcap'
    notbag.write_text('plain text')
    msgs = make_session(300)
    bagdir = write_bag(tmp_path / 'bag', msgs, chunk_size=4096)
    cut_in_middle(bagdir / 'session_0.mcap')
    for argv, needle in ((['info', str(nothing)], 'no such file'),
                         (['info', str(notbag)], 'not an MCAP'),
                         (['info', str(bagdir)], 'ulel-bag recover'),
                         (['play', str(nothing)], 'no such file'),
                         (['recover', str(tmp_path / 'empty_dir_missing')], 'no such file')):
        assert cli_main(argv) == 2, argv
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1, captured.err
        assert lines[0].startswith('ulel-bag: error:') and needle in lines[0]
        assert 'Traceback' not in captured.err + captured.out
    assert cli_main([]) == 2
    assert 'Traceback' not in capsys.readouterr().err
    # recover, then info works
    assert cli_main(['info', '--allow-truncated', str(bagdir)]) == 0
    assert 'truncated' in capsys.readouterr().out
    assert cli_main(['recover', str(bagdir), '-o', str(tmp_path / 'out')]) == 0
    assert 'recovered' in capsys.readouterr().out
    assert cli_main(['info', str(tmp_path / 'out')]) == 0
    assert 'Topic: /joint_states' in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# Playback through rclpy
# ---------------------------------------------------------------------------------------------

def test_play_republishes_recorded_bytes(tmp_path, monkeypatch):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from ulel_session.rosenv import reserve_domain_id
    domain = reserve_domain_id()
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    msgs = make_session(40)
    bagdir = write_bag(tmp_path / 'bag', msgs)
    recorded = {t: [m[2] for m in msgs if m[0] == t] for t in ('/joint_states',
                                                                 '/controller_state')}
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    executor = None
    try:
        node = rclpy.create_node('bag_play_probe', context=ctx)
        got = {t: [] for t in recorded}
        clocks = []
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(JointState, '/joint_states',
                                 lambda b: got['/joint_states'].append(b), qos, raw=True)
        node.create_subscription(Float64MultiArray, '/controller_state',
                                 lambda b: got['/controller_state'].append(b), qos, raw=True)
        node.create_subscription(Clock, '/clock', lambda m: clocks.append(
            m.clock.sec * 1_000_000_000 + m.clock.nanosec), qos)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        stats = play(bagdir, rate=2.0, clock=True, delay=1.5, context=ctx,
                     topics=['/joint_states', '/controller_state', '/clock'])
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(
                len(got[t]) < len(recorded[t]) for t in recorded):
            time.sleep(0.05)
        while time.monotonic() < deadline and len(clocks) < 40:
            time.sleep(0.05)
        assert stats['published'] == 120 and stats['clock'] == 0
        assert got == recorded
        # --clock replays the recorded /clock, not a clock made up from wall time
        assert clocks == [m[3] for m in msgs if m[0] == '/clock']
    finally:
        if executor is not None:
            executor.shutdown()
        rclpy.try_shutdown(context=ctx)


def _sim_bag(tmp_path, duration=0.4):
    """A lockstep-style (sim-time) session folder written by the batch bag writer."""
    from ulel_session import batch
    from ulel_session.batch_bag import write_trace_bag
    cfg = batch.session_config('paper', 'classic', 'none', duration, 0)
    tr, _ = batch.run(cfg)
    write_trace_bag(tmp_path / 'sess' / 'bag', cfg, tr)
    return tmp_path / 'sess'


def test_play_clock_gives_use_sim_time_nodes_the_session_time(tmp_path, monkeypatch):
    """A use_sim_time subscriber sees the session's own time while a sim-time bag plays."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from ulel_session.rosenv import reserve_domain_id
    domain = reserve_domain_id()
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    sess = _sim_bag(tmp_path)
    reader = B.BagReader(sess)                   # a session folder is accepted
    assert reader.time_base == 'sim'
    want = [(m.data, m.log_time_ns) for m in reader.messages(['/joint_states'])]
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    executor = None
    try:
        node = rclpy.create_node('sim_time_probe', context=ctx, parameter_overrides=[
            Parameter('use_sim_time', value=True)])
        seen = []
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(JointState, '/joint_states', lambda b: seen.append(
            (b, node.get_clock().now().nanoseconds)), qos, raw=True)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        stats = play(sess, rate=4.0, clock=True, delay=1.5, context=ctx)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(seen) < len(want):
            time.sleep(0.05)
        assert [d for d, _ in seen] == [d for d, _ in want]
        assert stats['clock'] == 0                   # the recorded /clock was replayed
        # the node's clock is the session's sim time (0 .. 0.4 s), never the wall clock
        now = [t for _, t in seen]
        assert all(0 <= t <= want[-1][1] for t in now)
        assert now[-1] >= want[-2][1]
        assert all(a <= b for a, b in zip(now, now[1:]))
    finally:
        if executor is not None:
            executor.shutdown()
        rclpy.try_shutdown(context=ctx)


def test_info_shows_sim_duration_and_provenance(tmp_path, capsys):
    sess = _sim_bag(tmp_path)
    assert cli_main(['info', str(sess)]) == 0
    out = capsys.readouterr().out
    assert 'Duration:          0.400s' in out and 'Start:             0.000 s (sim time)' in out
    assert 'Complete:          yes' in out and 'controller=classic' in out
    assert 'config_digest=sha256:' in out and 'software_version=ulel' in out
    info = B.BagReader(sess).info()
    assert info['complete'] is True and info['time_base'] == 'sim'
    assert json.loads(info['session']['session_info'])['scenario'] == 'paper'


def test_recover_and_reindex_act_only_on_the_file_named(tmp_path):
    """A .mcap named is repaired/indexed alone: a neighbour bag file is never merged."""
    d = tmp_path / 'mixed'
    write_bag(tmp_path / 'a', make_session(60), chunk_size=4096)
    sess = _sim_bag(tmp_path)
    d.mkdir()
    (d / 'killed.mcap').write_bytes((tmp_path / 'a' / 'session_0.mcap').read_bytes())
    (d / 'batch.mcap').write_bytes((sess / 'bag' / 'session_0.mcap').read_bytes())
    cut_in_middle(d / 'killed.mcap')
    batch_before = (d / 'batch.mcap').read_bytes()
    res = B.recover(d / 'killed.mcap')
    assert [Path(f['path']).name for f in res['files']] == ['killed.mcap']
    meta = yaml.safe_load((d / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['relative_file_paths'] == ['killed.mcap']
    assert meta['message_count'] == res['messages'] < 180
    assert (d / 'batch.mcap').read_bytes() == batch_before
    new = B.reindex(d / 'killed.mcap')
    assert new['relative_file_paths'] == ['killed.mcap']
    assert cli_main(['reindex', str(d / 'batch.mcap')]) == 0
    meta = yaml.safe_load((d / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['relative_file_paths'] == ['batch.mcap']
    assert meta['message_count'] == B.BagReader(d / 'batch.mcap').message_count()


def test_cli_flags_are_consistent(tmp_path, capsys):
    """--allow-truncated on info/play/reindex, --out on recover, one-line errors, exit 2."""
    bagdir = write_bag(tmp_path / 'bag', make_session(300), chunk_size=4096)
    cut_in_middle(bagdir / 'session_0.mcap')
    for argv, needle in ((['reindex', str(bagdir)], '--allow-truncated'),
                         (['play', str(bagdir)], '--allow-truncated'),
                         (['play', str(bagdir), '--rate', '0'], '--rate'),
                         (['play', str(bagdir), '--ros-args', '--bogus'], '--bogus')):
        assert cli_main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert needle in err[-1] and 'Traceback' not in ''.join(err), (argv, err)
    junk = tmp_path / 'junk.mcap'
    junk.write_text('not a bag')
    assert cli_main(['recover', str(junk), '--out', str(tmp_path / 'never')]) == 2
    assert not (tmp_path / 'never').exists()          # no empty --out folder left behind
    capsys.readouterr()
    assert cli_main(['reindex', '--allow-truncated', str(bagdir)]) == 0
    assert cli_main(['recover', str(bagdir), '--out', str(tmp_path / 'fixed')]) == 0
    assert not B.BagReader(tmp_path / 'fixed').truncated


def test_cdr_fast_path_agrees_with_rclpy_and_refuses_garbage():
    from ulel_session import graph as G
    from ulel_session.bag import cdr
    msgs = make_session(5)
    for topic, _, data, *_ in msgs:
        if topic == '/joint_states':
            m = B.decode(JS, data)
            t, names, pos, vel, eff = cdr.joint_state(data)
            assert t == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            assert names == list(m.name) and list(pos) == list(m.position)
            assert list(eff) == list(m.effort) and cdr.stamp_ns(data) == t
        if topic == '/controller_state':
            key, a = cdr.fma(data)
            assert list(a) == list(B.decode(FMA, data).data)
    enc = G.TORQUE_LAYOUT.encoder()
    st = cdr.SampleTime(4_000_000)
    f = st.for_type(FMA)
    for k in (0, 7, 3):
        assert f(serialize_message(G.encode_torque(enc, k, 0.004, [1.0, 2.0]))) == k * 4_000_000
    assert st.now == 7 * 4_000_000                      # the latest sim time seen
    other = st.for_type('std_msgs/msg/Int64')
    for junk in (b'', b'\x00\x01\x00\x00', b'\x01\x00\x00\x00' + bytes(40), bytes(range(64))):
        assert cdr.fma(junk) is None and cdr.joint_state(junk) is None
        assert f(junk) == st.now and other(junk) == st.now
