"""Foreign processes beside a session, and a deterministic way to kill one inside processing.

A *foreign* process is what a user starts next to the graph: a plotting tool or
``ros2 topic echo`` (a reader of our topics, reliable or best effort, depth 10), or a writer
of a topic of its own. It runs plain rclpy with rmw_fastrtps's own transports for
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (shared memory + UDPv4), none of the project's
environment (:func:`foreign_env`).

:class:`GdbKill` kills a process while one of its Fast DDS reception threads is inside
``MessageReceiver::processCDRMsg``: gdb attaches (the process allowed it at start,
``PR_SET_PTRACER``), breaks there, and on the first hit in a thread whose name starts with
``dds.shm.`` (a shared-memory port's listener; after ``udp_after_s`` also ``dds.udp.``, the
reception threads of a process without shared memory) kills it from the stop. A reader that
dies there leaves its shared-memory port "processing" forever: Fast DDS 2.14's writers then
run into the port-recovery defect (eProsima/Fast-DDS#6485) and stall. gdb is looked up
on PATH (scripts/env.sh installs it where it can); :func:`gdb_missing` says why it cannot run.

    python -m ulel_session.foreign reader --topics /a,/b [--qos reliable|best_effort|both]
    python -m ulel_session.foreign writer --topic /foreign/x [--qos ...] [--hz 100]
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

#: Where the graph's real-time data go: what a plotting tool would read.
DEFAULT_TOPICS = ('/controller_state', '/torque_command', '/joint_states')
BREAK_AT = 'eprosima::fastrtps::rtps::MessageReceiver::processCDRMsg'
PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def foreign_env(domain: int, base: dict | None = None) -> dict:
    """A user's shell for ``ros2 topic echo``: LOCALHOST, this domain, no profile of ours."""
    env = {k: v for k, v in (os.environ if base is None else base).items()
           if k not in PROFILE_VARS and k not in ('ULEL_TRANSPORT',
                                                   'RMW_FASTRTPS_PUBLICATION_MODE')}
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(domain),
               PYTHONUNBUFFERED='1')
    return env


def command(role: str, *args: str) -> list[str]:
    """The argv of a foreign ``reader`` or ``writer`` process."""
    return [sys.executable, '-m', 'ulel_session.foreign', role, *args]


def gdb_missing() -> str | None:
    """Why :class:`GdbKill` cannot run here (None: it can): no gdb, or ptrace forbidden."""
    if shutil.which('gdb') is None:
        return 'gdb not found on PATH (scripts/env.sh installs it with apt-get where it can)'
    try:
        scope = int(Path('/proc/sys/kernel/yama/ptrace_scope').read_text())
    except (OSError, ValueError):
        scope = 0
    if scope >= 2 and os.geteuid() != 0:
        return f'kernel.yama.ptrace_scope={scope}: only root may attach a debugger'
    if scope >= 3:
        return f'kernel.yama.ptrace_scope={scope}: no process may attach a debugger'
    return None


#: gdb's Python: attach, read libfastrtps's symbols, set the breakpoint disabled and let the
#: process run; on SIGINT (:meth:`GdbKill.arm`) enable it, and stop (then kill) only in the
#: wanted threads.
GDB_SCRIPT = '''
import os, time, gdb
REPORT = os.environ["ULEL_GDB_REPORT"]
UDP_AFTER = float(os.environ.get("ULEL_GDB_UDP_AFTER", "1.0"))
ARMED = []

class Inside(gdb.Breakpoint):
    def stop(self):
        if not ARMED:
            return False
        name = gdb.selected_thread().name or ""
        late = time.monotonic() - ARMED[0] > UDP_AFTER
        if name.startswith("dds.shm.") or (late and name.startswith("dds.udp.")):
            with open(REPORT, "w") as f:
                f.write(name)
            return True
        return False

gdb.execute("sharedlibrary libfastrtps")
bp = Inside("{where}")
bp.enabled = False
try:
    # arm()'s SIGINT may come before the continue (as soon as the marker exists): a
    # KeyboardInterrupt here is that signal, not a reason to give up
    open(os.environ["ULEL_GDB_ATTACHED"], "w").close()
    gdb.execute("continue")          # until arm() interrupts
except (gdb.error, KeyboardInterrupt):
    pass
ARMED.append(time.monotonic())
bp.enabled = True
gdb.execute("continue")
gdb.execute("kill")
'''

#: gdb settings before the attach: read the symbols of libfastrtps alone (not of every
#: library of a Python process: that took seconds of a stopped process on a loaded machine)
GDB_QUICK = ('-iex', 'set auto-load off', '-iex', 'set auto-solib-add off',
             '-iex', 'set pagination off', '-iex', 'set confirm off')


