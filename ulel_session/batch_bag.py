"""``ulel-batch --bag DIR``: write a batch trace as the bag a lockstep graph session records.

Same topics, types, labelled layouts and QoS as the graph, built by the graph's own encoders
(:mod:`ulel_session.wire`) and serialized with rclpy; stamps and log times are the sim time
``t_k`` (ns). One analysis (:mod:`ulel_session.bag_trace`) serves batch and graph sessions.
"""
from __future__ import annotations

import json

import numpy as np

from . import factory
from . import wire as W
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
    period = W.dt_ns(dt)
    n = len(trace.t)
    adaptive = bool(np.any(np.isfinite(trace.cost)))
    kind = 'torque' if _disturbance_kind(cfg) == 'torque' else 'acceleration'
    topics = [W.CLOCK, W.JOINT_STATES, W.REFERENCE, W.DISTURBANCE, W.TORQUE_COMMAND,
              W.CONTROLLER_STATE] + ([W.GAINS, W.PSO_STATUS] if adaptive else []) \
        + [W.SESSION_DONE]
    enc = {W.REFERENCE: W.REFERENCE_LAYOUT.encoder(),
           W.DISTURBANCE: W.DISTURBANCE_LAYOUTS[kind].encoder(),
           W.TORQUE_COMMAND: W.TORQUE_LAYOUT.encoder(),
           W.CONTROLLER_STATE: W.CONTROLLER_STATE_LAYOUT.encoder(),
           W.GAINS: W.GAINS_LAYOUT.encoder(), W.PSO_STATUS: W.PSO_STATUS_LAYOUT.encoder()}
    js = W.JointStateEncoder(dt)
    # z_prev of sample k is z of sample k-1 (0 at the start)
    z_prev = np.vstack([np.zeros((1, 2)), trace.z[:-1]]) if n else trace.z
    out = _Out()
    info = dict(factory.session_info(cfg, 'batch'), **start_fields())
    text = json.dumps(info)
    with BagWriter(directory, name=name, compression=compression,
                   custom_data={SESSION_INFO_KEY: text},
                   session={'session_info': text, 'time_base': 'sim',
                            'start_time_ns': info['start_time_ns']}) as bag:
        ch = {t: bag.add_topic(t, W.TOPIC_TYPES[t], W.qos_for(t)) for t in topics}
        w = bag.write
        for k in range(n):
            tns = k * period
            w(ch[W.CLOCK], serialize_message(W.clock_msg(k, period)), tns, tns)
            eff = trace.u_applied[k - 1] if k else (0.0, 0.0)
            w(ch[W.JOINT_STATES], serialize_message(js.msg(k, trace.q[k], trace.qd[k], eff)),
              tns, tns)
            w(ch[W.REFERENCE], serialize_message(
                W.encode_reference(enc[W.REFERENCE], k, dt, trace.ref[k])), tns, tns)
            w(ch[W.DISTURBANCE], serialize_message(
                W.encode_disturbance(enc[W.DISTURBANCE], k, dt, trace.d[k])), tns, tns)
            w(ch[W.TORQUE_COMMAND], serialize_message(
                W.encode_torque(enc[W.TORQUE_COMMAND], k, dt, trace.u[k])), tns, tns)
            out.e, out.e_dot, out.s = trace.e[k], trace.e_dot[k], trace.s[k]
            out.z_prev, out.z, out.u = z_prev[k], trace.z[k], trace.u[k]
            out.gains = trace.gains[k]
            # the trace keeps no saturation flag: |u| at the controller's limit is one
            out.saturated = (np.abs(trace.u[k]) >= np.asarray(
                cfg['controller']['torque_limit'])).astype(float)
            w(ch[W.CONTROLLER_STATE], serialize_message(W.encode_controller_state(
                enc[W.CONTROLLER_STATE], k, dt, trace.q[k], trace.qd[k], trace.ref[k], out)),
              tns, tns)
            if adaptive:
                nxt = trace.gains[k + 1] if k + 1 < n else trace.gains[k]
                w(ch[W.GAINS], serialize_message(W.encode_gains(enc[W.GAINS], k + 1, nxt)),
                  tns, tns)
                it = cfg['pso']['iterations']
                w(ch[W.PSO_STATUS], serialize_message(W.encode_pso_status(
                    enc[W.PSO_STATUS], k, trace.cost[k], trace.increment[k], it,
                    cfg['pso']['particles'] * (it + 1), 0.0)), tns, tns)
        end = n * period
        w(ch[W.SESSION_DONE], serialize_message(W.done_msg(n)), end, end)
    return bag.close()


def _disturbance_kind(cfg) -> str:
    """The disturbance unit of the session's scenario."""
    return factory.scenario(cfg).disturbance_kind
