"""Tests of the rosbag2 (Jazzy) MCAP layer: ulel_session.bag and the ulel-bag CLI.

Independent checks use the ``mcap`` package's reader and ``rosbags`` (its own MCAP reader and
CDR decoder), never this module's reader alone.
"""
import json
import math
import os
import random
import subprocess
import sys
import textwrap
import tracemalloc
from pathlib import Path

import pytest
import yaml

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.duration import Duration  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from ulel_session import bag as B  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / 'data'
SEP = '=' * 80
T0 = 1_700_000_000_000_000_000
DT = 4_000_000  # 250 Hz

JS = 'sensor_msgs/msg/JointState'
FMA = 'std_msgs/msg/Float64MultiArray'
CLK = 'rosgraph_msgs/msg/Clock'
TYPES = {'/clock': CLK, '/joint_states': JS, '/controller_state': FMA}


def share(pkg_type_ext):
    return Path(sys.prefix, 'share', pkg_type_ext)


# ---------------------------------------------------------------------------------------------
# A small session: what the recorder sees
# ---------------------------------------------------------------------------------------------

def make_session(steps=300, t0=T0):
    """List of (topic, type, data, log_ns, pub_ns, values) in log-time order."""
    out = []
    for k in range(steps):
        t = t0 + k * DT
        sec, nsec = divmod(t, 1_000_000_000)
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = sec, nsec
        out.append(('/clock', CLK, serialize_message(clock), t, t, {'sec': sec, 'nanosec': nsec}))
        js = JointState()
        js.header.stamp.sec, js.header.stamp.nanosec = sec, nsec
        js.header.frame_id = 'ulel'
        js.name = ['shoulder', 'elbow']
        q = [math.sin(0.01 * k), 0.5 * math.cos(0.02 * k)]
        js.position = q
        js.velocity = [0.01 * k, -0.02 * k]
        js.effort = [1.5, -2.25 + k]
        out.append(('/joint_states', JS, serialize_message(js), t + 1000, t + 500,
                    {'name': ['shoulder', 'elbow'], 'position': q, 'sec': sec}))
        cs = Float64MultiArray()
        cs.layout.dim = [
            MultiArrayDimension(label='quantity: e,e_dot,S,z,u', size=5, stride=10),
            MultiArrayDimension(label='joint: shoulder,elbow', size=2, stride=2)]
        cs.layout.data_offset = 0
        data = [float(k + i) / 7.0 for i in range(10)]
        cs.data = data
        out.append(('/controller_state', FMA, serialize_message(cs), t + 2000, t + 1500,
                    {'labels': ['quantity: e,e_dot,S,z,u', 'joint: shoulder,elbow'],
                     'data': data}))
    return out


QOS_JS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                    reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
QOS_CS = {'history': 'keep_all', 'depth': 0, 'reliability': 1, 'durability': 'volatile'}
QOS_CLK = 1


def write_bag(directory, msgs, **kw):
    with B.BagWriter(directory, **kw) as w:
        w.add_topic('/clock', CLK, qos=QOS_CLK)
        w.add_topic('/joint_states', JS, qos=QOS_JS)
        w.add_topic('/controller_state', FMA, qos=[QOS_CS, QOS_CS])
        for topic, _t, data, log_ns, pub_ns, _v in msgs:
            w.write(topic, data, log_ns, pub_ns)
    return Path(directory)


def as_records(msgs):
    return [(m[0], m[1], m[2], m[3], m[4]) for m in msgs]


# ---------------------------------------------------------------------------------------------
# Definitions, hashes, QoS
# ---------------------------------------------------------------------------------------------

