"""A session's :class:`~ulel_session.batch.Trace` decoded from its bag (batch or graph).

The bag is self-describing: every Float64MultiArray carries labelled layout dims
(``quantity: e,e_dot,S,...`` and ``joint: shoulder,elbow``), so values are picked by
label, not by position. ``ulel_session.graph`` is the wiring contract; when it provides
topic names, QoS and conversions they are used, else the local fallbacks below (same
names, same labels) apply.

Step alignment (lockstep): the k-th message on each per-step topic belongs to step k.
``/joint_states(k).effort`` is the torque the plant applied over the interval ending at
``t_k`` (so ``u_applied[k]`` comes from ``/joint_states(k+1)``; the last sample's applied
torque is the commanded one clipped to the plant limit stored in the session info).
"""
from __future__ import annotations

import json
import math
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .bag import BagError, BagReader, decode

try:                                   # the wiring contract, when present
    from . import graph as _graph      # noqa: F401
except Exception:                      # pragma: no cover - graph.py being written
    _graph = None

JOINTS = ('shoulder', 'elbow')
JS = 'sensor_msgs/msg/JointState'
FMA = 'std_msgs/msg/Float64MultiArray'
CLOCK = 'rosgraph_msgs/msg/Clock'
DIAG = 'diagnostic_msgs/msg/DiagnosticArray'
BOOL = 'std_msgs/msg/Bool'

#: topic -> type of every graph topic (local fallback of graph.py's table).
TOPICS: Dict[str, str] = {
    '/clock': CLOCK,
    '/joint_states': JS,
    '/reference': FMA,
    '/disturbance': FMA,
    '/torque_command': FMA,
    '/controller_state': FMA,
    '/gains': FMA,
    '/pso/status': FMA,
    '/estop': BOOL,
    '/diagnostics': DIAG,
    '/session/done': 'std_msgs/msg/UInt64',
}

#: quantity labels (first dim) of each Float64MultiArray topic, fallback order.
QUANTITIES: Dict[str, Tuple[str, ...]] = {
    '/reference': ('q_d', 'q_d_dot', 'q_d_ddot'),
    '/disturbance': ('d',),
    '/torque_command': ('u',),
    '/controller_state': ('e', 'e_dot', 'S', 'z', 'u', 'K1', 'K2', 'step'),
    '/gains': ('K1_1', 'K1_2', 'K2_1', 'K2_2'),
    '/pso/status': ('J', 'inc_K1_1', 'inc_K1_2', 'inc_K2_1', 'inc_K2_2', 'iterations',
                    'compute_time_s', 'step'),
}

SESSION_INFO_KEY = 'ulel.session_info'


def graph_topics() -> Dict[str, str]:
    """Topic -> type of the graph (graph.py's table if it has one)."""
    for name in ('TOPIC_TYPES', 'TOPICS'):
        table = getattr(_graph, name, None) if _graph is not None else None
        if isinstance(table, dict) and table:
            out = {}
            for k, v in table.items():
                tn = v if isinstance(v, str) else getattr(v, 'type_name', None)
                if tn is None and isinstance(v, type):
                    mod = v.__module__.split('.')[0]
                    tn = f'{mod}/msg/{v.__name__}'
                if tn:
                    out[k] = tn
            if out:
                return out
    return dict(TOPICS)


# --------------------------------------------------------------------- Float64MultiArray

def _parse_label(label: str) -> Tuple[str, List[str]]:
    name, _, items = label.partition(':')
    names = [s.strip() for s in items.split(',') if s.strip()]
    return name.strip(), names


