"""The wire's CDR fast paths: the bytes the nodes publish are the bytes rclpy serializes
(except alignment padding, which rclpy leaves uninitialised and ours sets to zero), and
decoding bytes gives what decoding the message gives, for the graph's own writers (fast
path) and for any other writer (full checks, the same refusals)."""
from __future__ import annotations

import array
import math

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ulel_session import wire as W

DT = 0.004


def same_message(ours: bytes, theirs: bytes, msg_type):
    """The same CDR message: same length, same bytes but for padding (zero in ours), and
    the same fields once deserialized."""
    assert len(ours) == len(theirs)
    diff = [i for i in range(len(ours)) if ours[i] != theirs[i]]
    assert all(ours[i] == 0 for i in diff), diff
    assert deserialize_message(ours, msg_type) == deserialize_message(theirs, msg_type)
PERIOD = W.dt_ns(DT)
LAYOUTS = [W.REFERENCE_LAYOUT, W.TORQUE_LAYOUT, W.CONTROLLER_STATE_LAYOUT, W.GAINS_LAYOUT,
           W.PSO_STATUS_LAYOUT, *W.DISTURBANCE_LAYOUTS.values()]


@pytest.mark.parametrize('seed', range(3))
def test_joint_state_bytes_equal_rclpy_serialization(seed):
    rng = np.random.default_rng(seed)
    obj, raw = W.JointStateEncoder(DT), W.JointStateEncoder(DT, raw=True)
    for _ in range(100):
        k = int(rng.integers(0, 2**31))
        q, qd, e = rng.normal(size=(3, 2)) * 10.0 ** rng.integers(-8, 4)
        b = raw.msg(k, q, qd, e)
        assert isinstance(b, bytes)
        same_message(b, serialize_message(obj.msg(k, q, qd, e)), JointState)
        k2, q2, qd2, e2 = W.decode_joint_state(b, PERIOD)
        k3, q3, qd3, e3 = W.decode_joint_state(deserialize_message(b, JointState), PERIOD)
        assert k2 == k3 == k
        assert list(q2) == list(q3) == [float(x) for x in q]        # bit-exact
        assert list(qd2) == list(qd3) and list(e2) == list(e3)


@pytest.mark.parametrize('lay', LAYOUTS, ids=lambda lay: lay.labels[0][:24])
def test_array_bytes_equal_rclpy_serialization(lay):
    rng = np.random.default_rng(1)
    obj, raw = lay.encoder(), lay.encoder(raw=True)
    for k in (0, 1, 12345, 2**40):
        vals = rng.normal(size=(lay.nq, lay.nj))
        for e in (obj, raw):
            e.a[:] = vals
            e.head(k, DT)
        b = raw.msg()
        same_message(b, serialize_message(obj.msg()), Float64MultiArray)
        k2, a2 = lay.decode(b, DT)
        k3, a3 = lay.decode(obj.msg(), DT)
        assert k2 == k3 == k
        np.testing.assert_array_equal(a2, a3)


def test_clock_bytes_equal_rclpy_serialization():
    for k in (0, 1, 249, 250, 10**9):
        from rosgraph_msgs.msg import Clock
        same_message(W.clock_cdr(k, PERIOD), serialize_message(W.clock_msg(k, PERIOD)), Clock)


def _torque_msg(k, u, labels=None, data_offset=0):
    lay = W.TORQUE_LAYOUT
    m = Float64MultiArray()
    m.layout.dim = lay.dims()
    if labels:
        m.layout.dim = [MultiArrayDimension(label=labels[0], size=lay.nq, stride=lay.size),
                        MultiArrayDimension(label=labels[1], size=lay.nj, stride=lay.nj)]
    m.layout.data_offset = data_offset
    m.data = array.array('d', [k, k, k * DT, k * DT, u[0], u[1]])
    return m


@pytest.mark.parametrize('bad, reason', [
    (dict(u=(math.nan, 0.0)), 'non_finite'),
    (dict(u=(math.inf, 0.0)), 'non_finite'),
    (dict(labels=('quantity: step,t,x', 'joint: shoulder,elbow')), 'layout'),
    (dict(data_offset=1), 'layout'),
])
def test_foreign_or_bad_bytes_get_the_same_refusal(bad, reason):
    """A message from another writer (other labels, offset, values): the bytes and the
    message object are refused for the same reason."""
    m = _torque_msg(7, bad.pop('u', (1.0, 2.0)), **bad)
    with pytest.raises(W.MessageError) as e1:
        W.decode_torque(m, DT)
    with pytest.raises(W.MessageError) as e2:
        W.decode_torque(serialize_message(m), DT)
    assert e1.value.reason == e2.value.reason == reason


def test_truncated_or_garbage_bytes_are_a_cdr_refusal():
    good = serialize_message(_torque_msg(3, (1.0, 2.0)))
    for b in (good[:-3], good[:20], b'\x00\x01\x00\x00' + b'\xff' * 12, b''):
        with pytest.raises(W.MessageError) as e:
            W.decode_torque(b, DT)
        assert e.value.reason in ('cdr', 'length', 'layout')
    with pytest.raises(W.MessageError) as e:
        W.decode_joint_state(b'\x00\x01\x00\x00garbage', PERIOD)
    assert e.value.reason == 'cdr'