def test_bag_module_imports_without_rclpy():
    code = textwrap.dedent('''
        import sys
        import ulel_session.bag as b
        b.schema_text('sensor_msgs/msg/JointState')
        b.type_hash('std_msgs/msg/Float64MultiArray')
        b.qos_profiles_yaml([{'depth': 3}])
        bad = [m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.')]
        assert not bad, bad
        print('ok')
    ''')
    env = dict(os.environ, PYTHONPATH=str(REPO))
    res = subprocess.run([sys.executable, '-c', code], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == 'ok'


def test_schema_text_jointstate_golden_and_rosbag2_layout():
    text = B.schema_text(JS)
    golden = (DATA / 'JointState.ros2msg').read_bytes().decode('utf-8')
    assert text == golden
    # The same text assembled by hand from the installed files with rosbag2's rules:
    # root verbatim, then per new dependency (sorted, depth first) "\n" + 80 '=' + "MSG: ...".
    js = share('sensor_msgs/msg/JointState.msg').read_text()
    header = share('std_msgs/msg/Header.msg').read_text()
    stamp = share('builtin_interfaces/msg/Time.msg').read_text()
    expected = (js + '\n' + SEP + '\nMSG: std_msgs/Header\n' + header
                + '\n' + SEP + '\nMSG: builtin_interfaces/Time\n' + stamp)
    assert text == expected
    assert B.message_definition(JS) == ('ros2msg', expected)


def test_schema_text_float64multiarray_and_clock():
    text = B.schema_text(FMA)
    layout = share('std_msgs/msg/MultiArrayLayout.msg').read_text()
    dim = share('std_msgs/msg/MultiArrayDimension.msg').read_text()
    root = share('std_msgs/msg/Float64MultiArray.msg').read_text()
    # MultiArrayLayout names "MultiArrayDimension" without package: the package context applies.
    assert text == (root + '\n' + SEP + '\nMSG: std_msgs/MultiArrayLayout\n' + layout
                    + '\n' + SEP + '\nMSG: std_msgs/MultiArrayDimension\n' + dim)
    clock = B.schema_text(CLK)
    assert clock.count(SEP) == 1 and '\nMSG: builtin_interfaces/Time\n' in clock


@pytest.fixture
def fake_prefix(tmp_path, monkeypatch):
    """An install prefix with a made-up interface package, found through AMENT_PREFIX_PATH."""
    prefix = tmp_path / 'prefix'
    msg = prefix / 'share' / 'fakepkg' / 'msg'
    msg.mkdir(parents=True)
    files = {
        'Root.msg': ('# a comment naming fakepkg/Nope n\n'
                     'fakepkg/Zed z\n'
                     'B b\n'
                     'fakepkg/A[] arr\n'
                     'int32 X=1\n'
                     'string<=5 s\n'
                     'uint8[3] u\n'),
        'A.msg': 'B from_a  # unqualified: fakepkg/B\n',
        'B.msg': 'float64 v\n',
        'Zed.msg': 'fakepkg/A again\nbuiltin_interfaces/Time t',  # no final newline
        'Broken.msg': 'fakepkg/Missing m\n',
        'OnlyIdl.idl': '#include "fakepkg/msg/Inc.idl"\n\nmodule fakepkg { };\n',
        'Inc.idl': 'module fakepkg { module msg { struct Inc { double x; }; }; };\n',
    }
    for name, body in files.items():
        (msg / name).write_text(body)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    return files


def test_definition_follows_rosbag2_rules(fake_prefix):
    f = fake_prefix
    stamp = share('builtin_interfaces/msg/Time.msg').read_text()

    def delim(name, kind='MSG'):
        return f'{SEP}\n{kind}: {name}\n'

    expected = (f['Root.msg']
                + '\n' + delim('fakepkg/A') + f['A.msg']
                + '\n' + delim('fakepkg/B') + f['B.msg']
                + '\n' + delim('fakepkg/Zed') + f['Zed.msg']
                + '\n' + delim('builtin_interfaces/Time') + stamp)
    assert B.message_definition('fakepkg/msg/Root') == ('ros2msg', expected)
    assert B.message_definition('fakepkg/Root') == ('ros2msg', expected)
    # IDL fallback: the root is preceded by a delimiter too.
    assert B.message_definition('fakepkg/msg/OnlyIdl') == (
        'ros2idl', delim('fakepkg/msg/OnlyIdl', 'IDL') + f['OnlyIdl.idl'] + '\n'
        + delim('fakepkg/msg/Inc', 'IDL') + f['Inc.idl'])
    # Nothing found (or a dependency missing): rosbag2 stores encoding 'unknown', no text.
    assert B.message_definition('fakepkg/msg/Broken') == ('unknown', '')
    assert B.message_definition('fakepkg/msg/Absent') == ('unknown', '')
    with pytest.raises(B.BagError, match='fakepkg/msg/Absent'):
        B.schema_text('fakepkg/msg/Absent')
    with pytest.raises(B.BagError):
        B.split_type_name('not a type')


def test_type_hash_equals_json_file():
    for type_name in (JS, FMA, CLK):
        pkg, _, name = type_name.split('/')
        doc = json.loads(share(f'{pkg}/msg/{name}.json').read_text())
        want = [h['hash_string'] for h in doc['type_hashes'] if h['type_name'] == type_name]
        assert len(want) == 1
        got = B.type_hash(type_name)
        assert got == want[0]
        assert got.startswith('RIHS01_') and len(got) == 7 + 64
    with pytest.raises(B.BagError):
        B.type_hash('std_msgs/msg/NoSuchType')


def test_qos_profiles_yaml_jazzy_format():
    profile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=7,
                         reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         deadline=Duration(seconds=1, nanoseconds=5))
    assert B.qos_profiles_yaml([profile]) == textwrap.dedent('''\
        - history: keep_last
          depth: 7
          reliability: best_effort
          durability: transient_local
          deadline:
            sec: 1
            nsec: 5
          lifespan:
            sec: 0
            nsec: 0
          liveliness: system_default
          liveliness_lease_duration:
            sec: 0
            nsec: 0
          avoid_ros_namespace_conventions: false''')
    assert B.qos_profiles_yaml(None) == '[]'
    assert B.qos_profiles_yaml([]) == '[]'
    two = B.qos_profiles_yaml([{'history': 2, 'reliability': 1, 'durability': 2,
                                'liveliness': 1, 'lifespan': 2**63 - 1}, 5])
    loaded = yaml.safe_load(two)
    assert [p['history'] for p in loaded] == ['keep_all', 'keep_last']
    assert loaded[0]['liveliness'] == 'automatic'
    assert loaded[0]['lifespan'] == {'sec': 9223372036, 'nsec': 854775807}  # infinite
    assert loaded[1]['depth'] == 5 and loaded[1]['reliability'] == 'reliable'
    assert B.parse_qos_profiles(two) == [B.qos_profile_to_dict(p) for p in loaded]
    # Independent parser: rosbags understands the strings.
    from rosbags.rosbag2.metadata import parse_qos
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    parsed = parse_qos(B.qos_profiles_yaml([profile]))
    assert parsed[0].history == QosHistory.KEEP_LAST and parsed[0].depth == 7
    assert parsed[0].reliability == QosReliability.BEST_EFFORT
    assert parsed[0].durability == QosDurability.TRANSIENT_LOCAL
    assert parsed[0].deadline.sec == 1 and parsed[0].deadline.nsec == 5
    # Old (metadata <= 8) integer encoding is still understood when reading.
    old = '- history: 1\n  depth: 3\n  reliability: 2\n  durability: 1\n'
    assert B.parse_qos_profiles(old)[0]['reliability'] == 'best_effort'
    for bad in ({'reliability': 'sometimes'}, {'colour': 1}, 'x', True):
        with pytest.raises(B.BagError):
            B.qos_profiles_yaml([bad])
    back = B.qos_profile_from_dict(profile)
    assert back.depth == 7 and back.reliability == ReliabilityPolicy.BEST_EFFORT
    assert back.deadline.nanoseconds == 1_000_000_005


