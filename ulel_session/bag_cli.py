"""``ulel-bag``: inspect, repair and replay rosbag2 (Jazzy) MCAP bags without the ros2 CLI.

Commands
--------
``ulel-bag info PATH [--allow-truncated]``
    Print the bag summary like ``ros2 bag info``.
``ulel-bag recover PATH [-o OUT] [--no-salvage]``
    Rebuild truncated files (killed recorder) and regenerate ``metadata.yaml``.
``ulel-bag reindex PATH``
    Regenerate ``metadata.yaml`` from complete MCAP files.
``ulel-bag play PATH [--rate R] [--topics T ...] [--loop] [--clock] [--delay S]``
    Republish the recorded CDR bytes with the recorded timing (log-time deltas / rate).

Errors (missing path, not a bag, truncated file, bad arguments) print one line on stderr and
exit with status 2; no traceback.
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from typing import Dict, Iterable, List, Optional, Sequence

from ulel_session.bag import (BagError, BagReader, format_info, message_class, qos_profile_to_dict,
                              recover, reindex)

_PROG = 'ulel-bag'


class _Stop(Exception):
    """Playback was asked to stop (stop event set or context shut down)."""


def play(path, *, rate: float = 1.0, topics: Optional[Iterable[str]] = None, loop: bool = False,
         clock: bool = False, clock_hz: float = 100.0, delay: float = 0.0, context=None,
         stop_event: Optional[threading.Event] = None, args: Optional[List[str]] = None,
         node_name: str = 'ulel_bag_player', log=None) -> Dict[str, int]:
    """Republish a bag's messages with rclpy, keeping the recorded timing.

    Publishers are created from the recorded type names; messages are published as the
    recorded CDR bytes (``Publisher.publish(bytes)``), reliable QoS, keep-last 1000, transient
    local only where every recorded publisher offered it. With ``clock`` a
    ``rosgraph_msgs/msg/Clock`` is published on ``/clock`` at ``clock_hz`` carrying the
    recorded time (and a recorded ``/clock`` topic is not replayed).

    Parameters
    ----------
    path : str or os.PathLike
        Bag directory or ``.mcap`` file.
    rate : float
        Playback speed factor (log-time deltas are divided by it).
    topics : iterable of str, optional
        Only replay these topics.
    loop : bool
        Start over at the end until stopped.
    clock : bool
        Publish ``/clock`` from the recorded time.
    clock_hz : float
        ``/clock`` rate in Hz (wall time).
    delay : float
        Seconds to wait after creating the publishers before the first message (lets
        subscribers discover the publishers; ``ros2 bag play --delay``).
    context : rclpy.context.Context, optional
        Use this (already initialized) context; by default ``rclpy.init(args=args)`` is called
        and ``rclpy.try_shutdown()`` runs at the end.
    stop_event : threading.Event, optional
        Set it to stop playback.
    args : list of str, optional
        ROS arguments for ``rclpy.init``.
    node_name : str
        Name of the player node.
    log : callable, optional
        Receives progress lines (default: nothing).

    Returns
    -------
    dict
        ``published`` (messages), ``clock`` (clock messages) and ``loops`` (completed passes).

    Raises
    ------
    BagError
        If the bag cannot be read or a type cannot be imported.
    """
    if not rate > 0:
        raise BagError(f'invalid --rate {rate!r} (must be > 0)')
    if clock and not clock_hz > 0:
        raise BagError(f'invalid clock rate {clock_hz!r}')
    reader = BagReader(path)
    recorded = reader.topics()
    wanted = set(topics) if topics else None
    if wanted:
        missing = sorted(wanted - set(recorded))
        if missing:
            raise BagError(f'{path}: topic(s) not in the bag: {", ".join(missing)}')
    selected = [t for t in recorded if wanted is None or t in wanted]
    if clock and '/clock' in selected:
        selected.remove('/clock')
    classes = {t: message_class(recorded[t][0]) for t in selected}
    log = log or (lambda line: None)

    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    own_context = context is None
    if own_context:
        rclpy.init(args=args)
        ctx = rclpy.get_default_context()
    else:
        ctx = context
    stats = {'published': 0, 'clock': 0, 'loops': 0}
    node = None
    try:
        node = rclpy.create_node(node_name, context=ctx)
        pubs = {}
        for topic in selected:
            offered = [qos_profile_to_dict(p) for p in reader.qos_profiles(topic)]
            latched = bool(offered) and all(p['durability'] == 'transient_local' for p in offered)
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=1000,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                            else DurabilityPolicy.VOLATILE))
            pubs[topic] = node.create_publisher(classes[topic], topic, qos)
        clock_pub = clock_cls = time_cls = None
        if clock:
            from builtin_interfaces.msg import Time as time_cls
            from rosgraph_msgs.msg import Clock as clock_cls
            clock_pub = node.create_publisher(
                clock_cls, '/clock', QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        log(f'playing {sum(recorded[t][1] for t in selected)} messages on {len(selected)} '
            f'topics at rate {rate}')

        def sleep(seconds: float) -> None:
            if seconds <= 0:
                return
            if stop_event is not None:
                if stop_event.wait(seconds):
                    raise _Stop()
            else:
                time.sleep(seconds)
            if not ctx.ok():
                raise _Stop()

        deadline = time.monotonic() + max(0.0, delay)
        while time.monotonic() < deadline:
            sleep(min(0.05, deadline - time.monotonic()))

        period = 1.0 / clock_hz
        while True:
            t0_bag = None
            t0_wall = 0.0
            next_clock = 0.0

            def bag_time_at(now: float) -> int:
                return t0_bag + int((now - t0_wall) * rate * 1e9)

            def publish_clock(now: float) -> None:
                ns = max(0, bag_time_at(now))
                clock_pub.publish(clock_cls(clock=time_cls(sec=ns // 1_000_000_000,
                                                           nanosec=ns % 1_000_000_000)))
                stats['clock'] += 1

            for msg in reader.messages(topics=selected):
                if stop_event is not None and stop_event.is_set():
                    raise _Stop()
                if t0_bag is None:
                    t0_bag = msg.log_time_ns
                    t0_wall = time.monotonic()
                    next_clock = t0_wall
                target = t0_wall + (msg.log_time_ns - t0_bag) / 1e9 / rate
                while True:
                    now = time.monotonic()
                    if clock_pub is not None and now >= next_clock:
                        publish_clock(now)
                        next_clock += period
                        if next_clock < now:
                            next_clock = now + period
                    if now >= target:
                        break
                    wake = target if clock_pub is None else min(target, next_clock)
                    sleep(min(wake - now, 0.1))
                if not ctx.ok():
                    raise _Stop()
                pubs[msg.topic].publish(msg.data)
                stats['published'] += 1
            stats['loops'] += 1
            if not loop or t0_bag is None:
                break
    except _Stop:
        pass
    finally:
        if node is not None:
            try:
                node.destroy_node()
            except Exception:  # context already shut down
                pass
        if own_context:
            rclpy.try_shutdown()
    log(f'published {stats["published"]} messages')
    return stats


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=_PROG, description='Inspect, recover and replay rosbag2 (Jazzy) MCAP bags.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True

    p = sub.add_parser('info', help='print a summary like `ros2 bag info`')
    p.add_argument('path', help='bag directory or .mcap file')
    p.add_argument('--allow-truncated', action='store_true',
                   help='summarize a truncated file up to its last complete chunk')
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser('recover', help='rebuild truncated MCAP files and metadata.yaml')
    p.add_argument('path', help='bag directory or .mcap file')
    p.add_argument('-o', '--output', help='write the repaired bag to this directory '
                                          '(default: in place, originals kept as *.truncated)')
    p.add_argument('--no-salvage', action='store_true',
                   help='drop the partial last chunk entirely')
    p.set_defaults(func=_cmd_recover)

    p = sub.add_parser('reindex', help='regenerate metadata.yaml from the MCAP files')
    p.add_argument('path', help='bag directory')
    p.set_defaults(func=_cmd_reindex)

    p = sub.add_parser('play', help='republish the recorded messages with rclpy')
    p.add_argument('path', help='bag directory or .mcap file')
    p.add_argument('-r', '--rate', type=float, default=1.0, help='playback speed factor')
    p.add_argument('--topics', nargs='+', metavar='TOPIC', help='only these topics')
    p.add_argument('-l', '--loop', action='store_true', help='repeat until interrupted')
    p.add_argument('--clock', action='store_true',
                   help='publish /clock (rosgraph_msgs/msg/Clock) from the recorded time')
    p.add_argument('--clock-hz', type=float, default=100.0, help='/clock rate (default 100)')
    p.add_argument('-d', '--delay', type=float, default=0.0,
                   help='seconds to wait after creating publishers')
    p.add_argument('--ros-args', nargs=argparse.REMAINDER, default=None,
                   help='ROS arguments passed to rclpy.init')
    p.set_defaults(func=_cmd_play)
    return parser


def _cmd_info(args) -> int:
    reader = BagReader(args.path, allow_truncated=args.allow_truncated)
    sys.stdout.write(format_info(reader.info()))
    return 0


def _cmd_recover(args) -> int:
    res = recover(args.path, args.output, salvage_partial=not args.no_salvage)
    for f in res['files']:
        if f['truncated']:
            extra = (f', {f["salvaged_messages"]} from the cut-off chunk'
                     if f['salvaged_messages'] else '')
            print(f'recovered {f["path"]}: {f["messages"]} messages{extra}; '
                  f'{f["dropped_bytes"]} bytes dropped')
        else:
            print(f'kept {f["path"]}: {f["messages"]} messages (complete)')
    print(f'bag {res["output"]}: {res["messages"]} messages, metadata.yaml written')
    return 0


def _cmd_reindex(args) -> int:
    meta = reindex(args.path)
    print(f'metadata.yaml written: {meta["message_count"]} messages in '
          f'{len(meta["relative_file_paths"])} file(s)')
    return 0


def _cmd_play(args) -> int:
    from rclpy.executors import ExternalShutdownException
    ros_args = None
    if args.ros_args is not None:
        ros_args = [sys.argv[0] if sys.argv else _PROG, '--ros-args', *args.ros_args]
    try:
        stats = play(args.path, rate=args.rate, topics=args.topics, loop=args.loop,
                     clock=args.clock, clock_hz=args.clock_hz, delay=args.delay, args=ros_args,
                     log=lambda line: print(line, flush=True))
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    return 0 if stats is not None else 1


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``ulel-bag`` console script.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status: 0 on success, 2 on a usage error or an unreadable/invalid bag.
    """
    parser = _build_parser()
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exc:  # argparse already printed usage and the error
        return int(exc.code) if isinstance(exc.code, int) else 2
    try:
        return args.func(args)
    except BagError as exc:
        print(f'{_PROG}: error: {exc}', file=sys.stderr)
        return 2
    except OSError as exc:
        name = f'{exc.filename}: ' if getattr(exc, 'filename', None) else ''
        print(f'{_PROG}: error: {name}{exc.strerror or exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
