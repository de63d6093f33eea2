"""``bench_batch.py --against REV``: this tree's ``ulel-batch`` beside the one of commit REV,
timed side by side in one run.

REV's files are exported (``git archive``) into a temporary directory and run with this
venv (``PYTHONPATH`` = that directory, so its ``ulel_*`` packages shadow the installed
ones). For each controller, the two trees' runs alternate (old, new, old, new, ...) so the
load of a shared machine falls on both alike; each run is a fresh process:

- ``cli``: ``python -m ulel_session.batch --controller C --duration D`` as a user runs it,
  its CPU time (user + sys of the child: imports, numba cache loads, the loop, the summary)
  and its wall time;
- ``loop``: in a process that has already run a tiny session (imports and kernels loaded),
  the CPU time of ``batch.run_streaming`` alone (``time.process_time``).

CPU time is reported first because on a loaded machine a process's wall time is mostly
time spent waiting for a core; the best (minimum) of the runs is the figure, the ratio is
new / REV. Both trees' numba caches are filled by one untimed run first.
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: the loop alone, in a process whose imports and kernels are loaded
LOOP = r'''
import json, sys, time
from ulel_session import batch
cfg = batch.session_config('paper', sys.argv[1], 'none', duration=0.1, seed=0)
batch.run_streaming(cfg)
cfg = batch.session_config('paper', sys.argv[1], 'none', duration=float(sys.argv[2]), seed=0)
c0, w0 = time.process_time(), time.perf_counter()
summ, _ = batch.run_streaming(cfg)
print(json.dumps({'cpu': time.process_time() - c0, 'wall': time.perf_counter() - w0,
                  'rms_e': summ['rms_e'], 'file': batch.__file__}))
'''


def export(rev: str, into: Path) -> Path:
    """The files of commit ``rev`` of this repository in ``into`` (``git archive``)."""
    arch = subprocess.run(['git', '-C', str(ROOT), 'archive', rev], check=True,
                          capture_output=True).stdout
    subprocess.run(['tar', '-x', '-C', str(into)], input=arch, check=True)
    return into


def _child(tree: Path, argv: list[str]) -> tuple[float, float, str]:
    """Run ``argv`` with ``tree``'s packages first; (CPU s of the child, wall s, stdout)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    out = subprocess.run(argv, cwd=tree, env=env, check=True, capture_output=True,
                         text=True).stdout
    wall = time.perf_counter() - w0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu, wall, out


def cli_run(tree: Path, controller: str, duration: float):
    return _child(tree, [sys.executable, '-m', 'ulel_session.batch', '--controller',
                         controller, '--duration', repr(duration)])


def loop_run(tree: Path, controller: str, duration: float):
    cpu, wall, out = _child(tree, [sys.executable, '-c', LOOP, controller, repr(duration)])
    return json.loads(out)


def compare(rev: str, controllers, duration: float, repeat: int) -> list[dict]:
    """The side-by-side figures (one dict per controller and kind); printed as it goes."""
    rows = []
    with tempfile.TemporaryDirectory(prefix='ulel_against_') as d:
        old = export(rev, Path(d))
        trees = {rev: old, 'this tree': ROOT}
        # 'NEW=OLD': this tree's controller NEW beside REV's OLD (a variant renamed since)
        names = {c: dict(zip(trees, (c.split('=')[-1], c.split('=')[0]))) for c in controllers}
        for ctrl in controllers:                       # fill both numba caches, untimed
            for name, t in trees.items():
                cli_run(t, names[ctrl][name], 0.1)
        print(f'\n## ulel-batch --controller C --duration {duration:g}: this tree vs {rev} '
              f'(best of {repeat}, runs alternating; CPU = user + sys of the process)')
        print(f'{"controller":<15} {"kind":<5} {rev[:10]:>12} {"this tree":>12} {"ratio":>7}'
              f'   wall {rev[:10]} / this tree (s, best)')
        for ctrl in controllers:
            cli = {k: [] for k in trees}
            loop = {k: [] for k in trees}
            for _ in range(repeat):
                for name, t in trees.items():
                    c, w, out = cli_run(t, names[ctrl][name], duration)
                    cli[name].append((c, w))
                    r = loop_run(t, names[ctrl][name], duration)
                    loop[name].append((r['cpu'], r['wall']))
                    assert Path(r['file']).resolve().is_relative_to(t.resolve()), r['file']
            for kind, runs in (('cli', cli), ('loop', loop)):
                best = {k: min(c for c, _ in v) for k, v in runs.items()}
                wall = {k: min(w for _, w in v) for k, v in runs.items()}
                ratio = best['this tree'] / best[rev]
                rows.append({'controller': ctrl, 'kind': kind, 'rev_cpu_s': best[rev],
                             'this_cpu_s': best['this tree'], 'ratio': ratio})
                print(f'{ctrl:<15} {kind:<5} {best[rev]:11.3f}s {best["this tree"]:11.3f}s '
                      f'{ratio:7.2f}   {wall[rev]:.2f} / {wall["this tree"]:.2f}', flush=True)
    return rows
