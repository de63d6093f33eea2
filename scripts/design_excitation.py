#!/usr/bin/env python3
"""Design the excitation scenario: optimise the Fourier series (ulel_ident/excitation.py)
and write config/scenario_excitation.yaml; print its condition number beside a plain
sinusoid of the same amplitude and the paper's Eq. 16 reference.

    python scripts/design_excitation.py [--starts N] [--out FILE]     (a few minutes)
    python scripts/design_excitation.py --check                       (print, no optimising)
"""
import argparse
import os
import sys
from pathlib import Path

import numpy as np
import yaml

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ulel_ident import excitation as E  # noqa: E402
from ulel_sim.model import ModelParams  # noqa: E402
from ulel_sim.scenarios import paper_reference  # noqa: E402
from ulel_sim.wearer import Subject, with_wearer  # noqa: E402

HEADER = """\
# Scenario 'excitation': the identification session (ulel-identify). A periodic Fourier
# series per joint, q_j = offset_j + ramp(t) sum_l (sin_j[l] sin(l w t) + cos_j[l] cos(l w t)),
# w = 2 pi / period, coefficients optimised by scripts/design_excitation.py for the condition
# number of the column-scaled base regressor (ulel_ident/regressor.py) inside the range of
# motion less 0.15 rad, |q'| <= 1.5 rad/s (OUR CHOICE) and 70 % of the torque limits with the
# empty exoskeleton and with subject_2 (the heaviest wearer). No disturbance. Runs under any
# controller (classic by default: --controller), in batch and in the graph.
#   condition number over one period: {cond:.3g} (plain sinusoid of the same amplitude:
#   {plain:.3g}; the paper's Eq. 16 reference: {paper:.3g})
"""


def report(sc, exo):
    t = np.linspace(0.0, sc['period'], 500, endpoint=False)
    q, qd, qdd = E.fourier(t, sc['offset'], sc['sin'], sc['cos'], sc['period'])
    cond = E.condition_of(q, qd, qdd, exo)
    amp = 0.5 * (q.max(axis=1) - q.min(axis=1))
    centre = 0.5 * (q.max(axis=1) + q.min(axis=1))
    plain = E.plain_sinusoid_condition(centre, amp, sc['period'], exo)
    tp = np.linspace(0.0, 100.0, 2500, endpoint=False)
    paper = E.condition_of(*paper_reference(tp), exo)
    print(f'excitation (Fourier, {len(sc["sin"][0])} harmonics, period {sc["period"]:g} s): '
          f'condition number {cond:.4g}')
    print(f'plain sinusoid of the same amplitude ({amp[0]:.3f}, {amp[1]:.3f} rad) and '
          f'period: {plain:.4g}')
    print(f"paper's Eq. 16 reference: {paper:.4g}")
    return cond, plain, paper


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--starts', type=int, default=4)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--out', default=str(ROOT / 'config' / 'scenario_excitation.yaml'))
    ap.add_argument('--check', action='store_true', help='only print the figures of --out')
    args = ap.parse_args()
    exo = ModelParams()
    if args.check:
        data = yaml.safe_load(Path(args.out).read_text())
        f = data['reference_generator']['ros__parameters']['scenario']['fourier']
        report({'offset': f['offset'], 'sin': [f['sin_shoulder'], f['sin_elbow']],
                'cos': [f['cos_shoulder'], f['cos_elbow']], 'period': f['period']}, exo)
        return 0
    heavy = with_wearer(exo, Subject('subject_2', 95.0, 1.88))
    sc = E.optimise(E.FourierDesign(), [exo, heavy], seed=args.seed, starts=args.starts)
    cond, plain, paper = report(sc, exo)
    r6 = lambda v: [round(float(x), 6) for x in v]  # noqa: E731
    doc = {'reference_generator': {'ros__parameters': {'scenario': {
        'name': 'excitation',
        'fourier': {'period': float(sc['period']), 'ramp_time': 5.0,
                    'offset': r6(sc['offset']),
                    'sin_shoulder': r6(sc['sin'][0]), 'sin_elbow': r6(sc['sin'][1]),
                    'cos_shoulder': r6(sc['cos'][0]), 'cos_elbow': r6(sc['cos'][1])}}}}}
    Path(args.out).write_text(HEADER.format(cond=cond, plain=plain, paper=paper)
                              + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
