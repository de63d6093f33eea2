"""Exercises: joint references and external disturbances, chosen by name.

Scenarios
---------
``paper``
    Reference of Eq. 16 and the resistive/assistive disturbance of Eq. 15 applied as the
    ``d(t)`` of Eq. 2, in rad/s^2: as a torque, d2 = 2 N m is about 20 rad/s^2 at the elbow,
    far above the classic K2 = 4, while the paper reports the classic error only about double
    the adaptive one.
``paper_torque``
    The same numbers applied as joint torques in N m: a much harder case (d2 = 2 N m is about
    20 rad/s^2 at the elbow of the empty exoskeleton).
``none``
    Reference of Eq. 16, no disturbance.
``reaching``
    Minimum-jerk point-to-point reaching (Flash and Hogan, 1985): from ``start`` to ``goal``
    in ``move_time`` s, hold ``hold_time`` s, back, and again; no disturbance unless set.
``multisine``
    Per joint ``offset + sum_i A_i sin(2 pi f_i t + phi_i)``: a rich excitation for
    robustness tests.
``excitation``
    The identification session: a periodic Fourier series per joint (:class:`Fourier`)
    whose coefficients are optimised for the condition number of the base regressor
    (``ulel_ident/excitation.py``, ``config/scenario_excitation.yaml``); no disturbance.

Every scenario's disturbance can be replaced by ``paper`` / ``none`` through config; the
disturbance windows used for the phase figures are :data:`PHASES`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

PI = math.pi
#: Disturbance phases of the paper (s): resistive on [20, 40], assistive on [60, 80].
PHASES = {'resistive': (20.0, 40.0), 'assistive': (60.0, 80.0)}


def phase_masks(t: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean masks over ``t`` (s) for ``passive``, ``resistive`` and ``assistive``."""
    t = np.asarray(t, dtype=float)
    res = (t >= PHASES['resistive'][0]) & (t <= PHASES['resistive'][1])
    ass = (t >= PHASES['assistive'][0]) & (t <= PHASES['assistive'][1])
    return {'passive': ~(res | ass), 'resistive': res, 'assistive': ass}


# ----------------------------------------------------------------------------- references

def paper_reference_rows(t: float) -> np.ndarray:
    """Eq. 16 at one time ``t`` (s) as a (3, 2) array: rows q_d, q_d', q_d''."""
    a = PI / 10.0
    ph1 = 0.5 * t - PI / 2.0
    ph2 = 0.7 * t + PI / 2.0
    s1, c1, s2, c2 = math.sin(ph1), math.cos(ph1), math.sin(ph2), math.cos(ph2)
    return np.array([[a * s1 + PI / 6.0, a * s2 + PI / 6.0],
                     [a * 0.5 * c1, a * 0.7 * c2],
                     [-a * 0.25 * s1, -a * 0.49 * s2]])


def paper_reference(t):
    """Eq. 16. Returns ``(q_d, q_d', q_d'')``, each shape (2,) + shape(t), rad, rad/s, rad/s^2.

    A Python ``float`` ``t`` takes a scalar fast path (``math``), used per sample by the batch
    loop and the reference node alike.
    """
    if isinstance(t, float):
        rows = paper_reference_rows(t)
        return rows[0], rows[1], rows[2]
    t = np.asarray(t, dtype=float)
    a = PI / 10.0
    ph1 = 0.5 * t - PI / 2.0
    ph2 = 0.7 * t + PI / 2.0
    q = np.array([a * np.sin(ph1) + PI / 6.0, a * np.sin(ph2) + PI / 6.0])
    qd = np.array([a * 0.5 * np.cos(ph1), a * 0.7 * np.cos(ph2)])
    qdd = np.array([-a * 0.25 * np.sin(ph1), -a * 0.49 * np.sin(ph2)])
    return q, qd, qdd


