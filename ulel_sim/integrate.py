"""Sampled plant: torque held over each sample (zero-order hold), RK4 substeps inside it.

The controller of the paper runs at ``dt = 4 ms``; the motor current (hence torque) it
commands is held until the next sample. Inside a sample we integrate the continuous dynamics
of :mod:`ulel_sim.model` with ``substeps`` classic fourth-order Runge-Kutta steps of
``h = dt / substeps`` (local error O(h^5)), the disturbance being held too. The default of 8
substeps (h = 0.5 ms) keeps ``h * friction_stiffness`` (about 2700 1/s for the empty
exoskeleton, so ``h lambda`` <= 1.4) well inside RK4's real-axis stability interval
(2.785; its decay factor is positive on all of it, so the velocity does not oscillate
around a stiction point) with accurate decay (factor 0.29 against exp(-1.36) = 0.26)
for the regularised dry friction (see :mod:`ulel_sim.model`); a substep count too coarse for
the configured model is refused at construction.

Measurements may be degraded like a real encoder chain: position quantised to the encoder
resolution, velocity with additive Gaussian noise from a seeded generator.

Command delay (``plant.command_delay_samples``, 0, 1 or 2): with ``d``, the torque commanded
at sample ``k`` is applied over sample ``k + d`` (the CANopen bridge applies a command one
SYNC later: ``d = 1``); zero torque is applied over the first ``d`` samples. It lives in the
plant core, so the batch loop and ``plant_sim`` delay alike.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .model import ModelParams, accel, friction_stiffness

#: Stability bound used for RK4 substeps (the real-axis limit is about 2.785).
RK4_STABILITY_LIMIT = 2.5
#: RK4 substeps per sample of the plant (and of the controller's delay predictor).
DEFAULT_SUBSTEPS = 8
#: Command delays the plant core holds (samples).
COMMAND_DELAYS = (0, 1, 2)

DISTURBANCE_KINDS = ('acceleration', 'torque')


@njit(cache=True)
def rk4_sample(p, q1, q2, qd1, qd2, tau1, tau2, dacc1, dacc2, dt, n_sub):
    """Integrate one sample of length ``dt`` with ``n_sub`` RK4 substeps.

    Torques ``tau`` (N m) and acceleration disturbance ``dacc`` (rad/s^2) are held.
    Returns the new ``(q1, q2, qd1, qd2)``.
    """
    h = dt / n_sub
    for _ in range(n_sub):
        a1, a2 = accel(p, q1, q2, qd1, qd2, tau1, tau2, dacc1, dacc2)
        k1q1, k1q2, k1v1, k1v2 = qd1, qd2, a1, a2
        a1, a2 = accel(p, q1 + 0.5 * h * k1q1, q2 + 0.5 * h * k1q2,
                       qd1 + 0.5 * h * k1v1, qd2 + 0.5 * h * k1v2, tau1, tau2, dacc1, dacc2)
        k2q1, k2q2, k2v1, k2v2 = qd1 + 0.5 * h * k1v1, qd2 + 0.5 * h * k1v2, a1, a2
        a1, a2 = accel(p, q1 + 0.5 * h * k2q1, q2 + 0.5 * h * k2q2,
                       qd1 + 0.5 * h * k2v1, qd2 + 0.5 * h * k2v2, tau1, tau2, dacc1, dacc2)
        k3q1, k3q2, k3v1, k3v2 = qd1 + 0.5 * h * k2v1, qd2 + 0.5 * h * k2v2, a1, a2
        a1, a2 = accel(p, q1 + h * k3q1, q2 + h * k3q2,
                       qd1 + h * k3v1, qd2 + h * k3v2, tau1, tau2, dacc1, dacc2)
        k4q1, k4q2, k4v1, k4v2 = qd1 + h * k3v1, qd2 + h * k3v2, a1, a2
        q1 = q1 + h / 6.0 * (k1q1 + 2.0 * k2q1 + 2.0 * k3q1 + k4q1)
        q2 = q2 + h / 6.0 * (k1q2 + 2.0 * k2q2 + 2.0 * k3q2 + k4q2)
        qd1 = qd1 + h / 6.0 * (k1v1 + 2.0 * k2v1 + 2.0 * k3v1 + k4v1)
        qd2 = qd2 + h / 6.0 * (k1v2 + 2.0 * k2v2 + 2.0 * k3v2 + k4v2)
    return q1, q2, qd1, qd2


@njit(cache=True)
def plant_sample(p, q, qd, hold, delay, u1, u2, lim1, lim2, d1, d2, torque, dt, n_sub):
    """One sample of :meth:`Plant.step` in one compiled call: the last-line limit of the
    command, the command delay, the held disturbance and the RK4 substeps.

    ``q``, ``qd`` (2,) are updated in place; ``hold`` (4,) the commands waiting (N m): the
    one applied next sample, then (``delay`` 2) the one after it; ``u`` the command (N m),
    ``lim`` the torque limit, ``d`` the disturbance (rad/s^2, or N m with ``torque``).
    Returns the torque applied over this sample (N m), shape (2,).
    """
    if not np.isfinite(u1):
        u1 = 0.0
    if not np.isfinite(u2):
        u2 = 0.0
    u1 = lim1 if u1 > lim1 else (-lim1 if u1 < -lim1 else u1)
    u2 = lim2 if u2 > lim2 else (-lim2 if u2 < -lim2 else u2)
    if delay == 2:
        u1, u2, hold[0], hold[1], hold[2], hold[3] = hold[0], hold[1], hold[2], hold[3], u1, u2
    elif delay == 1:
        u1, u2, hold[0], hold[1] = hold[0], hold[1], u1, u2
    if not np.isfinite(d1):
        d1 = 0.0
    if not np.isfinite(d2):
        d2 = 0.0
    if torque:
        t1, t2, a1, a2 = u1 + d1, u2 + d2, 0.0, 0.0
    else:
        t1, t2, a1, a2 = u1, u2, d1, d2
    q1, q2, v1, v2 = rk4_sample(p, q[0], q[1], qd[0], qd[1], t1, t2, a1, a2, dt, n_sub)
    q[0] = q1
    q[1] = q2
    qd[0] = v1
    qd[1] = v2
    out = np.empty(2)
    out[0] = u1
    out[1] = u2
    return out


def _finite_or_zero(x) -> float:
    x = float(x)
    return x if math.isfinite(x) else 0.0


def limit_torque(u, torque_limit) -> tuple[float, ...]:
    """The last-line torque filter of every plant side (plant_sim's :class:`Plant`, the
    CANopen bridge): a non-finite component -> 0, then clipped to ``+-torque_limit``.

    Parameters
    ----------
    u : array_like, shape (n,)
        Commanded motor torque per joint (N m).
    torque_limit : array_like, shape (n,)
        Positive limit per joint (N m).

    Returns
    -------
    tuple of float, length n
        The torque to apply (N m).
    """
    if len(u) == 2 and len(torque_limit) == 2:      # the arm's two joints, once per sample
        # plain floats throughout: a comparison with a numpy scalar costs ~1 us
        l1, l2 = float(torque_limit[0]), float(torque_limit[1])
        u1, u2 = float(u[0]), float(u[1])
        if not math.isfinite(u1):
            u1 = 0.0
        if not math.isfinite(u2):
            u2 = 0.0
        return (l1 if u1 > l1 else (-l1 if u1 < -l1 else u1),
                l2 if u2 > l2 else (-l2 if u2 < -l2 else u2))
    return tuple(min(max(_finite_or_zero(x), -lim), lim) for x, lim in zip(u, torque_limit))


class Plant:
    """The simulated exoskeleton (with or without wearer) as seen by a sampled controller.

    Parameters
    ----------
    params : ModelParams
        True plant parameters (exoskeleton plus wearer).
    dt : float
        Sample time (s), 0.004 in the paper.
    substeps : int
        RK4 substeps per sample.
    q0, qd0 : array_like, shape (2,)
        Initial position (rad) and velocity (rad/s).
    torque_limit : array_like, shape (2,)
        Last-line saturation of the applied motor torque (N m); non-finite commands are
        replaced by zero torque.
    encoder_counts : int
        Counts per joint revolution for position quantisation; 0 disables it.
    velocity_noise_std : float
        Standard deviation of the measured-velocity noise (rad/s); 0 disables it.
    seed : int
        Seed of the measurement-noise generator (numpy PCG64).
    command_delay : int
        Samples (0, 1 or 2) between a command and the sample over which it is applied.
    """

    def __init__(self, params: ModelParams, dt: float = 0.004, substeps: int = DEFAULT_SUBSTEPS,
                 q0=(0.0, 0.0), qd0=(0.0, 0.0), torque_limit=(40.0, 20.0),
                 encoder_counts: int = 0, velocity_noise_std: float = 0.0, seed: int = 0,
                 command_delay: int = 0):
        if not (isinstance(dt, float) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f'plant.dt: must be a positive finite float, got {dt!r}')
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f'plant.substeps: must be an integer >= 1, got {substeps!r}')
        self.p = params.as_array()
        stiff = friction_stiffness(self.p)
        if dt / substeps * stiff > RK4_STABILITY_LIMIT:
            need = math.ceil(dt * stiff / RK4_STABILITY_LIMIT)
            raise ValueError(
                f'plant.substeps: {substeps} substeps of {dt / substeps * 1e3:.3g} ms are '
                f'unstable for this model (friction stiffness {stiff:.0f} 1/s); use at '
                f'least {need}, or raise model.v_eps')
        self.params = params
        self.dt = dt
        self.substeps = substeps
        self.torque_limit = torque_limit
        if not np.all(np.isfinite(self.torque_limit)) or np.any(self.torque_limit <= 0):
            raise ValueError(f'plant.torque_limit: must be two positive finite values, '
                             f'got {torque_limit!r}')
        if not isinstance(encoder_counts, int) or encoder_counts < 0:
            raise ValueError(f'plant.encoder_counts: must be an integer >= 0, '
                             f'got {encoder_counts!r}')
        if not (math.isfinite(velocity_noise_std) and velocity_noise_std >= 0.0):
            raise ValueError(f'plant.velocity_noise_std: must be >= 0, '
                             f'got {velocity_noise_std!r}')
        if isinstance(command_delay, bool) or command_delay not in COMMAND_DELAYS:
            raise ValueError(f'plant.command_delay_samples: must be 0, 1 or 2, '
                             f'got {command_delay!r}')
        self.command_delay = int(command_delay)
        # the commands waiting (N m): the one applied next sample, then (delay 2) the one
        # after it
        self._hold = np.zeros(4)
        self.encoder_counts = encoder_counts
        self.velocity_noise_std = float(velocity_noise_std)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.q = np.asarray(q0, dtype=float).reshape(2).copy()
        self.qd = np.asarray(qd0, dtype=float).reshape(2).copy()
        if not (np.all(np.isfinite(self.q)) and np.all(np.isfinite(self.qd))):
            raise ValueError('plant.q0/qd0: initial state must be finite')
        self.k = 0

    @property
    def torque_limit(self) -> np.ndarray:
        """Last-line saturation of the applied motor torque (N m), shape (2,)."""
        return self._torque_limit

    @torque_limit.setter
    def torque_limit(self, value) -> None:
        self._torque_limit = np.asarray(value, dtype=float).reshape(2)
        self._lim = (float(self._torque_limit[0]), float(self._torque_limit[1]))

    @property
    def t(self) -> float:
        """Time of the current state (s), ``k * dt``."""
        return self.k * self.dt

    def limit_torque(self, u) -> np.ndarray:
        """Last-line torque filter: non-finite -> 0, then clip to ``torque_limit``."""
        return np.array(limit_torque(u, self.torque_limit))

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured ``(q, q')`` of the current state, shapes (2,), rad and rad/s."""
        q = self.q.copy()
        qd = self.qd.copy()
        if self.encoder_counts:
            res = 2.0 * math.pi / self.encoder_counts
            q = np.round(q / res) * res
        if self.velocity_noise_std > 0.0:
            qd = qd + self.rng.normal(0.0, self.velocity_noise_std, 2)
        return q, qd

    def step(self, u, disturbance=(0.0, 0.0), kind: str = 'acceleration') -> np.ndarray:
        """Apply motor torque ``u`` (N m) and ``disturbance`` over one sample.

        Parameters
        ----------
        u : array_like, shape (2,)
            Commanded motor torque (N m); limited by :meth:`limit_torque`.
        disturbance : array_like, shape (2,)
            Disturbance held over the sample, in rad/s^2 (``kind='acceleration'``, the d(t)
            of Eq. 2) or N m (``kind='torque'``, added to the motor torque).
        kind : {'acceleration', 'torque'}

        Returns
        -------
        ndarray, shape (2,)
            The motor torque actually applied over this sample (N m): the limited ``u``, or
            with ``command_delay`` d the limited command of the call d calls before.
        """
        if kind == 'acceleration':
            torque = False
        elif kind == 'torque':
            torque = True
        else:
            raise ValueError(f'disturbance kind must be one of {DISTURBANCE_KINDS}, got {kind!r}')
        lim = self._lim
        self.k += 1
        return plant_sample(self.p, self.q, self.qd, self._hold, self.command_delay,
                            float(u[0]), float(u[1]), lim[0], lim[1], float(disturbance[0]),
                            float(disturbance[1]), torque, self.dt, self.substeps)

    def resample_split(self, q0, qd0, before, after, frac: float,
                       disturbance=(0.0, 0.0), kind: str = 'acceleration') -> None:
        """Integrate again the sample that started at ``(q0, qd0)``, with the applied torque
        ``before`` over its first ``frac`` and ``after`` over the rest
        (:meth:`resample_pieces` of those two parts; ``frac`` clipped to [0, 1])."""
        frac = min(1.0, max(0.0, float(frac)))
        self.resample_pieces(q0, qd0, ((before, frac), (after, 1.0 - frac)), disturbance, kind)

    def resample_pieces(self, q0, qd0, pieces, disturbance=(0.0, 0.0),
                        kind: str = 'acceleration') -> None:
        """Integrate again the sample that started at ``(q0, qd0)`` as consecutive parts
        ``pieces`` = ``[(torque, fraction), ...]`` (fractions of ``dt`` summing to 1).

        A drive whose power stage is cut between two SYNCs (an asynchronous quick stop)
        stops producing torque at that moment, not at the sample's end: the virtual drives
        call this (with :func:`torque_cut_pieces`) to replace the sample :meth:`step`
        integrated at the SYNC. The torques are already applied (limited, delayed: what
        :meth:`step` returned), shape (2,), N m; the disturbance is the sample's. Each part
        takes as many RK4 substeps as keep the substep no longer than ``dt / substeps``.
        The state ends in ``self.q``, ``self.qd``; ``k`` is unchanged.
        """
        if kind not in DISTURBANCE_KINDS:
            raise ValueError(f'disturbance kind must be one of {DISTURBANCE_KINDS}, got {kind!r}')
        d1, d2 = _finite_or_zero(disturbance[0]), _finite_or_zero(disturbance[1])
        q1, q2 = float(q0[0]), float(q0[1])
        v1, v2 = float(qd0[0]), float(qd0[1])
        for tau, part in pieces:
            if part <= 0.0:
                continue
            t1, t2 = float(tau[0]), float(tau[1])
            a1, a2 = (0.0, 0.0) if kind == 'torque' else (d1, d2)
            if kind == 'torque':
                t1, t2 = t1 + d1, t2 + d2
            n_sub = max(1, math.ceil(part * self.substeps - 1e-9))
            q1, q2, v1, v2 = rk4_sample(self.p, q1, q2, v1, v2, t1, t2, a1, a2,
                                        part * self.dt, n_sub)
        self.q[0], self.q[1] = q1, q2
        self.qd[0], self.qd[1] = v1, v2


def torque_cut_pieces(applied, until) -> list:
    """The parts of a sample whose joint ``j`` produced ``applied[j]`` (N m) over its first
    ``until[j]`` (fraction in [0, 1]) and nothing after: ``[(torque (n,), fraction), ...]``
    in time order, for :meth:`Plant.resample_pieces`."""
    applied = np.asarray(applied, dtype=float)
    until = np.clip(np.asarray(until, dtype=float), 0.0, 1.0)
    edges = np.unique(np.concatenate(([0.0, 1.0], until)))
    return [(np.where(until >= b, applied, 0.0), b - a) for a, b in zip(edges[:-1], edges[1:])]
