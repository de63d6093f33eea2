"""Offline analysis from bags: batch bag == batch summary, rosbags reads it, hand figures,
ulel-analyze error paths."""
import json
import os
import subprocess
import sys

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from types import SimpleNamespace  # noqa: E402

from ulel_session import batch  # noqa: E402
from ulel_session.analyze_cli import analyze, main as analyze_main  # noqa: E402
from ulel_session.bag import BagWriter  # noqa: E402
from ulel_session import graph as G  # noqa: E402
from ulel_session.bag_trace import FMA, JS, minimal_cfg, trace_from_bag  # noqa: E402
from ulel_session.batch_bag import write_trace_bag  # noqa: E402

FIELDS = ('t', 'q', 'qd', 'ref', 'e', 'e_dot', 's', 'z', 'u', 'u_applied', 'd', 'gains',
          'cost', 'increment')


@pytest.fixture(scope='module', params=['adaptive', 'classic'])
def batch_bag(request, tmp_path_factory):
    cfg = batch.session_config('paper', request.param, 'none', 2.0, 3)
    tr, _ = batch.run(cfg)
    d = tmp_path_factory.mktemp('bb') / 'bag'
    write_trace_bag(d, cfg, tr)
    return cfg, tr, d


def test_batch_bag_gives_batch_figures_exactly(batch_bag):
    cfg, tr, d = batch_bag
    tr2, info = trace_from_bag(d)
    for f in FIELDS:
        a, b = getattr(tr, f), getattr(tr2, f)
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), f
    want = batch.summary_of(cfg, tr, None)
    got = batch.summary_of(minimal_cfg(info), tr2, None)
    assert json.dumps(got) == json.dumps(want)
    summ = analyze(d)
    for k in want:
        if k == 'pso_cost':
            for kk, v in want[k].items():
                assert summ[k][kk] == v
        else:
            assert json.dumps(summ[k]) == json.dumps(want[k]), k


def test_rosbags_reads_batch_bag(batch_bag):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    cfg, tr, d = batch_bag
    ts = get_typestore(Stores.ROS2_JAZZY)
    n = len(tr.t)
    counts, e = {}, []
    with Reader(d) as rd:
        types = {c.topic: c.msgtype for c in rd.connections}
        for conn, _, raw in rd.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == '/controller_state':
                m = ts.deserialize_cdr(raw, conn.msgtype)
                e.append(np.asarray(m.data).reshape(-1, 2)[G.CONTROLLER_STATE_LAYOUT.row['e']])
    assert types['/joint_states'] == JS and types['/controller_state'] == FMA
    for t in ('/clock', '/joint_states', '/reference', '/disturbance', '/torque_command',
              '/controller_state'):
        assert counts[t] == n, t
    assert np.array_equal(np.array(e), tr.e)


def _synthetic(d, e_sh, e_el, diags=()):
    """A hand-made bag: errors given, torque 2 / -2 N m, gains 1, everything else 0; then
    one /diagnostics message per dict of ``diags`` (status ``_name``, default plant_sim)."""
    from ulel_session.bag_trace import DIAG
    n = len(e_sh)
    enc = G.CONTROLLER_STATE_LAYOUT.encoder()
    js = G.JointStateEncoder(0.004)
    zero = np.zeros(2)
    with BagWriter(d) as bag:
        bag.add_topic(G.JOINT_STATES, JS, G.qos_for(G.JOINT_STATES))
        bag.add_topic(G.CONTROLLER_STATE, FMA, G.qos_for(G.CONTROLLER_STATE))
        if diags:
            bag.add_topic(G.DIAGNOSTICS, DIAG, G.qos_for(G.DIAGNOSTICS))
        for i, vals in enumerate(diags):
            vals = dict(vals)
            bag.write(G.DIAGNOSTICS, serialize_message(G.diagnostics_msg(
                vals.pop('_name', 'plant_sim'), 0, 'ok', vals)), n * 4_000_000 + i)
        for k in range(n):
            tns = k * 4_000_000
            bag.write(G.JOINT_STATES, serialize_message(js.msg(k, zero, zero, (2.0, -2.0))),
                      tns)
            out = SimpleNamespace(e=np.array([e_sh[k], e_el[k]], dtype=float), e_dot=zero,
                                  s=zero, z_prev=zero, z=zero, u=np.array([2.0, -2.0]),
                                  gains=np.ones(4), saturated=zero)
            bag.write(G.CONTROLLER_STATE, serialize_message(G.encode_controller_state(
                enc, k, 0.004, zero, zero, np.zeros((3, 2)), out)), tns)


def test_synthetic_bag_hand_computed(tmp_path):
    _synthetic(tmp_path / 's', [1, -1, 1, -1], [0, 0, 3, 4])
    s = analyze(tmp_path / 's')
    assert s['steps'] == 4
    assert s['rms_e'] == [1.0, 2.5]
    assert s['max_abs_e'] == [1.0, 4.0]
    assert s['rms_u'] == [2.0, 2.0] and s['tv_u'] == [0.0, 0.0]
    assert s['dt'] == 0.004
    assert s['phases']['passive']['steps'] == 4


