"""A session's :class:`~ulel_session.trace.Trace` decoded from its bag (batch or graph).

The bag is self-describing: every Float64MultiArray carries labelled layout dims
(``quantity: e,e_dot,S,...`` and ``joint: shoulder,elbow``), so values are picked by
label and checked against the graph's layouts (:mod:`ulel_session.graph`, the wiring
contract: one set of conversions for the nodes, the batch bag writer and this reader).

Step alignment (lockstep): the k-th message on each per-step topic belongs to step k.
``/joint_states(k).effort`` is the torque the plant applied over the interval ending at
``t_k`` (so ``u_applied[k]`` comes from ``/joint_states(k+1)``; the last sample's applied
torque is the commanded one clipped to the plant limit stored in the session info).
"""
from __future__ import annotations

import json
from typing import Any, Dict

import numpy as np

from . import wire as W
from .bag import BagError, BagReader, decode
from .bag.common import SESSION_INFO_KEY
from .bag.cdr import fma as _cdr_fma
from .bag.cdr import fma_meaning as _cdr_fma_meaning
from .bag.cdr import joint_state as _cdr_joint_state
from .bag.cdr import joint_state_shape as _cdr_joint_state_shape

JOINTS = W.JOINTS
JS = W.TOPIC_TYPES[W.JOINT_STATES]
FMA = W.TOPIC_TYPES[W.CONTROLLER_STATE]
CLOCK = W.TOPIC_TYPES[W.CLOCK]
DIAG = W.TOPIC_TYPES[W.DIAGNOSTICS]


def graph_topics() -> Dict[str, str]:
    """Topic -> type of every graph topic (the wiring contract's table)."""
    return dict(W.TOPIC_TYPES)


_MEANING: dict = {}


def _meaning(layout) -> np.ndarray:
    """The bytes of ``layout``'s CDR prefix that are not padding (:func:`fma_meaning`)."""
    if layout.cdr_prefix not in _MEANING:
        _MEANING[layout.cdr_prefix] = _cdr_fma_meaning(layout.cdr_prefix)
    return _MEANING[layout.cdr_prefix]


def _own_but_padding(layout, buf) -> bool:
    """``layout.is_own_cdr(buf)`` but for the alignment padding (rclpy's serializer leaves
    those bytes undefined; the graph's writers zero them)."""
    m, n = _meaning(layout), len(layout.cdr_prefix)
    return len(buf) == layout.cdr_size and bool(np.array_equal(
        np.frombuffer(buf, np.uint8, n)[m], np.frombuffer(layout.cdr_prefix, np.uint8)[m]))


