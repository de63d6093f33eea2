"""``ulel-batch --bag DIR``: write a batch trace as the bag a lockstep graph session records.

Same topics, types, labelled layouts and QoS as the graph; stamps and log times are the sim
time ``t_k`` (ns); messages are built as ROS messages and serialized with rclpy, so one
analysis (:mod:`ulel_session.bag_trace`) serves batch and graph sessions.
"""
from __future__ import annotations

import json

import numpy as np

from .bag import BagWriter
from .bag_trace import (CLOCK, FMA, JOINTS, JS, QUANTITIES, SESSION_INFO_KEY, fma_message)


def lockstep_qos():
    """Reliable, keep-all, volatile: the QoS of every per-step topic in lockstep."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def session_info_of(cfg, trace=None, source='batch') -> dict:
    """The session info JSON stored in the bag's custom_data."""
    info = {
        'source': source,
        'controller': cfg['controller']['mode'],
        'scenario': cfg['scenario']['name'],
        'subject': cfg['subject']['profile'],
        'seed': cfg['session']['seed'],
        'dt': cfg['session']['dt'],
        'duration': cfg['session'].get('duration'),
        'realtime': bool(cfg['session'].get('realtime', False)),
        'torque_limit': list(map(float, cfg['plant']['torque_limit'])),
    }
    if trace is not None and len(trace.gains):
        info['initial_gains'] = trace.gains[0].tolist()
    return info


def write_trace_bag(directory, cfg, trace, *, name='session', compression='zstd'):
    """Write ``trace`` (a :class:`batch.Trace`) as a rosbag2 MCAP bag in ``directory``.

    Returns the bag metadata (dict) written to ``metadata.yaml``.
    """
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import UInt64

    qos = lockstep_qos()
    info = session_info_of(cfg, trace)
    dt_ns = int(round(cfg['session']['dt'] * 1e9))
    n = len(trace.t)
    adaptive = bool(np.any(np.isfinite(trace.cost)))
    with BagWriter(directory, name=name, compression=compression,
                   custom_data={SESSION_INFO_KEY: json.dumps(info)}) as bag:
        ch = {t: bag.add_topic(t, ty, qos) for t, ty in (
            ('/clock', CLOCK), ('/joint_states', JS), ('/reference', FMA),
            ('/disturbance', FMA), ('/torque_command', FMA), ('/controller_state', FMA))}
        if adaptive:
            ch['/gains'] = bag.add_topic('/gains', FMA, qos)
            ch['/pso/status'] = bag.add_topic('/pso/status', FMA, qos)
        ch['/session/done'] = bag.add_topic('/session/done', 'std_msgs/msg/UInt64', qos)
        d_unit = 'rad/s^2'
        cs_q = QUANTITIES['/controller_state']
        ps_q = QUANTITIES['/pso/status']
        clk = Clock()
        js = JointState()
        js.name = list(JOINTS)
        w = bag.write
        for k in range(n):
            tns = k * dt_ns
            stamp = Time(sec=tns // 10**9, nanosec=tns % 10**9)
            clk.clock = stamp
            w(ch['/clock'], serialize_message(clk), tns, tns)
            js.header.stamp = stamp
            js.position = trace.q[k].tolist()
            js.velocity = trace.qd[k].tolist()
            js.effort = (trace.u_applied[k - 1] if k else np.zeros(2)).tolist()
            w(ch['/joint_states'], serialize_message(js), tns, tns)
            w(ch['/reference'], serialize_message(fma_message(
                QUANTITIES['/reference'], trace.ref[k])), tns, tns)
            w(ch['/disturbance'], serialize_message(fma_message(
                QUANTITIES['/disturbance'], trace.d[k], unit=d_unit)), tns, tns)
            w(ch['/torque_command'], serialize_message(fma_message(
                QUANTITIES['/torque_command'], trace.u[k], unit='N m')), tns, tns)
            g = trace.gains[k]
            cs = np.array([trace.e[k], trace.e_dot[k], trace.s[k], trace.z[k], trace.u[k],
                           g[0:2], g[2:4], [k, k]])
            w(ch['/controller_state'], serialize_message(fma_message(cs_q, cs)), tns, tns)
            if adaptive:
                nxt = trace.gains[k + 1] if k + 1 < n else trace.gains[k] + trace.increment[k]
                w(ch['/gains'], serialize_message(fma_message(
                    QUANTITIES['/gains'], nxt, joints=None)), tns, tns)
                ps = [trace.cost[k], *trace.increment[k], np.nan, np.nan, k]
                w(ch['/pso/status'], serialize_message(fma_message(ps_q, ps, joints=None)),
                  tns, tns)
        end = n * dt_ns
        w(ch['/session/done'], serialize_message(UInt64(data=n)), end, end)
    return bag.close()
