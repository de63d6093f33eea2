"""Compile (or load from numba's on-disk cache) every kernel once, so nodes start fast.

Run before starting several node processes at once: they then all load the cached machine
code instead of compiling concurrently. :func:`warm` is skipped (0 s) when the cache is
known fresh: a stamp written after the last warm-up names the numba and Python versions and
the size and modification time of every kernel module and of every cache file beside it;
any change (a kernel edited, the cache deleted, numba upgraded) makes it run again. Loading
the kernels costs a process about 0.5 s of CPU (numba's first dispatch), which the launcher
would otherwise spend before it starts the first node.
"""
from __future__ import annotations

import json
import os
import sys
import time

#: The modules holding numba kernels (``@njit(cache=True)``); test_process_end checks the list.
KERNEL_MODULES = ('ulel_sim/model.py', 'ulel_sim/integrate.py', 'ulel_control/gains.py',
                  'ulel_control/st_smc.py', 'ulel_control/predictor.py', 'ulel_pso/cost.py',
                  'ulel_pso/pso.py')
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: Where the stamp lives: beside the integrator's cache files (gone with them).
STAMP = os.path.join(ROOT, 'ulel_sim', '__pycache__', 'ulel-warmup.stamp')


def cache_state() -> dict:
    """What the cache depends on: versions, kernel sources and the cache files beside them."""
    from importlib import metadata
    try:
        numba_version = metadata.version('numba')
    except metadata.PackageNotFoundError:   # pragma: no cover - numba is a dependency
        numba_version = '?'
    files = {}
    for rel in KERNEL_MODULES:
        src = os.path.join(ROOT, rel)
        cache = os.path.join(os.path.dirname(src), '__pycache__')
        stem = os.path.basename(rel)[:-3] + '.'
        names = [src] + sorted(os.path.join(cache, n) for n in _listdir(cache)
                               if n.startswith(stem) and n.endswith(('.nbi', '.nbc')))
        for f in names:
            try:
                st = os.stat(f)
            except OSError:
                files[f] = None
                continue
            files[f] = [st.st_mtime_ns, st.st_size]
    return {'numba': numba_version, 'python': sys.version, 'files': files}


def _listdir(d):
    try:
        return os.listdir(d)
    except OSError:
        return []


def is_fresh(state: dict | None = None) -> bool:
    """True when the stamp of the last warm-up matches the cache as it is now."""
    try:
        with open(STAMP) as f:
            old = json.load(f)
    except (OSError, ValueError):
        return False
    return old == (state or cache_state())


def warm(force: bool = False) -> float:
    """Run one short session of each controller (unless the cache is fresh and not
    ``force``); returns the seconds it took (0.0 when skipped)."""
    if not force and is_fresh():
        return 0.0
    t0 = time.perf_counter()
    from . import batch
    for mode in ('classic', 'adaptive', 'shtessel'):
        cfg = batch.session_config('paper', mode, 'none', duration=0.02, seed=0)
        batch.run(cfg)
    # the delay predictor's kernels (delay 2 also shifts the command buffer)
    cfg = batch.session_config('paper', 'adaptive', 'none', duration=0.02, seed=0,
                               sets={'plant.command_delay_samples': 2})
    batch.run(cfg)
    # the managed bridge's hold torque (its idle tick, from activation to the start)
    import numpy as np

    from ulel_sim.model import ModelParams, gravity_vector
    gravity_vector(ModelParams().as_array(), np.zeros(2))
    took = time.perf_counter() - t0
    try:
        tmp = f'{STAMP}.{os.getpid()}'
        with open(tmp, 'w') as f:
            json.dump(cache_state(), f)
        os.replace(tmp, STAMP)
    except OSError:                       # read-only install: warm every time, as before
        pass
    return took


if __name__ == '__main__':
    print(f'warm-up {warm(force="--force" in sys.argv):.2f} s')
