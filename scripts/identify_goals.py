#!/usr/bin/env python3
"""The closed-loop figures of the identified model (README, *Identifying the wearer's arm*).

For each case (a plant off the nominal model by ``plant.model_error.*``, or a wearer): record
the excitation session (batch loop, classic controller, 60 s, encoder quantisation and
velocity noise), identify it (``ulel-identify``), then run the product adaptive controller on
the paper scenario (seeds 0-4) on the physical nominal model and on the identified one; print
RMS e per joint (mean over the seeds) and K1's share of samples at its bound.

    python scripts/identify_goals.py [--seeds 0-4] [--duration 100] [--cases NAME,...]
"""
import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ulel_session import batch, identify_cli  # noqa: E402
from ulel_session.batch_bag import write_trace_bag  # noqa: E402

NOISY = {'plant.encoder_counts': 4096 * 4 * 100, 'plant.velocity_noise_std': 0.01}
CASES = {
    'exact': ('none', {}),
    'heavier': ('none', {'plant.model_error.mass': 0.2, 'plant.model_error.inertia': 0.2}),
    'lighter': ('none', {'plant.model_error.mass': -0.2, 'plant.model_error.inertia': -0.2}),
    'subject_1': ('subject_1', {}),
    'subject_2': ('subject_2', {}),
}


def _seeds(text):
    if '-' in text:
        a, b = text.split('-')
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(',')]


def adaptive(subject, sets, seeds, duration, extra=()):
    rms, k1 = [], []
    for s in seeds:
        cfg = batch.session_config('paper', 'adaptive', subject, duration=duration, seed=s,
                                   sets=sets, extra_files=extra)
        summ, _ = batch.run_streaming(cfg)
        rms.append(summ['rms_e'])
        k1.append(summ['k1_at_bound_fraction'])
    return np.mean(rms, axis=0), np.max(k1, axis=0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--seeds', default='0-4')
    ap.add_argument('--duration', type=float, default=100.0)
    ap.add_argument('--cases', default=','.join(CASES))
    args = ap.parse_args()
    seeds = _seeds(args.seeds)
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases.split(','):
            subject, sets = CASES[name]
            cfg = batch.session_config('excitation', 'classic', subject, duration=60.0,
                                       sets={**sets, **NOISY})
            tr, _ = batch.run(cfg)
            bag = Path(tmp) / name
            write_trace_bag(bag, cfg, tr)
            out = Path(tmp) / f'{name}.yaml'
            rc = identify_cli.main([str(bag), '--out', str(out), '--quiet'])
            if rc:
                print(f'{name}: ulel-identify failed ({rc})')
                continue
            phys = adaptive(subject, sets, seeds, args.duration)
            ident = adaptive(subject, sets, seeds, args.duration, extra=[out])
            print(f'{name}: RMS e (rad, mean of seeds {args.seeds}) physical nominal '
                  f'{phys[0][0]:.3e}, {phys[0][1]:.3e}; identified {ident[0][0]:.3e}, '
                  f'{ident[0][1]:.3e}; ratio {ident[0][0] / phys[0][0]:.3f}, '
                  f'{ident[0][1] / phys[0][1]:.3f}; K1 at bound (max over seeds) physical '
                  f'{100 * phys[1][0]:.2f} %, {100 * phys[1][1]:.2f} %; identified '
                  f'{100 * ident[1][0]:.2f} %, {100 * ident[1][1]:.2f} %', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
