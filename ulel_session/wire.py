"""The wire contract of the node graph: topics, QoS, layouts and every message conversion.

Everything two nodes must agree on lives here, once (the names are the contract: nodes built
from them cannot disagree): topic names and types (:data:`TOPIC_TYPES`), QoS profiles
(:func:`qos_for`, :func:`sub_qos`), joint names, the labelled Float64MultiArray layouts, the
encoders and the validating decoders, the start barrier (``/session/ready``), the end notice
(``/session/done``), ``/diagnostics`` (message helpers and counters). No Node here: the node
base (:class:`GraphNode`, :class:`PlantBarrier`) is :mod:`ulel_session.node_base`, and
:mod:`ulel_session.graph` re-exports both (``from ulel_session import graph as G``). Layer 1
(README, Design): bag tools, the batch bag writer and the layouts import this module only.

Layouts
-------
Every Float64MultiArray is 2-D ``[quantity x joint]``, row-major::

    dim[0]  label 'quantity: step,t,q_d,...'   size n_q   stride 2 n_q
    dim[1]  label 'joint: shoulder,elbow'      size 2     stride 2
    data_offset 0,  data[2 i + j] = quantity i of joint j

Scalars (step, t, J, iterations, ...) are stored in both joint columns so the array stays
rectangular; decoders check both copies are equal. ``step`` is always row 0: the step index
``k`` travels with every message, and ``t_k = k dt`` is recomputed from ``k`` by whoever needs
it (never from a float stamp), so the graph reproduces :func:`ulel_session.batch.run` bit for
bit. /joint_states carries ``k`` in its stamp: ``header.stamp = k * dt`` exactly, in integer
nanoseconds (session time, in both modes).

==================  ============================================================
topic               quantities (rows)
==================  ============================================================
/reference          step, t, q_d, q_d_dot, q_d_ddot
/disturbance        step, t, d[rad/s^2] (acceleration)  or  d[N m] (torque)
/torque_command     step, t, u
/controller_state   step, t, q, q_dot, q_d, q_d_dot, q_d_ddot, e, e_dot, S, z_prev, z, u,
                    K1, K2, saturated
/gains              step, K1, K2          (the gains to apply at sample ``step``)
/pso/status         step, J, dK1, dK2, iterations, evaluations, compute_time_s
==================  ============================================================

/joint_states (sensor_msgs/JointState): names shoulder, elbow; position (rad), velocity
(rad/s), effort = the torque the plant applied over the previous sample (N m; 0 at k = 0).

QoS
---
Lockstep: every data topic reliable, keep-all, volatile (nothing is dropped; the k-th
message belongs to step k; nothing is published before the start barrier). Real time:
writers reliable keep-last 1024 (a slow reader never blocks a writer; a recorder may still
ask for reliable delivery); readers of the state/command stream (/joint_states,
/torque_command, /controller_state) best effort keep-last 1 (the latest sample wins, no
retransmission delays), readers of the look-ahead streams (/reference, /disturbance) and of
/gains reliable keep-last 1024. /estop and /session/done: reliable, transient local, depth 1
(latched). /session/ready: reliable, transient local, depth 16.

Start barrier (both modes)
--------------------------
Each node checks its own endpoints on a wall timer (start only, never in the data path): each
writer is read by its required number of graph nodes, counted by node name (plant side,
reference generator, controller, PSO server: a foreign reader such as ``ros2 topic echo``
never stands in for one), and by ``session_recorder`` when ``expect_recorder`` is true, and
every compatible reader of the topic is matched; each reader has at least one matched
writer. Then it publishes ``'<node> [needs=a,b]'`` on the latched /session/ready (the
adaptive controller needs ``pso_gain_server``). plant_sim starts (publishes step 0) only when
it is ready itself and has the ready message of every participant (its ``participants``
parameter plus every ``needs``), and, when ``plant.q0`` is empty, /reference(0) (the initial
state is the reference at t = 0, as in ``factory.make_plant``). Nothing is published on a data
topic before its writer is matched, so volatile keep-all delivery loses nothing.

End
---
After ``n = duration / dt`` steps plant_sim publishes the latched /session/done (``n``),
flushes its writers (``wait_for_all_acked``, bounded) and exits 0. The other nodes keep
running until they are stopped (SIGINT/SIGTERM: exit 0), or, with ``exit_on_done: true``,
finish by themselves once they have done their part of step ``n - 1``. Failures end the plant with a
non-zero code and a message naming what is missing: 2 = start barrier not met within
``start_timeout``, 3 = a lockstep step waited longer than ``lockstep_timeout``.
"""
from __future__ import annotations

