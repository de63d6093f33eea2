"""E-stop from a Foxglove WebSocket client through ``live_view``, real time.

One process, one executor: a real-time plant side (plant_sim, or ``--plant bridge``:
hardware_bridge on its virtual drives, 250 Hz), st_smc_controller (classic),
reference_generator and live_view (the operator's console, port 0), plus a Foxglove
WebSocket client (``websockets``, the foxglove.websocket.v1 protocol, as the Foxglove app
speaks it) that advertises /estop (std_msgs/msg/Bool, json) and, to show the allowlist, a
/torque_command channel too. Each trial waits a random 5-25 samples and a random fraction of
a period, then the client sends ``{"data": true}`` on /estop; then false, and the plant side
and the controller are re-armed over their ``~/rearm``. Between trials the client's
/torque_command (a torque of its own signature) is sent too: none may be applied.

The metric, from the plant side's own record (``record_file``,
:mod:`ulel_sim.plant_record`: per sample the plant's monotonic clock when it committed the
torque, and the torque applied), on the clock of the client's send (one process, one
``time.monotonic``):

* **send -> zero applied** (ms): from the client's send to the moment from which the applied
  torque is zero. plant_sim integrates sample ``j`` at the tick that ends it, with the
  torque committed then: the torque is zero from the *start* of the first zero sample (the
  tick that published its state; before the send when the stop zeroed the sample already
  under way, a negative figure). The bridge: the moment the last of the virtual drives cut
  its power stage (``VirtualDrives.torque_off``: on the immediate stop's SDO download, or
  at the SYNC whose RPDOs carried the quick stop when that came first).
* **within one period**: send -> zero applied <= 4 ms (one period).
* **first tick after arrival**: the first sample the plant side committed after its /estop
  reader took the stop is zero (the stop never waits a tick once it has arrived).
* the split: client send -> live_view's callback (SDK thread), callback -> published,
  published -> the plant side latched it ("read"; ``poll``: the tick's own take right before
  it commits the torque; ``executor``: the executor dispatched it first; ``waiter``: the
  e-stop thread), taken -> zero (from the reader's take of the word to the drives' cut: the
  bridge sends its SDO stop before it waits for the node's lock), taken -> latch (that wait),
  read -> the commit of the first zero torque.

``--live-process`` runs live_view in a process of its own, as ``session.sh --live`` does
(the client's message then waits for no GIL of the plant side's process; the split has no
live_view callback times, only send -> reader); by default it is a node of the bench's
process, whose GIL it shares with the plant side, the controller and the client.

Baselines of the same run: the same trials with the stop published by a plain rclpy writer
of the same process (``ros2 topic pub``'s default QoS) instead of the client, interleaved;
and ``bench/pingpong.py``'s plain rclpy 250 Hz ping-pong (two processes) before and after.

    python bench/bench_foxglove_estop.py [--trials 20] [--pingpong 10] [--rt-thread]
        [--plant sim|bridge] [--live-process] [--default-switch-interval]

The bench's process uses the GIL switch interval of a real-time node's process
(``rt.SWITCH_INTERVAL``, 0.5 ms; ``--default-switch-interval``: Python's 5 ms).

Figures are wall-clock real time and depend on load: say the machine's load with them.
Every node is destroyed and the pingpong children stopped by PID at the end.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

import numpy as np  # noqa: E402

#: the client's /torque_command: a torque no controller gives (inside the limits)
ROGUE = [13.125, -7.375]
PERIOD_MS = 4.0


def plant_side(ctx, kind: str, duration: float, rt_thread: bool, record: str):
    """The real-time plant side (``'sim'`` or ``'bridge'``), controller and reference."""
    from rclpy.parameter import Parameter

    from bench_authority import realtime_graph
    if kind == 'sim':
        return realtime_graph(ctx, duration, rt_thread,
                              [Parameter('record_file', value=record)])
    from ulel_control.controller_node import StSmcController
    from ulel_sim.hardware_node import HardwareBridge
    from ulel_sim.reference_node import ReferenceGenerator
    session = [Parameter('session.realtime', value=True),
               Parameter('session.duration', value=float(duration))]
    plant = HardwareBridge(context=ctx, parameter_overrides=list(session) + [
        Parameter('rt.thread', value=bool(rt_thread)),
        Parameter('virtual_drives', value=True), Parameter('autostart', value=True),
        Parameter('record_file', value=record)])
    ctl = StSmcController(context=ctx, parameter_overrides=list(session))
    ref = ReferenceGenerator(context=ctx, parameter_overrides=list(session))
    return plant, ctl, ref


class LiveProcess:
    """live_view in a process of its own (port 0; its URL from its log line); stopped by
    PID (SIGINT, then SIGKILL) at :meth:`stop`."""

    def __init__(self, timeout: float = 60.0):
        import re
        import subprocess
        import threading
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'ulel_session.live_node', '--ros-args', '-p', 'port:=0',
             '-p', 'wait_ready:=false', '-p', 'exit_on_done:=false'],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=str(ROOT))
        self.url = None
        got = threading.Event()

        def read():
            for line in self.proc.stdout:
                m = re.search(r'live view: (ws://\S+)', line)
                if m and self.url is None:
                    self.url = m.group(1)
                    got.set()
        threading.Thread(target=read, daemon=True).start()
        if not got.wait(timeout):
            self.stop()
            sys.exit('bench_foxglove_estop: live_view did not start')

    def stop(self):
        import signal
        import subprocess
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def analyse(trial: dict, rec: np.ndarray, bridge: bool) -> dict:
    """The figures of one trial from the plant record ``rec`` (columns of
    :data:`ulel_sim.plant_record.FIELDS`); times in ms from the client's send."""
    from ulel_sim.plant_record import COL
    wall, u = rec[:, COL['wall_s']], rec[:, [COL['u_shoulder'], COL['u_elbow']]]
    t_send, t_read = trial['t_send'], trial['t_read']
    after = np.nonzero(wall > t_send)[0]
    if not len(after) or after[0] == 0 or np.all(u[after[0] - 1] == 0.0):
        return {'missed': True, 'void': True}   # not applying torque before the send
    zero = [i for i in after if np.all(u[i] == 0.0)]
    if not zero or t_read is None:
        return {'missed': True}
    j = zero[0]
    first_after_read = int(np.nonzero(wall > t_read)[0][0])
    t_eff = wall[j] if bridge or j == 0 else wall[j - 1]
    if bridge and trial.get('t_off') is not None:
        t_eff = trial['t_off']        # the drives cut their power stage (the immediate stop)
    ms = 1e3
    out = {'missed': False, 'send_to_zero': (t_eff - t_send) * ms,
           'send_to_commit': (wall[j] - t_send) * ms,
           'ticks_late': int(j - after[0]), 'first_after_arrival': j == first_after_read,
           'read_to_commit': (wall[j] - t_read) * ms, 'send_to_read': (t_read - t_send) * ms,
           'how': trial['how']}
    if trial.get('t_taken') is not None:    # the reader's take -> the drives' cut / the latch
        out['taken_to_zero'] = (t_eff - trial['t_taken']) * ms
        out['taken_to_latch'] = (t_read - trial['t_taken']) * ms
    if trial.get('t_cb') is not None:
        out['send_to_callback'] = (trial['t_cb'] - t_send) * ms
        out['callback_to_published'] = (trial['t_pub'] - trial['t_cb']) * ms
        out['published_to_read'] = (t_read - trial['t_pub']) * ms
    return out


