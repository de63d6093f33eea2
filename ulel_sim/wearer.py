"""Wearer model: a subject's upper arm and forearm+hand added to the exoskeleton links.

Segment parameters come from the anthropometric table of D. A. Winter, *Biomechanics and
Motor Control of Human Movement*, 4th ed., Wiley 2009, Table 4.1 (after Dempster), and the
segment lengths as fractions of body height from Winter's Fig. 4.1 (after Drillis and
Contini):

============== =============== ================= ===================== ==================
segment        mass / body     length / height   CoM from proximal     radius of gyration
                                                 (fraction of length)  about CoM (fraction)
============== =============== ================= ===================== ==================
upper arm      0.028           0.186             0.436                 0.322
forearm+hand   0.022           0.146             0.682                 0.468
============== =============== ================= ===================== ==================

The forearm+hand length is Winter's elbow-axis-to-ulnar-styloid length, the reference for
its CoM and radius. The human segments are taken as rigidly strapped to the exoskeleton
links and aligned with their x axes (the exoskeleton is adjusted to the subject), so each
combined link has the summed mass, the mass-weighted CoM and, by the parallel-axis theorem,
the combined inertia about the new CoM. Joint friction and soft-tissue compliance of the
wearer are not modelled.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .model import ModelParams

# Winter (2009), Table 4.1 and Fig. 4.1.
UPPER_ARM = dict(mass_frac=0.028, length_frac=0.186, com_frac=0.436, gyration_frac=0.322)
FOREARM_HAND = dict(mass_frac=0.022, length_frac=0.146, com_frac=0.682, gyration_frac=0.468)


@dataclass(frozen=True)
class Subject:
    """A wearer by body mass (kg) and height (m); ``name`` is for reports."""

    name: str
    mass_kg: float
    height_m: float

    def __post_init__(self):
        for key, lo, hi in (('mass_kg', 10.0, 250.0), ('height_m', 1.0, 2.3)):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f'subject.{key}: must be a finite number in [{lo}, {hi}], '
                                 f'got {v!r}')


def segment(mass_kg: float, height_m: float, table: dict) -> tuple[float, float, float]:
    """Mass (kg), CoM distance from the proximal joint (m) and inertia about the CoM (kg m^2)."""
    m = table['mass_frac'] * mass_kg
    length = table['length_frac'] * height_m
    com = table['com_frac'] * length
    inertia = m * (table['gyration_frac'] * length) ** 2
    return m, com, inertia


def _combine(m_a, x_a, y_a, i_a, m_b, x_b, y_b, i_b):
    m = m_a + m_b
    x = (m_a * x_a + m_b * x_b) / m
    y = (m_a * y_a + m_b * y_b) / m
    i = (i_a + m_a * ((x_a - x) ** 2 + (y_a - y) ** 2)
         + i_b + m_b * ((x_b - x) ** 2 + (y_b - y) ** 2))
    return m, x, y, i


def with_wearer(exo: ModelParams, subject: Subject | None) -> ModelParams:
    """The exoskeleton links with the subject's upper arm and forearm+hand attached.

    Parameters
    ----------
    exo : ModelParams
        Empty exoskeleton.
    subject : Subject or None
        ``None`` returns ``exo`` unchanged (profile ``none``).

    Returns
    -------
    ModelParams
        Combined links; friction and ``v_eps`` are the exoskeleton's.
    """
    if subject is None:
        return exo
    ma, xa, ia = segment(subject.mass_kg, subject.height_m, UPPER_ARM)
    mf, xf, i_f = segment(subject.mass_kg, subject.height_m, FOREARM_HAND)
    m1, x1, y1, i1 = _combine(exo.m1, exo.x_m1, exo.y_m1, exo.I1, ma, xa, 0.0, ia)
    m2, x2, y2, i2 = _combine(exo.m2, exo.x_m2, exo.y_m2, exo.I2, mf, xf, 0.0, i_f)
    return replace(exo, m1=m1, x_m1=x1, y_m1=y1, I1=i1, m2=m2, x_m2=x2, y_m2=y2, I2=i2)
