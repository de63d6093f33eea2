"""The ROS environment every ulel process runs in, and the common ``main()`` of the nodes.

Rules (several helpers and CI share one machine, and DDS would otherwise find them all):

- DDS discovery never leaves this machine: :func:`ensure_ros_env`, which every node's
  ``main()`` calls before ``rclpy.init``, gives the process the project's Fast DDS profile
  (UDPv4 bound to and announcing 127.0.0.1 only, no shared memory; ``ULEL_TRANSPORT``) and
  the discovery range that keeps it (:func:`discovery_range`), or
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` with a profile file of the user's;
- each test session / demo / benchmark runs in a ``ROS_DOMAIN_ID`` of its own
  (:func:`reserve_domain_id`: locked per machine), never 0 (the default other tools use).

:func:`run_node` is the ``main()`` of every node, after ros2/examples ``composed.py``:
``ensure_ros_env(); rclpy.init(args); node; executor (:func:`make_executor`); spin until the
node says it is finished (or SIGINT/SIGTERM); node.flush_writers() (its last samples
acknowledged, bounded); node.close(); executor.shutdown();
node.destroy_node(); rclpy.try_shutdown()``. Its return value is the process exit code.

Clean stop in every phase (a stop may come during imports, bring-up or a step). rclpy's own signal handlers are not installed
(``SignalHandlerOptions.NO``): they shut the context down *from the signal*, while a callback,
a timer or ``close()`` may still publish ("publisher's context is invalid", logged FATAL).
Instead SIGINT/SIGTERM only set a flag (:class:`StopSignals`) that the spin loop reads every
0.1 s; the node is closed and destroyed while its context is still valid, and the process
exits 130 (SIGINT) or 143 (SIGTERM), or with the node's own code if it had finished. The
launcher (:mod:`ulel_session.launch`) starts every node with SIGINT/SIGTERM blocked
(:func:`stop_signals_blocked`), so a stop that arrives while Python is still importing
numpy/rclpy waits, pending, until :func:`accept_stop_signals` (called by
:func:`ensure_ros_env`) can take it: no KeyboardInterrupt traceback from an import.
"""
from __future__ import annotations

import contextlib
import os
import re
import signal
import sys

DISCOVERY_RANGE = 'LOCALHOST'


def ensure_ros_env() -> None:
    """Force localhost-only discovery (always; whatever the caller had).

    Also selects Fast DDS synchronous publication unless the caller chose a mode: the
    sample is handed to the transport in ``publish()`` instead of by a writer thread, which
    halves the latency of a lockstep hop on a 2-core machine; and the project's Fast DDS
    profile (:func:`set_fastdds_profile`: the transport of ``ULEL_TRANSPORT``, and reliable
    writers' heartbeat every 100 ms instead of 3 s, so the end-of-session acknowledgement
    wait returns at once instead of waiting out its budget) unless the caller gave a profile
    file of their own. With the loopback-UDP profile the discovery range is
    ``SYSTEM_DEFAULT`` (:func:`discovery_range`): the profile confines discovery to
    127.0.0.1, and with ``LOCALHOST`` rmw_fastrtps would replace its transports.
    """
    os.environ.setdefault('RMW_FASTRTPS_PUBLICATION_MODE', 'SYNCHRONOUS')
    use_ulel_transport(os.environ)
    dump_stacks_on(DUMP_SIGNAL)
    accept_stop_signals()


_DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'data')
#: The Fast DDS XML profile of every ulel process (see the file's own comment): UDPv4 on
#: 127.0.0.1 only, no shared memory (a foreign reader that dies inside message processing
#: cannot stall a writer of ours), discovery confined to loopback by the file itself.
FASTDDS_PROFILE = os.path.join(_DATA, 'fastdds.xml')
#: rmw_fastrtps's LOCALHOST transports (shared memory + UDPv4), the heartbeat alone changed:
#: the transport before the loopback one, kept to measure against (``ULEL_TRANSPORT=shm``).
FASTDDS_SHM_PROFILE = os.path.join(_DATA, 'fastdds_shm.xml')
#: ``ULEL_TRANSPORT`` -> profile file; the first is the default.
TRANSPORTS = {'udp': FASTDDS_PROFILE, 'shm': FASTDDS_SHM_PROFILE}
#: The profiles that confine discovery to this machine themselves (the process then runs
#: with ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT``, so that rmw_fastrtps keeps them).
LOOPBACK_PROFILES = (FASTDDS_PROFILE,)
#: The environment variables Fast DDS 2.x reads a profile file from (the first is its own).
PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def transport_profile(env) -> str:
    """The profile file of ``env['ULEL_TRANSPORT']`` (``udp`` by default, or ``shm``);
    ValueError naming the variable for another value."""
    kind = env.get('ULEL_TRANSPORT') or 'udp'
    if kind not in TRANSPORTS:
        raise ValueError(f'ULEL_TRANSPORT: one of {", ".join(TRANSPORTS)}, got {kind!r}')
    return TRANSPORTS[kind]