def fma_values(msg, topic: str = '') -> Dict[str, np.ndarray]:
    """Float64MultiArray -> ``{quantity: values}`` using its layout labels.

    With a 2-D layout (quantity x joint) each value is shape (n_joint,); with a 1-D
    layout each is a scalar array. Unlabelled quantities fall back to :data:`QUANTITIES`.
    """
    data = np.asarray(msg.data, dtype=float)
    dims = list(msg.layout.dim)
    off = int(msg.layout.data_offset)
    if not dims:
        names = list(QUANTITIES.get(topic, ()))
        if len(names) == len(data):
            return {n: data[i:i + 1] for i, n in enumerate(names)}
        return {'data': data}
    sizes = [int(d.size) for d in dims]
    total = int(np.prod(sizes))
    if off + total > len(data):
        raise BagError(f'{topic}: layout {sizes} does not fit {len(data)} values')
    arr = data[off:off + total].reshape(sizes) if len(sizes) > 1 else data[off:off + total]
    _, qnames = _parse_label(dims[0].label)
    if len(qnames) != sizes[0]:
        qnames = list(QUANTITIES.get(topic, ()))
        if len(qnames) != sizes[0]:
            qnames = [f'q{i}' for i in range(sizes[0])]
    return {n: np.atleast_1d(arr[i]) for i, n in enumerate(qnames)}