class _ArrayStream:
    """Decode the Float64MultiArray messages of one topic into ``(steps, values)``.

    The first message is decoded by rclpy and validated by its graph layout; the later ones
    are parsed straight from their CDR bytes when their layout (labels, sizes, strides,
    offset) is the first one's, else decoded and validated again. Bit-exact either way, and
    several times faster than rclpy per message.
    """

    def __init__(self, topic: str, layouts):
        self.topic = topic
        self.layouts = layouts
        self.key = None
        self.layout = None
        self.steps: list = []
        self.blocks: list = []
        self.raw: list = []              # messages of exactly the graph's layout (bulk)
        self._own = None                 # that layout, once a message of it was seen
        self._size = 0

    def add(self, data: bytes):
        if self._own is not None and len(data) == self._size:
            self.raw.append(data)        # of the layout's size: checked and decoded in bulk
            return
        self._add_one(data)

    def _add_one(self, data: bytes):
        parsed = _cdr_fma(data)
        if parsed is not None and self.key is not None and parsed[0] == self.key:
            a = parsed[1]
            self.steps.append(a[0])
            self.blocks.append(a)
            return
        msg = decode(FMA, data)
        for cand in self.layouts:
            if cand.matches(msg):
                try:
                    _, a = cand.decode(msg)
                except W.MessageError as exc:
                    raise BagError(f'{self.topic}: {exc}') from None
                break
        else:
            raise BagError(f'{self.topic}: layout {[d.label for d in msg.layout.dim]} is not '
                           f'one of the graph\'s')
        if self.layout is None:
            self.layout = cand
            if parsed is not None and np.array_equal(parsed[1], a.reshape(-1)):
                self.key = parsed[0]
            if cand.is_own_cdr(data) or _own_but_padding(cand, data):
                # the later messages that repeat the layout's prefix up to its alignment
                # padding (an rclpy-serialized bag, e.g. ulel-batch --bag, has undefined
                # padding bytes) are this layout: decoded in bulk
                self._own = cand
                self._size = cand.cdr_size
        elif cand is not self.layout:
            raise BagError(f'{self.topic}: layout changed within the bag')
        self.steps.append(a[0, 0])
        self.blocks.append(np.asarray(a, dtype=np.float64).reshape(-1))

    def arrays(self):
        """``(steps (N,) int, values (N, n_q, 2))``."""
        v = None
        if self.raw:
            own = self._own
            n, skip = len(self.raw), len(own.cdr_prefix)
            blob = np.frombuffer(b''.join(self.raw), dtype=np.uint8).reshape(n, own.cdr_size)
            mean = _meaning(own)
            ok = np.all(blob[:, :skip][:, mean] == np.frombuffer(
                own.cdr_prefix, dtype=np.uint8)[mean], axis=1)
            for i in np.flatnonzero(~ok):          # of the size only: one by one
                self._add_one(self.raw[i])
            v = blob[ok, skip:].copy().view('<f8').reshape(int(ok.sum()), own.nq, 2)
            self.raw = []
        if not self.blocks and v is None:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 0, 2))
        nq = self.layout.nq
        parts, steps = [], []
        if self.blocks:
            parts.append(np.vstack(self.blocks).reshape(len(self.blocks), nq, 2))
            steps.append(np.asarray(self.steps, dtype=np.float64))
        if v is not None:
            parts.append(v)
            steps.append(v[:, 0, 0])
        return np.concatenate(steps).astype(np.int64), np.concatenate(parts)