def paper_disturbance(t, amplitude=(5.0, 2.0)):
    """Eq. 15: ``-A sin(...)`` on [20, 40] s (resistive), ``+A sin(...)`` on [60, 80] s."""
    if isinstance(t, float):
        r, a = PHASES['resistive'], PHASES['assistive']
        sign = -1.0 if r[0] <= t <= r[1] else (1.0 if a[0] <= t <= a[1] else 0.0)
        if sign == 0.0:
            return np.zeros(2)
        return np.array([sign * amplitude[0] * math.sin(0.5 * t - PI / 2.0),
                         sign * amplitude[1] * math.sin(0.7 * t + PI / 2.0)])
    t = np.asarray(t, dtype=float)
    s1 = np.sin(0.5 * t - PI / 2.0)
    s2 = np.sin(0.7 * t + PI / 2.0)
    m = phase_masks(t)
    sign = np.where(m['resistive'], -1.0, np.where(m['assistive'], 1.0, 0.0))
    return np.array([sign * amplitude[0] * s1, sign * amplitude[1] * s2])


def min_jerk(tau):
    """Minimum-jerk profile ``s(tau)`` on [0, 1] and its first two derivatives in tau."""
    tau = np.clip(tau, 0.0, 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = 30 * tau**2 - 60 * tau**3 + 30 * tau**4
    dds = 60 * tau - 180 * tau**2 + 120 * tau**3
    return s, ds, dds


@dataclass(frozen=True)
class Reaching:
    """Repeated minimum-jerk reaching between ``start`` and ``goal`` (rad)."""

    start: tuple = (PI / 12, PI / 6)
    goal: tuple = (PI / 3, PI / 2)
    move_time: float = 2.0
    hold_time: float = 1.0

    def __post_init__(self):
        if not (self.move_time > 0 and self.hold_time >= 0):
            raise ValueError('scenario.reaching.move_time must be > 0 and hold_time >= 0')

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        period = 2.0 * (self.move_time + self.hold_time)
        tp = np.mod(t, period)
        half = self.move_time + self.hold_time
        outward = tp < half
        tl = np.where(outward, tp, tp - half)
        s, ds, dds = min_jerk(tl / self.move_time)
        a = np.asarray(self.start, dtype=float)[:, None] if t.ndim else np.asarray(self.start)
        b = np.asarray(self.goal, dtype=float)[:, None] if t.ndim else np.asarray(self.goal)
        frm = np.where(outward, a, b)
        to = np.where(outward, b, a)
        q = frm + (to - frm) * s
        qd = (to - frm) * ds / self.move_time
        qdd = (to - frm) * dds / self.move_time**2
        return q, qd, qdd


@dataclass(frozen=True)
class MultiSine:
    """Per joint ``offset + sum A_i sin(2 pi f_i t + phi_i)`` (rad, Hz, rad)."""

    offset: tuple = (PI / 4, PI / 3)
    amplitudes: tuple = ((0.15, 0.08, 0.04), (0.20, 0.10, 0.05))
    frequencies: tuple = ((0.05, 0.13, 0.31), (0.07, 0.17, 0.37))
    phases: tuple = ((0.0, 1.0, 2.0), (0.5, 1.5, 2.5))

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        out = []
        for j in range(2):
            q = np.full_like(t, self.offset[j])
            qd = np.zeros_like(t)
            qdd = np.zeros_like(t)
            for a, f, ph in zip(self.amplitudes[j], self.frequencies[j], self.phases[j]):
                w = 2 * PI * f
                q = q + a * np.sin(w * t + ph)
                qd = qd + a * w * np.cos(w * t + ph)
                qdd = qdd - a * w * w * np.sin(w * t + ph)
            out.append((q, qd, qdd))
        return tuple(np.array([out[0][i], out[1][i]]) for i in range(3))


def fourier(t, offset, sin_c, cos_c, period: float, ramp_time: float = 0.0):
    """Reference ``(q, q', q'')`` of the Fourier series, each shape (2,) + shape(t).

    Parameters
    ----------
    t : float or ndarray
        Time (s).
    offset : array_like, shape (2,)
        Centre of the motion (rad).
    sin_c, cos_c : array_like, shape (2, L)
        Coefficients (rad) of ``sin(l w_f t)`` and ``cos(l w_f t)``, ``l = 1..L``.
    period : float
        Base period (s).
    ramp_time : float
        Minimum-jerk fade-in of the series (s); 0: none.
    """
    t = np.asarray(t, dtype=float)
    sin_c = np.asarray(sin_c, dtype=float)
    cos_c = np.asarray(cos_c, dtype=float)
    L = sin_c.shape[1]
    w = 2.0 * math.pi / period * np.arange(1, L + 1)           # (L,)
    ph = np.multiply.outer(t, w)                                # shape(t) + (L,)
    s, c = np.sin(ph), np.cos(ph)
    f = np.stack([s @ sin_c[j] + c @ cos_c[j] for j in range(2)])
    fd = np.stack([(c * w) @ sin_c[j] - (s * w) @ cos_c[j] for j in range(2)])
    fdd = np.stack([-(s * w * w) @ sin_c[j] - (c * w * w) @ cos_c[j] for j in range(2)])
    if ramp_time > 0.0:
        x = np.clip(t / ramp_time, 0.0, 1.0)
        r = 10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5
        rd = (30 * x ** 2 - 60 * x ** 3 + 30 * x ** 4) / ramp_time
        rdd = (60 * x - 180 * x ** 2 + 120 * x ** 3) / ramp_time ** 2
        rd = np.where((t > 0) & (t < ramp_time), rd, 0.0)
        rdd = np.where((t > 0) & (t < ramp_time), rdd, 0.0)
        f, fd, fdd = r * f, rd * f + r * fd, rdd * f + 2 * rd * fd + r * fdd
    off = np.asarray(offset, dtype=float).reshape((2,) + (1,) * t.ndim)
    return off + f, fd, fdd



#: the optimised series of config/scenario_excitation.yaml (scripts/design_excitation.py)
FOURIER_DEFAULT = {
    'offset': (0.012539, 1.420882),
    'sin': ((-0.114617, 0.092904, -0.084128, 0.025516, -0.001225),
            (0.394174, 0.206738, 0.180358, 0.031504, -0.002268)),
    'cos': ((-0.120054, 0.042198, 0.01168, -0.044396, 0.003435),
            (-0.368046, -0.177493, 0.155629, 0.136269, 0.132825)),
}


@dataclass(frozen=True)
class Fourier:
    """Per joint ``offset + ramp(t) sum_l (sin_l sin(l w t) + cos_l cos(l w t))``,
    ``w = 2 pi / period`` (rad, s); defaults: ``config/scenario_excitation.yaml``."""

    period: float = 10.0
    ramp_time: float = 5.0
    offset: tuple = FOURIER_DEFAULT['offset']
    sin: tuple = FOURIER_DEFAULT['sin']
    cos: tuple = FOURIER_DEFAULT['cos']

    def __post_init__(self):
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f'scenario.fourier.period: must be > 0 s, got {self.period!r}')
        if not (math.isfinite(self.ramp_time) and self.ramp_time >= 0):
            raise ValueError(f'scenario.fourier.ramp_time: must be >= 0 s, '
                             f'got {self.ramp_time!r}')
        if len(self.offset) != 2:
            raise ValueError('scenario.fourier.offset: expected 2 values (shoulder, elbow)')
        lens = {len(x) for x in (*self.sin, *self.cos)}
        if len(self.sin) != 2 or len(self.cos) != 2 or len(lens) != 1 or 0 in lens:
            raise ValueError('scenario.fourier: sin_shoulder, sin_elbow, cos_shoulder and '
                             'cos_elbow must be lists of one common length >= 1')
        if not all(math.isfinite(v) for v in (*self.offset, *sum(self.sin + self.cos, ()))):
            raise ValueError('scenario.fourier: coefficients must be finite')

    def __call__(self, t):
        return fourier(t, self.offset, self.sin, self.cos, self.period, self.ramp_time)