def _cli(args, capsys):
    rc = analyze_main(args)
    return rc, capsys.readouterr().err


def test_errors_exit_2_one_line(tmp_path, capsys):
    (tmp_path / 'empty.mcap').write_bytes(b'')
    (tmp_path / 'junk.mcap').write_bytes(b'not an mcap file at all')
    (tmp_path / 'dir').mkdir()
    _synthetic(tmp_path / 'good', [1, 2, 3], [1, 2, 3])
    with BagWriter(tmp_path / 'nojs') as bag:
        bag.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
    mcap = next((tmp_path / 'good').glob('*.mcap'))
    raw = mcap.read_bytes()
    (tmp_path / 'trunc.mcap').write_bytes(raw[:len(raw) // 2])
    for p in ('missing', 'empty.mcap', 'junk.mcap', 'dir', 'nojs', 'trunc.mcap'):
        rc, err = _cli([str(tmp_path / p)], capsys)
        assert rc == 2, p
        assert err.startswith('ulel-analyze: error:') and err.count('\n') == 1, (p, err)
        assert 'Traceback' not in err
    assert _cli([str(tmp_path / 'good'), '--json', str(tmp_path / 'o.json')], capsys)[0] == 0
    assert json.loads((tmp_path / 'o.json').read_text())['steps'] == 3


def test_cli_subprocess_no_traceback(tmp_path):
    r = subprocess.run([sys.executable, '-m', 'ulel_session.analyze_cli', str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and 'Traceback' not in r.stderr and r.stderr.count('\n') == 1


# --------------------------------------------------------------------------- quality block

def _diag_bag(d, values, n=4):
    """A hand-made session bag (errors 1, torque 2) with plant /diagnostics after it."""
    _synthetic(d, [1.0] * n, [1.0] * n, diags=values)


def test_quality_block_from_plant_diagnostics(tmp_path):
    from ulel_session.analysis import QUALITY_KEYS
    _diag_bag(tmp_path / 'b', [
        {'steps': 2, 'deadline_misses': 1, 'watchdog_trips': 0, 'rejected': 1},
        {'steps': 4, 'deadline_misses': 2, 'watchdog_trips': 1, 'rejected': 3,
         'latency_s.p99': 0.0015, 'latency_s.max': 0.004, 'period_jitter_s.p99': 0.0002,
         'safe_steps': 3, 'safe_steps_estop': 1, 'wall_s': 0.75},
        {'_name': 'st_smc_controller', 'rejected': 5}])
    s = analyze(tmp_path / 'b')
    q = s['quality']
    assert list(q) == list(QUALITY_KEYS)
    assert q['steps'] == 4 and q['deadline_misses'] == 2 and q['miss_rate'] == 0.5
    assert q['latency_p99_s'] == 0.0015 and q['latency_max_s'] == 0.004
    assert q['jitter_p99_s'] == 0.0002
    assert q['safe_steps'] == 3 and q['safe_steps_estop'] == 1
    np.testing.assert_allclose(q['safe_time_s'], 3 * 0.004, rtol=1e-15)
    assert q['watchdog_trips'] == 1 and q['rejected_inputs'] == 3 + 5
    assert q['missing_samples'] == 0
    assert s['wall_time_s'] == 0.75                # "wall (s)" of a graph session
    # the same through the CLI JSON (launch reads summary.json)
    assert analyze_main([str(tmp_path / 'b'), '--out', str(tmp_path / 'o.json')]) == 0
    assert json.loads((tmp_path / 'o.json').read_text())['quality'] == q


def test_quality_of_an_old_bag_is_null_not_a_crash(batch_bag):
    _, _, d = batch_bag
    q = analyze(d)['quality']
    assert q['missing_samples'] == 0
    for k in ('steps', 'deadline_misses', 'miss_rate', 'latency_p99_s', 'safe_time_s',
              'watchdog_trips', 'rejected_inputs'):
        assert q[k] is None, k


def test_incomplete_flag_and_truncation_reach_quality(batch_bag):
    from ulel_session.analyze_cli import analyze_trace
    _, _, d = batch_bag
    tr, info = trace_from_bag(d)
    assert analyze_trace(tr, dict(info, complete=False))['quality']['complete'] is False
    assert analyze_trace(tr, dict(info, complete=True))['quality']['complete'] is True
    info.pop('complete', None)
    assert analyze_trace(tr, info)['quality']['complete'] is None     # unknown, not a crash
    assert analyze_trace(tr, dict(info, truncated=True))['quality']['complete'] is False


def test_accepts_session_folder_bag_folder_and_mcap(batch_bag, tmp_path, capsys):
    import shutil
    _, _, d = batch_bag
    sess = tmp_path / 'session'
    shutil.copytree(d, sess / 'bag')
    mcap = next((sess / 'bag').glob('*.mcap'))
    want = analyze(d)['rms_e']
    for p in (sess, sess / 'bag', mcap):
        rc, err = _cli([str(p), '--out', str(tmp_path / 'x.json')], capsys)
        assert rc == 0, (p, err)
        assert json.loads((tmp_path / 'x.json').read_text())['rms_e'] == want


def test_out_path_checked_before_reading(batch_bag, tmp_path, capsys):
    _, _, d = batch_bag
    f = tmp_path / 'afile'
    f.write_text('x')
    for out, needle in ((f / 'x.json', 'is a file'), (tmp_path, 'is a directory'),
                        (tmp_path / 'x.txt', '.json')):
        rc, err = _cli([str(d), '--out', str(out)], capsys)
        assert rc == 2 and err.count('\n') == 1 and needle in err and '--out' in err, err
    # --json is the same option (session.sh uses it)
    rc, _ = _cli([str(d), '--json', str(tmp_path / 'j.json')], capsys)
    assert rc == 0 and (tmp_path / 'j.json').is_file()


def test_rclpy_padding_bytes_take_the_bulk_path_and_decode_exactly():
    """rclpy's serializer leaves alignment padding undefined (``ulel-batch --bag`` writes
    through it): such messages are still decoded in bulk, to the same bits as one by one;
    a message of the layout's size whose meaningful bytes differ is decoded one by one."""
    from ulel_session import bag_trace as BT
    lay = G.CONTROLLER_STATE_LAYOUT
    meaning = BT._meaning(lay)
    pad = np.flatnonzero(~meaning)
    assert len(pad) > 0                          # the layout has padding (the test can fail)
    rng = np.random.default_rng(4)
    msgs, want = [], []
    for k in range(40):
        a = rng.normal(size=(lay.nq, 2))
        a[0] = k
        raw = bytearray(lay.cdr_prefix + a.astype('<f8').tobytes())
        raw[pad[0]] = 0x5B if k % 3 else 0x00     # rclpy's leftover byte, or a zero
        msgs.append(bytes(raw))
        want.append(a)
    # a foreign writer whose layout differs in a meaningful byte, same size: not bulk
    odd = bytearray(msgs[7])
    odd[np.flatnonzero(meaning)[20]] ^= 0x01
    st = BT._ArrayStream(G.CONTROLLER_STATE, (lay,))
    for i, m in enumerate(msgs):
        st.add(m if i != 7 else bytes(odd))
    assert len(st.raw) == 39                       # all but the first taken in bulk
    with pytest.raises(BT.BagError, match='controller_state'):
        st.arrays()                                # the odd one is checked, and refused
    st = BT._ArrayStream(G.CONTROLLER_STATE, (lay,))
    for m in msgs:
        st.add(m)
    steps, vals = st.arrays()
    np.testing.assert_array_equal(steps, np.arange(40))
    np.testing.assert_array_equal(vals, np.array(want))


def test_joint_states_of_one_shape_decode_in_bulk_exactly():
    """/joint_states messages of the first one's shape (rclpy-serialized, as ``ulel-batch
    --bag`` writes them) are decoded in bulk to the bits of the one-by-one path; one of
    another length, or of the same length with another name, is decoded one by one."""
    from sensor_msgs.msg import JointState

    from ulel_session import bag_trace as BT
    from ulel_session.bag.cdr import joint_state
    period = G.dt_ns(0.004)
    rng = np.random.default_rng(8)

    def js(k, names=('shoulder', 'elbow'), frame=''):
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * period, 1_000_000_000)
        m.header.frame_id = frame
        m.name = list(names)
        m.position, m.velocity, m.effort = (rng.normal(size=2).tolist() for _ in range(3))
        return serialize_message(m)

    msgs = [js(k) for k in range(30)]
    msgs[11] = js(11, frame='exoskeleton_base')          # another length: one by one
    st = BT._JointStates(period)
    kept = [st.add(m) for m in msgs]
    assert kept == [False] + [i != 11 for i in range(1, 30)]
    one_by_one = [(k, joint_state(m)[4]) for k, m in enumerate(msgs) if not kept[k]]
    ks, es = st.arrays([k for k, _ in one_by_one], [tuple(e) for _, e in one_by_one])
    order = np.argsort(ks)
    np.testing.assert_array_equal(ks[order], np.arange(30))
    np.testing.assert_array_equal(es[order], np.array([joint_state(m)[4] for m in msgs]))
    # the same length, another joint name: checked in the bulk pass, refused one by one
    st = BT._JointStates(period)
    for k in range(5):
        st.add(js(k) if k != 3 else js(3, names=('shoulder', 'elbOw')))
    with pytest.raises(BT.BagError, match='joint_states'):
        st.arrays([], [])