# ---------------------------------------------------------------------------------------------
# Round trip and independent readers
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize('compression', ['zstd', 'lz4', 'none'])
def test_round_trip_bytes_and_times(tmp_path, compression):
    msgs = make_session(200)
    bagdir = write_bag(tmp_path / 'bag', msgs, compression=compression, chunk_size=4096)
    reader = B.BagReader(bagdir)
    got = list(reader.messages())
    assert got == as_records(msgs)
    assert all(isinstance(m.data, bytes) for m in got)
    assert reader.topics() == {'/clock': (CLK, 200), '/joint_states': (JS, 200),
                               '/controller_state': (FMA, 200)}
    only = list(reader.messages(topics=['/joint_states']))
    assert only == [r for r in as_records(msgs) if r[0] == '/joint_states']
    window = list(reader.messages(start_ns=T0 + 10 * DT, end_ns=T0 + 20 * DT))
    assert window == [r for r in as_records(msgs) if T0 + 10 * DT <= r[3] < T0 + 20 * DT]
    info = reader.info()
    assert info['message_count'] == 600 and info['chunk_count'] > 3
    assert info['compression'] == [compression]
    assert info['start_ns'] == msgs[0][3] and info['end_ns'] == msgs[-1][3]
    assert info['ros_distro'] == 'jazzy' and info['profile'] == 'ros2'
    # The same file opened directly.
    single = B.BagReader(bagdir / 'session_0.mcap')
    assert list(single.messages()) == got
    # Decoding helper.
    decoded = B.decode(JS, got[1].data)
    assert list(decoded.name) == ['shoulder', 'elbow']
    assert list(decoded.position) == msgs[1][5]['position']


