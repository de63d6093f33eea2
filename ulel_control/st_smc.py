"""Super-twisting sliding-mode control law (Eq. 4) and its three gain policies.

Discrete law, per sample ``k`` (``dt`` the sample time)::

    e = q_d - q,   e' = q_d' - q',   S = e' + lambda e
    z_k = clip(z_{k-1} + K2 sign(S) dt, -z_max, z_max)      integral term of Eq. 4
    v = q_d'' + lambda e' + K1 sqrt|S| sign(S) + z_k
    u = sat(M(q) v + H(q, q'), u_max)                          (= g^-1 (v - f))

``M`` and ``H`` are the *nominal* model (by default the empty exoskeleton of Appendix A.2),
so a wearer and any external effort are uncertainty the law must reject. The integral is
updated before use (backward rectangle), so ``K2`` acts on the current command; ``z_max``
is an anti-windup bound (rad/s^2) and the saturation is the controller-side torque limit.

Gain policies
-------------
``classic``   fixed ``K1``, ``K2`` (default ``diag(6, 4)`` each, as the paper's baseline).
``adaptive``  gains given from outside each step (the PSO server, Eq. 8-14).
``shtessel``  the adaptive-gain super-twisting of Shtessel, Taleb and Plestan, "A novel
              adaptive-gain supertwisting sliding mode controller: methodology and
              application", Automatica 48(5):759-769, 2012: per joint
              ``alpha' = omega1 sqrt(gamma1/2) sign(|S| - mu)`` while ``alpha > alpha_m``,
              else ``alpha' = eta``; ``beta = 2 epsilon alpha``; here ``K1 = alpha`` and
              ``K2 = beta`` (their ``v' = -beta sign(s)`` is our ``z' = K2 sign(S)``).
              Integrated with forward Euler at ``dt``.

Discretisation of the ``K1`` term (``controller.discretization``)
-----------------------------------------------------------------
``explicit``       ``K1 sqrt|S_k| sign(S_k)``, forward Euler as in the paper's Simulink target.
                   Under the nominal reduced dynamics of ``S`` (``S' = -K1 phi(S) - (z + d)``
                   with ``z + d`` left out) one sample gives
                   ``S_{k+1} = S_k - h K1 sqrt|S_k| sign S_k``, which overshoots zero as soon
                   as ``sqrt|S_k| < h K1 / 2``: the term flips sign from sample to sample
                   (discretisation chattering, torque variation growing as ``K1^2``).
``semi_implicit``  the ``K1`` term is evaluated at the ``S`` it produces (implicit Euler on
                   that term only): ``S_{k+1} = S_k - h K1 sqrt|S_{k+1}| sign S_{k+1}`` has
                   the solution ``sign S_{k+1} = sign S_k``, ``sqrt|S_{k+1}| = r`` with
                   ``r^2 + h K1 r - |S_k| = 0``, i.e.
                   ``r = (-h K1 + sqrt(h^2 K1^2 + 4 |S_k|)) / 2``, computed as the
                   cancellation-free ``2 |S_k| / (h K1 + sqrt(h^2 K1^2 + 4 |S_k|))``; the term
                   is ``K1 r sign(S_k)``. ``|S_{k+1}| = r^2 <= |S_k|`` for every ``K1``, so
                   the nominal ``S`` never crosses zero in one step; ``r -> sqrt|S_k|`` as
                   ``h -> 0`` (the continuous law). The integral ``z`` stays explicit: the
                   fully implicit scheme (Acary and Brogliato 2010; Brogliato and Polyakov
                   2015) solves ``S_{k+1} = 0`` with a set-valued sign, which lets the
                   ``K1`` term absorb ``z`` and leaves a steady error of about ``h d``.
                   Semi-implicit / implicit super-twisting: Efimov, Polyakov, Levant and
                   Perruquetti, IEEE TAC 62(11), 2017; Seeber and Andritsch, Automatica 173,
                   2025; Kikuuwe's proxy-based sliding mode is the same idea for position
                   control. :func:`law_torque` is the one kernel: the law and the PSO's cost
                   (:mod:`ulel_pso.cost`) both call it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ulel_sim.model import ModelParams, bias_terms, mass_terms

from .predictor import (_DET_DELAY, DET_SIZE, MEM_SIZE, detector_observe, detector_push,
                        predict_into, push_command)

CONTROLLER_MODES = ('classic', 'adaptive', 'shtessel')
#: ``controller.discretization`` names; the index is the code the compiled kernels take.
DISCRETIZATIONS = ('explicit', 'semi_implicit')
EXPLICIT, SEMI_IMPLICIT = 0, 1


def discretization_code(name: str) -> int:
    """Kernel code of a ``controller.discretization`` name (``ValueError`` if unknown)."""
    if name not in DISCRETIZATIONS:
        raise ValueError(f'controller.discretization: must be one of {DISCRETIZATIONS}, '
                         f'got {name!r}')
    return DISCRETIZATIONS.index(name)


@njit(cache=True)
def sliding_terms(q1, q2, qd1, qd2, r1, r2, rd1, rd2, lam):
    """Errors, sliding variable ``S = e' + lambda e`` (Eq. 3) and ``sign(S)`` per joint.

    Returns ``(e1, e2, ed1, ed2, s1, s2, sg1, sg2)``; ``sign(0) = 0``.
    """
    e1 = r1 - q1
    e2 = r2 - q2
    ed1 = rd1 - qd1
    ed2 = rd2 - qd2
    s1 = ed1 + lam * e1
    s2 = ed2 + lam * e2
    sg1 = 1.0 if s1 > 0.0 else (-1.0 if s1 < 0.0 else 0.0)
    sg2 = 1.0 if s2 > 0.0 else (-1.0 if s2 < 0.0 else 0.0)
    return e1, e2, ed1, ed2, s1, s2, sg1, sg2


@njit(cache=True)
def twisting_term(s, sg, k1, dt, disc):
    """The ``K1`` term of Eq. 4 for one joint: ``K1 sqrt|S| sign(S)`` (``disc`` 0, explicit)
    or ``K1 r sign(S)`` with ``r = 2|S| / (h K1 + sqrt(h^2 K1^2 + 4|S|))`` (``disc`` 1,
    semi-implicit; see the module docstring). ``sg`` is ``sign(S)``; rad/s^2."""
    if disc == 0:
        return k1 * math.sqrt(abs(s)) * sg
    if s == 0.0:
        return 0.0
    a = dt * k1
    sa = abs(s)
    w = k1 * (2.0 * sa / (a + math.sqrt(a * a + 4.0 * sa)))
    if dt * w > sa:          # rounding only (exactly, h w = |S| - r^2 <= |S|): keep the sign
        w = sa / dt * (1.0 - 4.0e-16)
    return w * sg


@njit(cache=True)
def law_torque(m11, m12, m22, h1, h2, b1, b2, s1, s2, sg1, sg2, zp1, zp2,
               k11, k12, k21, k22, dt, umax1, umax2, zmax, disc):
    """The kernel of Eq. 4 shared by the law and the PSO cost.

    ``M = [[m11, m12], [m12, m22]]`` and ``H = (h1, h2)`` the nominal model at the state,
    ``b = q_d'' + lambda e'``, ``S``/``sign S`` per joint, ``zp`` the integral before this
    sample, gains ``K1``, ``K2``, ``disc`` the discretisation code (:data:`DISCRETIZATIONS`).
    Returns ``(u1, u2, z1, z2, sat1, sat2)``.
    """
    z1 = min(max(zp1 + k21 * sg1 * dt, -zmax), zmax)
    z2 = min(max(zp2 + k22 * sg2 * dt, -zmax), zmax)
    v1 = b1 + twisting_term(s1, sg1, k11, dt, disc) + z1
    v2 = b2 + twisting_term(s2, sg2, k12, dt, disc) + z2
    u1 = m11 * v1 + m12 * v2 + h1
    u2 = m12 * v1 + m22 * v2 + h2
    sat1 = 0.0
    sat2 = 0.0
    if u1 > umax1:
        u1, sat1 = umax1, 1.0
    elif u1 < -umax1:
        u1, sat1 = -umax1, 1.0
    if u2 > umax2:
        u2, sat2 = umax2, 1.0
    elif u2 < -umax2:
        u2, sat2 = -umax2, 1.0
    return u1, u2, z1, z2, sat1, sat2


@njit(cache=True)
def st_smc_law(p, q1, q2, qd1, qd2, r1, r2, rd1, rd2, rdd1, rdd2, zp1, zp2,
               k11, k12, k21, k22, lam, dt, umax1, umax2, zmax, disc=0):
    """One sample of Eq. 4 for both joints (``disc``: discretisation code, 0 explicit).

    Returns ``(u1, u2, e1, e2, ed1, ed2, s1, s2, z1, z2, sat1, sat2)``; ``u`` in N m after
    saturation, ``z`` the updated integral (rad/s^2), ``sat`` 1.0 where ``u`` was limited.
    """
    e1, e2, ed1, ed2, s1, s2, sg1, sg2 = sliding_terms(q1, q2, qd1, qd2, r1, r2, rd1, rd2, lam)
    m11, m12, m22 = mass_terms(p, q2)
    h1, h2 = bias_terms(p, q1, q2, qd1, qd2)
    u1, u2, z1, z2, sat1, sat2 = law_torque(m11, m12, m22, h1, h2, rdd1 + lam * ed1,
                                            rdd2 + lam * ed2, s1, s2, sg1, sg2, zp1, zp2,
                                            k11, k12, k21, k22, dt, umax1, umax2, zmax, disc)
    return u1, u2, e1, e2, ed1, ed2, s1, s2, z1, z2, sat1, sat2


@njit(cache=True)
def st_smc_step(p, q, qd, ref, z, gains, lam, dt, umax, zmax, disc=0):
    """:func:`st_smc_law` on arrays; updates ``z`` in place (``disc``: discretisation code).

    Returns a (14,) vector: ``u(2), e(2), e_dot(2), S(2), z_prev(2), z(2), saturated(2)``.
    """
    out = np.empty(14)
    (u1, u2, e1, e2, ed1, ed2, s1, s2, z1, z2, st1, st2) = st_smc_law(
        p, q[0], q[1], qd[0], qd[1], ref[0, 0], ref[0, 1], ref[1, 0], ref[1, 1],
        ref[2, 0], ref[2, 1], z[0], z[1], gains[0], gains[1], gains[2], gains[3], lam, dt,
        umax[0], umax[1], zmax, disc)
    out[0], out[1], out[2], out[3], out[4], out[5] = u1, u2, e1, e2, ed1, ed2
    out[6], out[7], out[8], out[9] = s1, s2, z[0], z[1]
    out[10], out[11], out[12], out[13] = z1, z2, st1, st2
    z[0] = z1
    z[1] = z2
    return out


@njit(cache=True)
def st_smc_detect(p, q, qd, ref, z, gains, lam, dt, umax, zmax, disc, det, e1, e2, echo,
                  alpha, ratio, hold):
    """:func:`st_smc_step` with the delay detector's work of the sample in the same call:
    with ``echo``, :func:`~ulel_control.predictor.detector_observe` of ``(e1, e2)`` on the
    detector state ``det`` first; if the delay it follows changes, nothing else is done and
    an empty vector is returned (the caller then predicts over the new delay). Otherwise the
    law's (14,) vector, its command pushed to ``det``
    (:func:`~ulel_control.predictor.detector_push`).
    """
    if echo:
        d0 = int(det[_DET_DELAY])
        if detector_observe(det, e1, e2, alpha, ratio, hold) != d0:
            return np.empty(0)
    out = st_smc_step(p, q, qd, ref, z, gains, lam, dt, umax, zmax, disc)
    detector_push(det, out[0], out[1])
    return out


@njit(cache=True)
def st_smc_predict(p, q, qd, ref, z, gains, lam, dt, umax, zmax, disc, pbuf, delay, pgain,
                   pest, n_sub, det, e1, e2, echo, alpha, ratio, hold):
    """The law on the state predicted ``delay`` samples ahead, in one call: the detector's
    observation as in :func:`st_smc_detect` (an empty vector if the delay it follows
    changes), :func:`~ulel_control.predictor.predict_into` on the predictor memory
    ``pbuf`` (a :class:`~ulel_control.predictor.DelayPredictor`'s ``buf``), the law on the
    prediction, ``e``, ``e'``, ``S`` of the measured state, the command pushed to the
    predictor's and the detector's memories. Returns a (16,) vector: the law's 14, then
    ``S`` at the predicted state (2)."""
    if echo:
        d0 = int(det[_DET_DELAY])
        if detector_observe(det, e1, e2, alpha, ratio, hold) != d0:
            return np.empty(0)
    pout = pbuf[0:10]
    ub = pbuf[10 + MEM_SIZE:10 + MEM_SIZE + 2 * delay].reshape((delay, 2))
    predict_into(pout, p, q, qd, ref, ub, delay, pbuf[10:10 + MEM_SIZE], pgain, pest, z, dt,
                 n_sub)
    v = st_smc_step(p, pout[0:2], pout[2:4], pout[4:10].reshape((3, 2)), z, gains, lam, dt,
                    umax, zmax, disc)
    out = np.empty(16)
    out[0:14] = v
    out[14] = v[6]
    out[15] = v[7]
    out[2], out[3], out[4], out[5], out[6], out[7], _, _ = sliding_terms(
        q[0], q[1], qd[0], qd[1], ref[0, 0], ref[0, 1], ref[1, 0], ref[1, 1], lam)
    u1 = v[0] if np.isfinite(v[0]) else 0.0
    u2 = v[1] if np.isfinite(v[1]) else 0.0
    push_command(ub, delay, u1, u2)
    detector_push(det, v[0], v[1])
    return out


@njit(cache=True)
def shtessel_update(k1, s_abs, dt, omega1, gamma1, mu, alpha_m, eta, epsilon, alpha_max):
    """One Euler step of the Shtessel-Taleb-Plestan adaptation for one joint.

    Returns the new ``(K1, K2)`` = ``(alpha, 2 epsilon alpha)``; ``alpha`` is capped at
    ``alpha_max`` (our safety addition: the published law has no upper bound).
    """
    if k1 > alpha_m:
        rate = omega1 * math.sqrt(gamma1 / 2.0)
        k1 = k1 + dt * (rate if s_abs > mu else -rate)
    else:
        k1 = k1 + dt * eta
    k1 = min(k1, alpha_max)
    return k1, 2.0 * epsilon * k1


@dataclass(frozen=True)
class ShtesselParams:
    """Tuning of the Shtessel-Taleb-Plestan adaptation (our choice, see config)."""

    omega1: float = 20.0
    gamma1: float = 2.0
    mu: float = 0.001
    alpha_m: float = 4.0
    eta: float = 5.0
    epsilon: float = 0.5
    alpha_max: float = 40.0

    def __post_init__(self):
        for k in ('omega1', 'gamma1', 'mu', 'alpha_m', 'eta', 'epsilon', 'alpha_max'):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'shtessel.{k}: must be a positive finite number, got {v!r}')


@dataclass
class ControlOutput:
    """What one sample of the law produced (arrays of shape (2,), joint order shoulder, elbow).

    ``gains`` are the gains that were applied (shape (4,)).
    """

    u: np.ndarray
    e: np.ndarray
    e_dot: np.ndarray
    s: np.ndarray
    z_prev: np.ndarray
    z: np.ndarray
    saturated: np.ndarray
    gains: np.ndarray
    soft_limited: np.ndarray | None = None   # (2,) bool: the soft zone changed u there
    #: with a delay: the ``(q, q', ref)`` the law acted on, predicted at ``k + d`` (shapes
    #: (2,), (2,), (3, 2); views the next step overwrites)
    predicted: tuple | None = None


class SuperTwistingController:
    """Stateful super-twisting controller (the state is the integral term ``z``).

    Parameters
    ----------
    nominal : ModelParams
        Model used for ``M`` and ``H`` in Eq. 4.
    mode : {'classic', 'adaptive', 'shtessel'}
    gains : array_like, shape (4,)
        Initial ``[K1_1, K1_2, K2_1, K2_2]``.
    lam : float
        Sliding-surface slope lambda (1/s).
    dt : float
        Sample time (s).
    torque_limit : array_like, shape (2,)
        Controller-side saturation (N m).
    z_max : float
        Anti-windup bound on the integral (rad/s^2).
    shtessel : ShtesselParams, optional
    limits : ulel_control.safety.JointLimits, optional
        Range of motion: within ``soft_zone`` of a hard limit the command may not push
        outward beyond the gravity hold (:func:`~ulel_control.safety.soft_zone_torque`),
        applied after the saturation (and saturated again). ``None``: no soft zone. It
        changes nothing while every joint is outside its soft zones.
    discretization : {'explicit', 'semi_implicit'}
        Discretisation of the ``K1`` term (module docstring); ``explicit`` is the paper's.
    delay_samples : int
        Command delay ``d`` (0, 1, 2) the law predicts over
        (:class:`ulel_control.predictor.DelayPredictor`): the law acts on the state and the
        reference predicted at ``k + d``; ``e``, ``e'`` and ``S`` of the output stay the
        measured ones of sample ``k``. 0: no predictor (the law without delay, bit for bit).
    observer_gain, disturbance_estimate
        The predictor's disturbance estimate (:mod:`ulel_control.predictor`).
    follow_delay : bool
        Measure the plant's delay from its echo of the applied torque (the ``applied``
        argument of :meth:`step`) and predict over the delay found
        (:class:`ulel_control.predictor.DelayDetector`); :attr:`delay_samples` is then the
        delay the law predicts over now, :attr:`assumed_delay` the configured one.
    follow_hold : int
        Samples of evidence before another delay is followed
        (:attr:`DelayDetector.HOLD`, or ``HOLD_REALTIME`` in real time).
    """

    def __init__(self, nominal: ModelParams, mode: str = 'classic',
                 gains=(6.0, 4.0, 6.0, 4.0), lam: float = 5.0, dt: float = 0.004,
                 torque_limit=(40.0, 20.0), z_max: float = 200.0,
                 shtessel: ShtesselParams | None = None, limits=None,
                 discretization: str = 'explicit', delay_samples: int = 0,
                 observer_gain: float = 1.0, disturbance_estimate: str = 'observer',
                 follow_delay: bool = True, follow_hold: int = 3):
        if mode not in CONTROLLER_MODES:
            raise ValueError(f'controller.mode: must be one of {CONTROLLER_MODES}, got {mode!r}')
        if not (math.isfinite(lam) and lam > 0):
            raise ValueError(f'controller.lambda: must be > 0, got {lam!r}')
        self.p = nominal.as_array()
        self.mode = mode
        self.discretization = discretization
        self.disc = discretization_code(discretization)
        self.gains = np.asarray(gains, dtype=float).reshape(4).copy()
        if not np.all(np.isfinite(self.gains)) or np.any(self.gains <= 0):
            raise ValueError(f'controller.gains: must be 4 positive finite values, got {gains!r}')
        self.lam = float(lam)
        self.dt = float(dt)
        self.torque_limit = np.asarray(torque_limit, dtype=float).reshape(2)
        self.z_max = float(z_max)
        self.shtessel = shtessel or ShtesselParams()
        self.z = np.zeros(2)
        self.limits = limits
        self._set_zone()
        from .predictor import DELAYS, DelayDetector, DelayPredictor
        if isinstance(delay_samples, bool) or delay_samples not in DELAYS:
            raise ValueError(f'controller.delay_samples: must be one of {DELAYS}, '
                             f'got {delay_samples!r}')
        self.delay_samples = int(delay_samples)
        self.assumed_delay = self.delay_samples
        self._observer = (float(observer_gain), disturbance_estimate)
        self.predictor = (DelayPredictor(self.p, self.delay_samples, self.dt, observer_gain,
                                         disturbance_estimate)
                          if self.delay_samples else None)
        self.detector = DelayDetector(self.delay_samples, follow_hold) if follow_delay else None
        self._no_det = np.zeros(DET_SIZE)        # the kernels' detector memory without one

    def assume_delay(self, d: int) -> None:
        """Predict over ``d`` samples (0, 1, 2) from the next :meth:`step`: the delay the
        plant side declares, for a controller told to follow it (``controller.delay_samples``
        -1, started on its own), as when the echo detector finds another delay (with the
        commands already sent: none before the first step, which is then as if constructed
        with ``d``). ValueError for a bad ``d``."""
        from .predictor import DELAYS
        if isinstance(d, bool) or d not in DELAYS:
            raise ValueError(f'delay: must be one of {DELAYS}, got {d!r}')
        d = int(d)
        if d != self.delay_samples:
            if self.detector is not None:
                self.detector.assume(d)
            self._follow(d)
        self.assumed_delay = d

    def _set_zone(self):
        """Inner edges of the soft zones (plain floats: a cheap test in :meth:`step`)."""
        lim = self.limits
        if lim is None:
            self._zone = None
        else:
            self._zone = (float(lim.q_min[0]) + lim.soft_zone, float(lim.q_max[0]) - lim.soft_zone,
                          float(lim.q_min[1]) + lim.soft_zone, float(lim.q_max[1]) - lim.soft_zone)

    def set_limits(self, limits):
        """New range of motion (``None``: no soft zone) from the next :meth:`step`."""
        self.limits = limits
        self._set_zone()

    def reconfigure(self, *, lam: float | None = None, torque_limit=None,
                    z_max: float | None = None, shtessel: ShtesselParams | None = None,
                    limits=None) -> None:
        """Run-time change of the given settings, from the next :meth:`step` (the node's
        parameter callback has checked the rules; here: each value valid, all or nothing).
        A lower ``z_max`` clips the integral term (bumpless otherwise).

        Parameters
        ----------
        lam : float, optional
            Sliding-surface slope (1/s), > 0.
        torque_limit : array_like, shape (2,), optional
            Controller-side saturation (N m), >= 0.
        z_max : float, optional
            Anti-windup bound (rad/s^2), >= 0.
        shtessel : ShtesselParams, optional
        limits : ulel_control.safety.JointLimits, optional
        """
        if lam is not None and not (math.isfinite(lam) and lam > 0):
            raise ValueError(f'controller.lambda: must be > 0, got {lam!r}')
        tl = None if torque_limit is None else np.asarray(torque_limit, dtype=float).reshape(2)
        if tl is not None and not (np.all(np.isfinite(tl)) and np.all(tl >= 0)):
            raise ValueError(f'controller.torque_limit: must be finite and >= 0, got {tl!r}')
        if z_max is not None and not (math.isfinite(z_max) and z_max >= 0):
            raise ValueError(f'controller.z_max: must be finite and >= 0, got {z_max!r}')
        if lam is not None:
            self.lam = float(lam)
        if tl is not None:
            self.torque_limit = tl
        if z_max is not None:
            self.z_max = float(z_max)
            np.clip(self.z, -self.z_max, self.z_max, out=self.z)
        if shtessel is not None:
            self.shtessel = shtessel
        if limits is not None:
            self.set_limits(limits)

    def reset(self):
        """Zero the integral term."""
        self.z[:] = 0.0

    def replace_command(self, u) -> None:
        """The command actually sent at the last :meth:`step` when it was not ``out.u``
        (zero on a stop): what the predictor counts as acting over the next samples."""
        if self.predictor is not None:
            self.predictor.replace_last(u)
        if self.detector is not None:
            self.detector.replace_last(u)

    def _follow(self, d: int) -> None:
        """Another delay ``d`` (samples), found in the echo or declared: predict over it from
        this sample, with the commands already sent (zero without a detector)."""
        from .predictor import DelayPredictor
        det = self.detector
        self.predictor = DelayPredictor.following(
            self.predictor, self.p, d, self.dt,
            det.commands(d) if det is not None else np.zeros((d, 2)), *self._observer)
        self.delay_samples = d

    def set_gains(self, gains):
        """Gains for the next :meth:`step` (adaptive mode: the PSO's output)."""
        self.gains = np.asarray(gains, dtype=float).reshape(4).copy()

    def step(self, q, qd, ref, applied=None) -> ControlOutput:
        """One sample.

        Parameters
        ----------
        q, qd : array_like, shape (2,)
            Measured position (rad) and velocity (rad/s).
        ref : array_like, shape (3, 2)
            Rows ``q_d`` (rad), ``q_d'`` (rad/s), ``q_d''`` (rad/s^2).
        applied : array_like, shape (2,), optional
            The plant's echo: the torque (N m) it applied over the previous sample; with
            ``follow_delay`` the delay is measured from it (None: not known this sample).
        """
        det, pr, g = self.detector, self.predictor, self.gains
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        ref = np.asarray(ref, dtype=np.float64)
        echo = applied is not None and det is not None
        e1 = float(applied[0]) if echo else 0.0
        e2 = float(applied[1]) if echo else 0.0
        ds = det.state if det is not None else self._no_det
        alpha, ratio, hold = (det.ALPHA, det.RATIO, det.hold) if det is not None else (0., 0., 1)
        for _ in range(2):      # a second time only when the echo fits another delay
            if pr is None:      # the detector's work in the law's own call
                v = st_smc_detect(self.p, q, qd, ref, self.z, g, self.lam, self.dt,
                                  self.torque_limit, self.z_max, self.disc, ds, e1, e2, echo,
                                  alpha, ratio, hold)
            else:               # the law on the state its command will act on, k + d
                v = st_smc_predict(self.p, q, qd, ref, self.z, g, self.lam, self.dt,
                                   self.torque_limit, self.z_max, self.disc, pr.buf,
                                   pr.delay, pr.gain, pr.est, pr.substeps, ds, e1, e2, echo,
                                   alpha, ratio, hold)
            if len(v):
                break
            self._follow(det.delay)             # observed: predict over it from here
            pr, echo = self.predictor, False
        s1, s2 = (v[6], v[7]) if pr is None else (v[14], v[15])
        out = ControlOutput(u=v[0:2], e=v[2:4], e_dot=v[4:6], s=v[6:8], z_prev=v[8:10],
                            z=v[10:12], saturated=v[12:14], gains=g.copy())
        zn = self._zone
        if zn is not None:
            q1, q2 = float(q[0]), float(q[1])
            # the soft zone is only evaluated near a limit (or on a non-finite position)
            if not (zn[0] < q1 < zn[1] and zn[2] < q2 < zn[3]):
                from .safety import soft_zone_torque
                u, limited = soft_zone_torque(self.p, q, out.u, self.limits)
                lim = self.torque_limit
                out.u = np.clip(np.where(np.isfinite(u), u, 0.0), -lim, lim)
                out.soft_limited = limited
        if self.mode == 'shtessel':
            sp = self.shtessel
            new = g.copy()
            for i, s in enumerate((s1, s2)):
                new[i], new[2 + i] = shtessel_update(g[i], abs(s), self.dt, sp.omega1,
                                                     sp.gamma1, sp.mu, sp.alpha_m, sp.eta,
                                                     sp.epsilon, sp.alpha_max)
            self.gains = new
        if out.soft_limited is not None:        # the command sent is the soft zone's
            if pr is not None:
                pr.replace_last(out.u)
            if det is not None:
                det.replace_last(out.u)
        if pr is not None:
            out.predicted = (pr._q, pr._qd, pr._ref)
        return out