import array
import math
import struct

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Int64, MultiArrayDimension, String

from ulel_sim.supervisor import Counts

from .bag.cdr import STAMP as _STAMP, scan_float64_multi_array
from .bag.interfaces import message_class as type_class
from .stats import RingStats  # noqa: F401 (part of the contract's diagnostics helpers)

# ------------------------------------------------------------------------ names

JOINTS = ('shoulder', 'elbow')
N_JOINTS = 2

CLOCK = '/clock'
JOINT_STATES = '/joint_states'
REFERENCE = '/reference'
DISTURBANCE = '/disturbance'
TORQUE_COMMAND = '/torque_command'
CONTROLLER_STATE = '/controller_state'
GAINS = '/gains'
PSO_STATUS = '/pso/status'
ESTOP = '/estop'
DIAGNOSTICS = '/diagnostics'
SESSION_DONE = '/session/done'
SESSION_READY = '/session/ready'

#: topic -> ROS type name of every graph topic
TOPIC_TYPES = {
    CLOCK: 'rosgraph_msgs/msg/Clock',
    JOINT_STATES: 'sensor_msgs/msg/JointState',
    REFERENCE: 'std_msgs/msg/Float64MultiArray',
    DISTURBANCE: 'std_msgs/msg/Float64MultiArray',
    TORQUE_COMMAND: 'std_msgs/msg/Float64MultiArray',
    CONTROLLER_STATE: 'std_msgs/msg/Float64MultiArray',
    GAINS: 'std_msgs/msg/Float64MultiArray',
    PSO_STATUS: 'std_msgs/msg/Float64MultiArray',
    ESTOP: 'std_msgs/msg/Bool',
    DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
    SESSION_DONE: 'std_msgs/msg/Int64',
    SESSION_READY: 'std_msgs/msg/String',
}

def message_class(topic: str):
    """The message class of a graph topic (the bag layer's one type lookup)."""
    return type_class(TOPIC_TYPES[topic])


#: the per-step data topics (the ones a recorder must get completely)
DATA_TOPICS = (CLOCK, JOINT_STATES, REFERENCE, DISTURBANCE, TORQUE_COMMAND,
               CONTROLLER_STATE, GAINS, PSO_STATUS)

#: node names of the graph
PLANT, REFERENCE_GENERATOR, CONTROLLER, PSO_SERVER, RECORDER = (
    'plant_sim', 'reference_generator', 'st_smc_controller', 'pso_gain_server', 'session_recorder')

# ------------------------------------------------------------------------ QoS

#: real-time writers of the streams that run ahead of the loop (/reference, /disturbance,
#: /gains): the newest 1024 samples (4 s; the reference's lead is 0.4 s)
REALTIME_DEPTH = 1024
#: real-time writers of the per-step answers (:data:`_LATEST_TOPICS`): the graph reads only
#: the newest of each (best effort, depth 1), and a reliable reader (the recorder, a
#: plotter, ``ros2 topic echo``) is repaired from the newest 16 (64 ms; the recorder's
#: 4 MB socket buffer, not the writer's history, is what carries it through a stall). A
#: reliable writer resends up to its whole history to a reader that fell behind, at every
#: heartbeat: with 1024, foreign readers frozen or stopped under gdb beside a session made
#: the writers' repair threads take 60 % of a core and the loop missed 3-6 % of its
#: deadlines (bench/bench_isolation.py; 1.1 % with 64, 0.08 % with 16)
REALTIME_ANSWER_DEPTH = 16


def _keep_last(depth, rel=ReliabilityPolicy.RELIABLE, dur=DurabilityPolicy.VOLATILE):
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=rel, durability=dur)


LOCKSTEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
REALTIME_PUB_QOS = _keep_last(REALTIME_DEPTH)
REALTIME_ANSWER_QOS = _keep_last(REALTIME_ANSWER_DEPTH)
REALTIME_LATEST_QOS = _keep_last(1, ReliabilityPolicy.BEST_EFFORT)
#: real-time readers of the stream topics (/reference, /disturbance, /gains): what the
#: writers keep, the same profile (reliable, the newest REALTIME_DEPTH)
REALTIME_STREAM_QOS = REALTIME_PUB_QOS
LATCHED_QOS = _keep_last(1, dur=DurabilityPolicy.TRANSIENT_LOCAL)
READY_QOS = _keep_last(16, dur=DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_QOS = _keep_last(10)

_LATEST_TOPICS = (JOINT_STATES, TORQUE_COMMAND, CONTROLLER_STATE, CLOCK, PSO_STATUS)


def qos_for(topic: str, realtime: bool = False) -> QoSProfile:
    """QoS of the publishers of ``topic`` (a recorder subscribing with it gets everything)."""
    if topic in (ESTOP, SESSION_DONE):
        return LATCHED_QOS
    if topic == SESSION_READY:
        return READY_QOS
    if topic == DIAGNOSTICS:
        return DIAGNOSTICS_QOS
    if not realtime:
        return LOCKSTEP_QOS
    return REALTIME_ANSWER_QOS if topic in _LATEST_TOPICS else REALTIME_PUB_QOS


def sub_qos(topic: str, realtime: bool = False) -> QoSProfile:
    """QoS of the graph's own subscriptions to ``topic``."""
    if topic in (ESTOP, SESSION_DONE, SESSION_READY, DIAGNOSTICS):
        return qos_for(topic)
    if not realtime:
        return LOCKSTEP_QOS
    return REALTIME_LATEST_QOS if topic in _LATEST_TOPICS else REALTIME_STREAM_QOS


# ------------------------------------------------------------------------ errors


class MessageError(ValueError):
    """A message refused by a decoder; ``reason`` is a short key for the counters."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f'{reason}: {detail}')
        self.reason = reason


# ------------------------------------------------------------------------ CDR

class _Dim:
    __slots__ = ('label', 'size', 'stride')


class _Layout:
    __slots__ = ('dim', 'data_offset')


class ArrayView:
    """A Float64MultiArray read straight from its CDR bytes: ``layout.dim[i].label/size/
    stride``, ``layout.data_offset`` and ``data`` (a read-only float64 ndarray), what the
    decoders of this module read (duck-typed)."""

    __slots__ = ('layout', 'data')


_U32 = struct.Struct('<I')


class _Cdr:
    """A little-endian CDR writer (XCDR1, what rmw_fastrtps writes), zero padding: builds
    the fixed parts of the graph's messages once."""

    def __init__(self):
        self.b = bytearray(b'\x00\x01\x00\x00')   # encapsulation: CDR_LE, no options

    def align(self, n: int):
        self.b.extend(bytes(-(len(self.b) - 4) % n))

    def u32(self, v: int):
        self.align(4)
        self.b.extend(_U32.pack(v))

    def string(self, text: str):
        raw = text.encode('utf-8') + b'\x00'
        self.u32(len(raw))
        self.b.extend(raw)

    def doubles(self, n: int) -> int:
        """A sequence of ``n`` float64 (zeros); returns the byte offset of the first."""
        self.u32(n)
        self.align(8)
        at = len(self.b)
        self.b.extend(bytes(8 * n))
        return at


def parse_cdr_float64_multi_array(buf: bytes) -> ArrayView:
    """Parse a little-endian CDR std_msgs/Float64MultiArray (about 10x faster than
    ``deserialize_message``, values bit-exact); :class:`MessageError` (``cdr``, a
    ValueError) when it is not one."""
    try:
        return _parse_f64ma(buf)
    except (ValueError, struct.error, IndexError) as exc:
        raise MessageError('cdr', f'not a std_msgs/Float64MultiArray ({exc})') from None


def _parse_f64ma(buf) -> ArrayView:
    dims, data_offset, pos, n = scan_float64_multi_array(buf)
    if pos + 8 * n > len(buf):
        raise ValueError('data beyond the buffer')
    lay = _Layout()
    lay.dim = []
    for label, size, stride in dims:
        d = _Dim()
        d.label = label.decode('utf-8', 'replace')
        d.size, d.stride = size, stride
        lay.dim.append(d)
    lay.data_offset = data_offset
    v = ArrayView()
    v.layout = lay
    v.data = np.frombuffer(buf, dtype='<f8', count=n, offset=pos)
    return v


# ------------------------------------------------------------------------ time

def dt_ns(dt: float) -> int:
    """The sample time in integer nanoseconds (stamps are ``k * dt_ns``)."""
    n = int(round(dt * 1e9))
    if n <= 0:
        raise ValueError(f'session.dt: {dt!r} s is not a positive number of nanoseconds')
    return n


def stamp_of(k: int, period_ns: int) -> Time:
    ns = k * period_ns
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def step_of_stamp(stamp, period_ns: int) -> int:
    """``k`` from a stamp ``k * dt`` (exact integer arithmetic); MessageError otherwise."""
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    k, rem = divmod(ns, period_ns)
    if rem or ns < 0:
        raise MessageError('stamp', f'stamp {ns} ns is not a multiple of dt = {period_ns} ns')
    return k


# ------------------------------------------------------------------------ layouts


class ArrayLayout:
    """A labelled ``[quantity x joint]`` Float64MultiArray layout, with encoder and decoder.

    ``row[name]`` is the row index of a quantity. :meth:`encoder` gives a reusable message
    with a preallocated buffer; :meth:`decode` validates a message and returns ``(k, a)``,
    ``a`` an ``(n_q, 2)`` float64 array of its own, one type from every writer (numba: one
    specialisation per type; a read-only view cost a controller's first answer 11-21 ms).
    """

    def __init__(self, topic: str, quantities, joints=JOINTS):
        self.topic = topic
        self.quantities = tuple(quantities)
        self.joints = tuple(joints)
        self.nq = len(self.quantities)
        self.nj = len(self.joints)
        self.size = self.nq * self.nj
        self.row = {q: i for i, q in enumerate(self.quantities)}
        self.labels = ('quantity: ' + ','.join(self.quantities),
                       'joint: ' + ','.join(self.joints))
        self.has_t = 't' in self.row
        if self.quantities[0] != 'step':
            raise ValueError('row 0 of every layout is the step')
        # the serialized message up to its data (encapsulation, layout, data count, zero
        # padding): every message of this layout is cdr_prefix + 8 * size float64 bytes
        c = _Cdr()
        c.u32(2)
        for label, size, stride in ((self.labels[0], self.nq, self.size),
                                    (self.labels[1], self.nj, self.nj)):
            c.string(label)
            c.u32(size)
            c.u32(stride)
        c.u32(0)                         # data_offset
        c.u32(self.size)
        c.align(8)
        self.cdr_prefix = bytes(c.b)
        self.cdr_size = len(self.cdr_prefix) + 8 * self.size

    def dims(self):
        return [MultiArrayDimension(label=self.labels[0], size=self.nq, stride=self.size),
                MultiArrayDimension(label=self.labels[1], size=self.nj, stride=self.nj)]

    def encoder(self, raw: bool = False) -> 'ArrayEncoder':
        """A reusable encoder; ``raw``: its ``msg()`` gives CDR bytes (:class:`RawArrayEncoder`)."""
        return RawArrayEncoder(self) if raw else ArrayEncoder(self)

    def matches(self, msg) -> bool:
        d = msg.layout.dim
        return len(d) == 2 and d[0].label == self.labels[0]

    def is_own_cdr(self, buf) -> bool:
        """True when the CDR bytes ``buf`` are a message of exactly this layout as the
        graph's writers make it (``cdr_prefix`` + the values): the fast paths."""
        return len(buf) == self.cdr_size and buf.startswith(self.cdr_prefix)

    def decode(self, msg, dt: float | None = None):
        """Validate ``msg`` (a message, or its CDR bytes as a raw subscription or a
        :class:`~ulel_session.gid_reader.GidReader` gives them); returns ``(k, a)``;
        raises :class:`MessageError`."""
        if isinstance(msg, (bytes, bytearray, memoryview)):
            if self.is_own_cdr(msg):
                # fast path (the graph's own writers): the layout is the expected one
                a = np.frombuffer(msg, dtype='<f8', offset=len(self.cdr_prefix)).copy()
                return self._check(a, dt)
            msg = parse_cdr_float64_multi_array(msg)    # a foreign writer: the full checks
        dims = msg.layout.dim
        if len(dims) != 2:
            raise MessageError('layout', f'expected 2 dims (quantity, joint), got {len(dims)}')
        d0, d1 = dims
        if d0.label != self.labels[0] or d1.label != self.labels[1]:
            raise MessageError('layout', f'labels {d0.label!r}, {d1.label!r}; expected '
                                         f'{self.labels[0]!r}, {self.labels[1]!r}')
        if (d0.size != self.nq or d1.size != self.nj or d0.stride != self.size
                or d1.stride != self.nj or msg.layout.data_offset != 0):
            raise MessageError('layout', f'sizes/strides {d0.size}x{d1.size} '
                                         f'({d0.stride},{d1.stride}) offset '
                                         f'{msg.layout.data_offset}; expected '
                                         f'{self.nq}x{self.nj} ({self.size},{self.nj}) 0')
        data = msg.data
        if len(data) != self.size:
            raise MessageError('length', f'{len(data)} values, expected {self.size}')
        a = np.array(data, dtype=np.float64)        # a copy, writable, whatever ``data`` is
        return self._check(a, dt)

    def _check(self, a, dt):
        """Values of a well-formed layout: finite, one integer step, ``t = k dt``."""
        if not np.isfinite(a).all():
            raise MessageError('non_finite', 'NaN or Inf in the data')
        a = a.reshape(self.nq, self.nj)
        s = a[0, 0]
        if a[0, 1] != s or s < 0 or s != math.floor(s) or s > 2.0**52:
            raise MessageError('step', f'step row {a[0].tolist()} is not one integer >= 0')
        k = int(s)
        if self.has_t and dt is not None:
            t = k * dt
            r = self.row['t']
            if a[r, 0] != t or a[r, 1] != t:
                raise MessageError('time', f't row {a[r].tolist()} is not k dt = {t!r}')
        return k, a


class ArrayEncoder:
    """Reusable message and buffer of one layout: fill :attr:`a`, then :meth:`msg`."""

    def __init__(self, layout: ArrayLayout):
        self.layout = layout
        self.buf = array.array('d', bytes(8 * layout.size))
        self.a = np.frombuffer(self.buf, dtype=np.float64).reshape(layout.nq, layout.nj)
        self._msg = Float64MultiArray()
        self._msg.layout.dim = layout.dims()
        self._msg.layout.data_offset = 0

    def head(self, k: int, dt: float | None = None):
        """Write the step row (and ``t = k dt`` when the layout has it)."""
        a = self.a
        a[0, 0] = a[0, 1] = k
        if self.layout.has_t:
            a[1, 0] = a[1, 1] = k * dt
        return a

    def msg(self) -> Float64MultiArray:
        self._msg.data = self.buf
        return self._msg

    def cdr(self) -> bytes:
        """The same message as CDR bytes (the bytes ``serialize_message(self.msg())`` gives,
        with zero padding, at a fraction of its cost): ``Publisher.publish`` takes them as
        they are."""
        return self.layout.cdr_prefix + self.buf.tobytes()


class RawArrayEncoder(ArrayEncoder):
    """An :class:`ArrayEncoder` whose :meth:`msg` gives the CDR bytes (the nodes' writers:
    no message object is converted on the hot path; the bytes are the ones rclpy would
    serialize, so every reader, ``ros2 topic echo`` or a bag, sees the same message)."""

    msg = ArrayEncoder.cdr


REFERENCE_LAYOUT = ArrayLayout(REFERENCE, ('step', 't', 'q_d', 'q_d_dot', 'q_d_ddot'))
DISTURBANCE_UNITS = {'acceleration': 'rad/s^2', 'torque': 'N m'}
DISTURBANCE_LAYOUTS = {kind: ArrayLayout(DISTURBANCE, ('step', 't', f'd[{unit}]'))
                       for kind, unit in DISTURBANCE_UNITS.items()}
TORQUE_LAYOUT = ArrayLayout(TORQUE_COMMAND, ('step', 't', 'u'))
CONTROLLER_STATE_LAYOUT = ArrayLayout(CONTROLLER_STATE, (
    'step', 't', 'q', 'q_dot', 'q_d', 'q_d_dot', 'q_d_ddot', 'e', 'e_dot', 'S', 'z_prev', 'z',
    'u', 'K1', 'K2', 'saturated'))
GAINS_LAYOUT = ArrayLayout(GAINS, ('step', 'K1', 'K2'))
PSO_STATUS_LAYOUT = ArrayLayout(PSO_STATUS, ('step', 'J', 'dK1', 'dK2', 'iterations',
                                             'evaluations', 'compute_time_s'))

#: topic -> layout (the disturbance has one per unit)
LAYOUTS = {REFERENCE: REFERENCE_LAYOUT, TORQUE_COMMAND: TORQUE_LAYOUT,
           CONTROLLER_STATE: CONTROLLER_STATE_LAYOUT, GAINS: GAINS_LAYOUT,
           PSO_STATUS: PSO_STATUS_LAYOUT}

_CS = CONTROLLER_STATE_LAYOUT.row
CS_Q, CS_QD, CS_REF, CS_E, CS_ED, CS_S, CS_ZP, CS_Z, CS_U, CS_K, CS_SAT = (
    _CS['q'], _CS['q_dot'], _CS['q_d'], _CS['e'], _CS['e_dot'], _CS['S'], _CS['z_prev'],
    _CS['z'], _CS['u'], _CS['K1'], _CS['saturated'])


# -- /reference

def encode_reference(enc: ArrayEncoder, k: int, dt: float, ref) -> Float64MultiArray:
    """``ref`` shape (3, 2): rows q_d, q_d', q_d'' (rad, rad/s, rad/s^2)."""
    enc.head(k, dt)[2:5] = ref
    return enc.msg()


def decode_reference(msg, dt: float):
    """-> ``(k, ref)`` with ``ref`` a (3, 2) view."""
    k, a = REFERENCE_LAYOUT.decode(msg, dt)
    return k, a[2:5]


# -- /disturbance

def encode_disturbance(enc: ArrayEncoder, k: int, dt: float, d) -> Float64MultiArray:
    """``enc`` from ``DISTURBANCE_LAYOUTS[kind].encoder()``; ``d`` shape (2,)."""
    enc.head(k, dt)[2] = d
    return enc.msg()


def decode_disturbance(msg, dt: float):
    """-> ``(k, d, kind)``; the unit in the label gives the kind."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        for kind, lay in DISTURBANCE_LAYOUTS.items():
            if msg.startswith(lay.cdr_prefix):
                k, a = lay.decode(msg, dt)
                return k, a[2], kind
        msg = parse_cdr_float64_multi_array(msg)
    for kind, lay in DISTURBANCE_LAYOUTS.items():
        if lay.matches(msg):
            k, a = lay.decode(msg, dt)
            return k, a[2], kind
    labels = [d.label for d in msg.layout.dim]
    raise MessageError('layout', f'labels {labels}; expected one of '
                                 f'{[lay.labels[0] for lay in DISTURBANCE_LAYOUTS.values()]}')


# -- /torque_command

def encode_torque(enc: ArrayEncoder, k: int, dt: float, u) -> Float64MultiArray:
    enc.head(k, dt)[2] = u
    return enc.msg()


def decode_torque(msg, dt: float):
    """-> ``(k, u)`` with ``u`` shape (2,), N m."""
    k, a = TORQUE_LAYOUT.decode(msg, dt)
    return k, a[2]


# -- /controller_state

def encode_controller_state(enc: ArrayEncoder, k: int, dt: float, q, qd, ref,
                            out) -> Float64MultiArray:
    """``out`` is the :class:`~ulel_control.st_smc.ControlOutput` of sample ``k``."""
    a = enc.head(k, dt)
    a[CS_Q] = q
    a[CS_QD] = qd
    a[CS_REF:CS_REF + 3] = ref
    a[CS_E] = out.e
    a[CS_ED] = out.e_dot
    a[CS_S] = out.s
    a[CS_ZP] = out.z_prev
    a[CS_Z] = out.z
    a[CS_U] = out.u
    a[CS_K:CS_K + 2] = out.gains.reshape(2, 2)
    a[CS_SAT] = out.saturated
    return enc.msg()


class ControllerState:
    """A decoded /controller_state: views on its decoded array (shapes (2,), ref (3, 2))."""

    __slots__ = ('k', 'a')

    def __init__(self, k, a):
        self.k = k
        self.a = a

    q = property(lambda self: self.a[CS_Q])
    qd = property(lambda self: self.a[CS_QD])
    ref = property(lambda self: self.a[CS_REF:CS_REF + 3])
    e = property(lambda self: self.a[CS_E])
    e_dot = property(lambda self: self.a[CS_ED])
    s = property(lambda self: self.a[CS_S])
    z_prev = property(lambda self: self.a[CS_ZP])
    z = property(lambda self: self.a[CS_Z])
    u = property(lambda self: self.a[CS_U])
    gains = property(lambda self: self.a[CS_K:CS_K + 2].reshape(4))
    saturated = property(lambda self: self.a[CS_SAT])


def decode_controller_state(msg, dt: float) -> ControllerState:
    k, a = CONTROLLER_STATE_LAYOUT.decode(msg, dt)
    return ControllerState(k, a)


# -- /gains

def encode_gains(enc: ArrayEncoder, k: int, theta) -> Float64MultiArray:
    """Gains ``theta = [K1_1, K1_2, K2_1, K2_2]`` to apply at sample ``k``."""
    enc.head(k)[1:3] = np.asarray(theta, dtype=np.float64).reshape(2, 2)
    return enc.msg()


def decode_gains(msg):
    """-> ``(k, theta)`` with ``theta`` shape (4,)."""
    k, a = GAINS_LAYOUT.decode(msg)
    return k, a[1:3].reshape(4)


# -- /pso/status

def encode_pso_status(enc: ArrayEncoder, k: int, cost: float, increment, iterations: int,
                      evaluations: int, compute_time_s: float) -> Float64MultiArray:
    a = enc.head(k)
    a[1] = cost
    a[2:4] = np.asarray(increment, dtype=np.float64).reshape(2, 2)
    a[4] = iterations
    a[5] = evaluations
    a[6] = compute_time_s
    return enc.msg()


def decode_pso_status(msg):
    """-> ``(k, dict)`` with J, increment (4,), iterations, evaluations, compute_time_s."""
    k, a = PSO_STATUS_LAYOUT.decode(msg)
    return k, {'J': float(a[1, 0]), 'increment': a[2:4].reshape(4),
               'iterations': int(a[4, 0]), 'evaluations': int(a[5, 0]),
               'compute_time_s': float(a[6, 0])}


# -- /joint_states

class _JointStateCdr:
    """The graph's JointState in CDR (names shoulder, elbow, empty frame_id, two values per
    array, zero padding): the template bytes, the stamp's and each array's byte offsets."""

    def __init__(self):
        c = _Cdr()
        self.stamp_at = len(c.b)
        c.b.extend(bytes(8))             # header.stamp: int32 sec, uint32 nanosec
        c.string('')                     # header.frame_id
        c.u32(len(JOINTS))
        for j in JOINTS:
            c.string(j)
        self.offsets = tuple(c.doubles(2) for _ in range(3))   # position, velocity, effort
        self.template = bytes(c.b)
        self.size = len(self.template)
        self.fixed = [(self.stamp_at + 8, self.offsets[0])] + [
            (self.offsets[i] + 16, self.offsets[i + 1]) for i in range(2)]
        self.fixed_bytes = [self.template[a:b] for a, b in self.fixed]
        self.header = self.template[:self.stamp_at]


_JS = _JointStateCdr()


_D2 = struct.Struct('<2d')


class JointStateEncoder:
    """Reusable JointState of the two joints, stamped ``k * dt``; ``raw``: :meth:`msg`
    gives the CDR bytes (the bytes rclpy serializes, with zero padding, without the
    conversion)."""

    def __init__(self, dt: float, raw: bool = False):
        self.period_ns = dt_ns(dt)
        self.raw = raw
        self._msg = JointState()
        self._msg.name = list(JOINTS)
        if raw:
            self._t = _JS
            self._buf = bytearray(self._t.template)

    def msg(self, k: int, q, qd, effort):
        if self.raw:
            t, b = self._t, self._buf
            ns = k * self.period_ns
            _STAMP.pack_into(b, t.stamp_at, ns // 1_000_000_000, ns % 1_000_000_000)
            o0, o1, o2 = t.offsets
            _D2.pack_into(b, o0, float(q[0]), float(q[1]))
            _D2.pack_into(b, o1, float(qd[0]), float(qd[1]))
            _D2.pack_into(b, o2, float(effort[0]), float(effort[1]))
            return bytes(b)
        m = self._msg
        m.header.stamp = stamp_of(k, self.period_ns)
        m.position = array.array('d', (float(q[0]), float(q[1])))
        m.velocity = array.array('d', (float(qd[0]), float(qd[1])))
        m.effort = array.array('d', (float(effort[0]), float(effort[1])))
        return m


def decode_joint_state(msg, period_ns: int):
    """-> ``(k, q, qd, effort)`` (sequences of 2 floats); MessageError if malformed.

    ``msg`` is a JointState or its CDR bytes (a raw subscription)."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        t = _JS
        if len(msg) == t.size and msg[:t.stamp_at] == t.header and all(
                msg[a:b] == f for (a, b), f in zip(t.fixed, t.fixed_bytes)):
            sec, nsec = _STAMP.unpack_from(msg, t.stamp_at)
            o0, o1, o2 = t.offsets
            p = _D2.unpack_from(msg, o0)
            v = _D2.unpack_from(msg, o1)
            e = _D2.unpack_from(msg, o2)
            isf = math.isfinite
            if not (isf(p[0]) and isf(p[1]) and isf(v[0]) and isf(v[1]) and isf(e[0])
                    and isf(e[1])):
                raise MessageError('non_finite', 'NaN or Inf in the joint state')
            ns = sec * 1_000_000_000 + nsec
            k, rem = divmod(ns, period_ns)
            if rem or ns < 0:
                raise MessageError('stamp', f'stamp {ns} ns is not a multiple of dt = '
                                            f'{period_ns} ns')
            return k, p, v, e
        try:                             # another writer's layout: the full checks
            msg = deserialize_message(bytes(msg), JointState)
        except Exception as exc:         # noqa: BLE001 - rclpy raises several types
            raise MessageError('cdr', f'not a sensor_msgs/JointState ({exc})') from None
    if list(msg.name) != list(JOINTS):
        raise MessageError('names', f'joint names {list(msg.name)}, expected {list(JOINTS)}')
    p, v, e = msg.position, msg.velocity, msg.effort
    if len(p) != 2 or len(v) != 2 or len(e) not in (0, 2):
        raise MessageError('length', f'position/velocity/effort lengths {len(p)}/{len(v)}/'
                                     f'{len(e)}, expected 2/2/2')
    isf = math.isfinite
    if not (isf(p[0]) and isf(p[1]) and isf(v[0]) and isf(v[1])
            and all(isf(x) for x in e)):
        raise MessageError('non_finite', 'NaN or Inf in the joint state')
    k = step_of_stamp(msg.header.stamp, period_ns)
    return k, p, v, (e if len(e) else (0.0, 0.0))


