"""``ulel-batch --bag DIR``: write a batch trace as the bag a lockstep graph session records.

Same topics, types, labelled layouts and QoS as the graph, built by the graph's own encoders
(:mod:`ulel_session.wire`) and serialized with rclpy; stamps and log times are the sim time
``t_k`` (ns). One analysis (:mod:`ulel_session.bag_trace`) serves batch and graph sessions.
"""
from __future__ import annotations

import json

import numpy as np

from . import config as C
from . import wire as G
from .bag import BagWriter
from .bag.common import SESSION_INFO_KEY
from .provenance import start_fields


class _Out:
    """What ``encode_controller_state`` reads from a ControlOutput, from trace rows."""

    __slots__ = ('e', 'e_dot', 's', 'z_prev', 'z', 'u', 'gains', 'saturated')


def write_trace_bag(directory, cfg, trace, *, name='session', compression='zstd'):
    """Write ``trace`` (a :class:`trace.Trace`) as a rosbag2 MCAP bag in ``directory``.

    Returns the bag metadata (dict) written to ``metadata.yaml``.
    """
    from rclpy.serialization import serialize_message

    dt = float(cfg['session']['dt'])
    period = G.dt_ns(dt)
    n = len(trace.t)
    adaptive = bool(np.any(np.isfinite(trace.cost)))
    kind = 'torque' if _disturbance_kind(cfg) == 'torque' else 'acceleration'
    topics = [G.CLOCK, G.JOINT_STATES, G.REFERENCE, G.DISTURBANCE, G.TORQUE_COMMAND,
              G.CONTROLLER_STATE] + ([G.GAINS, G.PSO_STATUS] if adaptive else []) \
        + [G.SESSION_DONE]
    enc = {G.REFERENCE: G.REFERENCE_LAYOUT.encoder(),
           G.DISTURBANCE: G.DISTURBANCE_LAYOUTS[kind].encoder(),
           G.TORQUE_COMMAND: G.TORQUE_LAYOUT.encoder(),
           G.CONTROLLER_STATE: G.CONTROLLER_STATE_LAYOUT.encoder(),
           G.GAINS: G.GAINS_LAYOUT.encoder(), G.PSO_STATUS: G.PSO_STATUS_LAYOUT.encoder()}
    js = G.JointStateEncoder(dt)
    # z_prev of sample k is z of sample k-1 (0 at the start)
    z_prev = np.vstack([np.zeros((1, 2)), trace.z[:-1]]) if n else trace.z
    out = _Out()
    info = dict(C.session_info(cfg, 'batch'), **start_fields())
    text = json.dumps(info)
    with BagWriter(directory, name=name, compression=compression,
                   custom_data={SESSION_INFO_KEY: text},
                   session={'session_info': text, 'time_base': 'sim',
                            'start_time_ns': info['start_time_ns']}) as bag:
        ch = {t: bag.add_topic(t, G.TOPIC_TYPES[t], G.qos_for(t)) for t in topics}
        w = bag.write
        for k in range(n):
            tns = k * period
            w(ch[G.CLOCK], serialize_message(G.clock_msg(k, period)), tns, tns)
            eff = trace.u_applied[k - 1] if k else (0.0, 0.0)
            w(ch[G.JOINT_STATES], serialize_message(js.msg(k, trace.q[k], trace.qd[k], eff)),
              tns, tns)
            w(ch[G.REFERENCE], serialize_message(
                G.encode_reference(enc[G.REFERENCE], k, dt, trace.ref[k])), tns, tns)
            w(ch[G.DISTURBANCE], serialize_message(
                G.encode_disturbance(enc[G.DISTURBANCE], k, dt, trace.d[k])), tns, tns)
            w(ch[G.TORQUE_COMMAND], serialize_message(
                G.encode_torque(enc[G.TORQUE_COMMAND], k, dt, trace.u[k])), tns, tns)
            out.e, out.e_dot, out.s = trace.e[k], trace.e_dot[k], trace.s[k]
            out.z_prev, out.z, out.u = z_prev[k], trace.z[k], trace.u[k]
            out.gains = trace.gains[k]
            # the trace keeps no saturation flag: |u| at the controller's limit is one
            out.saturated = (np.abs(trace.u[k]) >= np.asarray(
                cfg['controller']['torque_limit'])).astype(float)
            w(ch[G.CONTROLLER_STATE], serialize_message(G.encode_controller_state(
                enc[G.CONTROLLER_STATE], k, dt, trace.q[k], trace.qd[k], trace.ref[k], out)),
              tns, tns)
            if adaptive:
                nxt = trace.gains[k + 1] if k + 1 < n else trace.gains[k]
                w(ch[G.GAINS], serialize_message(G.encode_gains(enc[G.GAINS], k + 1, nxt)),
                  tns, tns)
                it = cfg['pso']['iterations']
                w(ch[G.PSO_STATUS], serialize_message(G.encode_pso_status(
                    enc[G.PSO_STATUS], k, trace.cost[k], trace.increment[k], it,
                    cfg['pso']['particles'] * (it + 1), 0.0)), tns, tns)
        end = n * period
        w(ch[G.SESSION_DONE], serialize_message(G.done_msg(n)), end, end)
    return bag.close()


def _disturbance_kind(cfg) -> str:
    """The disturbance unit of the session's scenario."""
    return C.scenario(cfg).disturbance_kind