# ----------------------------------------------------------------------------- scenarios

@dataclass(frozen=True)
class Scenario:
    """A named exercise: reference generator and disturbance with its unit.

    ``disturbance_kind`` is ``'acceleration'`` (rad/s^2, the d(t) of Eq. 2) or ``'torque'``
    (N m, added to the motor torque).
    """

    name: str
    reference_kind: str = 'paper'
    disturbance_profile: str = 'paper'
    disturbance_kind: str = 'acceleration'
    disturbance_amplitude: tuple = (5.0, 2.0)
    reaching: Reaching = field(default_factory=Reaching)
    multisine: MultiSine = field(default_factory=MultiSine)
    fourier: Fourier = field(default_factory=Fourier)

    def reference(self, t):
        """``(q_d, q_d', q_d'')`` at ``t`` (s); arrays of shape (2,) + shape(t)."""
        if self.reference_kind == 'paper':
            return paper_reference(t)
        if self.reference_kind == 'reaching':
            return self.reaching(t)
        if self.reference_kind == 'multisine':
            return self.multisine(t)
        if self.reference_kind == 'fourier':
            return self.fourier(t)
        raise ValueError(f'scenario.reference: unknown reference {self.reference_kind!r}')

    def reference_rows(self, t: float) -> np.ndarray:
        """The reference at one time ``t`` (s) as one (3, 2) array: rows q_d, q_d', q_d''."""
        if self.reference_kind == 'paper':
            return paper_reference_rows(t)
        return np.array(self.reference(t), dtype=float)

    def disturbance(self, t):
        """Disturbance at ``t`` (s), shape (2,) + shape(t), unit per ``disturbance_kind``."""
        if self.disturbance_profile == 'none':
            return np.zeros((2,) + np.shape(t))
        if self.disturbance_profile == 'paper':
            return paper_disturbance(t, self.disturbance_amplitude)
        raise ValueError(f'scenario.disturbance: unknown profile {self.disturbance_profile!r}')

    @property
    def disturbance_unit(self) -> str:
        return 'rad/s^2' if self.disturbance_kind == 'acceleration' else 'N m'


