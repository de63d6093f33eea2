"""The nominal model of the controller and the PSO: physical or identified (no rclpy).

``model.source: physical`` (default) takes the ``model`` section (with the wearer when
``controller.nominal_subject``); ``model.source: identified`` takes the ``identified``
section that ``ulel-identify`` writes: the ten base parameters of
:mod:`ulel_ident.regressor` with the constants they were identified with and their
provenance. The identified base parameters are turned into links by
:func:`ulel_ident.regressor.realise` (any links with these base parameters have the same
``M`` and ``H``), so the law and the PSO's cost run unchanged on the flat parameter vector.
Layer 1 (with :mod:`ulel_session.config`, which declares these settings).
"""
from __future__ import annotations

import math

import numpy as np

from ulel_ident import regressor as reg
from ulel_sim.model import ModelParams

SOURCES = ('physical', 'identified')

#: the ``identified`` section: key -> (default, description); read-only like the model
IDENTIFIED_KEYS = {
    'theta': ([], 'identified base parameters ZZ1R, ZZ2R, MX1R, MY1, MX2, MY2, fv1, fv2, fd1, '
                  'fd2 (SI units; ulel_ident/regressor.py)'),
    'std': ([], 'standard deviation of each identified base parameter'),
    'constants': ([], 'l1 (m), g (m/s^2), v_eps (rad/s) the parameters were identified with '
                      '(must equal model.l1, model.g, model.v_eps)'),
    'sessions': ('', 'input sessions of the identification (; separated)'),
    'digests': ('', 'sha256 of each input session\'s bag files (; separated)'),
    'date': ('', 'when the identification ran (ISO 8601 UTC)'),
    'method': ('', 'identification method and its settings'),
    'fit': ('', 'fit figures: condition number, rows, validation RMS error per joint'),
}


class NominalError(ValueError):
    """A bad identified section (the message names the key)."""


def identified_params(sec: dict, like: ModelParams) -> ModelParams:
    """Links realising the identified base parameters of ``sec`` (the ``identified``
    section), with ``like``'s ``l1``, ``g``, ``v_eps`` (checked against
    ``identified.constants``).

    Raises
    ------
    NominalError
        Missing or malformed values, constants that differ from the model's, or base
        parameters that no physical links have.
    """
    theta = np.asarray(sec.get('theta') or [], dtype=float)
    if theta.shape != (reg.N_BASE,):
        raise NominalError(f'identified.theta: expected {reg.N_BASE} base parameters '
                           f'({", ".join(reg.BASE_NAMES)}), got {theta.size} (model.source is '
                           f'identified: pass the file ulel-identify wrote with --config)')
    if not np.all(np.isfinite(theta)):
        raise NominalError('identified.theta: must be finite')
    const = list(sec.get('constants') or [])
    if len(const) != 3:
        raise NominalError('identified.constants: expected l1, g, v_eps (3 values)')
    for name, got in zip(('l1', 'g', 'v_eps'), const):
        want = getattr(like, name)
        if not math.isclose(got, want, rel_tol=1e-9, abs_tol=0.0):
            raise NominalError(f'identified.constants: {name} = {got!r} was identified with, '
                               f'but model.{name} = {want!r}')
    try:
        return reg.realise(theta, like)
    except ValueError as exc:
        raise NominalError(f'identified.theta: {exc}') from None


def provenance(cfg) -> dict:
    """What a recording stores about its nominal model (``session_info['nominal_model']``)."""
    src = cfg['model'].get('source', 'physical')
    out = {'source': src}
    if src == 'identified':
        sec = cfg['identified']
        out.update({k: sec[k] for k in ('theta', 'std', 'sessions', 'digests', 'date',
                                        'method', 'fit')})
        out['theta'] = [float(x) for x in sec['theta']]
        out['std'] = [float(x) for x in sec['std']]
    else:
        out['nominal_subject'] = bool(cfg['controller']['nominal_subject'])
    return out