def _med(xs):
    return f'{statistics.median(xs):.2f}' if xs else '-'


def _max(xs):
    return f'{max(xs):.2f}' if xs else '-'


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--trials', type=int, default=20)
    ap.add_argument('--pingpong', type=float, default=10.0, help='s of baseline (0: none)')
    ap.add_argument('--rt-thread', action='store_true', help='plant tick on its SCHED_FIFO '
                    'thread (rt.thread) instead of the executor timer')
    ap.add_argument('--plant', choices=('sim', 'bridge'), default='sim',
                    help='plant_sim, or hardware_bridge on its virtual drives')
    ap.add_argument('--default-switch-interval', action='store_true',
                    help="keep Python's 5 ms GIL switch interval (the nodes' real-time "
                         "processes use rt.SWITCH_INTERVAL; the bench's one process by default too)")
    ap.add_argument('--live-process', action='store_true',
                    help='live_view in a process of its own (as session.sh --live)')
    args = ap.parse_args(argv)
    from ulel_session.rosenv import ensure_ros_env, reserve_domain_id
    if not os.environ.get('ROS_DOMAIN_ID'):
        os.environ['ROS_DOMAIN_ID'] = str(reserve_domain_id())
    ensure_ros_env()
    import pingpong
    from ulel_session import rt
    # the GIL's switch interval of a real-time node's process (RtOptions.apply): with
    # Python's default 5 ms the one-process bench let a thread hold the GIL for more than
    # a period while the e-stop's callback and reader waited for it, which no session's
    # process does
    if not args.default_switch_interval:
        sys.setswitchinterval(min(sys.getswitchinterval(), rt.SWITCH_INTERVAL))
    domain = int(os.environ['ROS_DOMAIN_ID'])
    bridge = args.plant == 'bridge'
    print(f'Foxglove e-stop bench ({"hardware_bridge, virtual drives" if bridge else "plant_sim"}'
          f'): {args.trials} trials, {os.cpu_count()} cores (load average '
          f'{os.getloadavg()[0]:.1f}), GIL switch interval '
          f'{sys.getswitchinterval() * 1e3:g} ms', flush=True)
    pp = [pingpong.run('realtime', args.pingpong, domain)] if args.pingpong > 0 else []

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger
    from websockets.sync.client import connect

    from bench_authority import spinner
    from ulel_session import foxglove_client as FC
    from ulel_session import graph as G
    from ulel_session.live_node import LiveView
    from ulel_sim.plant_record import COL, read_plant_record

    tmp = tempfile.TemporaryDirectory(prefix='ulel-fg-estop-')
    record = str(Path(tmp.name) / 'plant_record.bin')
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    plant, ctl, ref = plant_side(ctx, args.plant, 3600.0, args.rt_thread, record)
    live_proc = LiveProcess() if args.live_process else None
    live = None if live_proc else LiveView(context=ctx, parameter_overrides=[
        Parameter('port', value=0), Parameter('wait_ready', value=False)])
    url = live_proc.url if live_proc else live.url
    probe = rclpy.create_node('foxglove_estop_probe', context=ctx)
    nodes = [n for n in (plant, ctl, ref, live, probe) if n is not None]
    for n in nodes:
        ex.add_node(n)
    direct = probe.create_publisher(Bool, G.ESTOP, 10)   # `ros2 topic pub`'s QoS
    spin_until = spinner(ex, 0.002)

    stack = contextlib.ExitStack()
    from bench_common import Steal
    steal = Steal()           # a real-time figure is only comparable with the steal beside it
    trials = []
    refused_rearms = 0
    try:
        if not spin_until(lambda: plant.started, 60.0):
            sys.exit(f'bench_foxglove_estop: the plant side did not start: '
                     f'{plant.status_message}')
        ws = stack.enter_context(connect(url, subprotocols=FC.SUBPROTOCOLS))
        FC.advertise(ws, {1: (G.ESTOP, 'std_msgs/msg/Bool'),
                         2: (G.TORQUE_COMMAND, 'std_msgs/msg/Float64MultiArray')})

        def live_matched():
            if live is not None:
                return live.console.estop_pub.get_subscription_count() >= 2
            return any(i.node_name == 'live_view'
                       for i in probe.get_publishers_info_by_topic(G.ESTOP))
        if not spin_until(lambda: live_matched() and direct.get_subscription_count() >= 2
                          and plant.k > 250):
            sys.exit('bench_foxglove_estop: live_view\'s /estop writer is not matched')
        rearm = [probe.create_client(Trigger, f'/{plant.get_name()}/rearm'),
                 probe.create_client(Trigger, f'/{G.CONTROLLER}/rearm')]

        def rearm_all(clients=rearm):
            nonlocal refused_rearms
            for cli in clients:
                for _ in range(50):             # a late duplicate may still assert
                    fut = cli.call_async(Trigger.Request())
                    spin_until(fut.done)
                    if fut.done() and fut.result().success:
                        break
                    refused_rearms += 1
                    spin_until(lambda: False, 0.05)
            spin_until(lambda: plant.sup.mode.value == 'running', 5.0)
            spin_until(lambda: False, 0.1)       # the re-armed torque flows again
        spin_until(lambda: plant.sup.mode.value == 'running', 10.0)
        if plant.sup.mode.value != 'running':    # e.g. the bridge's slow first SYNC
            print(f'  (the plant side was {plant.sup.mode.value} before the trials: '
                  f'{plant.sup.reason}; re-armed)')
            rearm_all(rearm[:1])
        rng = np.random.default_rng(0)
        for trial in range(2 * args.trials):
            via = 'foxglove' if trial % 2 == 0 else 'rclpy'
            k_wait = plant.k + int(rng.integers(5, 25))
            while plant.k < k_wait:
                ws.send(FC.client_message(2, {'data': ROGUE}))   # refused by live_view
                spin_until(lambda: False, float(rng.uniform(0.001, 0.004)))
            k_now = plant.k                      # any phase of the period (spinning)
            spin_until(lambda: plant.k > k_now, 1.0)
            spin_until(lambda: False, float(rng.uniform(0.0, plant.dt)))
            # a trial starts from the running plant side (a watchdog hold under load: later)
            spin_until(lambda: plant.sup.mode.value == 'running', 2.0)
            plant.estop.last_stop = plant.estop.last_taken = None
            if live is not None:
                live.console.last_estop = None
            t_send = time.monotonic()
            if via == 'foxglove':
                ws.send(FC.client_message(1, {'data': True}))
            else:
                direct.publish(Bool(data=True))
            k_stop = plant.k
            ok = spin_until(lambda: plant.estop.last_stop is not None
                            and plant.k >= k_stop + 3, 5.0)
            ls = plant.estop.last_stop
            taken = plant.estop.last_taken[0] if plant.estop.last_taken else None
            le = live.console.last_estop if live is not None else None
            t_off = None
            if bridge and plant.drives is not None:    # the drives' own power-stage cut
                cuts = {}
                for _, j, t in list(plant.drives.torque_off):
                    if t > t_send:
                        cuts.setdefault(j, t)
                if len(cuts) == len(plant.drives.joints):
                    t_off = max(cuts.values())
            trials.append({'via': via, 't_send': t_send, 'ok': ok, 't_off': t_off,
                           't_read': ls[0] if ls else None, 'how': ls[1] if ls else None,
                           't_taken': taken,
                           't_cb': le[0] if le and via == 'foxglove' else None,
                           't_pub': le[1] if le and via == 'foxglove' else None})
            if via == 'foxglove':
                ws.send(FC.client_message(1, {'data': False}))
            else:
                direct.publish(Bool(data=False))
            spin_until(lambda: not plant.estop.book.asserted, 5.0)
            rearm_all()
        c = dict(live.console.counts) if live is not None else None
    finally:
        stack.close()
        if live_proc is not None:
            live_proc.stop()
        ex.shutdown()
        for n in nodes:
            if hasattr(n, 'close'):
                n.close()
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
    steal_pct = steal.pct()
    rec, _ = read_plant_record(record)
    tmp.cleanup()
    if args.pingpong > 0:
        pp.append(pingpong.run('realtime', args.pingpong, domain))
    cmd = rec[:, [COL['cmd_shoulder'], COL['cmd_elbow']]]
    rogue_applied = int(np.sum(np.all(np.abs(cmd - ROGUE) <= 1e-9, axis=1)))
    print(f'e-stop, real time 250 Hz, {"hardware_bridge (virtual drives)" if bridge else "plant_sim"}'
          f' ({"tick thread" if args.rt_thread else "executor timer"}; live_view '
          f'{"in its own process" if live_proc else "in this process"}), {args.trials} trials '
          f'each; from the plant record: send -> zero applied (ms; '
          f'{"the drives cut their power stage" if bridge else "start of the first zero sample"}), '
          f'within one period = <= {PERIOD_MS:g} ms')
    ok = True
    for via in ('foxglove', 'rclpy'):
        res = [analyse(t, rec, bridge) for t in trials if t['via'] == via]
        for i, r in enumerate(res):           # each stop slower than a period, in full
            if not r['missed'] and r['send_to_zero'] > PERIOD_MS:
                print(f'  slow {via} trial {i}: ' + ', '.join(
                    f'{k} {v:.2f}' if isinstance(v, float) else f'{k} {v}'
                    for k, v in r.items() if k != 'missed'))
        void = sum(1 for r in res if r.get('void'))
        fin = [r for r in res if not r['missed']]
        s2z = [r['send_to_zero'] for r in fin]
        within = sum(1 for x in s2z if x <= PERIOD_MS)
        arrival = sum(1 for r in fin if r['first_after_arrival'])
        polled = sum(1 for r in fin if r['how'] == 'poll')
        waited = sum(1 for r in fin if r['how'] == 'waiter')
        if via == 'foxglove':
            ok = ok and len(fin) == len(res) and within == len(res)
        name = ('Foxglove client -> live_view' if via == 'foxglove'
                else 'baseline: rclpy writer (ros2 topic pub QoS)')
        print(f'  {name}: within one period {within}/{len(res)}, missed '
              f'{len(res) - len(fin)} (of which void: no torque before the send {void}); send -> zero applied median {_med(s2z)}, max '
              f'{_max(s2z)} ms; send -> zero committed median '
              f'{_med([r["send_to_commit"] for r in fin])}, max '
              f'{_max([r["send_to_commit"] for r in fin])} ms; zero at the first tick after '
              f'arrival {arrival}/{len(fin)} (taken by the tick {polled}, by the e-stop '
              f'thread {waited}, by the executor {len(fin) - polled - waited}); ticks after '
              f'the send before zero '
              f'{[r["ticks_late"] for r in fin]}')
        parts = (['send_to_callback', 'callback_to_published', 'published_to_read']
                 if via == 'foxglove' and live is not None else ['send_to_read'])
        print('    split (median / max ms): ' + '; '.join(
            f'{p.replace("_", " ")} {_med([r[p] for r in fin if p in r])} / '
            f'{_max([r[p] for r in fin if p in r])}'
            for p in parts + ['taken_to_zero', 'taken_to_latch', 'read_to_commit'])
            + '; reader -> committed when the tick took it '
            f'{_med([r["read_to_commit"] for r in fin if r["how"] == "poll"])} / '
            f'{_max([r["read_to_commit"] for r in fin if r["how"] == "poll"])}')
    console = ('live_view in its own process' if c is None else
               f'estops forwarded {c["estops_forwarded"]}, refused channels '
               f'{c["refused_channels"]}, refused messages {c["refused_messages"]}')
    print(f'  console: {console}; rogue samples applied {rogue_applied} (of {len(rec)} '
          f'recorded); re-arm retries {refused_rearms}')
    for i, r in enumerate(pp):
        print(f'  baseline {"before" if i == 0 else "after"}: plain rclpy ping-pong 250 Hz '
              f'RTT p50 {r["rtt_p50"] * 1e3:.3f} ms, p99 {r["rtt_p99"] * 1e3:.3f} ms '
              f'({r["received"]}/{r["sent"]})')
    print(f'  load average after: {os.getloadavg()[0]:.1f}; CPU steal during the trials '
          f'{steal_pct:.1f} %')
    return 0 if ok and not rogue_applied else 3


if __name__ == '__main__':
    sys.exit(main())