def test_out_of_order_log_times_come_back_sorted(tmp_path):
    rng = random.Random(4)
    msgs = make_session(150)
    jittered = []
    for m in msgs:
        jittered.append((m[0], m[1], m[2], m[3] + rng.randrange(-30 * DT, 30 * DT), m[4], m[5]))
    bagdir = write_bag(tmp_path / 'bag', jittered, chunk_size=2048)
    got = list(B.BagReader(bagdir).messages())
    # Sorted by log time; ties keep write order (Python's sort is stable).
    assert got == sorted(as_records(jittered), key=lambda r: r[3])


def test_rosbags_reads_the_bag(tmp_path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    msgs = make_session(120)
    bagdir = write_bag(tmp_path / 'bag', msgs, chunk_size=8192)
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bagdir) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {t: c.msgtype for t, c in conns.items()} == TYPES
        assert {t: c.msgcount for t, c in conns.items()} == {t: 120 for t in TYPES}
        assert reader.message_count == 360
        assert reader.start_time == msgs[0][3] and reader.end_time == msgs[-1][3] + 1
        for topic, conn in conns.items():
            assert conn.digest == B.type_hash(TYPES[topic])
            assert conn.msgdef.data == B.schema_text(TYPES[topic])
        assert conns['/joint_states'].ext.offered_qos_profiles[0].depth == 10
        assert len(conns['/controller_state'].ext.offered_qos_profiles) == 2
        seen = []
        for conn, ts, raw in reader.messages():
            seen.append((conn.topic, ts, bytes(raw), store.deserialize_cdr(raw, conn.msgtype)))
    assert [(s[0], s[1], s[2]) for s in seen] == [(m[0], m[3], m[2]) for m in msgs]
    for (topic, _ts, _raw, msg), m in zip(seen, msgs):
        want = m[5]
        if topic == '/clock':
            assert (msg.clock.sec, msg.clock.nanosec) == (want['sec'], want['nanosec'])
        elif topic == '/joint_states':
            assert list(msg.name) == want['name']
            assert list(msg.position) == want['position']
            assert msg.header.stamp.sec == want['sec'] and msg.header.frame_id == 'ulel'
        else:
            assert [d.label for d in msg.layout.dim] == want['labels']
            assert [d.size for d in msg.layout.dim] == [5, 2]
            assert list(msg.data) == want['data']


# ---------------------------------------------------------------------------------------------
# metadata.yaml against the MCAP files (independent mcap reader)
# ---------------------------------------------------------------------------------------------

def mcap_summary(path):
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return header, summary, metadata


@pytest.mark.parametrize('split', [{}, {'split_duration_s': 0.3},
                                   {'split_size_bytes': 12_000}])