class GdbKill:
    """Kill process ``pid`` inside ``processCDRMsg`` (see the module docstring).

    :meth:`start` attaches gdb (niced; the process is stopped while gdb reads the symbols,
    then runs on at full speed: the breakpoint is inserted disabled); :attr:`attached` says
    when that is done; :meth:`arm` enables the breakpoint (gdb interrupts the process once);
    :meth:`done` / :meth:`wait` say whether gdb killed it, and in which thread.
    """

    def __init__(self, pid: int, workdir: Path, udp_after_s: float = 1.0, nice: int = 19):
        self.pid, self.dir, self.udp_after_s = int(pid), Path(workdir), float(udp_after_s)
        self.nice = int(nice)
        self.report = self.dir / f'gdb_{pid}.thread'
        self.marker = self.dir / f'gdb_{pid}.attached'
        self.proc: subprocess.Popen | None = None
        self.armed = False

    def start(self) -> None:
        script = self.dir / 'gdb_inside.py'
        script.write_text(GDB_SCRIPT.replace('{where}', BREAK_AT))
        env = dict(os.environ, ULEL_GDB_REPORT=str(self.report),
                   ULEL_GDB_ATTACHED=str(self.marker), ULEL_GDB_UDP_AFTER=repr(self.udp_after_s))
        log = open(self.dir / f'gdb_{self.pid}.log', 'w')
        self.proc = subprocess.Popen(
            ['gdb', '-q', '-nx', '-batch', *GDB_QUICK, '-p', str(self.pid), '-x', str(script)],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
            start_new_session=True,
            preexec_fn=lambda: os.nice(self.nice))   # its symbol reading is a CPU burst
        log.close()

    @property
    def attached(self) -> bool:
        return self.marker.exists() and self.proc is not None and self.proc.poll() is None

    def arm(self) -> None:
        """Enable the breakpoint: the next hit in a wanted thread kills the process."""
        if self.attached and not self.armed:
            self.proc.send_signal(signal.SIGINT)
            self.armed = True

    def done(self) -> bool:
        return self.proc is not None and self.proc.poll() is not None

    def thread(self) -> str | None:
        """The thread name the process was killed in (None: not, or not yet)."""
        return self.report.read_text() if self.report.exists() else None

    def wait(self, timeout: float = 30.0) -> str | None:
        """:meth:`thread` once gdb ended (ended here after ``timeout``: gdb detaches then,
        and the process runs on)."""
        if self.proc is None:
            return None
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return self.thread()

    def log_tail(self) -> str:
        p = self.dir / f'gdb_{self.pid}.log'
        return p.read_text()[-2000:] if p.exists() else ''


def fastdds_loaded(pid: int) -> bool:
    """Process ``pid`` has Fast DDS mapped (gdb can set its breakpoint now)."""
    try:
        return 'libfastrtps' in Path(f'/proc/{pid}/maps').read_text()
    except OSError:
        return False


def allow_any_tracer() -> None:
    """Let a debugger that is not our parent attach (Yama ``ptrace_scope`` 1)."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(0x59616d61, ctypes.c_ulong(-1 & 0xFFFFFFFFFFFFFFFF), 0, 0, 0)
    except (OSError, AttributeError):     # not Linux / no prctl: attaching may be refused
        pass


def _qos_list(which: str, depth: int):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    kinds = {'reliable': [ReliabilityPolicy.RELIABLE], 'best_effort':
             [ReliabilityPolicy.BEST_EFFORT], 'both': [ReliabilityPolicy.RELIABLE,
                                                      ReliabilityPolicy.BEST_EFFORT]}[which]
    return [QoSProfile(depth=depth, reliability=k) for k in kinds]


def _main_loop(node, stop, ready, is_ready) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    said = False
    while not stop:
        ex.spin_once(timeout_sec=0.05)
        if ready and not said and is_ready():
            Path(ready).write_text(str(os.getpid()))
            said = True
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description='A foreign reader or writer beside a session.')
    ap.add_argument('role', choices=('reader', 'writer'))
    ap.add_argument('--topics', default=','.join(DEFAULT_TOPICS),
                    help='reader: topics to read (comma separated)')
    ap.add_argument('--topic', default='/foreign/chatter', help='writer: its topic')
    ap.add_argument('--qos', choices=('reliable', 'best_effort', 'both'), default='both')
    ap.add_argument('--depth', type=int, default=10)
    ap.add_argument('--hz', type=float, default=100.0, help='writer: publications per s')
    ap.add_argument('--ready', help='a file written when every reader/writer matched')
    a = ap.parse_args(argv)
    allow_any_tracer()
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f'foreign_{a.role}_{os.getpid()}')
    qos = _qos_list(a.qos, a.depth)
    if a.role == 'reader':
        from std_msgs.msg import String

        from ulel_session.wire import message_class

        def kind(t):                  # a foreign writer's topic (String), or one of ours
            return String if t.startswith('/foreign/') else message_class(t)
        subs, got = [], [0]

        def count(_msg):
            got[0] += 1
        for t in [t for t in a.topics.split(',') if t]:
            for q in qos:
                subs.append(node.create_subscription(kind(t), t, count, q))

        _main_loop(node, stop, a.ready, lambda: got[0] > 0)       # data flows to us
        return 0
    from std_msgs.msg import String
    pubs = [node.create_publisher(String, a.topic, q) for q in qos]
    period = 1.0 / max(a.hz, 1e-3)
    k = [0]

    def send():
        for p in pubs:
            p.publish(String(data=str(k[0])))
        k[0] += 1
    node.create_timer(period, send)
    _main_loop(node, stop, a.ready, lambda: k[0] > 0)
    return 0


if __name__ == '__main__':
    sys.exit(main())
