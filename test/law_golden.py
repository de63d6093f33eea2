"""Golden traces of the explicit law, recorded from the code before ``controller.discretization``
existed (``python test/law_golden.py --write``); ``test_law_discretization`` compares bit for bit.

Each case is a short ``paper`` session (25 s: passive start and the resistive edge at 20 s);
the golden is the SHA-256 of the trace arrays' bytes plus a few readable figures.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

GOLDEN = Path(__file__).parent / 'data' / 'law_golden.json'
CASES = {
    'classic': dict(controller='classic', subject='none', initial_gains='good', seed=0),
    'adaptive_good': dict(controller='adaptive_paper', subject='none', initial_gains='good',
                          seed=1),
    'adaptive_bad': dict(controller='adaptive_paper', subject='none', initial_gains='bad',
                         seed=0),
    'shtessel': dict(controller='shtessel', subject='subject_1', initial_gains='good', seed=0),
}
DURATION = 25.0
FIELDS = ('q', 'qd', 'u', 'u_applied', 'z', 's', 'gains', 'cost')


def trace_digest(tr) -> dict:
    """SHA-256 per trace field and readable end values of one session trace."""
    out = {f: hashlib.sha256(np.ascontiguousarray(getattr(tr, f)).tobytes()).hexdigest()
           for f in FIELDS}
    out['q_end'] = [float(x) for x in tr.q[-1]]
    out['gains_end'] = [float(x) for x in tr.gains[-1]]
    return out


def run_case(case: dict, sets: dict | None = None):
    """The trace of one golden case (``sets``: extra ``--set`` overrides)."""
    from ulel_session import batch
    cfg = batch.session_config('paper', case['controller'], case['subject'], DURATION,
                               case['seed'], case['initial_gains'], sets)
    return batch.run(cfg)[0]


def main(argv):
    if argv[1:] != ['--write']:
        print('usage: law_golden.py --write', file=sys.stderr)
        return 2
    data = {name: trace_digest(run_case(case)) for name, case in CASES.items()}
    GOLDEN.write_text(json.dumps(data, indent=1) + '\n')
    print(f'wrote {GOLDEN}')
    return 0


if __name__ == '__main__':
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    sys.exit(main(sys.argv))
