"""Compile (or load from numba's on-disk cache) every kernel once, so nodes start fast.

Run before starting several node processes at once: they then all load the cached machine
code instead of compiling concurrently.
"""
from __future__ import annotations

import time


def warm() -> float:
    """Run one short session of each controller; returns the seconds it took."""
    t0 = time.perf_counter()
    from . import batch
    for mode in ('classic', 'adaptive', 'shtessel'):
        cfg = batch.session_config('paper', mode, 'none', duration=0.02, seed=0)
        batch.run(cfg)
    return time.perf_counter() - t0


if __name__ == '__main__':
    print(f'warm-up {warm():.2f} s')
