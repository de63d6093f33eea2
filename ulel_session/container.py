"""``ulel_container --nodes A,B [--ros-args ...]``: several graph nodes in one process.

The nodes stay what they are (their own names, parameters, topics, services: ``ros2 node
list``, ``ros2 param set /pso_gain_server ...`` see each one), like nodes loaded into a ROS 2
component container or the nodes of ros2/examples ``composed.py``; they share one process
and one executor (:func:`ulel_session.rosenv.run_node` with several factories). What the
process saves: a message between two of its nodes is delivered by Fast DDS within the
process (no transport, no wake-up of another process), so in lockstep the controller ->
PSO -> controller path and the plant -> reference generator refill cost no context
switches (100 s lockstep: see README, Benchmarks).

The launcher composes only lockstep sessions (``session.sh`` without ``--realtime``;
``--no-compose`` keeps one process per node): in real time each node keeps a process of its
own, so that the plant's watchdog outlives a controller that crashes or stalls.

Exit code: the first non-zero exit code of its nodes (the process ends as soon as one node
finishes with one), else 0; 130/143 when stopped before the end; 2 on a bad argument.
"""
from __future__ import annotations

import sys

NODE_NAMES = ('plant_sim', 'hardware_bridge', 'reference_generator', 'st_smc_controller',
              'pso_gain_server')


def factories() -> dict:
    """``{node name: factory}`` of the nodes a container can run: each module's
    ``NODE_FACTORY``, what its own ``main()`` runs (real-time set-up included, a no-op in
    lockstep)."""
    from ulel_control import controller_node
    from ulel_pso import gain_server_node
    from ulel_sim import hardware_node, plant_node, reference_node
    return {'plant_sim': plant_node.NODE_FACTORY,
            'hardware_bridge': hardware_node.NODE_FACTORY,
            'reference_generator': reference_node.NODE_FACTORY,
            'st_smc_controller': controller_node.NODE_FACTORY,
            'pso_gain_server': gain_server_node.NODE_FACTORY}


def parse_nodes(argv: list[str]) -> tuple[list[str], list[str]]:
    """``--nodes A,B`` (before ``--ros-args``) -> ``(names, the remaining argv)``; raises
    ``ValueError`` with the reason."""
    rest, names = [], None
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == '--ros-args':
            rest += argv[i:]
            break
        if a == '--nodes' and i + 1 < len(argv):
            names = [n.strip() for n in argv[i + 1].split(',') if n.strip()]
            i += 2
            continue
        if a.startswith('--nodes='):
            names = [n.strip() for n in a.split('=', 1)[1].split(',') if n.strip()]
            i += 1
            continue
        raise ValueError(f'unexpected argument {a!r} (usage: ulel_container --nodes A,B '
                         f'[--ros-args ...])')
    if not names:
        raise ValueError('--nodes: give the nodes to run, comma-separated (of: '
                         f'{", ".join(NODE_NAMES)})')
    bad = [n for n in names if n not in NODE_NAMES]
    if bad:
        raise ValueError(f'--nodes: unknown node {bad[0]!r} (known: {", ".join(NODE_NAMES)})')
    if len(set(names)) != len(names):
        raise ValueError('--nodes: a node is named twice')
    return names, rest


def main(args=None):
    from .rosenv import run_node
    argv = list(sys.argv[1:] if args is None else args)
    try:
        names, rest = parse_nodes(argv)
    except ValueError as exc:
        print(f'ulel_container: error: {exc}', file=sys.stderr)
        return 2
    make = factories()
    return run_node([make[n] for n in names], [sys.argv[0]] + rest, '+'.join(names))


if __name__ == '__main__':
    sys.exit(main())
