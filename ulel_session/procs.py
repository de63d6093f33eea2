"""Child processes of a launcher (:class:`Children`): started so that they stop cleanly.

Used by :mod:`ulel_session.launch` for the nodes and by the benches for their helper
processes (ping-pong roles, busy load).
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from . import rosenv


class Children:
    """Child processes of one launcher, each logged to ``log_dir/<name>.log``.

    Every child starts with SIGINT/SIGTERM blocked (:func:`rosenv.stop_signals_blocked`; a
    node takes them once it can stop cleanly) and in a process group of its own, so a
    terminal's Ctrl-C reaches the launcher only and the launcher stops the nodes in order.
    Stopped by PID only.
    """

    def __init__(self, log_dir: Path, env: dict, pid_file: Path | None = None):
        self.log_dir = Path(log_dir)
        self.env = env
        self.pid_file = pid_file
        self.procs: dict[str, subprocess.Popen] = {}
        self.rc: dict[str, int] = {}
        self.exited_at: dict[str, float] = {}     # time.monotonic() its exit was seen
        if pid_file is not None:
            Path(pid_file).write_text('')

    def spawn(self, name: str, argv: list[str], rlimits: dict | None = None,
              block_signals: bool = True, aliases=()) -> subprocess.Popen:
        """Start ``argv`` as child ``name``; ``rlimits``: ``{resource.RLIMIT_*: limit}``
        set on it right after the start (e.g. a file-size limit to inject a disk-full).
        ``block_signals=False`` for a child that never calls
        :func:`rosenv.accept_stop_signals` (not a node): it gets SIGINT at once.
        ``aliases``: more names of the same process (the other nodes of a container,
        :mod:`ulel_session.container`): each is a child of its own name for :meth:`alive`,
        :meth:`poll` and :meth:`stop`, its log ``<alias>.log`` a link to the process's."""
        blocked = rosenv.stop_signals_blocked() if block_signals else contextlib.nullcontext()
        with open(self.log_dir / f'{name}.log', 'w') as log, blocked:
            kw = {'process_group': 0} if sys.version_info >= (3, 11) \
                else {'start_new_session': True}
            p = subprocess.Popen(argv, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, **kw)
        self.procs[name] = p
        for a in aliases:
            self.procs[a] = p
            link = self.log_dir / f'{a}.log'
            with contextlib.suppress(OSError):
                link.unlink(missing_ok=True)
                link.symlink_to(f'{name}.log')
        if rlimits:
            import resource
            for res, lim in rlimits.items():
                resource.prlimit(p.pid, res, (lim, lim))
        if self.pid_file is not None:
            with open(self.pid_file, 'a') as f:
                for n in (name, *aliases):
                    f.write(f'{n} {p.pid}\n')
        return p

    def same_process(self, a: str, b: str) -> bool:
        """True when children ``a`` and ``b`` are one process (a container's nodes)."""
        pa, pb = self.procs.get(a), self.procs.get(b)
        return pa is not None and pa is pb

    def renice(self, name: str, nice: int) -> bool:
        """Set the nice value of every thread of child ``name`` (Linux: nice is per
        thread; ``/proc/PID/task``); False when it is gone or the OS refuses."""
        p = self.procs.get(name)
        if p is None or not self.alive(name):
            return False
        try:
            for tid in os.listdir(f'/proc/{p.pid}/task'):
                os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        except OSError:
            return False
        return True

    def alive(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and self.poll(name) is None

    def poll(self, name: str):
        """Exit code of ``name`` (None while it runs); reaps it."""
        if name in self.rc:
            return self.rc[name]
        rc = self.procs[name].poll()
        if rc is not None:
            self.rc[name] = 128 - rc if rc < 0 else rc      # killed by a signal: 128 + n
            self.exited_at[name] = time.monotonic()         # (seen by this poll)
        return self.rc.get(name)

    def pids(self) -> dict[str, int]:
        return {n: p.pid for n, p in self.procs.items()}

    def wait_for(self, names, timeout: float, poll=None, stop=None) -> bool:
        """Wait up to ``timeout`` s until every one of ``names`` ended; ``poll()`` each 50 ms;
        give up early when ``stop()`` is true."""
        end = time.monotonic() + timeout
        while True:
            if not [n for n in names if self.alive(n)]:
                return True
            if time.monotonic() >= end or (stop is not None and stop()):
                return False
            if poll is not None:
                poll()
            time.sleep(0.05)

    def stop(self, names, grace_int: float = 5.0, grace_term: float = 3.0, say=None,
             poll=None) -> None:
        """SIGINT ``names`` still running, SIGTERM after ``grace_int`` s, SIGKILL after
        ``grace_term`` more; by PID only."""
        for sig, grace in ((signal.SIGINT, grace_int), (signal.SIGTERM, grace_term)):
            alive = [n for n in names if self.alive(n)]
            if not alive:
                return
            for p in {id(self.procs[n]): self.procs[n] for n in alive}.values():
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(sig)
            if self.wait_for(alive, grace, poll):
                return
        for n in names:
            if self.alive(n):                  # (an alias of a process killed above: no)
                if say is not None:
                    say(f'{n} (pid {self.procs[n].pid}) ignored SIGINT and SIGTERM; killing it'
                        f' (its stacks are at the end of its log)')
                with contextlib.suppress(ProcessLookupError):
                    self.procs[n].send_signal(rosenv.DUMP_SIGNAL)   # a node dumps its stacks
                    time.sleep(0.3)
                    self.procs[n].kill()
                self.procs[n].wait()
                self.poll(n)

    def stop_in_order(self, groups, **kw) -> None:
        for g in groups:
            self.stop([n for n in g if n in self.procs], **kw)

    def tail(self, name: str, n: int = 5) -> str:
        try:
            lines = (self.log_dir / f'{name}.log').read_text(errors='replace').splitlines()
        except OSError:
            return ''
        return '\n'.join(lines[-n:])
