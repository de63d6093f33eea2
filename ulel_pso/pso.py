"""Online particle swarm of Section 3.2 (Eq. 8-10, Table I) that re-tunes the gains each sample.

Each sample the swarm searches the gain *increment* ``X`` in a box; after ``j_max``
iterations the global best ``G`` gives ``theta(t + dt) = theta(t) + G``, which is then
projected into the feasible set and the per-step rate limit
(:meth:`ulel_control.gains.GainBounds.project`).

Velocity update (Eq. 8, after Dang and Hoshino), per particle ``i`` and iteration ``j``::

    V <- w_j V + c1 (P_i - X_i) + c2 (G - X_i) + c3 r_j / max(||V||^2, v_floor^2)
    V <- clip(V, -v_max, v_max);   X <- clip(X + V, lo, hi)                     (Eq. 9)
    w_j = w_max - (w_max - w_min) j / j_max                                     (Eq. 10)

with ``j = 0 .. j_max - 1`` for the ``j_max`` velocity updates, literally as printed (so the
last update uses ``w_min + (w_max - w_min) / j_max``).

``r_j`` is a positive uniform random vector. The ``c3`` term of the paper is unbounded as
``V -> 0``; we floor ``||V||^2`` at ``v_floor^2`` and clamp ``V``. Eq. 8 as printed has no
random factors on the ``c1``/``c2`` terms; ``stochastic_coefficients`` adds the usual uniform
``r1``, ``r2`` of Kennedy and Eberhart. ``include_zero`` seeds particle 0 at ``X = 0`` (keep
the gains) and ``warm_start`` particle 1 at the last sample's ``G``: then ``J(G) <= J(0)``
always holds (our choice; the paper initialises all particles at random).

All random numbers come from a ``numpy`` PCG64 generator owned by the optimizer and are drawn
in one block per sample: the same seed gives the same gains, bit for bit, in the batch loop
and in the gain-server node.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ulel_control.gains import GainBounds, _project
from ulel_control.predictor import MEM_SIZE, predict_into, push_command
from ulel_control.st_smc import discretization_code

from .cost import PREDICTIONS, cost, make_context, prediction_code


COST = cost  # the cost the module-level search calls; make_search() rebinds it


def _search(ctx, x, v, rc3, r12, lo, hi, vmax, c1, c2, c3, w_min, w_max, v_floor,
           stochastic, n_iter):
    """Run ``n_iter`` iterations of Eq. 8-10 from positions ``x`` (n, 4), velocities ``v``.

    ``rc3`` (n_iter, n, 4) and ``r12`` (n_iter, 2, n, 4) are uniform random numbers drawn by
    the caller; ``x`` and ``v`` are updated in place. Returns ``(G, J(G))``.
    """
    n, m = x.shape
    pbest = x.copy()
    pcost = np.empty(n)
    g = np.zeros(m)
    gcost = np.inf
    for i in range(n):
        j0 = COST(ctx, x[i, 0], x[i, 1], x[i, 2], x[i, 3])
        pcost[i] = j0
        if j0 < gcost:
            gcost = j0
            g[:] = x[i]
    vf2 = v_floor * v_floor
    for j in range(n_iter):
        w = w_max - (w_max - w_min) * j / n_iter
        for i in range(n):
            nv2 = 0.0
            for d in range(m):
                nv2 += v[i, d] * v[i, d]
            if nv2 < vf2:
                nv2 = vf2
            for d in range(m):
                a = c1
                b = c2
                if stochastic:
                    a = c1 * r12[j, 0, i, d]
                    b = c2 * r12[j, 1, i, d]
                vd = (w * v[i, d] + a * (pbest[i, d] - x[i, d]) + b * (g[d] - x[i, d])
                      + c3 * rc3[j, i, d] / nv2)
                vd = min(max(vd, -vmax[d]), vmax[d])
                v[i, d] = vd
                xd = x[i, d] + vd
                x[i, d] = min(max(xd, lo[d]), hi[d])
            jc = COST(ctx, x[i, 0], x[i, 1], x[i, 2], x[i, 3])
            if jc < pcost[i]:
                pcost[i] = jc
                pbest[i, :] = x[i]
                if jc < gcost:
                    gcost = jc
                    g[:] = x[i]
    return g, gcost


def make_search(cost_fn, cache: bool = False):
    """The swarm loop compiled around another jitted ``cost_fn(ctx, x0, x1, x2, x3) -> float``.

    Used by tests and benchmarks (e.g. a cost with a known minimum); same code as
    :func:`search_gain_increment`, with ``COST`` bound to ``cost_fn``.
    """
    import types
    glb = dict(_search.__globals__)
    glb['COST'] = cost_fn
    fn = types.FunctionType(_search.__code__, glb, 'search', _search.__defaults__)
    return njit(cache=cache)(fn)


#: The swarm loop on the real predictive cost (compiled once, cached on disk).
search_gain_increment = njit(cache=True)(_search)

#: layout of the packed float settings of :func:`pso_sample` (``OnlinePSO._pack``), after
#: the box ``lo``, ``hi``, ``v_max`` (4 each) and the gain bounds ``k2_lo``, ``k1_min``,
#: ``k1_max``, ``k2_max`` (2 each), ``rate_limit`` (4), ``margin``
SETTINGS = ('lam', 'dt', 'horizon', 'umax1', 'umax2', 'z_max', 'alpha', 'beta', 'gamma',
            'smoothness', 'c1', 'c2', 'c3', 'w_min', 'w_max', 'v_floor')
#: layout of the packed integer flags of :func:`pso_sample`
FLAGS = ('disc', 'pred', 'stochastic', 'include_zero', 'warm_start')
_K = 25                  # index of the first of SETTINGS in the packed vector


@njit(cache=True)
def pso_sample(block, st, fl, n, it, p, q, qd, ref, zp, theta, up, last_g, pbuf, own, pgain,
               pest, n_sub):
    """One sample of :meth:`OnlinePSO.update` in one compiled call (done step by step in
    Python, the bookkeeping and the argument passing cost as much as the swarm).

    ``block`` holds the sample's uniform random numbers (initial positions, velocities,
    ``r_j``, then ``r1``/``r2`` if stochastic); ``st`` the box, the gain bounds and the
    settings (layout: :data:`SETTINGS`), ``fl`` the flags of :data:`FLAGS`; ``n`` particles,
    ``it`` iterations. ``q``, ``qd``, ``zp``, ``up`` shape (2,), ``ref`` (3, 2), ``theta``
    (4,); ``last_g`` (4,) the last sample's ``G`` (overwritten with this one's). ``own`` > 0:
    the swarm's own delay predictor over ``own`` samples (``pbuf``: the memory of a
    :class:`~ulel_control.predictor.DelayPredictor`) predicts from the measured state, then
    takes ``up`` as the command sent. Returns a (9,) vector: ``G`` (4), the projected gains
    (4), ``J(G)``; the same bits as the steps done one by one.
    """
    lo = st[0:4]
    hi = st[4:8]
    vmax = st[8:12]
    k = st[_K:]
    x = np.empty((n, 4))
    v = np.empty((n, 4))
    for i in range(n):
        for d in range(4):
            x[i, d] = lo[d] + (hi[d] - lo[d]) * block[4 * i + d]
            v[i, d] = (block[4 * n + 4 * i + d] - 0.5) * vmax[d]
    rc3 = block[8 * n:8 * n + 4 * n * it].reshape((it, n, 4))
    stochastic = fl[2] != 0
    if stochastic:
        r12 = block[8 * n + 4 * n * it:8 * n + 12 * n * it].reshape((it, 2, n, 4))
    else:
        r12 = np.empty((0, 2, n, 4))
    if fl[3] != 0:
        for d in range(4):
            x[0, d] = 0.0
    if fl[4] != 0 and n > 1:
        for d in range(4):
            x[1, d] = min(max(last_g[d], lo[d]), hi[d])
    if own > 0:                 # the law's own prediction of the state at k + d
        pout = pbuf[0:10]
        ub = pbuf[10 + MEM_SIZE:10 + MEM_SIZE + 2 * own].reshape((own, 2))
        predict_into(pout, p, q, qd, ref, ub, own, pbuf[10:10 + MEM_SIZE], pgain, pest, zp,
                     k[1], n_sub)
        q = pout[0:2]
        qd = pout[2:4]
        ref = pout[4:10].reshape((3, 2))
        u1, u2 = up[0], up[1]
        push_command(ub, own, u1 if np.isfinite(u1) else 0.0, u2 if np.isfinite(u2) else 0.0)
    ctx = make_context(p, q[0], q[1], qd[0], qd[1], ref[0, 0], ref[0, 1], ref[1, 0],
                       ref[1, 1], ref[2, 0], ref[2, 1], zp[0], zp[1],
                       theta[0], theta[1], theta[2], theta[3], k[0], k[1], k[2], k[3], k[4],
                       k[5], k[6], k[7], k[8], up[0], up[1], k[9], fl[0], fl[1])
    g, j = search_gain_increment(ctx, x, v, rc3, r12, lo, hi, vmax, k[10], k[11], k[12],
                                 k[13], k[14], k[15], stochastic, it)
    res = np.empty(9)
    res[0:4] = g
    last_g[:] = g
    res[4:8] = _project(theta + g, theta, True, st[12:14], st[14:16], st[16:18],
                        st[18:20], st[20:24], st[24])
    res[8] = j
    return res


_ZERO2 = np.zeros(2)
_NO_BUF = np.zeros(10 + MEM_SIZE + 2)      # no predictor: a memory the kernel does not read


def _f64(a) -> np.ndarray:
    """``a`` as a C-contiguous float64 array (no copy when it is one already)."""
    return np.ascontiguousarray(a, dtype=np.float64)


@dataclass(frozen=True)
class PSOConfig:
    """Swarm settings (Table IV of the paper is unknown: every value is our choice)."""

    particles: int = 10
    iterations: int = 10
    c1: float = 0.6
    c2: float = 0.8
    c3: float = 8e-9
    w_min: float = 0.3
    w_max: float = 0.9
    v_floor: float = 1e-3
    v_max: tuple = (0.08, 0.08, 0.08, 0.08)
    search_box: tuple = (0.2, 0.2, 0.2, 0.2)
    stochastic_coefficients: bool = False
    include_zero: bool = True
    warm_start: bool = True
    alpha: float = 1.0
    beta: float = 1e-3
    gamma: float = 1e-4
    horizon: float = 0.004
    smoothness: float = 0.0
    prediction: str = 'nominal'

    def __post_init__(self):
        if not isinstance(self.particles, int) or not 1 <= self.particles <= 1000:
            raise ValueError(f'pso.particles: integer in [1, 1000] expected, got {self.particles!r}')
        if not isinstance(self.iterations, int) or not 0 <= self.iterations <= 1000:
            raise ValueError(f'pso.iterations: integer in [0, 1000] expected, '
                             f'got {self.iterations!r}')
        for k in ('c1', 'c2', 'c3', 'w_min', 'w_max', 'alpha', 'beta', 'gamma', 'smoothness'):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f'pso.{k}: must be a finite number >= 0, got {v!r}')
        if self.w_min > self.w_max:
            raise ValueError(f'pso.w_min: must be <= w_max ({self.w_max}), got {self.w_min}')
        for k in ('v_floor', 'horizon'):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'pso.{k}: must be a finite number > 0, got {v!r}')
        if self.prediction not in PREDICTIONS:
            raise ValueError(f'pso.prediction: must be one of {", ".join(PREDICTIONS)}, '
                             f'got {self.prediction!r}')
        for k in ('v_max', 'search_box'):
            a = np.asarray(getattr(self, k), dtype=float).reshape(-1)
            if a.size != 4 or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ValueError(f'pso.{k}: expected 4 positive finite numbers, '
                                 f'got {getattr(self, k)!r}')

    @classmethod
    def from_mapping(cls, values: dict, where: str = 'pso') -> 'PSOConfig':
        known = set(cls.__dataclass_fields__)
        kw = {}
        for k, v in values.items():
            if k not in known:
                raise ValueError(f'{where}.{k}: unknown PSO setting (known: '
                                 f'{", ".join(sorted(known))})')
            kw[k] = tuple(v) if isinstance(v, list) else v
        for k in ('c1', 'c2', 'c3', 'w_min', 'w_max', 'v_floor', 'alpha', 'beta', 'gamma',
                  'horizon', 'smoothness'):
            if k in kw and isinstance(kw[k], int) and not isinstance(kw[k], bool):
                kw[k] = float(kw[k])
        return cls(**kw)


@dataclass
class PSOResult:
    """Outcome of one sample's search."""

    gains: np.ndarray        # (4,) projected gains for the next sample
    increment: np.ndarray    # (4,) G, the swarm's best increment (before projection)
    cost: float              # J(G)
    iterations: int
    evaluations: int