class _JointStates:
    """The /joint_states messages of the shape of the first one (:func:`joint_state_shape`:
    same names, sizes and frame, the step in the stamp), decoded in bulk: their stamps and
    efforts read from one array of their bytes. The first message, and any later one that
    is not of that shape, go through the per-message path of :func:`trace_from_bag`."""

    def __init__(self, period_ns: int):
        self.period_ns = period_ns
        self.shape = None
        self.first = None
        self.raw: list = []

    def add(self, data: bytes) -> bool:
        """True when ``data`` is kept for the bulk decode."""
        if self.shape is None:
            if self.first is None:          # the reference: checked one by one
                self.first = bytes(data)
                p = _cdr_joint_state(data)
                if (p is not None and p[1] == list(JOINTS) and len(p[2]) == 2
                        and len(p[3]) == 2 and len(p[4]) == 2):
                    self.shape = _cdr_joint_state_shape(data)
            return False
        if len(data) != self.shape[0]:
            return False
        self.raw.append(data)
        return True

    def arrays(self, steps: list, effs: list):
        """``(steps (N,) int, efforts (N, 2))`` of these and the one-by-one ``steps``,
        ``effs``; a kept message that differs from the first where it must not, or whose
        stamp is not on a step, is decoded one by one."""
        k1 = np.asarray(steps, dtype=np.int64)
        e1 = np.asarray(effs, dtype=float).reshape(-1, 2)
        if not self.raw:
            return k1, e1
        size, fixed, at = self.shape
        blob = np.frombuffer(b''.join(self.raw), dtype=np.uint8).reshape(len(self.raw), size)
        ref = np.frombuffer(self.first, dtype=np.uint8)
        sec = blob[:, 4:8].copy().view('<i4')[:, 0].astype(np.int64)
        nsec = blob[:, 8:12].copy().view('<u4')[:, 0].astype(np.int64)
        ns = sec * 1_000_000_000 + nsec
        ok = (np.all(blob[:, fixed] == ref[fixed], axis=1) & (sec >= 0)
              & (nsec < 1_000_000_000) & (ns % self.period_ns == 0))
        eff = blob[ok, at:at + 16].copy().view('<f8').reshape(-1, 2)
        ks, es = [k1, ns[ok] // self.period_ns], [e1, eff]
        for i in np.flatnonzero(~ok):
            try:
                k, _, _, e = W.decode_joint_state(decode(JS, self.raw[i]), self.period_ns)
            except W.MessageError as exc:
                raise BagError(f'/joint_states: {exc}') from None
            ks.append(np.array([k], dtype=np.int64))
            es.append(np.asarray(e, dtype=float).reshape(1, 2))
        return np.concatenate(ks), np.concatenate(es)


# --------------------------------------------------------------------- session info

def session_info(reader: BagReader) -> Dict[str, Any]:
    """The session info JSON stored by the recorder / batch writer (``{}`` if none).

    From metadata.yaml's ``custom_data``, else the files' rosbag2 records, else the
    provenance record written when the recording started (a killed recorder leaves only
    that one).
    """
    texts = [((doc or {}).get('custom_data') or {}).get(SESSION_INFO_KEY)
             for doc in [reader.metadata] + list(reader.file_metadata())]
    texts.append(reader.session.get('session_info'))
    for text in texts:
        if text:
            try:
                v = json.loads(text)
                return v if isinstance(v, dict) else {}
            except (TypeError, ValueError):
                return {}
    return {}


def minimal_cfg(info: Dict[str, Any]) -> dict:
    """The parts of a config that :func:`trace.summary_of` reads, from the session info."""
    me = info.get('model_error') or {}
    return {'controller': {'mode': info.get('controller', 'unknown'),
                           'profile': info.get('controller_profile'),
                           'discretization': info.get('discretization'),
                           'delay_samples': info.get('delay_samples')},
            'scenario': {'name': info.get('scenario', 'unknown')},
            'subject': {'profile': info.get('subject', 'unknown')},
            'session': {'seed': info.get('seed'), 'dt': info.get('dt')},
            'pso': {'prediction': info.get('prediction')},
            'plant': {'command_delay_samples': info.get('command_delay_samples'),
                      'model_error.mass': me.get('mass'),
                      'model_error.inertia': me.get('inertia')},
            'gains': {'k1_max': info.get('k1_max')}}


# --------------------------------------------------------------------- trace

NEEDED = (W.JOINT_STATES, W.CONTROLLER_STATE)
_ARRAY_TOPICS = {
    W.CONTROLLER_STATE: (W.CONTROLLER_STATE_LAYOUT,),
    W.DISTURBANCE: tuple(W.DISTURBANCE_LAYOUTS.values()),
    W.PSO_STATUS: (W.PSO_STATUS_LAYOUT,),
}


def _place(n, steps, values, fill=np.nan):
    """Rows of ``values`` at their step index in an array of ``n`` rows (gaps: ``fill``)."""
    out = np.full((n,) + values.shape[1:], fill)
    ok = (steps >= 0) & (steps < n)
    out[steps[ok]] = values[ok]
    return out


def trace_from_bag(path, *, allow_truncated: bool = False):
    """Decode a session bag into a :class:`trace.Trace` and an info dict.

    Rows are placed by the step index each message carries, so a real-time session with
    missing samples leaves NaN rows rather than shifting the series. Row ``k`` of the
    trace is sample ``k`` of /controller_state; the applied torque of sample ``k`` is the
    effort of /joint_states(k+1) (the last one: the command clipped to the plant limit).

    Returns
    -------
    (Trace, dict)
        The trace and ``info``: the stored session info plus ``topics`` (counts), ``dt``,
        ``steps``, ``compute_time_s`` and ``iterations`` (arrays or None), ``diagnostics``
        (decoded DiagnosticArray messages), ``truncated``, ``complete`` (False when the
        recording did not end cleanly: killed recorder, even after ``ulel-bag recover``) and
        ``time_base`` (``'sim'``, ``'receive'`` or ``''``).

    Raises
    ------
    BagError
        Not a bag, a topic the analysis needs is missing or empty, or a message that is not
        in the graph's layout.
    """
    from .trace import Trace
    reader = BagReader(path, allow_truncated=allow_truncated)
    tops = reader.topics()
    for t in NEEDED:
        if t not in tops or tops[t][1] == 0:
            raise BagError(f'{path}: topic {t} missing or empty; not a ULEL session bag')
    info = session_info(reader)
    dt = float(info.get('dt') or 0.004)
    period_ns = W.dt_ns(dt)
    streams = {t: _ArrayStream(t, lays) for t, lays in _ARRAY_TOPICS.items() if t in tops}
    js_steps, js_eff = [], []
    js = _JointStates(period_ns)
    diags = []
    want = [t for t in (W.JOINT_STATES, W.DIAGNOSTICS, *streams) if t in tops]
    for m in reader.messages(want):
        st = streams.get(m.topic)
        if st is not None:
            st.add(m.data)
        elif m.topic == W.JOINT_STATES and js.add(m.data):
            pass                            # of the first one's shape: decoded in bulk
        elif m.topic == W.JOINT_STATES:
            p = _cdr_joint_state(m.data)
            if (p is not None and p[1] == list(JOINTS) and p[0] % period_ns == 0
                    and len(p[2]) == 2 and len(p[3]) == 2 and len(p[4]) == 2):
                k, eff = p[0] // period_ns, p[4]
            else:
                try:
                    k, _, _, eff = W.decode_joint_state(decode(JS, m.data), period_ns)
                except W.MessageError as exc:
                    raise BagError(f'{path}: /joint_states: {exc}') from None
            js_steps.append(k)
            js_eff.append(tuple(eff))
        else:
            diags.append(decode(m.type_name, m.data))
    cs_steps, cs = streams[W.CONTROLLER_STATE].arrays()
    n = int(cs_steps.max()) + 1 if len(cs_steps) else 0
    R = W.CONTROLLER_STATE_LAYOUT.row
    cs = _place(n, cs_steps, cs)

    def rows(name, count=1):
        i = R[name]
        return cs[:, i:i + count].reshape(n, 2) if count == 1 else cs[:, i:i + count]

    e, e_dot, s, z, u = rows('e'), rows('e_dot'), rows('S'), rows('z'), rows('u')
    gains = cs[:, R['K1']:R['K1'] + 2].reshape(n, 4)
    ref = cs[:, R['q_d']:R['q_d'] + 3]
    ks, es = js.arrays(js_steps, js_eff)
    eff = _place(n + 1, ks, es)
    u_applied = eff[1:n + 1].copy()
    if n and not np.all(np.isfinite(u_applied[-1])):
        lim = info.get('torque_limit')
        last = np.where(np.isfinite(u[-1]), u[-1], 0.0)
        u_applied[-1] = np.clip(last, -np.asarray(lim), np.asarray(lim)) if lim else last
    d = np.full((n, 2), np.nan)
    if W.DISTURBANCE in streams:
        ds, dv = streams[W.DISTURBANCE].arrays()
        if len(ds):
            d = _place(n, ds, dv[:, 2])           # row 2 of both units' layouts: d
    cost = np.full(n, np.nan)
    inc = np.zeros((n, 4))
    compute = iters = None
    if W.PSO_STATUS in streams:
        ps, pv = streams[W.PSO_STATUS].arrays()
        if len(ps):
            P = W.PSO_STATUS_LAYOUT.row
            cost = _place(n, ps, pv[:, P['J'], 0])
            inc = _place(n, ps, pv[:, P['dK1']:P['dK1'] + 2].reshape(-1, 4), fill=0.0)
            compute = _place(n, ps, pv[:, P['compute_time_s'], 0])
            iters = _place(n, ps, pv[:, P['iterations'], 0])
    tr = Trace(t=np.arange(n) * dt, q=rows('q'), qd=rows('q_dot'), ref=ref, e=e,
               e_dot=e_dot, s=s, z=z, u=u, u_applied=u_applied, d=d, gains=gains,
               cost=cost, increment=inc)
    out = dict(info)
    out.update({'topics': {k: v[1] for k, v in tops.items()}, 'dt': dt, 'steps': n,
                'compute_time_s': compute, 'iterations': iters, 'diagnostics': diags,
                'truncated': reader.truncated, 'complete': reader.complete,
                'time_base': reader.time_base})
    return tr, out