def set_fastdds_profile(env) -> bool:
    """Point ``env`` at the profile of ``ULEL_TRANSPORT`` (:func:`transport_profile`) unless
    it names a profile file that is not one of ours (the user's wins) or the file is missing;
    True when set."""
    profile = transport_profile(env)
    named = [env.get(v) for v in PROFILE_VARS if env.get(v)]
    if any(f not in TRANSPORTS.values() for f in named) or not os.path.isfile(profile):
        return False
    for v in PROFILE_VARS[1:]:
        env.pop(v, None)
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = profile
    return True


def use_ulel_transport(env) -> None:
    """The profile of ``ULEL_TRANSPORT`` (unless the user named one) and its discovery
    range, in ``env`` (what :func:`ensure_ros_env` does, for tools with their own main)."""
    set_fastdds_profile(env)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = discovery_range(env)


def discovery_range(env) -> str:
    """``ROS_AUTOMATIC_DISCOVERY_RANGE`` for a process with environment ``env``.

    ``SYSTEM_DEFAULT`` when its Fast DDS profile is one of :data:`LOOPBACK_PROFILES`: with
    ``LOCALHOST`` rmw_fastrtps (Jazzy, ``participant.cpp``) sets the transports itself
    (``use_builtin_transports = false`` plus shared memory and UDPv4 on every interface,
    appended to the profile's), so the profile's loopback-only transport would not be the
    only one; with ``SYSTEM_DEFAULT`` it leaves the profile alone, and the profile binds,
    announces and sends on 127.0.0.1 only. ``LOCALHOST`` otherwise (a user's profile file,
    or ``ULEL_TRANSPORT=shm``): rmw's own confinement to this machine.
    """
    named = [env.get(v) for v in PROFILE_VARS if env.get(v)]
    if named and all(f in LOOPBACK_PROFILES for f in named):
        return 'SYSTEM_DEFAULT'
    return DISCOVERY_RANGE


#: The signal on which a node writes the Python stack of every thread to stderr (its log),
#: even while its main thread is stuck in C code (``faulthandler``); the launcher sends it
#: to a node that ignored SIGINT and SIGTERM before it kills it.
DUMP_SIGNAL = signal.SIGUSR1


def dump_stacks_on(signum: int = DUMP_SIGNAL) -> None:
    """Write every thread's Python stack to stderr when ``signum`` arrives (from the C
    signal handler: works while Python is stuck). Nothing else changes."""
    import faulthandler
    try:
        faulthandler.register(signum, file=sys.stderr, all_threads=True, chain=False)
    except (ValueError, RuntimeError, OSError, AttributeError):  # no stderr / no support
        pass


