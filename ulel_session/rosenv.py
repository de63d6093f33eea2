"""The ROS environment every ulel process runs in, and the common ``main()`` of the nodes.

Rules (ARCHITECTURE, "Environment rules that are not optional"):

- DDS discovery never leaves this machine: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` is set
  by :func:`ensure_ros_env`, which every node's ``main()`` calls before ``rclpy.init``;
- each test session / demo / benchmark runs in a ``ROS_DOMAIN_ID`` of its own
  (:func:`reserve_domain_id`: locked per machine), never 0 (the default other tools use).

:func:`run_node` is the ``main()`` of every node, after ros2/examples ``composed.py``:
``ensure_ros_env(); rclpy.init(args); node; executor (:func:`make_executor`); spin until the
node says it is finished (or SIGINT/SIGTERM); executor.shutdown(); node.destroy_node();
rclpy.try_shutdown()``. Its return value is the process exit code.
"""
from __future__ import annotations

import os
import sys

DISCOVERY_RANGE = 'LOCALHOST'


def ensure_ros_env() -> None:
    """Force localhost-only discovery (always; whatever the caller had).

    Also selects Fast DDS synchronous publication unless the caller chose a mode: the
    sample is handed to the transport in ``publish()`` instead of by a writer thread, which
    halves the latency of a lockstep hop on a 2-core machine.
    """
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = DISCOVERY_RANGE
    os.environ.setdefault('RMW_FASTRTPS_PUBLICATION_MODE', 'SYNCHRONOUS')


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
    """Environment for a child node process: LOCALHOST and the given (or an own) domain."""
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = DISCOVERY_RANGE
    if domain_id is None:
        domain_id = int(env['ROS_DOMAIN_ID']) if env.get('ROS_DOMAIN_ID') \
            else reserve_domain_id()
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def make_executor(context=None):
    """The executor of a node process: ``ULEL_EXECUTOR=events`` (default) or ``single``.

    ``events`` is rclpy's C++ EventsExecutor (``rclpy.experimental``, Jazzy): one wake-up
    per message without rebuilding a Python wait set, which on this 2-core machine halves the
    cost of a hop (lockstep 100 s adaptive: ~17 s wall instead of ~37 s; real time: p99
    state-to-command latency ~0.8 ms instead of ~1.9 ms). ``single`` is the
    SingleThreadedExecutor of ros2/examples ``composed.py`` (what the tests use in-process).
    """
    kind = os.environ.get('ULEL_EXECUTOR', 'events')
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


def run_node(node_factory, args=None, name: str = 'ulel') -> int:
    """Run one node until it finishes its session or the process is interrupted.

    ``node_factory(**kwargs)`` builds the node (its constructor never spins). The node may
    have a ``finished`` future (an ``rclpy.task.Future``) that it completes when its
    session is over, and an ``exit_code`` attribute (0 by default).
    """
    ensure_ros_env()
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=args)
    node = None
    executor = None
    rc = 0
    try:
        node = node_factory()
        executor = make_executor()
        executor.add_node(node)
        prof = None
        if os.environ.get('ULEL_PROFILE_DIR'):     # developer aid: cProfile of the spin
            import cProfile
            prof = cProfile.Profile()
            prof.enable()
        try:
            fut = getattr(node, 'finished', None)
            if fut is None:
                while rclpy.ok():
                    executor.spin_once(timeout_sec=1.0)
            else:
                while not fut.done() and rclpy.ok():
                    executor.spin_until_future_complete(fut, timeout_sec=1.0)
        finally:
            if prof is not None:
                prof.disable()
                prof.dump_stats(os.path.join(os.environ['ULEL_PROFILE_DIR'],
                                             f'{name}.prof'))
        rc = int(getattr(node, 'exit_code', 0) or 0)
    except (KeyboardInterrupt, ExternalShutdownException):
        rc = int(getattr(node, 'exit_code', 0) or 0) if node is not None else 0
    except Exception as exc:   # bad parameter file, refused value, ...: say which and why
        print(f'{name}: error: {exc}', file=sys.stderr)
        rc = 1
    finally:
        if node is not None and hasattr(node, 'close'):
            try:
                node.close()
            except Exception as exc:  # pragma: no cover - best effort at exit
                print(f'{name}: error while closing: {exc}', file=sys.stderr)
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return rc
