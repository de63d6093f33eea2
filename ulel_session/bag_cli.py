"""``ulel-bag``: inspect, repair and replay rosbag2 (Jazzy) MCAP bags without the ros2 CLI.

PATH is a session folder (``session.sh --out``/``ulel-batch --bag``), a bag folder or one
``.mcap`` file, for every command.

Commands
--------
``ulel-bag info PATH [--allow-truncated]``
    Print the bag summary like ``ros2 bag info`` (plus time base, completeness, provenance).
``ulel-bag recover PATH [--out DIR] [--no-salvage]``
    Rebuild truncated files (killed recorder) and regenerate ``metadata.yaml``; a .mcap named
    is repaired alone, never merged with a neighbour.
``ulel-bag reindex PATH [--allow-truncated]``
    Regenerate ``metadata.yaml`` from the MCAP files of the bag (or the one file) named.
``ulel-bag play PATH [--rate R] [--topics T ...] [--loop] [--clock] [--delay S]
[--allow-truncated] [--ros-args ...]``
    Republish the recorded CDR bytes with the recorded timing (log-time deltas / rate); in a
    lockstep (sim-time) bag that is the session's own time, and ``--clock`` republishes the
    recorded /clock (or, without one, a /clock from the log times) for ``use_sim_time`` nodes.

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
         node_name: str = 'ulel_bag_player', log=None, allow_truncated: bool = False,
         progress_s: float = 5.0) -> Dict[str, int]:
    """Republish a bag's messages with rclpy, keeping the recorded timing.

    Publishers are created from the recorded type names; messages are published as the
    recorded CDR bytes (``Publisher.publish(bytes)``), reliable QoS, keep-last 1000, transient
    local only where every recorded publisher offered it. With ``clock``: a recorded
    ``/clock`` topic is replayed as recorded (in a lockstep bag: the session's sim time, one
    per sample); a bag without one gets a ``rosgraph_msgs/msg/Clock`` at ``clock_hz`` carrying
    the recorded log time. Without ``clock`` a recorded ``/clock`` is replayed too (like
    ``ros2 bag play``), unless ``topics`` leaves it out.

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
    allow_truncated : bool
        Play a truncated file up to its last complete chunk.
    progress_s : float
        Wall seconds between progress lines.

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
    reader = BagReader(path, allow_truncated=allow_truncated)
    recorded = reader.topics()
    wanted = set(topics) if topics else None
    if wanted:
        missing = sorted(wanted - set(recorded))
        if missing:
            raise BagError(f'{path}: topic(s) not in the bag: {", ".join(missing)}')
    selected = [t for t in recorded if wanted is None or t in wanted]
    replay_clock = clock and '/clock' in recorded
    if replay_clock and '/clock' not in selected:
        selected.append('/clock')           # --clock with --topics: the clock comes along
    synth_clock = clock and not replay_clock
    classes = {t: message_class(recorded[t][0]) for t in selected}
    log = log or (lambda line: None)

    from .rosenv import use_ulel_transport
    use_ulel_transport(os.environ)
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
        if synth_clock:
            from builtin_interfaces.msg import Time as time_cls
            from rosgraph_msgs.msg import Clock as clock_cls
            clock_pub = node.create_publisher(
                clock_cls, '/clock', QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        info = reader.info()
        span = info['duration_ns'] / 1e9
        base = {'sim': 'sim time', 'receive': 'receive time'}.get(reader.time_base, 'log time')
        log(f'playing {sum(recorded[t][1] for t in selected)} messages on {len(selected)} '
            f'topics, {span:.1f} s of {base} at rate {rate} (~{span / rate:.1f} s)'
            + (' with the recorded /clock' if replay_clock else
               ' with /clock from the log time' if synth_clock else ''))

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
        next_progress = time.monotonic() + progress_s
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
                if now >= next_progress:
                    done_s = (msg.log_time_ns - t0_bag) / 1e9
                    log(f'play: {done_s:.1f} / {span:.1f} s, {stats["published"]} messages')
                    next_progress = now + progress_s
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


_PATH_HELP = 'session folder, bag folder or .mcap file'


def _command(sub, name: str, help: str, func, truncated: str | None = None):
    """Subcommand ``name`` on a bag ``path`` run by ``func(args)``; ``truncated``: the help
    of its ``--allow-truncated`` flag (none without it)."""
    p = sub.add_parser(name, help=help)
    p.add_argument('path', help=_PATH_HELP)
    if truncated is not None:
        p.add_argument('--allow-truncated', action='store_true', help=truncated)
    p.set_defaults(func=func)
    return p


def _positive(name: str):
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{name}: {text!r} is not a number') from None
        if not v > 0 or v != v or v == float('inf'):
            raise argparse.ArgumentTypeError(f'{name}: {text!r} must be a finite number > 0')
        return v
    return conv


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=_PROG, description='Inspect, recover and replay rosbag2 (Jazzy) MCAP bags.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True

    _command(sub, 'info', 'print a summary like `ros2 bag info`', _cmd_info,
             'summarize a truncated file up to its last complete chunk')
    p = _command(sub, 'recover', 'rebuild truncated MCAP files and metadata.yaml',
                 _cmd_recover)
    p.add_argument('--out', '-o', '--output', dest='out', metavar='DIR',
                   help='write the repaired bag to this directory '
                        '(default: in place, originals kept as *.truncated)')
    p.add_argument('--no-salvage', action='store_true',
                   help='drop the partial last chunk entirely')
    _command(sub, 'reindex', 'regenerate metadata.yaml from the MCAP files', _cmd_reindex,
             'index a truncated file up to its last complete chunk')
    p = _command(sub, 'play', 'republish the recorded messages with rclpy', _cmd_play,
                 'play a truncated file up to its last complete chunk')
    p.add_argument('-r', '--rate', type=_positive('--rate'), default=1.0,
                   help='playback speed factor (2: twice as fast as recorded)')
    p.add_argument('--topics', nargs='+', metavar='TOPIC', help='only these topics')
    p.add_argument('-l', '--loop', action='store_true', help='repeat until interrupted')
    p.add_argument('--clock', action='store_true',
                   help='republish the recorded /clock (a lockstep bag: the session\'s sim '
                        'time), or publish one from the log time if none was recorded')
    p.add_argument('--clock-hz', type=_positive('--clock-hz'), default=100.0,
                   help='rate of a /clock made from the log time (default 100)')
    p.add_argument('-d', '--delay', type=float, default=0.0,
                   help='seconds to wait after creating publishers')
    p.add_argument('--ros-args', nargs=argparse.REMAINDER, default=None,
                   help='ROS arguments passed to rclpy.init')
    return parser


def _cmd_info(args) -> int:
    reader = BagReader(args.path, allow_truncated=args.allow_truncated)
    sys.stdout.write(format_info(reader.info()))
    return 0


def _cmd_recover(args) -> int:
    res = recover(args.path, args.out, salvage_partial=not args.no_salvage)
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
    meta = reindex(args.path, allow_truncated=args.allow_truncated)
    print(f'metadata.yaml written: {meta["message_count"]} messages in '
          f'{len(meta["relative_file_paths"])} file(s)')
    return 0


def _check_ros_args(ros_args: List[str]) -> None:
    """Refuse ROS arguments that rclpy cannot parse, with one line (rclpy would raise)."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    try:
        rclpy.init(args=ros_args, context=ctx)
    except Exception as exc:                   # rclpy's RCLError / _rclpy.RCLInvalidROSArgsError
        text = ' '.join(str(exc).split())
        if type(exc).__name__ == 'UnknownROSArgsError':
            text = 'unknown ROS argument(s) ' + text.strip("[]").replace("'", '')
        raise BagError(f'--ros-args: {text} (see `--ros-args --help` of any ROS node)') from None
    rclpy.try_shutdown(context=ctx)


def _cmd_play(args) -> int:
    from rclpy.executors import ExternalShutdownException
    ros_args = None
    if args.ros_args is not None:
        ros_args = [sys.argv[0] if sys.argv else _PROG, '--ros-args', *args.ros_args]
    if ros_args is not None:
        _check_ros_args(ros_args)
    try:
        stats = play(args.path, rate=args.rate, topics=args.topics, loop=args.loop,
                     clock=args.clock, clock_hz=args.clock_hz, delay=args.delay, args=ros_args,
                     log=lambda line: print(line, flush=True),
                     allow_truncated=args.allow_truncated)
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
    except Exception as exc:                    # anything else: still one line, no traceback
        print(f'{_PROG}: error: {type(exc).__name__}: {" ".join(str(exc).split())}',
              file=sys.stderr)
        return 2


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
