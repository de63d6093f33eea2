"""``ulel-analyze DIR|FILE [--json PATH]``: the session summary computed from a recording.

The figures of ``ulel-batch`` (per joint, overall and per phase) from the bag alone, plus
PSO cost statistics, gain convergence time, controller/PSO compute time and, for a real-time
session, deadline misses and latency from ``/diagnostics``. Bad input: one line on stderr,
exit 2.
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np


def _stats(x):
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if not x.size:
        return None
    return {'mean': float(np.mean(x)), 'median': float(np.median(x)),
            'p99': float(np.percentile(x, 99)), 'max': float(np.max(x)),
            'min': float(np.min(x)), 'final': float(x[-1]), 'count': int(x.size)}


def _diagnostics(diags):
    """Last value of every numeric key per status name (counters are cumulative)."""
    out = {}
    for arr in diags:
        for st in arr.status:
            d = out.setdefault(st.name, {})
            for kv in st.values:
                try:
                    d[kv.key] = float(kv.value)
                except ValueError:
                    d[kv.key] = kv.value
    return out


def analyze(path) -> dict:
    """Summary dict of a bag (raises BagError on bad input)."""
    from .batch import summary_of
    from .bag_trace import minimal_cfg, trace_from_bag
    tr, info = trace_from_bag(path)
    summ = summary_of(minimal_cfg(info), tr, None)
    summ['source'] = info.get('source', 'graph')
    summ['topics'] = info['topics']
    summ['dt'] = info['dt']
    if info.get('truncated'):
        summ['truncated'] = True
    if 'pso_cost' in summ:
        summ['pso_cost'] = _stats(tr.cost) | {k: summ['pso_cost'][k] for k in summ['pso_cost']}
    ct = info.get('compute_time_s')
    summ['pso_compute_time_s'] = _stats(ct) if ct is not None else None
    diags = info.get('diagnostics') or []
    if diags:
        d = _diagnostics(diags)
        summ['diagnostics'] = d
        rt = {}
        for name, vals in d.items():
            for k, v in vals.items():
                lk = k.lower()
                if isinstance(v, float) and any(w in lk for w in ('miss', 'late', 'latency',
                                                                  'jitter', 'deadline')):
                    rt[f'{name}/{k}'] = v
        summ['realtime'] = rt
    return summ


def main(argv=None):
    ap = argparse.ArgumentParser(prog='ulel-analyze', description=__doc__.split('\n')[0])
    ap.add_argument('path', help='bag directory, metadata.yaml or .mcap file')
    ap.add_argument('--json', metavar='PATH', help='also write the summary JSON here')
    args = ap.parse_args(argv)
    from .analysis import to_json
    from .bag import BagError
    try:
        summ = analyze(args.path)
        print(to_json(summ, args.json))
    except BagError as exc:
        print(f'ulel-analyze: error: {exc}', file=sys.stderr)
        return 2
    except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
        msg = ' '.join(str(exc).split()) or type(exc).__name__
        print(f'ulel-analyze: error: {args.path}: cannot analyse: {msg}', file=sys.stderr)
        return 2
    except Exception as exc:    # e.g. a CDR decode failure deep in rclpy
        msg = ' '.join(str(exc).split()) or type(exc).__name__
        print(f'ulel-analyze: error: {args.path}: {type(exc).__name__}: {msg}',
              file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