SCENARIOS = {
    'paper': dict(reference_kind='paper', disturbance_profile='paper',
                  disturbance_kind='acceleration'),
    'paper_torque': dict(reference_kind='paper', disturbance_profile='paper',
                         disturbance_kind='torque'),
    'none': dict(reference_kind='paper', disturbance_profile='none'),
    'reaching': dict(reference_kind='reaching', disturbance_profile='none'),
    'multisine': dict(reference_kind='multisine', disturbance_profile='none'),
    'excitation': dict(reference_kind='fourier', disturbance_profile='none'),
}
REFERENCE_KINDS = ('paper', 'reaching', 'multisine', 'fourier')
DISTURBANCE_PROFILES = ('paper', 'none')


def make_scenario(name: str, overrides: dict | None = None) -> Scenario:
    """Scenario ``name`` with optional config overrides.

    ``overrides`` may hold ``reference``, ``disturbance``, ``disturbance_kind``,
    ``disturbance_amplitude``, ``reaching`` (dict) and ``multisine`` (dict) and ``fourier`` (dict of :class:`Fourier`'s fields).
    """
    if name not in SCENARIOS:
        raise ValueError(f'scenario: unknown scenario {name!r} (known: {", ".join(SCENARIOS)})')
    kw = dict(SCENARIOS[name])
    for key, value in (overrides or {}).items():
        if key == 'reference':
            if value not in REFERENCE_KINDS:
                raise ValueError(f'scenario.reference: unknown reference {value!r} '
                                 f'(known: {", ".join(REFERENCE_KINDS)})')
            kw['reference_kind'] = value
        elif key == 'disturbance':
            if value not in DISTURBANCE_PROFILES:
                raise ValueError(f'scenario.disturbance: unknown profile {value!r} '
                                 f'(known: {", ".join(DISTURBANCE_PROFILES)})')
            kw['disturbance_profile'] = value
        elif key == 'disturbance_kind':
            if value not in ('acceleration', 'torque'):
                raise ValueError(f"scenario.disturbance_kind: must be 'acceleration' or "
                                 f"'torque', got {value!r}")
            kw['disturbance_kind'] = value
        elif key == 'disturbance_amplitude':
            amp = tuple(float(v) for v in value)
            if len(amp) != 2 or not all(math.isfinite(a) for a in amp):
                raise ValueError('scenario.disturbance_amplitude: two finite numbers expected')
            kw['disturbance_amplitude'] = amp
        elif key == 'reaching':
            kw['reaching'] = Reaching(**{k: (tuple(v) if isinstance(v, list) else v)
                                         for k, v in value.items()})
        elif key == 'multisine':
            kw['multisine'] = MultiSine(**{k: _tuplify(v) for k, v in value.items()})
        elif key == 'fourier':
            kw['fourier'] = Fourier(**{k: _tuplify(v) for k, v in value.items()})
        else:
            raise ValueError(f'scenario.{key}: unknown scenario setting')
    return Scenario(name=name, **kw)


def _tuplify(v):
    if isinstance(v, list):
        return tuple(_tuplify(x) for x in v)
    return v
