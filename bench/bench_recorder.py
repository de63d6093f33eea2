"""Recorder throughput (no loss) with a publisher process; ulel-analyze of a 100 s batch bag.

    .venv/bin/python bench/bench_recorder.py [--rates 5000,10000,20000,40000] [--seconds 5]
        [--mode poll|executor] [--profile]

The recorder runs as its ``main()`` does (``--mode poll``: one take-everything pass every
``poll_s``, no executor wake-up per message) with sim-time stamping (a lockstep session
info), or driven by an executor (``--mode executor``, how tests embed it). ``--profile``
prints the recorder's top functions (cProfile) for the last rate.
"""
import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
if not os.environ.get('ROS_DOMAIN_ID'):
    from ulel_session.rosenv import reserve_domain_id
    os.environ['ROS_DOMAIN_ID'] = str(reserve_domain_id())

PUB = r'''
import os, sys, time
import rclpy
from ulel_session.recorder_node import qos_for
from ulel_session import graph as G
from sensor_msgs.msg import JointState
rate, secs = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
n = rclpy.create_node('bench_pub')
topics = ['/joint_states', '/torque_command', '/controller_state', '/reference']
js = JointState(name=['shoulder', 'elbow'], position=[0.1, 0.2], velocity=[0.0, 1.0],
                effort=[1.0, 2.0])
cs = G.encode_torque(G.TORQUE_LAYOUT.encoder(), 0, 0.004, [1.0, 2.0])
pubs = [n.create_publisher(JointState if t == '/joint_states' else type(cs), t, qos_for(t))
        for t in topics]
while not all(p.get_subscription_count() for p in pubs):
    time.sleep(0.01)
total = int(rate * secs)
t0 = time.perf_counter()
for i in range(total):
    p = pubs[i % 4]
    p.publish(js if i % 4 == 0 else cs)
    if i % 200 == 0:
        lag = i / rate - (time.perf_counter() - t0)
        if lag > 0:
            time.sleep(lag)
el = time.perf_counter() - t0
print(total, el, flush=True)
time.sleep(1.0)
rclpy.shutdown()
'''


LOCKSTEP_INFO = '{"realtime": false, "dt": 0.004, "controller": "bench"}'


def bench_rate(rate, secs, mode='poll', profile=False):
    import psutil
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from ulel_session.recorder_node import SessionRecorder
    out = tempfile.mkdtemp(prefix='benchrec')
    shutil.rmtree(out)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    rec = SessionRecorder(context=ctx, parameter_overrides=[
        Parameter('output_dir', value=out), Parameter('compression', value='zstd'),
        Parameter('session_info', value=LOCKSTEP_INFO)])
    assert rec.time_base == 'sim'
    ex = SingleThreadedExecutor(context=ctx)
    if mode == 'executor':
        ex.add_node(rec)

    def spin():
        if mode == 'executor':
            ex.spin_once(timeout_sec=0.05)
        else:
            time.sleep(rec.poll_s)
            rec.drain()
    prof = None
    if profile:
        import cProfile
        prof = cProfile.Profile()
        prof.enable()
    proc = subprocess.Popen([sys.executable, '-c', PUB, str(rate), str(secs)],
                            stdout=subprocess.PIPE, text=True)
    me = psutil.Process()
    rss = []
    t0 = None
    last = time.monotonic()
    cpu0 = time.process_time()
    while proc.poll() is None:
        spin()
        got = sum(rec.counts.values())
        if got and t0 is None:
            t0 = time.perf_counter()
        if time.monotonic() - last > 0.5:
            rss.append(me.memory_info().rss / 2**20)
            last = time.monotonic()
    total, pub_el = proc.stdout.read().split()
    total = int(total)
    end = time.monotonic() + 5
    while sum(rec.counts.values()) < total and time.monotonic() < end:
        spin()
    got = sum(rec.counts.values())
    cpu = time.process_time() - cpu0
    if prof is not None:
        import pstats
        prof.disable()
        pstats.Stats(prof).sort_stats('tottime').print_stats(12)
    rec.close()
    rec.destroy_node()
    rclpy.try_shutdown(context=ctx)
    shutil.rmtree(out, ignore_errors=True)
    print(f'rate {rate:>7.0f}/s target: published {total} in {float(pub_el):.2f} s '
          f'({total / float(pub_el):,.0f}/s), recorded {got} (lost {total - got}) [{mode}, '
          f'sim time]; recorder CPU {1e6 * cpu / max(got, 1):.1f} us/msg; '
          f'RSS MiB min/max {min(rss or [0]):.0f}/{max(rss or [0]):.0f}', flush=True)
    return total == got


def bench_analyze():
    from ulel_session import batch
    from ulel_session.batch_bag import write_trace_bag
    cfg = batch.session_config('paper', 'adaptive', 'none', 100.0, 0)
    tr, wall = batch.run(cfg)
    d = tempfile.mkdtemp(prefix='benchan') + '/bag'
    write_trace_bag(d, cfg, tr)
    t = time.perf_counter()
    r = subprocess.run([sys.executable, '-m', 'ulel_session.analyze_cli', d],
                       capture_output=True, text=True)
    el = time.perf_counter() - t
    print(f'ulel-analyze 100 s adaptive batch bag: {el:.2f} s wall (process, rc {r.returncode})'
          f'; goal < 2 s', flush=True)
    shutil.rmtree(os.path.dirname(d), ignore_errors=True)


if __name__ == '__main__':
    ap = argparse.ArgumentParser()
    ap.add_argument('--rates', default='5000,10000,20000,30000')
    ap.add_argument('--seconds', type=float, default=5.0)
    ap.add_argument('--skip-analyze', action='store_true')
    ap.add_argument('--mode', choices=('poll', 'executor'), default='poll')
    ap.add_argument('--profile', action='store_true')
    a = ap.parse_args()
    rates = a.rates.split(',')
    for i, r in enumerate(rates):
        bench_rate(float(r), a.seconds, a.mode, a.profile and i == len(rates) - 1)
    if not a.skip_analyze:
        bench_analyze()