# -- /clock, /session/done, /session/ready

def clock_msg(k: int, period_ns: int) -> Clock:
    return Clock(clock=stamp_of(k, period_ns))


_CLOCK_HEAD = b'\x00\x01\x00\x00'      # CDR little endian, no options


def clock_cdr(k: int, period_ns: int) -> bytes:
    """:func:`clock_msg` as CDR bytes (``serialize_message`` of it, without the conversion)."""
    ns = k * period_ns
    return _CLOCK_HEAD + _STAMP.pack(ns // 1_000_000_000, ns % 1_000_000_000)


def done_msg(steps: int) -> Int64:
    return Int64(data=int(steps))


def ready_msg(name: str, needs=(), fields=None) -> String:
    """``'<node> [needs=a,b] [key=value ...]'``: ``fields`` are declarations of the node
    (the plant side's ``command_delay``: the samples before a command applies)."""
    extra = ''.join(f' {k}={v}' for k, v in (fields or {}).items())
    return String(data=name + (f' needs={",".join(needs)}' if needs else '') + extra)


def parse_ready(text: str) -> tuple[str, tuple[str, ...]]:
    name, _, rest = text.strip().partition(' ')
    needs = ()
    for tok in rest.split():
        if tok.startswith('needs='):
            needs = tuple(x for x in tok[len('needs='):].split(',') if x)
    return name, needs


def ready_field(text: str, key: str) -> str | None:
    """The ``key=value`` declaration of a /session/ready text (None when absent)."""
    for tok in text.strip().split()[1:]:
        k, eq, v = tok.partition('=')
        if eq and k == key:
            return v
    return None


#: the /session/ready field in which the plant side declares its command delay (samples)
READY_DELAY = 'command_delay'


# ------------------------------------------------------------------------ diagnostics


class Counters(Counts):
    """Named event counters of a node (messages in/out, rejections by reason, ...); the
    supervisor's :class:`~ulel_sim.supervisor.Counts` plus the initial names."""

    def __init__(self, *names):
        super().__init__()
        self.declare(*names)

    def rejected(self, topic: str | None = None) -> dict[str, int]:
        pre = 'rejected ' + (f'{topic} ' if topic else '')
        return {k: v for k, v in self.c.items() if k.startswith(pre)}


def diagnostics_msg(name: str, level: int, message: str, values: dict,
                    stamp=None) -> DiagnosticArray:
    st = DiagnosticStatus(level=bytes([level]), name=name, message=message,
                          hardware_id='ulel')
    st.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    arr = DiagnosticArray(status=[st])
    if stamp is not None:
        arr.header.stamp = stamp
    return arr


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, np.integer):
        return str(int(v))
    return str(v)


def diagnostics_values(msg: DiagnosticArray) -> dict[str, dict[str, str]]:
    """``{status name: {key: value}}`` of a DiagnosticArray."""
    return {s.name: {kv.key: kv.value for kv in s.values} for s in msg.status}