def test_padding_garbage_of_another_writer_is_decoded_alike():
    """rclpy leaves padding bytes uninitialised: such bytes miss the fast path and decode
    (slower) to the same values."""
    raw = W.JointStateEncoder(DT, raw=True)
    b = bytearray(raw.msg(9, (0.5, -0.5), (1.0, 2.0), (3.0, 4.0)))
    t = W._JS
    pad = t.offsets[0] - 4          # the 4 padding bytes before the position values
    b[pad:pad + 4] = b'\xff' * 4
    got = W.decode_joint_state(bytes(b), PERIOD)
    assert (got[0], list(got[1]), list(got[2]), list(got[3])) == (
        9, [0.5, -0.5], [1.0, 2.0], [3.0, 4.0])
    lay = W.GAINS_LAYOUT                 # its data count is followed by 4 padding bytes
    pre = lay.cdr_prefix
    assert pre[-4:] == bytes(4) and int.from_bytes(pre[-8:-4], 'little') == lay.size
    e = lay.encoder(raw=True)
    e.a[1:3] = [[1.5, -2.5], [3.0, 4.0]]
    e.head(4)
    a = bytearray(e.msg())
    a[len(pre) - 4:len(pre)] = b'\xee' * 4
    k, theta = W.decode_gains(bytes(a))
    assert k == 4 and list(theta) == [1.5, -2.5, 3.0, 4.0]


def test_joint_state_of_another_writer_takes_the_full_checks():
    """A frame_id, other names, one joint, a stamp off the grid: each decoded from bytes
    as from the object."""
    m = JointState()
    m.header.frame_id = 'base'
    m.header.stamp.sec, m.header.stamp.nanosec = 1, 8_000_000
    m.name = list(W.JOINTS)
    m.position, m.velocity, m.effort = [0.1, 0.2], [0.3, 0.4], []
    k, q, qd, e = W.decode_joint_state(serialize_message(m), PERIOD)
    assert (k, list(q), list(qd), list(e)) == (252, [0.1, 0.2], [0.3, 0.4], [0.0, 0.0])
    m.name = ['elbow', 'shoulder']
    with pytest.raises(W.MessageError, match='names'):
        W.decode_joint_state(serialize_message(m), PERIOD)
    m.name = list(W.JOINTS)
    m.header.stamp.nanosec = 8_000_001
    with pytest.raises(W.MessageError) as e:
        W.decode_joint_state(serialize_message(m), PERIOD)
    assert e.value.reason == 'stamp'
    raw = W.JointStateEncoder(DT, raw=True)
    b = bytearray(raw.msg(5, (0.0, 0.0), (0.0, math.nan), (0.0, 0.0)))
    with pytest.raises(W.MessageError) as e:
        W.decode_joint_state(bytes(b), PERIOD)
    assert e.value.reason == 'non_finite'


@pytest.mark.parametrize('dims, data', [
    ([], []), ([], [1.5]), ([('u', 2, 2)], [1.0, -2.0]),
    ([('k', 1, 9), ('q[rad]', 2, 8), ('', 0, 0)], list(np.linspace(-1, 1, 9))),
    ([('x' * 7, 3, 3)], []),
])
def test_one_array_parser_for_the_bags_and_the_wire(dims, data):
    """bag.cdr.scan_float64_multi_array serves both readers: every layout rclpy serializes
    (empty data included, which rclpy writes without alignment padding) gives its fields."""
    from ulel_session.bag import cdr
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=lb, size=sz, stride=st) for lb, sz, st in dims]
    msg.layout.data_offset = 3
    msg.data = array.array('d', data)
    b = serialize_message(msg)
    got_dims, offset, pos, count = cdr.scan_float64_multi_array(b)
    assert got_dims == [(lb.encode(), sz, st) for lb, sz, st in dims]
    assert (offset, count) == (3, len(data)) and pos + 8 * count == len(b)
    key, view = cdr.fma(b)                           # bags: exact length
    assert key == tuple(got_dims) + (3,)
    np.testing.assert_array_equal(view, data)
    v = W.parse_cdr_float64_multi_array(b)           # the wire: any writer
    assert [(d.label, d.size, d.stride) for d in v.layout.dim] == dims
    np.testing.assert_array_equal(v.data, data)
    assert cdr.fma_data_offset(b + b'\x00' * 8) is None          # not exactly one message
    with pytest.raises(ValueError, match='truncated|beyond|not little-endian'):
        W._parse_f64ma(b[:-8] if data else b[:12])


def test_array_parser_refuses_an_absurd_dimension_count():
    from ulel_session.bag import cdr
    b = b'\x00\x01\x00\x00' + (65).to_bytes(4, 'little') + b'\x00' * 16
    with pytest.raises(ValueError, match='65 dims'):
        cdr.scan_float64_multi_array(b)
    with pytest.raises(W.MessageError):
        W.parse_cdr_float64_multi_array(b)


@pytest.mark.parametrize('lay', LAYOUTS, ids=lambda lay: lay.labels[0][:24])
def test_decoded_array_is_the_same_type_from_every_writer(lay):
    """Own CDR bytes (fast path), another writer's bytes (full checks) and a message object
    all decode to a writable C-order float64 array of its own: numba specialises per type,
    and a new type met in a session costs the loop a compilation or a cache load."""
    enc = lay.encoder(raw=True)
    enc.a[:] = np.arange(lay.size, dtype=float).reshape(lay.nq, lay.nj)
    k = 7
    enc.head(k, DT)
    b = enc.msg()
    foreign = b + bytes(4)                  # a longer buffer misses the fast path
    assert lay.is_own_cdr(b) and not lay.is_own_cdr(foreign)
    msg = deserialize_message(b, Float64MultiArray)
    for src in (b, foreign, msg):
        k2, a = lay.decode(src, DT)
        assert k2 == k
        assert a.dtype == np.float64 and a.shape == (lay.nq, lay.nj)
        assert a.flags.writeable and a.flags.c_contiguous
        a[0, 0] = -1.0                               # writable, and not the message's
    assert lay.decode(b, DT)[1][0, 0] == k
