"""Plant-side command-authority figures, measured in real time.

    .venv/bin/python bench/bench_authority.py [--repeats N]

A real-time plant_sim (250 Hz wall timer), st_smc_controller (classic) and
reference_generator in one process (one executor, in-process DDS; the default rclpy
executor of the tests), plus probe nodes:

1. e-stop reaction in sample periods for each sender QoS (volatile reliable = ``ros2 topic
   pub --once``, best effort, transient local): the step the stop was published at to the
   first sample integrated with the safe torque (0 = the next sample after the stop);
   released and re-armed between repeats.
2. a rogue /torque_command writer (30 N m on both joints, each sample stamped with the
   plant's current step): refused samples, worst torque the plant applied while it wrote
   (the controller's own torque is below 8 N m here; the plant goes safe on the first
   refused sample: the worst applied is the safe torque, 0).
3. worst applied torque over all probes against ``plant.torque_limit``.

Figures are wall-clock real-time and depend on load: say the machine's load with them.
ROS_DOMAIN_ID 230, localhost only; every node is destroyed at the end.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '230')
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def realtime_graph(ctx, duration: float, rt_thread: bool, plant_params=()):
    """A real-time plant_sim (tick on its thread if ``rt_thread``; ``plant_params`` more of
    its Parameters), st_smc_controller (classic) and reference_generator of ``duration`` s
    in ``ctx`` (also bench_foxglove_estop's)."""
    from rclpy.parameter import Parameter

    from ulel_control.controller_node import StSmcController
    from ulel_sim.plant_node import PlantSim
    from ulel_sim.reference_node import ReferenceGenerator
    session = [Parameter('session.realtime', value=True),
               Parameter('session.duration', value=float(duration))]
    plant = PlantSim(context=ctx, parameter_overrides=list(session) + [
        Parameter('rt.thread', value=bool(rt_thread))] + list(plant_params))
    ctl = StSmcController(context=ctx, parameter_overrides=list(session))
    ref = ReferenceGenerator(context=ctx, parameter_overrides=list(session))
    return plant, ctl, ref


def spinner(ex, period: float = 0.005):
    """``spin_until(pred, timeout=20.0)`` on executor ``ex``: True once ``pred()`` holds."""
    def spin_until(pred, timeout=20.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=period)
            if pred():
                return True
        return False
    return spin_until


def record_applied(plant, applied: list, walls: list | None = None) -> None:
    """Wrap the started plant's step: ``applied`` gets ``(k, u)`` of every integrated
    sample (the torque the plant applied), ``walls`` its wall time (``time.monotonic``)."""
    step = plant.plant.step

    def rec(u, d, kind='acceleration', _s=step):
        out = _s(u, d, kind)
        applied.append((plant.k, out.copy()))
        if walls is not None:
            walls.append(time.monotonic())
        return out
    plant.plant.step = rec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--repeats', type=int, default=5, help='stops per QoS (default 5)')
    ap.add_argument('--rt-thread', action='store_true', help='plant tick on its SCHED_FIFO '
                    'thread (rt.thread) instead of the executor timer')
    args = ap.parse_args(argv)

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Bool, Float64MultiArray
    from std_srvs.srv import Trigger

    from ulel_session import graph as G

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    plant, ctl, ref = realtime_graph(ctx, 600.0, args.rt_thread)
    probe = rclpy.create_node('authority_probe', context=ctx)
    nodes = [plant, ctl, ref, probe]
    for n in nodes:
        ex.add_node(n)
    applied = []                                # (k, u) of every integrated sample
    spin_until = spinner(ex)

    try:
        assert spin_until(lambda: plant.started and plant.plant is not None, 60.0), \
            plant.status_message
        record_applied(plant, applied)
        assert spin_until(lambda: plant.k > 250)
        qos = {'volatile': QoSProfile(depth=10),
               'best_effort': QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
               'transient_local': QoSProfile(depth=1,
                                             durability=DurabilityPolicy.TRANSIENT_LOCAL)}
        rearm = [probe.create_client(Trigger, f'/{n}/rearm') for n in (G.PLANT, G.CONTROLLER)]
        reaction = {}
        refused_rearms = []
        for name, q in qos.items():
            pub = probe.create_publisher(Bool, G.ESTOP, q)
            assert spin_until(lambda: pub.get_subscription_count() >= 1)
            got = []
            for _ in range(args.repeats):
                spin_until(lambda: False, 0.3)
                k0 = plant.k
                n0 = len(applied)
                pub.publish(Bool(data=True))
                assert spin_until(lambda: any(np.all(u == 0) for _, u in applied[n0:]))
                k_zero = next(k for k, u in applied[n0:] if np.all(u == 0))
                got.append(k_zero - k0)
                pub.publish(Bool(data=False))
                assert spin_until(lambda: not plant.estop.book.asserted)
                for cli in rearm:
                    for _ in range(50):             # a late duplicate may still assert
                        fut = cli.call_async(Trigger.Request())
                        assert spin_until(fut.done)
                        if fut.result().success:
                            break
                        refused_rearms.append(fut.result().message)
                        spin_until(lambda: False, 0.05)
                assert spin_until(lambda: plant.sup.mode.value == 'running'), \
                    plant.sup.mode
            reaction[name] = got
            probe.destroy_publisher(pub)
        # rogue writer
        rogue = rclpy.create_node('rogue_torque', context=ctx)
        ex.add_node(rogue)
        nodes.append(rogue)
        rpub = rogue.create_publisher(Float64MultiArray, G.TORQUE_COMMAND,
                                      G.qos_for(G.TORQUE_COMMAND, True))
        assert spin_until(lambda: rpub.get_subscription_count() >= 1)
        enc = G.TORQUE_LAYOUT.encoder()
        n0 = len(applied)
        sent = 0
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            rpub.publish(G.encode_torque(enc, plant.k, plant.dt, [30.0, 30.0]))
            sent += 1
            ex.spin_once(timeout_sec=0.002)
        rogue_applied = max(float(np.abs(u).max()) for _, u in applied[n0:])
        lim = np.asarray(plant.sup.cfg.torque_limit)
        worst = max(float((np.abs(u) / lim).max()) for _, u in applied)
        print(f'e-stop reaction, samples after the one running when the stop was published '
              f'(0 = the next sample; {args.repeats} stops each):')
        for name, got in reaction.items():
            print(f'  {name:16s} {got}  max {max(got)}')
        print(f're-arms refused after the release (retried): {len(refused_rearms)} '
              f'{refused_rearms[:1]}')
        print(f'rogue /torque_command writer: {sent} samples at 30 N m, refused '
              f'{plant.counters.get("writer_refusals")}, mode {plant.sup.mode.value}, worst '
              f'applied while it wrote {rogue_applied:.3g} N m')
        print(f'worst applied torque over all probes: {worst:.3f} of plant.torque_limit '
              f'({len(applied)} samples)')
        j = plant.jitter.summary()
        print(f'plant period jitter over the run (including the rogue flood): p99 '
              f'{j["p99"] * 1e3:.3f} ms, max {j["max"] * 1e3:.3f} ms'
              + (f'; tick thread {plant.tick_thread.stats.as_dict()}, warnings '
                 f'{plant.rt_warnings or "none"}' if plant.tick_thread else ''))
    finally:
        plant.close()
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
        rclpy.shutdown(context=ctx)


if __name__ == '__main__':
    sys.exit(main())
