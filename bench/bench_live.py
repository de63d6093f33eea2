"""What the live view costs a lockstep session: wall time with and without ``live_view``.

    .venv/bin/python bench/bench_live.py [--duration 20] [--controller adaptive] [--pairs 2]

Each run starts the graph's console scripts as separate processes (plant_sim,
reference_generator, st_smc_controller, pso_gain_server for adaptive) on the paper scenario,
and times from start to the plant's exit. The "live" run adds ``live_view`` with a Foxglove
WebSocket client (this process, ``websockets``) subscribed to every channel, i.e. a viewer
attached. Runs alternate (plain, live, plain, live, ...) so that a change of machine load
hits both; the ratio is sum(live) / sum(plain) over the same invocation. Goal: < 1.10.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

from ulel_session import config as C  # noqa: E402
from ulel_session import foxglove_client as FC  # noqa: E402
from ulel_session import graph as G  # noqa: E402
from ulel_session.rosenv import reserve_domain_id, ros_env  # noqa: E402

BIN = Path(sys.executable).parent


class Viewer(threading.Thread):
    """A Foxglove WebSocket client subscribed to every advertised channel."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port = port
        self.messages = 0
        self.stop = threading.Event()

    def run(self):
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect
        end = time.monotonic() + 60
        ws = None
        while ws is None and time.monotonic() < end and not self.stop.is_set():
            try:
                ws = connect(f'ws://127.0.0.1:{self.port}', subprotocols=FC.SUBPROTOCOLS)
            except OSError:
                time.sleep(0.1)
        if ws is None:
            return
        try:
            for doc in FC.incoming(ws, self.stop.is_set, 0.2):
                if isinstance(doc, dict):
                    if doc.get('op') == 'advertise':
                        ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                            {'id': c['id'], 'channelId': c['id']} for c in doc['channels']]}))
                else:
                    self.messages += 1
        except ConnectionClosed:
            pass
        finally:
            ws.close()


def run_once(duration: float, controller: str, live: bool, port: int, logdir: Path):
    domain = reserve_domain_id()
    env = ros_env(domain)
    files = [str(f) for f in C.profile_files('paper', 'none', controller)]
    cli = ['--ros-args']
    for f in files:
        cli += ['--params-file', f]
    cli += ['-p', f'session.duration:={duration}', '-p', 'exit_on_done:=true']
    names = [G.PLANT, G.REFERENCE_GENERATOR, G.CONTROLLER]
    if controller == 'adaptive':
        names.append(G.PSO_SERVER)
    procs = {}
    viewer = None
    import resource
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    try:
        if live:
            with open(logdir / 'live_view.log', 'w') as log:
                procs['live_view'] = subprocess.Popen(
                    [str(BIN / 'live_view'), '--ros-args', '-p', f'port:={port}'],
                    env=env, stdout=log, stderr=subprocess.STDOUT)
            viewer = Viewer(port)
            viewer.start()
        for name in names:
            with open(logdir / f'{name}.log', 'w') as log:
                procs[name] = subprocess.Popen([str(BIN / name)] + cli, env=env, stdout=log,
                                               stderr=subprocess.STDOUT)
        rc = procs[G.PLANT].wait(timeout=600)
        wall = time.perf_counter() - t0
    finally:
        for sig in (signal.SIGINT, signal.SIGKILL):
            alive = [p for p in procs.values() if p.poll() is None]
            for p in alive:
                p.send_signal(sig)
            end = time.monotonic() + 5
            while time.monotonic() < end and any(p.poll() is None for p in alive):
                time.sleep(0.05)
        if viewer is not None:
            viewer.stop.set()
            viewer.join(5)
        for p in procs.values():
            p.wait()
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    import re
    m = re.search(r'session done: \d+ steps in ([0-9.]+) s wall',
                  (logdir / f'{G.PLANT}.log').read_text())
    return (wall, (float(m.group(1)) if m else float('nan')), cpu, rc,
            (viewer.messages if viewer else 0))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--duration', type=float, default=20.0)
    ap.add_argument('--controller', default='adaptive')
    ap.add_argument('--pairs', type=int, default=2)
    ap.add_argument('--port', type=int, default=18765)
    a = ap.parse_args()
    import tempfile
    logdir = Path(tempfile.mkdtemp(prefix='benchlive'))
    walls = {False: [], True: []}
    sessions = {False: [], True: []}
    cpus = {False: [], True: []}
    for i in range(a.pairs):
        for live in (False, True):
            wall, sess, cpu, rc, got = run_once(a.duration, a.controller, live, a.port,
                                                logdir)
            walls[live].append(wall)
            sessions[live].append(sess)
            cpus[live].append(cpu)
            print(f'pair {i + 1} {"live " if live else "plain"}: {wall:6.2f} s wall from '
                  f'start, session itself {sess:6.2f} s ({a.duration / sess:.2f}x real time), '
                  f'CPU of all processes {cpu:6.2f} s, plant rc {rc}'
                  + (f', viewer got {got} messages' if live else ''), flush=True)

    def r(d):
        return sum(d[True]) / sum(d[False])
    import statistics
    med = statistics.median(b / a_ for a_, b in zip(sessions[False], sessions[True]))
    print(f'lockstep {a.controller} {a.duration:.0f} s, live/plain: session wall '
          f'{r(sessions):.3f} (median of pairs {med:.3f}), whole run wall {r(walls):.3f}, '
          f'CPU {r(cpus):.3f}; goal < 1.10; logs in {logdir}', flush=True)


if __name__ == '__main__':
    main()
