"""``scripts/demo.sh``: the paper's scenario as four recorded lockstep sessions, then the report.

``demo.sh [OUT_DIR] [--duration S] [--seed N]`` runs, through :class:`ulel_session.launch.
Session` (the one launcher), classic; adaptive from the good start; adaptive from the bad
start; Shtessel (paper scenario, no wearer), each into ``OUT_DIR/<controller>_<start>``; then
``ulel-report`` into ``OUT_DIR/report`` and the side-by-side summary table on stdout. Every
setting of the four sessions is checked before the first one starts (a bad one: one line,
exit 2). A failed session stops the demo (exit 1, naming it); Ctrl-C stops it (130).
A previous run in ``OUT_DIR`` is kept: it is moved to ``OUT_DIR.<its time>`` first (said in
one line), so running the demo again never fails on, nor overwrites, an earlier recording.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from .launch import EXIT_OK, UsageError, session

RUNS = (('classic', 'good'), ('adaptive', 'good'), ('adaptive', 'bad'), ('shtessel', 'good'))
LABELS = ('classic', 'adaptive/good', 'adaptive/bad', 'shtessel/good')


def keep_previous(out: Path) -> Path | None:
    """Move a non-empty ``out`` aside to ``out.<YYYYmmdd-HHMMSS of its mtime>`` (a suffix
    ``-N`` if that exists too); the new name, or None when there was nothing to keep."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return None
    stamp = time.strftime('%Y%m%d-%H%M%S', time.localtime(out.stat().st_mtime))
    dest = out.with_name(f'{out.name}.{stamp}')
    n = 1
    while dest.exists():
        dest = out.with_name(f'{out.name}.{stamp}-{n}')
        n += 1
    out.rename(dest)
    return dest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='demo.sh', description=__doc__.split('\n')[0])
    ap.error = lambda m: ap.exit(2, f'demo.sh: error: {m}\n')
    ap.add_argument('out', nargs='?', default='out/demo')
    ap.add_argument('--duration', type=float, default=100.0)
    ap.add_argument('--seed', type=int, default=0)
    a = ap.parse_args(argv)
    if not a.duration > 0:
        ap.error(f'--duration: must be a positive number, got {a.duration:g}')
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        ap.error(f'{out}: exists and is not a directory')
    sessions = []
    try:
        for ctrl, start in RUNS:
            # every setting checked before anything starts
            s = session(out / f'{ctrl}_{start}',
                        ['--controller', ctrl, '--initial-gains', start, '--scenario', 'paper',
                         '--subject', 'none', '--duration', repr(a.duration),
                         '--seed', str(a.seed)], quiet=False, handle_signals=True)
            sessions.append(s)
    except UsageError as exc:
        print(str(exc).replace('session.sh:', 'demo.sh:', 1), file=sys.stderr)
        return 2
    try:
        prev = keep_previous(out)
    except OSError as exc:
        print(f'demo.sh: error: {out} holds a previous run that cannot be moved aside '
              f'({exc})', file=sys.stderr)
        return 2
    if prev is not None:
        print(f'demo.sh: the previous run in {out} is kept in {prev}', file=sys.stderr)
    for i, ((ctrl, start), s) in enumerate(zip(RUNS, sessions), 1):
        print(f'== session {i}/{len(RUNS)}: {ctrl} from the {start} start, paper scenario, '
              f'{a.duration:g} s simulated', file=sys.stderr, flush=True)
        try:
            res = s.run()
        except (UsageError, RuntimeError) as exc:
            print(f'demo.sh: {exc}', file=sys.stderr)
            return 1
        if res.exit_code >= 128:
            return res.exit_code
        s.report(res, summary=False)
        if res.exit_code != EXIT_OK:
            print(f'demo.sh: session {ctrl}/{start} failed (logs in {s.out / "logs"})',
                  file=sys.stderr)
            return 1
    print('== report', file=sys.stderr, flush=True)
    dirs = [str(s.out) for s in sessions]
    labels = [x for lab in LABELS for x in ('--label', lab)]
    r = subprocess.run([str(Path(sys.executable).parent / 'ulel-report'), *dirs, *labels,
                        '--out', str(out / 'report'), '--csv'], stdout=subprocess.DEVNULL)
    if r.returncode != 0:
        print('demo.sh: report failed', file=sys.stderr)
        return 1
    # the summary table (a failure of the table alone does not fail the demo, as before)
    subprocess.run([sys.executable, '-m', 'ulel_session.compare',
                    *[str(s.out / 'summary.json') for s in sessions]])
    print(f'report: {out}/report/index.html (and report.md); recordings: {out}/*/bag',
          file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
