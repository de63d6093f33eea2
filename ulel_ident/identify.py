"""Identification of the base parameters from sampled joint data (pure numpy/scipy, no ROS).

Pipeline (:func:`prepare` then :func:`fit`), for samples ``k`` at ``t_k = k dt`` with the
measured ``q_k``, ``q'_k`` and the torque ``tau_k`` the plant applied over
``[t_k, t_k+1)`` (zero-order hold):

1. gaps (missing samples of a real-time session) are bridged linearly and their
   neighbourhood left out;
2. ``q`` and ``q'`` are low-passed without phase lag (:func:`ulel_ident.filters.filtfilt`,
   ``scipy.signal.filtfilt``'s filter: Butterworth of order 4 run forward and backward:
   order 8, cut-off :data:`CUTOFF_HZ` by default,
   well above the excitation's 0.5 Hz and below the 125 Hz Nyquist frequency where the
   velocity noise and the sample-rate torque ripple live);
3. ``q''`` is the central difference of the filtered ``q'``; it spans ``[t_k-1, t_k+1]``,
   over which the applied torque is ``tau_k-1`` then ``tau_k``, so the torque it is
   matched with is their mean, low-passed by the same filter (the parallel filter of
   Gautier: both sides of ``Y theta = tau`` see the same filter);
4. rows are left out: near zero velocity of their joint (the dry-friction band, where the
   dynamics are stiff and ``tanh`` amplifies noise), saturated torque, a safe state (the
   applied torque is not the command), the filter's edge transients and gaps; a joint's
   row is one equation, so a slow shoulder does not remove the elbow's sample;
5. the rows are decimated to the filter's bandwidth (every :data:`DECIMATE`-th sample) so
   that the residuals are close to independent and the reported standard deviations hold.

:func:`fit` solves ordinary least squares, estimates each joint's noise from its residuals,
solves weighted least squares with those weights, reports each parameter's standard
deviation (``sigma^2 (Y^T W Y)^-1``), checks physical consistency
(:func:`ulel_ident.regressor.consistency_violations`) and, when violated, solves the same
weighted problem under the constraints with SLSQP (:func:`constrained_solve`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import regressor as reg

#: default low-pass cut-off (Hz) of the zero-phase filter of each method: the derivative
#: form differentiates the filtered velocity (8 Hz keeps the 0.5 Hz excitation and its
#: closed-loop response flat and removes the noise above); the momentum form filters its
#: exact equations, where the velocity noise enters through momentum differences (an
#: errors-in-variables bias that falls with the cut-off cubed): 4 Hz
CUTOFFS_HZ = {'derivative': 8.0, 'momentum': 4.0}
CUTOFF_HZ = CUTOFFS_HZ['derivative']
FILTER_ORDER = 4
#: rows of a joint whose filtered speed is below this (rad/s) are left out
V_MIN = 0.05
#: keep every DECIMATE-th sample after filtering (250 Hz -> 25 Hz at the default)
DECIMATE = 10
#: the regressor's column-scaled condition number above which a session is refused
COND_LIMIT = 1000.0
#: a fit needs at least this many usable rows per parameter
MIN_ROWS_PER_PARAM = 20
#: and at least this share of the samples not saturated / not in a safe state
MIN_ACTIVE_FRACTION = 0.5
#: a session with at least this share of samples in a safe state is "only safe states"
ONLY_SAFE_FRACTION = 0.95


class IdentError(ValueError):
    """Input that cannot be identified from (one line: why)."""


@dataclass
class Samples:
    """Sampled joint data of one session.

    Attributes
    ----------
    dt : float
        Sample time (s).
    q, qd : ndarray, shape (N, 2)
        Measured positions (rad) and velocities (rad/s); NaN rows are missing samples.
    tau : ndarray, shape (N, 2)
        Torque applied over ``[t_k, t_k+1)`` (N m).
    saturated, safe : ndarray of bool, shape (N,)
        Samples whose torque was at a limit / not the controller's command.
    acc_disturbance : ndarray, shape (N, 2)
        A known acceleration disturbance held over the sample (rad/s^2), as the plant's
        ``d(t)``; torque disturbances are added to ``tau`` by the caller.
    name : str
        For messages.
    """

    dt: float
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    saturated: np.ndarray
    safe: np.ndarray
    acc_disturbance: np.ndarray | None = None
    name: str = 'session'

    def __post_init__(self):
        n = len(self.q)
        for k in ('qd', 'tau'):
            if getattr(self, k).shape != (n, 2):
                raise IdentError(f'{self.name}: {k} has shape {getattr(self, k).shape}, '
                                 f'expected ({n}, 2)')
        if self.acc_disturbance is None:
            self.acc_disturbance = np.zeros((n, 2))

    def part(self, lo: int, hi: int) -> 'Samples':
        """Samples ``lo..hi-1``."""
        return Samples(self.dt, self.q[lo:hi], self.qd[lo:hi], self.tau[lo:hi],
                       self.saturated[lo:hi], self.safe[lo:hi], self.acc_disturbance[lo:hi],
                       self.name)


@dataclass
class Prepared:
    """Regression rows of one or several sessions."""

    y: np.ndarray               # (2N, 10) stacked (shoulder rows, then elbow rows)
    tau: np.ndarray             # (2N,)
    joint: np.ndarray           # (2N,) 0 or 1
    t: np.ndarray               # (2N,) sample time (s) within its session
    counts: dict = field(default_factory=dict)

    @staticmethod
    def concat(parts) -> 'Prepared':
        parts = list(parts)
        counts: dict = {}
        for p in parts:
            for k, v in p.counts.items():
                counts[k] = counts.get(k, 0) + v
        return Prepared(np.concatenate([p.y for p in parts]),
                        np.concatenate([p.tau for p in parts]),
                        np.concatenate([p.joint for p in parts]),
                        np.concatenate([p.t for p in parts]), counts)


def _bridge_gaps(x: np.ndarray) -> np.ndarray:
    """Columns of ``x`` with NaN runs replaced by linear interpolation (ends: nearest)."""
    out = x.copy()
    idx = np.arange(len(x))
    for j in range(x.shape[1]):
        ok = np.isfinite(x[:, j])
        if ok.any() and not ok.all():
            out[:, j] = np.interp(idx, idx[ok], x[ok, j])
    return out


def _near(mask: np.ndarray, width: int) -> np.ndarray:
    """``mask`` widened by ``width`` samples on each side."""
    if width <= 0 or not mask.any():
        return mask.copy()
    k = np.ones(2 * width + 1)
    return np.convolve(mask.astype(float), k, mode='same') > 0


def prepare(s: Samples, l1: float, g: float, v_eps: float, cutoff_hz: float = CUTOFF_HZ,
            v_min: float = V_MIN, decimate: int = DECIMATE) -> Prepared:
    """Regression rows of a session (module docstring, steps 1-5).

    Raises
    ------
    IdentError
        Too few samples to filter, only safe states, or mostly saturated.
    """
    from .filters import filtfilt
    n = len(s.q)
    b, a = _design(s.dt, cutoff_hz)
    edge = int(math.ceil(1.0 / s.dt / cutoff_hz)) * 3     # filter transients at the ends
    missing = _usable(s, 2 * edge + 10, 'to filter and differentiate')
    inactive = s.safe | s.saturated
    q = _bridge_gaps(s.q)
    qd = _bridge_gaps(s.qd)
    tau = _bridge_gaps(s.tau)
    dist = _bridge_gaps(np.where(np.isfinite(s.acc_disturbance), s.acc_disturbance, 0.0))
    qf = filtfilt(b, a, q, axis=0)
    qdf = filtfilt(b, a, qd, axis=0)
    qdd = np.zeros_like(qdf)
    qdd[1:-1] = (qdf[2:] - qdf[:-2]) / (2.0 * s.dt)
    # the torque and disturbance over [t_k-1, t_k+1]: the mean of the two held values
    tau_c = tau.copy()
    tau_c[1:] = 0.5 * (tau[1:] + tau[:-1])
    d_c = dist.copy()
    d_c[1:] = 0.5 * (dist[1:] + dist[:-1])
    tauf = filtfilt(b, a, tau_c, axis=0)
    df = filtfilt(b, a, d_c, axis=0)
    y = reg.regressor(qf, qdf, qdd - df, l1, g, v_eps)          # (N, 2, 10)
    bad = _near(missing, edge) | _near(inactive | np.roll(inactive, 1), 2)
    bad[:edge] = True
    bad[-edge:] = True
    keep = np.zeros(n, dtype=bool)
    keep[::max(1, int(decimate))] = True
    keep &= ~bad
    slow = [np.abs(qdf[:, j]) < v_min for j in range(2)]
    return _rows(s, missing, y, tauf, np.arange(n) * s.dt, keep, slow)


def _rows(s: Samples, missing, y, tau, t, keep, slow) -> Prepared:
    """The kept rows of both joints: candidate ``y`` (M, 2, 10) and ``tau`` (M, 2) at times
    ``t`` (M,), kept where ``keep`` (M,) and the joint is not ``slow[j]`` (M,)."""
    rows_y, rows_tau, rows_j, rows_t = [], [], [], []
    slow_rows = 0
    for j in range(2):
        ok = keep & ~slow[j]
        slow_rows += int(np.sum(keep & slow[j]))
        rows_y.append(y[ok, j, :])
        rows_tau.append(tau[ok, j])
        rows_j.append(np.full(int(ok.sum()), j))
        rows_t.append(t[ok])
    counts = {'samples': len(s.q), 'missing': int(missing.sum()),
              'saturated': int(s.saturated.sum()), 'safe': int(s.safe.sum()),
              'slow_rows': slow_rows, 'rows': int(sum(len(r) for r in rows_tau))}
    return Prepared(np.concatenate(rows_y), np.concatenate(rows_tau),
                    np.concatenate(rows_j), np.concatenate(rows_t), counts)


#: intervals summed into one equation of the momentum method (100 ms at 250 Hz)
WINDOW = 25


def _model_terms(q, qd, theta, l1, g, v_eps):
    """``M(q)`` (N, 2, 2) and ``H(q, q')`` (N, 2) of the base parameters ``theta``."""
    n = len(q)
    zero = np.zeros((n, 2))
    h = reg.regressor(q, qd, zero, l1, g, v_eps) @ theta
    g0 = reg.regressor(q, zero, zero, l1, g, v_eps) @ theta
    m = np.empty((n, 2, 2))
    for i in range(2):
        e = zero.copy()
        e[:, i] = 1.0
        m[:, :, i] = reg.regressor(q, zero, e, l1, g, v_eps) @ theta - g0
    return m, h


def _rate_derivative(q, qd, qdd, l1, g, v_eps, eps=1e-5):
    """``d/dt Y_g`` along ``(q', q'')`` (central difference in time, step ``eps`` s)."""
    return (reg.momentum_rate_regressor(q + eps * qd, qd + eps * qdd, l1, g, v_eps)
            - reg.momentum_rate_regressor(q - eps * qd, qd - eps * qdd, l1, g, v_eps)) / (2 * eps)


def _lowpass(s: Samples, signals, cutoff_hz: float):
    """Each ``(N, 2)`` signal through the zero-phase Butterworth filter (gaps bridged)."""
    from .filters import filtfilt
    b, a = _design(s.dt, cutoff_hz)
    return [filtfilt(b, a, _bridge_gaps(x), axis=0) for x in signals]


def prepare_momentum(s: Samples, l1: float, g: float, v_eps: float, theta=None,
                     window: int = WINDOW, v_min: float = V_MIN,
                     cutoff_hz: float | None = CUTOFFS_HZ['momentum']) -> Prepared:
    """Regression rows of the momentum (integral) form, exact for sampled data.

    Over each sample interval the torque is constant (zero-order hold), so with the
    generalised momentum ``p = M(q) q' = Y_M theta`` and ``dp/dt = tau - Y_g theta``
    (:func:`~ulel_ident.regressor.momentum_rate_regressor`)::

        (Y_M(k+1) - Y_M(k)) theta + (integral of Y_g over [t_k, t_k+1]) theta = tau_k dt

    with no differentiation of measured signals. The integral is the trapezoid rule with
    its end corrections (``- dt^2/12 (dY_g/dt(t_k+1-) - dY_g/dt(t_k+))``, error O(dt^5)),
    whose one-sided accelerations come from ``theta`` (the previous estimate; None: no
    correction, error O(dt^3)); the viscous columns integrate ``q'`` exactly (the change of
    ``q``), which keeps the equation exact when the other joint is in its stiff
    dry-friction band and makes the velocity inside the sample vary fast. ``window`` consecutive intervals are summed into one
    equation (the momentum terms telescope), divided by ``window * dt`` to N m: a moving
    average, the low-pass of this method (first zero at ``1 / (window dt)`` Hz), with
    non-overlapping windows so that the residuals are independent. A window is left out
    for a joint when its speed is below ``v_min`` anywhere in it (its stiff dry-friction
    band, where ``tanh(q'/v_eps)`` inside a sample is not smooth enough for the
    quadrature), and for both when a sample is missing, saturated or in a safe state.

    With ``cutoff_hz`` (Hz; None or 0: none) ``q`` and ``q'`` are first low-passed by the
    zero-phase filter of :func:`prepare`: the velocity noise enters ``Y_M`` unfiltered
    otherwise (an errors-in-variables bias of the inertia terms). On exact measurements
    leave it off: the filter rounds the sample-to-sample ripple of the motion the
    equation is exact for.
    """
    n = len(s.q)
    window = max(1, int(window))
    missing = _usable(s, 2 * window + 2, 'for the momentum form')
    dt = s.dt
    q = np.where(np.isfinite(s.q), s.q, 0.0)
    qd = np.where(np.isfinite(s.qd), s.qd, 0.0)
    speed = np.abs(_lowpass(s, (s.qd,), cutoff_hz)[0] if cutoff_hz else qd)
    tau = np.where(np.isfinite(s.tau), s.tau, 0.0)
    dist = np.where(np.isfinite(s.acc_disturbance), s.acc_disturbance, 0.0)
    ym = reg.momentum_regressor(q, qd, l1)
    yg = reg.momentum_rate_regressor(q, qd, l1, g, v_eps)
    a0, a1 = slice(0, n - 1), slice(1, n)
    inc = ym[a1] - ym[a0] + 0.5 * dt * (yg[a0] + yg[a1])
    # the viscous columns integrate q' exactly: the integral is the change of position
    inc[:, 0, 6] = q[a1, 0] - q[a0, 0]
    inc[:, 1, 7] = q[a1, 1] - q[a0, 1]
    if np.any(dist):
        inc -= 0.5 * dt * (reg.momentum_regressor(q[a0], dist[a0], l1)
                           + reg.momentum_regressor(q[a1], dist[a0], l1))
    if theta is not None:
        th = np.asarray(theta, dtype=float)
        m0, h0 = _model_terms(q[a0], qd[a0], th, l1, g, v_eps)
        m1, h1 = _model_terms(q[a1], qd[a1], th, l1, g, v_eps)
        acc0 = np.linalg.solve(m0, (tau[a0] - h0)[..., None])[..., 0] + dist[a0]
        acc1 = np.linalg.solve(m1, (tau[a0] - h1)[..., None])[..., 0] + dist[a0]
        corr = dt * dt / 12.0 * (_rate_derivative(q[a1], qd[a1], acc1, l1, g, v_eps)
                                 - _rate_derivative(q[a0], qd[a0], acc0, l1, g, v_eps))
        corr[:, 0, 6] = corr[:, 1, 7] = 0.0        # exact already
        inc -= corr
    rhs = tau[a0] * dt                                          # (n-1, 2)
    inactive = missing | s.safe | s.saturated
    both_bad = inactive[a0] | missing[a1]
    slow = speed < v_min
    if cutoff_hz:
        # the parallel filter: the same zero-phase low-pass on every column of the exact
        # per-sample equations and on their torque keeps them exact, and removes the
        # velocity noise that the momentum differences carry; rows within the filter's
        # reach of a left-out sample are left out too (there the momentum differences
        # no longer telescope: their noise is not filtered); then decimated to its
        # bandwidth
        from .filters import filtfilt
        fs = 1.0 / dt
        b, a = _design(dt, cutoff_hz)
        # a left-out equation is zeroed before filtering, so that a kept row combines
        # only kept (exact) equations
        drop = np.stack([both_bad | slow[a0, j] | slow[a1, j] for j in range(2)], axis=1)
        Y = filtfilt(b, a, np.where(drop[..., None], 0.0, inc), axis=0) / dt
        T = filtfilt(b, a, np.where(drop, 0.0, rhs), axis=0) / dt
        reach = int(math.ceil(fs / cutoff_hz))
        step = max(1, int(math.ceil(fs / (2.0 * cutoff_hz))))
        pick = np.zeros(n - 1, dtype=bool)
        pick[::step] = True
        pick[:reach] = pick[-reach:] = False
        wb = _near(both_bad, reach) | ~pick
        t0 = np.arange(n - 1) * dt
        slow_j = [_near(slow[a0, j] | slow[a1, j], reach) for j in range(2)]
    else:
        m = (n - 1) // window
        cut = m * window
        Y = inc[:cut].reshape(m, window, 2, reg.N_BASE).sum(axis=1) / (window * dt)
        T = rhs[:cut].reshape(m, window, 2).sum(axis=1) / (window * dt)
        wb = both_bad[:cut].reshape(m, window).any(axis=1)
        t0 = np.arange(m) * window * dt
        slow_j = [(slow[a0, j] | slow[a1, j])[:cut].reshape(m, window).any(axis=1)
                  for j in range(2)]
    return _rows(s, missing, Y, T, t0, ~wb, slow_j)


def _design(dt: float, cutoff_hz: float):
    """The zero-phase filter's Butterworth ``(b, a)`` at ``cutoff_hz`` for samples ``dt``."""
    from .filters import butter
    fs = 1.0 / dt
    if not 0.0 < cutoff_hz < 0.5 * fs:
        raise IdentError(f'--cutoff: {cutoff_hz:g} Hz must be in (0, {0.5 * fs:g}) Hz')
    return butter(FILTER_ORDER, cutoff_hz / (0.5 * fs))


def _usable(s: Samples, need: int, what: str) -> np.ndarray:
    """The missing samples of ``s`` (N,), after refusing a session shorter than ``need``
    samples, only in safe states or mostly saturated."""
    n = len(s.q)
    if n < need:
        raise IdentError(f'{s.name}: too short ({n} samples, {n * s.dt:.3g} s) {what} '
                         f'(need > {need * s.dt:.3g} s)')
    missing = ~(np.all(np.isfinite(s.q), axis=1) & np.all(np.isfinite(s.qd), axis=1)
                & np.all(np.isfinite(s.tau), axis=1))
    _check_activity(s, missing)
    return missing


def _check_activity(s: Samples, missing: np.ndarray) -> None:
    present = ~missing
    if not present.any():
        raise IdentError(f'{s.name}: no complete sample (q, q\', torque)')
    if np.mean(s.safe[present]) >= ONLY_SAFE_FRACTION:
        raise IdentError(f'{s.name}: only safe states ({100 * np.mean(s.safe[present]):.0f} % '
                         f'of the samples: the applied torque is not the controller\'s): '
                         f'nothing to identify from')
    active = float(np.mean(~(s.safe | s.saturated)[present]))
    if active < MIN_ACTIVE_FRACTION:
        raise IdentError(f'{s.name}: mostly saturated or in a safe state '
                         f'({100 * (1 - active):.0f} % of the samples; at most '
                         f'{100 * (1 - MIN_ACTIVE_FRACTION):.0f} %)')


@dataclass
class Fit:
    """Result of :func:`fit`."""

    theta: np.ndarray           # (10,) the reported estimate (WLS, or constrained)
    std: np.ndarray             # (10,) standard deviations of theta
    theta_ols: np.ndarray
    std_ols: np.ndarray
    theta_wls: np.ndarray
    sigma: np.ndarray           # (2,) per-joint residual std (N m)
    condition: float            # column-scaled condition number of Y
    rows: int
    violations: list            # consistency violations of the unconstrained WLS estimate
    constrained: bool
    method: str = 'wls'

    @property
    def rel_std(self) -> np.ndarray:
        """``std / |theta|`` (inf where theta is 0)."""
        with np.errstate(divide='ignore'):
            return self.std / np.abs(self.theta)


def _ls(y, tau):
    theta, *_ = np.linalg.lstsq(y, tau, rcond=None)
    return theta


def constrained_solve(y, tau, l1: float, start, eps: float = 1e-6) -> np.ndarray:
    """Least squares ``min ||y theta - tau||^2`` under physical consistency.

    Constraints: ``ZZ2R >= eps``, ``ZZ1R ZZ2R - l1^2 (MX2^2 + MY2^2) >= eps`` (``det M(q) >=
    eps`` at every elbow angle, the planar form of the pseudo-inertia condition of Wensing,
    Kim and Slotine) and each friction coefficient ``>= 0``; solved by SLSQP on the
    column-scaled problem from ``start`` (the unconstrained estimate).
    """
    from scipy.optimize import minimize
    sc = np.linalg.norm(y, axis=0)
    sc[sc == 0] = 1.0
    ys = y / sc
    h = ys.T @ ys
    c = ys.T @ tau

    def cost(x):
        return 0.5 * x @ h @ x - c @ x, h @ x - c

    def det(x):
        t = x / sc
        return (reg.min_det_mass(t, l1) - eps) * 1e3

    cons = [{'type': 'ineq', 'fun': det},
            {'type': 'ineq', 'fun': lambda x: x[1] / sc[1] - eps}]
    bounds = [(None, None)] * 6 + [(0.0, None)] * 4
    x0 = np.asarray(start, dtype=float) * sc
    x0[6:] = np.maximum(x0[6:], 0.0)
    res = minimize(cost, x0, jac=True, method='SLSQP', bounds=bounds, constraints=cons,
                   options={'maxiter': 500, 'ftol': 1e-14})
    return res.x / sc


def fit(p: Prepared, l1: float) -> Fit:
    """OLS, per-joint WLS, standard deviations, consistency (module docstring).

    Raises
    ------
    IdentError
        Too few rows, or the regressor is rank deficient / worse conditioned than
        :data:`COND_LIMIT` (the session does not excite every parameter).
    """
    nrows = len(p.tau)
    need = MIN_ROWS_PER_PARAM * reg.N_BASE
    if nrows < need:
        raise IdentError(f'too short: {nrows} usable rows after the exclusions, need at '
                         f'least {need} ({MIN_ROWS_PER_PARAM} per parameter); record a '
                         f'longer excitation session')
    cond = reg.condition_number(p.y)
    if not cond <= COND_LIMIT:
        weak = _weakest(p.y)
        raise IdentError(f'no excitation: the regressor\'s condition number is {cond:.3g} '
                         f'(limit {COND_LIMIT:g}; weakest direction mostly {weak}); record '
                         f'the excitation scenario')
    theta_ols = _ls(p.y, p.tau)
    r = p.y @ theta_ols - p.tau
    sigma = np.array([math.sqrt(np.sum(r[p.joint == j] ** 2)
                                / max(1, np.sum(p.joint == j) - reg.N_BASE / 2))
                      for j in range(2)])
    cov_ols = (r @ r / max(1, nrows - reg.N_BASE)) * np.linalg.inv(p.y.T @ p.y)
    sigma = np.maximum(sigma, 1e-300)
    w = 1.0 / sigma[p.joint]
    yw, tw = p.y * w[:, None], p.tau * w
    theta_wls = _ls(yw, tw)
    rw = yw @ theta_wls - tw
    s2 = rw @ rw / max(1, nrows - reg.N_BASE)
    cov = s2 * np.linalg.inv(yw.T @ yw)
    viol = reg.consistency_violations(theta_wls, l1)
    theta = theta_wls
    if viol:
        theta = constrained_solve(yw, tw, l1, theta_wls)
    return Fit(theta=theta, std=np.sqrt(np.diag(cov)), theta_ols=theta_ols,
               std_ols=np.sqrt(np.diag(cov_ols)), theta_wls=theta_wls, sigma=sigma,
               condition=cond, rows=nrows, violations=viol, constrained=bool(viol))


def _weakest(y) -> str:
    norms = np.linalg.norm(y, axis=0)
    norms[norms == 0] = 1.0
    _, _, vt = np.linalg.svd(y / norms, full_matrices=False)
    v = np.abs(vt[-1])
    top = np.argsort(v)[::-1][:2]
    return ', '.join(reg.BASE_NAMES[i] for i in top)


def validate(p: Prepared, theta) -> dict:
    """Torque prediction on held-out rows: per joint RMS error (N m), RMS torque and
    their ratio in %."""
    pred = p.y @ np.asarray(theta)
    out = {}
    for j, name in enumerate(('shoulder', 'elbow')):
        m = p.joint == j
        if not m.any():
            out[name] = {'rows': 0, 'rms_error': None, 'rms_torque': None, 'percent': None}
            continue
        err = float(np.sqrt(np.mean((pred[m] - p.tau[m]) ** 2)))
        rms = float(np.sqrt(np.mean(p.tau[m] ** 2)))
        out[name] = {'rows': int(m.sum()), 'rms_error': err, 'rms_torque': rms,
                     'percent': 100.0 * err / rms if rms > 0 else None}
    return out


METHODS = ('momentum', 'derivative')


def rows_of(s: Samples, consts, method: str, theta=None, cutoff_hz='default',
            window: int = WINDOW, v_min: float = V_MIN) -> Prepared:
    """Regression rows of one session by ``method`` (``consts = (l1, g, v_eps)``;
    ``cutoff_hz``: Hz, ``'default'`` for :data:`CUTOFFS_HZ`, None or 0 for no filter)."""
    l1, g, v_eps = consts
    if cutoff_hz == 'default':
        cutoff_hz = CUTOFFS_HZ.get(method)
    if method == 'momentum':
        return prepare_momentum(s, l1, g, v_eps, theta, window=window, v_min=v_min,
                                cutoff_hz=cutoff_hz)
    if method == 'derivative':
        if not cutoff_hz:
            raise IdentError('--cutoff: the derivative method needs a cut-off > 0 Hz')
        return prepare(s, l1, g, v_eps, cutoff_hz=cutoff_hz, v_min=v_min)
    raise IdentError(f'--method: unknown method {method!r} (known: {", ".join(METHODS)})')


def identify(sessions, consts, method: str = 'momentum', cutoff_hz='default',
             window: int = WINDOW, v_min: float = V_MIN, passes: int = 3, progress=None):
    """Fit the base parameters to one or several sessions.

    Parameters
    ----------
    sessions : sequence of Samples
    consts : tuple
        ``(l1, g, v_eps)``: link length (m), gravity (m/s^2), dry-friction band (rad/s).
    method : {'momentum', 'derivative'}
        The integral form (:func:`prepare_momentum`, exact for sampled data) or the filtered
        derivative form (:func:`prepare`: filtfilt, central differences).
    passes : int
        Momentum form: the first pass has no end correction, each later one uses the
        previous estimate for it.
    progress : callable or None
        ``progress(text)`` for each stage.

    Returns
    -------
    (Fit, Prepared)
    """
    say = progress or (lambda text: None)
    theta = None
    n = passes if method == 'momentum' else 1
    for k in range(n):
        parts = []
        for i, s in enumerate(sessions):
            say(f'pass {k + 1}/{n}: rows of {s.name} ({i + 1}/{len(sessions)}, '
                f'{len(s.q)} samples)')
            parts.append(rows_of(s, consts, method, theta, cutoff_hz, window, v_min))
        prep = Prepared.concat(parts)
        say(f'pass {k + 1}/{n}: least squares on {len(prep.tau)} rows')
        f = fit(prep, consts[0])
        f.method = method
        theta = f.theta
    return f, prep