#: The signals that stop a node; the launcher blocks them while it spawns one.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """SIGINT/SIGTERM handlers that only record the first signal (:attr:`signum`).

    Installed by :func:`run_node` before anything else, so that no phase of a node (import,
    construction, spin, callback, close) is interrupted by an exception from a signal.
    """

    installed: 'StopSignals | None' = None

    def __init__(self):
        self.signum: int | None = None
        for sig in STOP_SIGNALS:
            signal.signal(sig, self)
        StopSignals.installed = self

    def __call__(self, signum, frame):
        if self.signum is None:
            self.signum = signum

    @property
    def exit_code(self) -> int:
        """128 + the signal number (130 SIGINT, 143 SIGTERM); 0 when none arrived."""
        return 128 + self.signum if self.signum else 0


@contextlib.contextmanager
def stop_signals_blocked():
    """Block :data:`STOP_SIGNALS` in the calling thread (inherited by a child it spawns).

    ``with stop_signals_blocked(): subprocess.Popen(...)``: the child starts with them
    blocked, and one sent early stays pending until the child calls
    :func:`accept_stop_signals`. A signal for this process meanwhile goes to another thread
    or waits: it is not lost.
    """
    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def accept_stop_signals() -> None:
    """Unblock :data:`STOP_SIGNALS` (blocked by the launcher at spawn).

    With :class:`StopSignals` installed, a pending stop is simply delivered to it. Without
    (a node with a ``main()`` of its own), a stop that arrived during start-up ends the
    process quietly here (``SystemExit(128 + signal)``): nothing has been opened yet.
    """
    blocked = set(STOP_SIGNALS) & set(signal.pthread_sigmask(signal.SIG_BLOCK, []))
    if not blocked:
        return
    if StopSignals.installed is None:
        got = signal.sigtimedwait(blocked, 0)     # consumes a pending one, never waits
        if got is not None:
            raise SystemExit(128 + got.si_signo)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


#: Lock files of the domain ids in use by ulel runs on this machine (see reserve_domain_id).
DOMAIN_LOCK_DIR = os.environ.get('ULEL_DOMAIN_LOCK_DIR', '/tmp/ulel-ros-domains')
DOMAIN_RANGE = range(1, 101)
_held: dict[int, int] = {}


def own_domain_id(seed: int | None = None) -> int:
    """A domain id in 1..100 derived from ``seed`` (default: this process id)."""
    return (os.getpid() if seed is None else int(seed)) % 100 + 1


def reserve_domain_id() -> int:
    """A ``ROS_DOMAIN_ID`` no other ulel run on this machine holds, kept for this process.

    Each id has a lock file in :data:`DOMAIN_LOCK_DIR`; the first one whose ``flock`` this
    process gets (starting from a pid-derived id) is returned, and the lock stays held until
    the process exits (children inherit it). ``scripts/env.sh`` takes the same locks, so
    tests, demos and benchmarks that run at the same time never share a domain.
    """
    import fcntl
    os.makedirs(DOMAIN_LOCK_DIR, exist_ok=True)
    ids = list(DOMAIN_RANGE)
    start = own_domain_id() - ids[0]
    for i in ids[start:] + ids[:start]:
        if i in _held:
            continue
        fd = os.open(os.path.join(DOMAIN_LOCK_DIR, f'{i}.lock'), os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        os.set_inheritable(fd, True)
        _held[i] = fd
        return i
    raise RuntimeError(f'no free ROS domain id in {DOMAIN_RANGE} (locks in {DOMAIN_LOCK_DIR})')


def ros_env(domain_id: int | None = None, base: dict | None = None) -> dict:
    """Environment for a child node process: the given (or an own) domain, the Fast DDS
    profile of ``ULEL_TRANSPORT`` and its discovery range (:func:`discovery_range`)."""
    env = dict(os.environ if base is None else base)
    if domain_id is None:
        domain_id = int(env['ROS_DOMAIN_ID']) if env.get('ROS_DOMAIN_ID') \
            else reserve_domain_id()
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env.setdefault('PYTHONUNBUFFERED', '1')
    use_ulel_transport(env)
    return env


def make_executor(context=None, kind: str | None = None):
    """The executor of a node process: ``ULEL_EXECUTOR=events`` (default) or ``single``.

    ``events`` is rclpy's C++ EventsExecutor (``rclpy.experimental``, Jazzy): one wake-up
    per message without rebuilding a Python wait set, which on this 2-core machine halves the
    cost of a hop (lockstep 100 s adaptive: ~17 s wall instead of ~37 s; real time: p99
    state-to-command latency ~0.8 ms instead of ~1.9 ms). ``single`` is the
    SingleThreadedExecutor of ros2/examples ``composed.py`` (what the tests use in-process).
    """
    kind = kind or os.environ.get('ULEL_EXECUTOR', 'events')
    if kind == 'events':
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:  # pragma: no cover - rclpy without it
            kind = 'single'
        else:
            return EventsExecutor(context=context)
    if kind != 'single':
        raise ValueError(f"ULEL_EXECUTOR: 'events' or 'single', got {kind!r}")
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor(context=context)


def parameter_error(exc: Exception) -> tuple[str, bool]:
    """``(one line, is_a_parameter_error)`` of an exception from a node's constructor: a
    wrongly typed or out-of-range override (rclpy) or a refused setting (ConfigError) is a
    parameter error, said as ``name: why`` (exit 2 in :func:`run_node`)."""
    from rclpy.exceptions import (InvalidParameterTypeException,
                                  InvalidParameterValueException, ParameterException)
    msg = ' '.join(str(exc).split())
    if isinstance(exc, InvalidParameterTypeException):
        m = re.match(r"Trying to set parameter '([^']+)' to '(.*)' of type '(\w+)', "
                     r"expecting type '(\w+)'", msg)
        if m:
            return (f'{m.group(1)}: expected {m.group(4).lower()}, got {m.group(2)!r} '
                    f'({m.group(3).lower()})'), True
        return msg, True
    if isinstance(exc, InvalidParameterValueException):
        m = re.search(r'Reason: (.*?): (\S+)$', msg)
        return (f'{m.group(2)}: {m.group(1)}' if m else msg), True
    if isinstance(exc, ParameterException):
        return msg, True
    from .config import ConfigError   # lazy: rosenv imports nothing heavy at module level
    return msg, isinstance(exc, ConfigError)


def _spin(rclpy, executor, nodes, stop, name: str) -> int:
    """Spin ``nodes`` on ``executor`` until every one finished (or one with a non-zero code)
    or a stop signal came; the exit code (see :func:`run_node`)."""
    from rclpy.clock import Clock, ClockType
    from rclpy.task import Future

    for node in nodes:
        executor.add_node(node)
    # the stop flag is turned into a completed future by a steady timer of the node,
    # in the executor's own thread: the EventsExecutor returns from a busy spin only when
    # a future it waits on completes (its queue never runs dry in lockstep)
    stopping = Future()

    def _end(_=None):
        if not stopping.done():
            stopping.set_result(None)

    def _node_done(node) -> bool:   # a Future, or a plain flag (the recorder's)
        fut = getattr(node, 'finished', None)
        if hasattr(fut, 'add_done_callback'):
            return fut.done()
        return bool(fut)

    def _all_done() -> bool:
        done = [_node_done(n) for n in nodes]
        return all(done) or any(d and _code(n) for d, n in zip(done, nodes))

    for node in nodes:
        fut = getattr(node, 'finished', None)
        if hasattr(fut, 'add_done_callback'):
            fut.add_done_callback(lambda _: _all_done() and _end())
    stop_timer = nodes[0].create_timer(0.1, lambda: (stop.signum or _all_done()) and _end(),
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))
    prof = None
    if os.environ.get('ULEL_PROFILE_DIR'):     # developer aid: cProfile of the spin
        import cProfile
        prof = cProfile.Profile()
        prof.enable()
    try:
        while not stopping.done() and not stop.signum and rclpy.ok():
            executor.spin_until_future_complete(stopping, timeout_sec=0.1)
    finally:
        if prof is not None:
            prof.disable()
            prof.dump_stats(os.path.join(os.environ['ULEL_PROFILE_DIR'],
                                         f'{name}.prof'))
        nodes[0].destroy_timer(stop_timer)
    if stop.signum and not _all_done():
        rc = stop.exit_code                    # stopped before the session's end
    else:
        rc = next((c for c in map(_code, nodes) if c), 0)
    return rc


def run_node(node_factory, args=None, name: str = 'ulel', executor_kind: str | None = None,
             error_rc: int = 1) -> int:
    """Run one node (or several: a container) until it finishes its session or the
    process is stopped.

    ``node_factory(**kwargs)`` builds the node (its constructor never spins); a list of
    factories runs their nodes in this one process on one executor, as ros2/examples
    ``composed.py`` does (:mod:`ulel_session.container`). A node may have a ``finished``
    future (an ``rclpy.task.Future``) that it completes when its session is over (or a
    ``finished`` flag it sets, read every 0.1 s), and an ``exit_code`` attribute (0 by
    default). The process ends when every node finished, or when one finished with a
    non-zero code (the others could wait for it forever). SIGINT/SIGTERM end the spin
    within 0.1 s; each node's ``flush_writers()`` and ``close()`` then run with a valid
    context. Returns the (first non-zero) exit code of the nodes if they finished, else 130
    (SIGINT) / 143 (SIGTERM); on an error (printed as one line naming the node) 2 for a
    bad parameter, else ``error_rc``.
    ``executor_kind``: as :func:`make_executor` (default ``ULEL_EXECUTOR``). A polling node
    (:class:`ulel_session.polling.PollingNode`: the recorder, the live view) runs alone,
    with its own ``run(ok)`` instead of an executor (it takes its queues every ``poll_s``).
    """
    factories = list(node_factory) if isinstance(node_factory, (list, tuple)) \
        else [node_factory]
    stop = StopSignals()
    try:
        ensure_ros_env()                # also delivers a stop that came during imports
    except ValueError as exc:           # a bad ULEL_TRANSPORT: say which, exit 2
        print(f'{name}: error: {exc}', file=sys.stderr)
        return 2
    if stop.signum:
        return stop.exit_code
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes = []
    executor = None
    rc = 0
    try:
        if stop.signum:
            return stop.exit_code
        for make in factories:
            nodes.append(make())
        if len(nodes) == 1 and getattr(nodes[0], 'polls', False):
            nodes[0].run(lambda: rclpy.ok() and not stop.signum)
            rc = stop.exit_code if stop.signum and not nodes[0].finished \
                else _code(nodes[0])
        else:
            executor = make_executor(kind=executor_kind)
            rc = _spin(rclpy, executor, nodes, stop, name)
    except (KeyboardInterrupt, ExternalShutdownException):
        rc = stop.exit_code or 130
    except Exception as exc:   # bad parameter file, refused value, ...: say which and why
        why, bad_param = parameter_error(exc)
        print(f'{name}: error: {why}', file=sys.stderr)
        if os.environ.get('ULEL_DEBUG'):          # developer aid: the whole traceback
            import traceback
            traceback.print_exc()
        rc = 2 if bad_param else error_rc
    finally:
        # the process ends from here: a teardown (or interpreter exit) still running after
        # TEARDOWN_DUMP_S writes every thread's stack to the log, so a hang says where it is
        dump_stacks_later(TEARDOWN_DUMP_S)
        for node in nodes:
            if hasattr(node, 'flush_writers'):
                try:                  # the last samples reach their readers (bounded)
                    node.flush_writers()
                except Exception as exc:  # pragma: no cover - best effort at exit
                    print(f'{name}: error while flushing: {exc}', file=sys.stderr)
        for node in reversed(nodes):
            if hasattr(node, 'close'):
                try:
                    node.close()
                except Exception as exc:  # pragma: no cover - best effort at exit
                    print(f'{name}: error while closing: {exc}', file=sys.stderr)
        if executor is not None:
            executor.shutdown()
        for node in reversed(nodes):
            node.destroy_node()
        rclpy.try_shutdown()
        # nothing is left to close cleanly: a stop signal from now on ends the process
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_DFL)
    if is_node_program():
        end_process(rc)                      # no interpreter finalization (end_process)
    return rc


#: the programs (console scripts, ``python -m`` modules) that are one node process each
NODE_PROGRAMS = frozenset(('plant_sim', 'hardware_bridge', 'reference_generator',
                           'st_smc_controller', 'pso_gain_server', 'session_recorder',
                           'live_view', 'ulel_container', 'container', 'recorder_node',
                           'live_node', 'plant_node', 'hardware_node', 'reference_node',
                           'controller_node', 'gain_server_node'))


def is_node_program() -> bool:
    """True when this process runs a node program (not a test or a tool in process)."""
    main = getattr(sys.modules.get('__main__'), '__file__', None) or ''
    return os.path.splitext(os.path.basename(main))[0] in NODE_PROGRAMS


def end_process(rc: int) -> None:
    """End a node process with ``rc`` right after its teardown, skipping the interpreter's
    finalization.

    Everything that must be closed is closed by then (nodes, context, bag, plant record);
    what finalization would still do is garbage collection of the whole heap (~130,000
    objects of numba, llvmlite, rclpy, numpy: each full collection 1.4-1.6 s of a starved
    process on this loaded machine, several of them in a finalization) and the C++ static
    destructors. py-spy showed node processes 4 s after their session in
    ``gc_collect_main`` with no Python frame left, at 100 % of their CPU share, and the
    teardown dump (:data:`TEARDOWN_DUMP_S`) caught them there after 10 s: the plant that
    "kept running after session done". Python's and C's stdio buffers are flushed first.
    """
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except Exception:  # pragma: no cover - a closed stream
            pass
    try:
        import ctypes
        ctypes.CDLL(None).fflush(None)
    except Exception:  # pragma: no cover - no libc symbol table
        pass
    os._exit(rc)


def _code(node) -> int:
    return int(getattr(node, 'exit_code', 0) or 0)


#: s a node's teardown may take before its stacks are written to its log (a normal one
#: takes well under a second; the launcher stops a plant stuck 35 s after its session).
TEARDOWN_DUMP_S = 10.0


def dump_stacks_later(seconds: float) -> None:
    """Write every thread's Python stack to stderr if this process is still alive after
    ``seconds`` (``faulthandler``'s own thread: works while Python is stuck in C code)."""
    import faulthandler
    try:
        faulthandler.dump_traceback_later(seconds, exit=False, file=sys.stderr)
    except (ValueError, RuntimeError, OSError, AttributeError):  # no stderr here
        pass
