"""``ulel-analyze SESSION [--out FILE.json]``: the session summary computed from a recording.

``SESSION`` is a session folder, a bag folder or a ``.mcap`` file. The figures of
``ulel-batch`` (per joint, overall and per phase) from the bag alone, plus PSO cost
statistics, gain convergence time, controller/PSO compute time, the real-time figures of
``/diagnostics`` and the ``quality`` block (completeness, missing samples, deadline misses,
latency, time in the safe state, watchdog trips, rejected inputs; a missing figure is null).
With the plant side's own record beside the bag (``plant_record.bin``, see
:mod:`ulel_sim.plant_record`), the applied torque and state of every sample the bag lacks
come from it, its account is ``plant_record`` and ``sources`` says where each group of
figures was read.
Bad input: one line on stderr, exit 2, nothing written.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from . import cli
from .analysis import diagnostics_last, quality


def _stats(x):
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if not x.size:
        return None
    return {'mean': float(np.mean(x)), 'median': float(np.median(x)),
            'p99': float(np.percentile(x, 99)), 'max': float(np.max(x)),
            'min': float(np.min(x)), 'final': float(x[-1]), 'count': int(x.size)}


def analyze_trace(tr, info: dict) -> dict:
    """Summary dict of a decoded session (``trace_from_bag``'s trace and info)."""
    from .trace import summary_of
    from .bag_trace import minimal_cfg
    summ = summary_of(minimal_cfg(info), tr, None)
    summ['source'] = info.get('source', 'graph')
    if info.get('initial_gains') is not None:
        summ['initial_gains_spec'] = info['initial_gains']
    summ['topics'] = info.get('topics')
    summ['dt'] = info.get('dt')
    if info.get('truncated'):
        summ['truncated'] = True
    if 'pso_cost' in summ:
        summ['pso_cost'] = _stats(tr.cost) | {k: summ['pso_cost'][k] for k in summ['pso_cost']}
    ct = info.get('compute_time_s')
    summ['pso_compute_time_s'] = _stats(ct) if ct is not None else None
    d = diagnostics_last(info.get('diagnostics') or [])
    if d:
        summ['diagnostics'] = d
        rt = {}
        for name, vals in d.items():
            for k, v in vals.items():
                lk = k.lower()
                if isinstance(v, float) and any(w in lk for w in ('miss', 'late', 'latency',
                                                                  'jitter', 'deadline')):
                    rt[f'{name}/{k}'] = v
        summ['realtime'] = rt
        if summ.get('wall_time_s') is None:
            # a graph session: the plant's own wall clock since the start barrier
            wall = next((vals.get('wall_s') for n, vals in d.items()
                         if n in ('plant_sim', 'hardware_bridge')), None)
            if isinstance(wall, float):
                summ['wall_time_s'] = wall
    complete = False if info.get('truncated') else info.get('complete')
    summ['quality'] = quality(d, complete=complete,
                              missing_samples=summ.get('missing_samples'),
                              dt=info.get('dt'))
    _with_plant_record(summ, info)
    return summ


#: where each group of figures comes from, without a plant record
_BAG_SOURCES = {'tracking': 'bag (/controller_state)',
                'torque_applied': 'bag (/joint_states effort)',
                'counters': "bag (the plant's last /diagnostics)"}


def _with_plant_record(summ, info):
    """``sources`` (figure group -> where it was read) and, with a plant record, its
    account (``plant_record``) and the counters the bag lacks."""
    src = dict(_BAG_SOURCES)
    acc = info.get('plant_record')
    if info.get('plant_record_error'):
        summ['plant_record_error'] = info['plant_record_error']
    if acc:
        summ['plant_record'] = acc
        m = acc['filled_from_record']['u_applied']
        how = acc['sources']['u_applied']
        if how == 'plant record':
            src['torque_applied'] = 'plant record'
        elif how != 'bag':
            src['torque_applied'] = (f'bag (/joint_states effort) + plant record ({m} '
                                     f'samples the bag lacks)')
        q = summ['quality']
        filled = []
        for key, val in (('steps', acc['samples']), ('safe_steps', acc['safe_samples'])):
            if q.get(key) is None:
                q[key] = val
                filled.append(key)
        if filled:
            dt = info.get('dt')
            if q.get('safe_time_s') is None and dt and q.get('safe_steps') is not None:
                q['safe_time_s'] = q['safe_steps'] * dt
            src['counters'] = f'{src["counters"]}; {", ".join(filled)}: plant record'
    summ['sources'] = src


def _merge_plant_record(bag, tr, info):
    """The trace with what the bag lacks taken from the session's plant record
    (``plant_record.bin`` beside ``bag/``), when there is one."""
    from ulel_sim.plant_record import FILE_NAME, merge_into_trace, read_plant_record
    p = cli.session_dir_of(bag) / FILE_NAME
    if not p.is_file():
        return tr
    try:
        rec, head = read_plant_record(p)
    except (OSError, ValueError) as exc:
        info['plant_record_error'] = cli.one_line(exc)
        return tr
    tr, acc = merge_into_trace(tr, rec, head)
    acc['path'] = str(p)
    info['plant_record'] = acc
    return tr


def load(path, *, allow_truncated: bool = False, arg: str = 'SESSION'):
    """``(bag path, trace, info)`` of a session folder, bag folder or .mcap.

    Raises :class:`cli.CliError` (one line) for every bad input.
    """
    from .bag import BagError
    from .bag_trace import trace_from_bag
    bag = cli.find_bag(path, arg)
    try:
        tr, info = trace_from_bag(str(bag), allow_truncated=allow_truncated)
    except BagError as exc:
        raise cli.CliError(cli.one_line(exc)) from None
    except Exception as exc:  # noqa: BLE001 - e.g. a CDR decode failure deep in rclpy
        raise cli.CliError(f'{bag}: cannot read the bag: {type(exc).__name__}: '
                           f'{cli.one_line(exc)}') from None
    tr = _merge_plant_record(bag, tr, info)
    if len(tr.t) == 0:
        raise cli.CliError(f'{bag}: the bag has no samples')
    return bag, tr, info


def analyze(path, *, allow_truncated: bool = False) -> dict:
    """Summary dict of a session folder, bag folder or .mcap (raises cli.CliError)."""
    _, tr, info = load(path, allow_truncated=allow_truncated)
    return analyze_trace(tr, info)


def main(argv=None):
    ap = cli.Parser(prog='ulel-analyze', description=__doc__.split('\n')[0])
    ap.add_argument('path', metavar='SESSION',
                    help='session folder, bag folder, metadata.yaml or .mcap file')
    ap.add_argument('--out', dest='out', metavar='FILE.json',
                    help='also write the summary JSON here')
    ap.add_argument('--json', dest='out', help=argparse.SUPPRESS)     # the old name
    ap.add_argument('--allow-truncated', action='store_true',
                    help='read a killed recording up to its last complete chunk')
    args = ap.parse_args(argv)
    from .analysis import to_json
    try:
        if args.out:
            cli.check_out_file('--out', args.out, '.json')
        summ = analyze(args.path, allow_truncated=args.allow_truncated)
        text = to_json(summ)
        if args.out:
            cli.write_text_atomic(args.out, text + '\n')
    except cli.CliError as exc:
        return cli.fail('ulel-analyze', exc)
    except Exception as exc:  # noqa: BLE001 - never a traceback for a bad input
        return cli.fail('ulel-analyze', f'{args.path}: cannot analyse: '
                        f'{type(exc).__name__}: {cli.one_line(exc)}')
    print(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