class OnlinePSO:
    """The gain optimizer of one session.

    Parameters
    ----------
    config : PSOConfig
    nominal_p : ndarray, shape (N_PARAMS,)
        Nominal model parameter vector (``ModelParams.as_array()``).
    bounds : GainBounds
    lam, dt, torque_limit, z_max, discretization
        The controller's settings (the cost re-evaluates its law, with the same
        discretisation of the ``K1`` term).
    seed : int
    delay_samples, observer_gain, disturbance_estimate
        The controller's prediction over the command delay ``d``: the swarm runs its own
        :class:`~ulel_control.predictor.DelayPredictor` on the states and commands it is
        given (the same kernel, hence the same bits as the law's), and the cost starts from
        the state predicted at ``k + d``, so it scores ``S`` at ``k + 1 + d``, the first
        sample the candidate gains can still change. 0: no predictor. The search box, the
        velocity clamp and the gains' rate limit are ``bounds.delay_factor(d)`` times the
        configured ones (:meth:`~ulel_control.gains.GainBounds.rate`).
    """

    def __init__(self, config: PSOConfig, nominal_p: np.ndarray, bounds: GainBounds, *,
                 lam: float, dt: float, torque_limit, z_max: float, seed: int = 0,
                 discretization: str = 'explicit', delay_samples: int = 0,
                 observer_gain: float = 1.0, disturbance_estimate: str = 'observer'):
        self.config = config
        self.p = np.asarray(nominal_p, dtype=float)
        self.bounds = bounds
        self.lam = float(lam)
        self.dt = float(dt)
        self.torque_limit = np.asarray(torque_limit, dtype=float).reshape(2)
        self.z_max = float(z_max)
        self.disc = discretization_code(discretization)
        self.pred = prediction_code(config.prediction)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.hi = np.asarray(config.search_box, dtype=float).reshape(4)
        self.lo = -self.hi
        self.vmax = np.asarray(config.v_max, dtype=float).reshape(4)
        self.last_g = np.zeros(4)
        from ulel_control.predictor import DelayPredictor
        self.delay_samples = int(delay_samples)
        self.predictor = (DelayPredictor(self.p, self.delay_samples, self.dt, observer_gain,
                                         disturbance_estimate)
                          if self.delay_samples else None)
        self._observer = (float(observer_gain), disturbance_estimate)
        self._pack()

    def _pack(self) -> None:
        """What :func:`pso_sample` reads, packed once (``__init__``, :meth:`reconfigure`):
        box, gain bounds and float settings (:data:`SETTINGS`), flags (:data:`FLAGS`)."""
        c, b = self.config, self.bounds
        k1_min, k1_max, k2_max, _ = b._arr
        # the box is the rate limit (the swarm searches what can be applied): both, and the
        # velocity clamp with them, grow with the delay predicted over (GainBounds.rate)
        f = b.delay_factor(self.delay_samples)
        self._st = np.concatenate([
            self.lo * f, self.hi * f, self.vmax * f, b._k2_lo, k1_min, k1_max, k2_max,
            b.rate(self.delay_samples),
            [b.margin, self.lam, self.dt, c.horizon, self.torque_limit[0],
             self.torque_limit[1], self.z_max, c.alpha, c.beta, c.gamma, c.smoothness,
             c.c1, c.c2, c.c3, c.w_min, c.w_max, c.v_floor]]).astype(np.float64)
        self._fl = np.array([self.disc, self.pred, bool(c.stochastic_coefficients),
                             bool(c.include_zero), bool(c.warm_start)], dtype=np.int64)

    def follow_delay(self, delay: int, commands) -> None:
        """Predict over ``delay`` from the next :meth:`update` (the controller measured it
        from the plant's echo: :class:`~ulel_control.predictor.DelayDetector`); ``commands``
        are the last ``delay`` sent, oldest first, shape (delay, 2)."""
        from ulel_control.predictor import DelayPredictor
        self.predictor = DelayPredictor.following(self.predictor, self.p, int(delay), self.dt,
                                                  commands, *self._observer)
        self.delay_samples = int(delay)
        self._pack()                    # the box and the rate limit follow the delay

    def reconfigure(self, *, config: PSOConfig | None = None, bounds: GainBounds | None = None,
                    lam: float | None = None, torque_limit=None, z_max: float | None = None
                    ) -> None:
        """Run-time change of the given settings, from the next :meth:`update` (the
        caller holds whatever lock orders it with the search). ``config.prediction`` is
        fixed for a session; the search box and velocity clamp follow ``config``.

        Parameters
        ----------
        config : PSOConfig, optional
        bounds : GainBounds, optional
        lam : float, optional
            The controller's sliding-surface slope (1/s), > 0.
        torque_limit : array_like, shape (2,), optional
            The controller's saturation (N m).
        z_max : float, optional
            The controller's anti-windup bound (rad/s^2).
        """
        if config is not None and config.prediction != self.config.prediction:
            raise ValueError('pso.prediction: fixed while a session runs')
        if lam is not None and not (math.isfinite(lam) and lam > 0):
            raise ValueError(f'controller.lambda: must be > 0, got {lam!r}')
        if config is not None:
            self.config = config
            self.hi = np.asarray(config.search_box, dtype=float).reshape(4)
            self.lo = -self.hi
            self.vmax = np.asarray(config.v_max, dtype=float).reshape(4)
        if bounds is not None:
            self.bounds = bounds
        if lam is not None:
            self.lam = float(lam)
        if torque_limit is not None:
            self.torque_limit = np.asarray(torque_limit, dtype=float).reshape(2)
        if z_max is not None:
            self.z_max = float(z_max)
        self._pack()

    def update(self, theta, q, qd, ref, z_prev, u_now=None, predicted=None) -> PSOResult:
        """Gains for the next sample from the controller state of this one.

        Parameters
        ----------
        theta : array_like, shape (4,)
            Gains applied at this sample.
        q, qd : array_like, shape (2,)
            Measured state (rad, rad/s).
        ref : array_like, shape (3, 2)
            Reference ``q_d, q_d', q_d''`` at this sample.
        z_prev : array_like, shape (2,)
            Integral term before this sample's update.
        u_now : array_like, shape (2,), optional
            Torque commanded at this sample (N m), for the ``smoothness`` term and, with a
            delay, the predictor's buffer of commands sent (None: zero).
        predicted : tuple, optional
            With a delay: the controller's own prediction ``(q, q', ref)`` at ``k + d`` of
            this sample (``ControlOutput.predicted``, the same kernel on the same inputs:
            the batch loop hands it over instead of predicting twice). Without it the
            swarm's own predictor runs; give it always or never in one session.
        """
        cfg = self.config
        n, it = cfg.particles, cfg.iterations
        block = self.rng.random(8 * n + 4 * n * it * (3 if cfg.stochastic_coefficients else 1))
        f = _f64
        theta = f(theta).reshape(4)
        pr = self.predictor
        if predicted is not None and pr is not None:
            q, qd, ref = predicted
            pr = None
        up = _ZERO2 if u_now is None else f(u_now)
        if pr is None:
            r = pso_sample(block, self._st, self._fl, n, it, self.p, f(q), f(qd),
                           f(ref).reshape(3, 2), f(z_prev), theta, up, self.last_g, _NO_BUF,
                           0, 1.0, 0, 1)
        else:
            r = pso_sample(block, self._st, self._fl, n, it, self.p, f(q), f(qd),
                           f(ref).reshape(3, 2), f(z_prev), theta, up, self.last_g, pr.buf,
                           pr.delay, pr.gain, pr.est, pr.substeps)
        return PSOResult(gains=r[4:8], increment=r[0:4], cost=float(r[8]), iterations=it,
                         evaluations=n * (it + 1))