def fma_message(quantities: Sequence[str], values, joints: Optional[Sequence[str]] = JOINTS,
                unit: str = ''):
    """Build a labelled Float64MultiArray (``quantity`` x ``joint`` or 1-D ``quantity``)."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    v = np.asarray(values, dtype=float)
    m = Float64MultiArray()
    q_label = 'quantity: ' + ','.join(quantities) + (f' [{unit}]' if unit else '')
    if joints:
        v = v.reshape(len(quantities), len(joints))
        m.layout.dim = [
            MultiArrayDimension(label=q_label, size=len(quantities), stride=v.size),
            MultiArrayDimension(label='joint: ' + ','.join(joints), size=len(joints),
                                stride=len(joints))]
    else:
        v = v.reshape(len(quantities))
        m.layout.dim = [MultiArrayDimension(label=q_label, size=len(quantities),
                                            stride=len(quantities))]
    m.data = v.ravel().tolist()
    return m


# --------------------------------------------------------------------- session info

def session_info(reader: BagReader) -> Dict[str, Any]:
    """The session info JSON stored by the recorder / batch writer (``{}`` if none)."""
    docs = [reader.metadata] + list(reader.file_metadata())
    for doc in docs:
        cd = (doc or {}).get('custom_data') or {}
        if SESSION_INFO_KEY in cd:
            try:
                v = json.loads(cd[SESSION_INFO_KEY])
                return v if isinstance(v, dict) else {}
            except (TypeError, ValueError):
                return {}
    return {}


def minimal_cfg(info: Dict[str, Any]) -> dict:
    """The parts of a config that :func:`batch.summary_of` reads, from the session info."""
    return {'controller': {'mode': info.get('controller', 'unknown')},
            'scenario': {'name': info.get('scenario', 'unknown')},
            'subject': {'profile': info.get('subject', 'unknown')},
            'session': {'seed': info.get('seed'), 'dt': info.get('dt')}}


# --------------------------------------------------------------------- trace

NEEDED = ('/joint_states', '/controller_state')


def _collect(reader: BagReader, topics):
    out: Dict[str, list] = {t: [] for t in topics}
    pub: Dict[str, list] = {t: [] for t in topics}
    for m in reader.messages(list(topics)):
        out[m.topic].append(decode(m.type_name, m.data))
        pub[m.topic].append(m.log_time_ns)
    return out, pub


def trace_from_bag(path, *, allow_truncated: bool = False):
    """Decode a session bag into a :class:`batch.Trace` and an info dict.

    Returns
    -------
    (Trace, dict)
        The trace (row k = step k) and ``info``: the stored session info plus
        ``topics`` (counts), ``dt``, ``steps``, ``compute_time_s`` (array or None),
        ``iterations`` and ``diagnostics`` (list of decoded DiagnosticArray, realtime).

    Raises
    ------
    BagError
        Not a bag, or a topic the analysis needs is missing or empty.
    """
    from .batch import Trace
    reader = BagReader(path, allow_truncated=allow_truncated)
    tops = reader.topics()
    for t in NEEDED:
        if t not in tops or tops[t][1] == 0:
            raise BagError(f'{path}: topic {t} missing or empty; not a ULEL session bag')
    info = session_info(reader)
    want = [t for t in ('/joint_states', '/controller_state', '/reference', '/disturbance',
                        '/pso/status', '/torque_command', '/diagnostics') if t in tops]
    msgs, _ = _collect(reader, want)
    js = msgs['/joint_states']
    cs = [fma_values(m, '/controller_state') for m in msgs['/controller_state']]
    n = min(len(js), len(cs))
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in js[:n]],
                      dtype=np.int64)
    if info.get('dt'):
        dt = float(info['dt'])
    elif n > 1:
        dt = int(np.median(np.diff(stamps))) / 1e9
    else:
        dt = 0.004
    t = np.arange(n) * dt
    q = np.array([m.position[:2] for m in js[:n]], dtype=float).reshape(n, 2)
    qd = np.array([m.velocity[:2] for m in js[:n]], dtype=float).reshape(n, 2)
    eff = np.array([(list(m.effort[:2]) + [math.nan, math.nan])[:2] for m in js],
                   dtype=float).reshape(-1, 2)

    def col(name, rows=cs):
        return np.array([r[name] for r in rows[:n]], dtype=float).reshape(n, -1)

    e, e_dot, s, z, u = (col(k) for k in ('e', 'e_dot', 'S', 'z', 'u'))
    gains = np.hstack([col('K1'), col('K2')])
    u_applied = np.empty((n, 2))
    if n:
        u_applied[:-1] = eff[1:n] if len(eff) >= n else np.nan
        lim = info.get('torque_limit')
        u_applied[-1] = np.clip(u[-1], -np.asarray(lim), np.asarray(lim)) if lim else u[-1]
    ref = np.full((n, 3, 2), np.nan)
    if '/reference' in msgs:
        rr = [fma_values(m, '/reference') for m in msgs['/reference'][:n]]
        for k, r in enumerate(rr):
            ref[k] = [r['q_d'], r['q_d_dot'], r['q_d_ddot']]
    d = np.full((n, 2), np.nan)
    if '/disturbance' in msgs:
        for k, m in enumerate(msgs['/disturbance'][:n]):
            v = fma_values(m, '/disturbance')
            d[k] = next(iter(v.values()))[:2]
    cost = np.full(n, np.nan)
    inc = np.zeros((n, 4))
    compute = None
    iters = None
    if '/pso/status' in msgs and msgs['/pso/status']:
        ps = [fma_values(m, '/pso/status') for m in msgs['/pso/status']]
        steps = [int(p['step'][0]) if 'step' in p else k for k, p in enumerate(ps)]
        compute = np.full(n, np.nan)
        iters = np.full(n, np.nan)
        for k, p in zip(steps, ps):
            if 0 <= k < n:
                cost[k] = p['J'][0]
                inc[k] = [p[f'inc_{g}'][0] for g in ('K1_1', 'K1_2', 'K2_1', 'K2_2')]
                compute[k] = p.get('compute_time_s', [math.nan])[0]
                iters[k] = p.get('iterations', [math.nan])[0]
    tr = Trace(t=t, q=q, qd=qd, ref=ref, e=e, e_dot=e_dot, s=s, z=z, u=u,
               u_applied=u_applied, d=d, gains=gains, cost=cost, increment=inc)
    out = dict(info)
    out.update({'topics': {k: v[1] for k, v in tops.items()}, 'dt': dt, 'steps': n,
                'compute_time_s': compute, 'iterations': iters,
                'diagnostics': msgs.get('/diagnostics', []),
                'truncated': reader.truncated})
    return tr, out