def test_metadata_yaml_matches_mcap(tmp_path, split):
    msgs = make_session(300)
    bagdir = write_bag(tmp_path / 'bag', msgs, chunk_size=2048, **split)
    meta = yaml.safe_load((bagdir / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    files = sorted(bagdir.glob('*.mcap'), key=lambda p: int(p.stem.rsplit('_', 1)[1]))
    assert meta['relative_file_paths'] == [p.name for p in files]
    assert [f['path'] for f in meta['files']] == [p.name for p in files]
    if split:
        assert len(files) > 1
    else:
        assert len(files) == 1
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['ros_distro'] == 'jazzy'
    assert meta['compression_format'] == '' and meta['compression_mode'] == ''
    totals = {}
    for path, fmeta in zip(files, meta['files']):
        header, summary, records = mcap_summary(path)
        stats = summary.statistics
        assert header.profile == 'ros2'
        assert fmeta['message_count'] == stats.message_count
        assert fmeta['starting_time']['nanoseconds_since_epoch'] == stats.message_start_time
        assert (fmeta['duration']['nanoseconds']
                == stats.message_end_time - stats.message_start_time)
        assert summary.chunk_indexes and stats.chunk_count == len(summary.chunk_indexes)
        for cid, ch in summary.channels.items():
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == 'cdr'
            assert schema.encoding == 'ros2msg'
            assert schema.name == TYPES[ch.topic]
            assert schema.data.decode() == B.schema_text(schema.name)
            assert ch.metadata['topic_type_hash'] == B.type_hash(schema.name)
            assert set(ch.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            totals[ch.topic] = totals.get(ch.topic, 0) + stats.channel_message_counts.get(cid, 0)
        assert records['rosbag2']['ROS_DISTRO'] == 'jazzy'
        inner = yaml.safe_load(records['rosbag2']['serialized_metadata'])
        assert inner['version'] == 9
        assert inner['files'][-1] == fmeta
        if 'split_duration_s' in split:
            assert fmeta['duration']['nanoseconds'] <= 0.3e9
    assert inner == meta  # the last file carries the final metadata
    assert meta['message_count'] == sum(totals.values()) == len(msgs)
    assert meta['starting_time']['nanoseconds_since_epoch'] == msgs[0][3]
    assert meta['duration']['nanoseconds'] == msgs[-1][3] - msgs[0][3]
    by_topic = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert {k: v['message_count'] for k, v in by_topic.items()} == totals
    _, summary, _ = mcap_summary(files[0])
    for ch in summary.channels.values():
        tm = by_topic[ch.topic]['topic_metadata']
        assert tm['type'] == TYPES[ch.topic]
        assert tm['serialization_format'] == 'cdr'
        assert tm['type_description_hash'] == ch.metadata['topic_type_hash']
        assert tm['offered_qos_profiles'] == yaml.safe_load(ch.metadata['offered_qos_profiles'])
    if 'split_size_bytes' in split:
        assert all(p.stat().st_size >= 12_000 for p in files[:-1])
    # Reading across the split files gives everything back in order.
    assert list(B.BagReader(bagdir).messages()) == as_records(msgs)


def test_writer_rejects_misuse(tmp_path):
    bagdir = write_bag(tmp_path / 'bag', make_session(3))
    with pytest.raises(B.BagError, match='already holds a bag'):
        B.BagWriter(bagdir)
    with pytest.raises(B.BagError, match='compression'):
        B.BagWriter(tmp_path / 'x', compression='gzip')
    w = B.BagWriter(tmp_path / 'y')
    cid = w.add_topic('/a', FMA)
    assert w.add_topic('/a', FMA) == cid
    with pytest.raises(B.BagError, match='already added'):
        w.add_topic('/a', JS)
    with pytest.raises(B.BagError, match='unknown topic'):
        w.write('/b', b'\x00\x01\x00\x00', 1)
    w.write(cid, b'\x00\x01\x00\x00' + bytes(12), 5)
    meta = w.close()
    assert meta['message_count'] == 1
    assert w.close()['message_count'] == 1  # idempotent
    with pytest.raises(B.BagError, match='closed'):
        w.write('/a', b'', 6)
    assert list(B.BagReader(tmp_path / 'y').messages())[0].log_time_ns == 5


def test_writer_memory_stays_bounded(tmp_path):
    n = 60_000
    tracemalloc.start()
    try:
        with B.BagWriter(tmp_path / 'bag', compression='zstd') as w:
            for i in range(4):
                w.add_topic(f'/t{i}', FMA)
            base = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            for k in range(n):
                data = b'\x00\x01\x00\x00' + k.to_bytes(8, 'little') * 12  # fresh 100 B object
                w.write(k & 3, data, T0 + k * 1000)
            peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    # Keeping the messages would need > 7 MB (n * ~130 B); streaming needs about one chunk
    # (measured ~2.5 MB, independent of n).
    assert peak < 5_000_000, peak
    assert B.BagReader(tmp_path / 'bag').message_count() == n


# ---------------------------------------------------------------------------------------------
# Damaged files: truncation and recovery
