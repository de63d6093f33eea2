#!/usr/bin/env python3
"""The closed-loop figures of the identified model (README, *Identifying the wearer's arm*).

For each case (a plant off the nominal model by ``plant.model_error.*``, or a wearer): record
the excitation session on that plant (batch loop, classic controller, 60 s, encoder
quantisation and velocity noise), identify it (``ulel-identify``), then run the product
adaptive controller on the paper scenario (seeds 0-4) with three nominal models: the
physical one (unidentified), the identified one, and the truth (the plant's own base
parameters written as an identified file: the best any identification can give, which
separates what the identification costs from what the plant itself does). Prints per
model RMS e per joint (mean over the seeds), K1's share of samples at its bound and the
share of samples with the shoulder/elbow torque at the controller's limit (max over the
seeds), the identified figure over the unidentified one and, when the case ``exact`` ran
first, over the exact plant's identified figure ("without model error").

    python scripts/identify_goals.py [--seeds 0-4] [--duration 100] [--cases NAME,...]
                                     [--set SECTION.KEY=VALUE ...]

``--set`` applies to every case and model (e.g. ``--set model.fd1=0 --set model.fd2=0``: the
same plants without dry friction).
"""
import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ulel_ident import regressor as reg  # noqa: E402
from ulel_session import batch, identify_cli  # noqa: E402
from ulel_session import factory  # noqa: E402
from ulel_session.batch_bag import write_trace_bag  # noqa: E402
from ulel_session.trace import summary_of  # noqa: E402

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
    """Mean RMS e (rad, per joint), max K1-at-bound and torque-at-limit shares."""
    rms, k1, sat = [], [], []
    for s in seeds:
        cfg = batch.session_config('paper', 'adaptive', subject, duration=duration, seed=s,
                                   sets=sets, extra_files=extra)
        tr, wall = batch.run(cfg)
        summ = summary_of(cfg, tr, wall)
        lim = np.asarray(cfg['controller']['torque_limit'], dtype=float)
        rms.append(summ['rms_e'])
        k1.append(summ['k1_at_bound_fraction'])
        sat.append(np.mean(np.abs(np.asarray(tr.u)) >= 0.999 * lim, axis=0))
    return np.mean(rms, axis=0), np.max(k1, axis=0), np.max(sat, axis=0)


def truth_file(cfg, path: Path) -> Path:
    """The plant's own base parameters as an identified parameter file (the oracle)."""
    like = factory.model_params(cfg)
    doc = {'/**': {'ros__parameters': {'model': {'source': 'identified'}, 'identified': {
        'theta': [float(x) for x in reg.base_parameters(factory.plant_model(cfg))],
        'std': [0.0] * reg.N_BASE, 'constants': [like.l1, like.g, like.v_eps],
        'method': 'the simulated plant\'s own base parameters (scripts/identify_goals.py)'}}}}
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _fmt(label, r):
    return (f'{label} {r[0][0]:.3e}, {r[0][1]:.3e} (K1 at bound {100 * r[1][0]:.2f} %, '
            f'{100 * r[1][1]:.2f} %; torque at limit {100 * r[2][0]:.2f} %, '
            f'{100 * r[2][1]:.2f} %)')


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--seeds', default='0-4')
    ap.add_argument('--duration', type=float, default=100.0)
    ap.add_argument('--cases', default=','.join(CASES))
    ap.add_argument('--set', action='append', default=[], metavar='SECTION.KEY=VALUE')
    args = ap.parse_args()
    common = {k: yaml.safe_load(v) for k, _, v in (x.partition('=') for x in args.set)}
    seeds = _seeds(args.seeds)
    base = None
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases.split(','):
            subject, sets = CASES[name]
            sets = {**sets, **common}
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
            truth = truth_file(cfg, Path(tmp) / f'{name}_truth.yaml')
            phys = adaptive(subject, sets, seeds, args.duration)
            ident = adaptive(subject, sets, seeds, args.duration, extra=[out])
            oracle = adaptive(subject, sets, seeds, args.duration, extra=[truth])
            if name == 'exact':
                base = ident[0]
            ratio = ident[0] / phys[0]
            line = (f'{name}: RMS e (rad, mean of seeds {args.seeds}) '
                    + '; '.join([_fmt('physical nominal', phys), _fmt('identified', ident),
                                 _fmt('truth as nominal', oracle)])
                    + f'; identified / physical {ratio[0]:.3f}, {ratio[1]:.3f}')
            if base is not None and name != 'exact':
                line += (f'; identified / exact plant identified {ident[0][0] / base[0]:.3f}, '
                         f'{ident[0][1] / base[1]:.3f}; truth / exact plant identified '
                         f'{oracle[0][0] / base[0]:.3f}, {oracle[0][1] / base[1]:.3f}')
            print(line, flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
