"""Prediction over the command delay: the state ``d`` samples ahead under the commands sent.

With a command delay of ``d`` samples (``controller.delay_samples``; the plant side's
``plant.command_delay_samples``, or the bridge's SYNC: 1) the torque computed from the state
``x_k`` first acts over sample ``k + d``; over samples ``k .. k + d - 1`` act the commands
``u_{k-d} .. u_{k-1}`` already sent. The law therefore acts on the predicted state
``x^_{k+d}`` (a Smith / Artstein reduction of the delayed loop): :func:`predict_ahead`
integrates the *nominal* model over ``d`` samples from the measured ``x_k`` with those
commands and a held acceleration disturbance estimate ``d^``, with the plant's own RK4
substeps (:func:`ulel_sim.integrate.rk4_sample`; the tanh dry friction is stiff, about
2700 1/s, and one Euler step is wrong near a velocity reversal). The reference at ``k + d``
is its second-order Taylor expansion from ``(q_d, q_d', q_d'')``, as in the PSO cost.

Disturbance estimate (``controller.disturbance_estimate``)
-------------------------------------------------------
``observer`` (default)  a residual-acceleration observer: the velocity predicted one sample
                        ahead at ``k - 1``, ``q^'_k``, is compared with the measured one,
                        ``d^_k = d^_{k-1} + L (q'_k - q^'_k) / h`` (``L``:
                        ``controller.observer_gain``; 1 = the whole residual of one sample).
``integral``            ``d^ = -z`` (the law's integral estimates ``-d`` in the closed loop).
                        Kept for comparison only: the commands already sent hold
                        ``u = M (b + K1 phi + z) + H``, so ``M^-1 (u - H) - z = b + K1 phi``:
                        the integral drops out of the prediction, which then ignores the
                        disturbance it is meant to carry (README: the sweep).

Following the actual delay (:class:`DelayDetector`, ``controller.follow_delay``)
-------------------------------------------------------------------------------
A law that predicts over the wrong delay is unstable: on the one-state reduced loop
``S_{k+1} = S_k - g S^`` with the deadbeat semi-implicit gain ``g = 1``, predicting one
sample on a plant with none gives ``z^2 + z - 1`` (a root at -1.62) and on a plant with two
a root of modulus 1.32. Both mismatches are stable only for ``g < 2/3`` (spectral radius
0.71 and 0.83 at ``g = 1/2``), where the matched loop's pole is ``1 - g``: a margin of one
sample costs the deadbeat convergence the goals need (a term over two samples was tried:
K1 at its bound more often when matched, and in the full loop the observer took the
misplaced command for a disturbance and the mismatch stayed unstable). So the law does not
try to be robust to it: it measures the delay. The plant side echoes the torque it applied over the previous sample
(``/joint_states`` effort; the plant core's return value in the batch loop); with a delay
of ``j`` samples that echo is the command sent ``j + 1`` samples ago. The detector scores
each ``j`` in :data:`DELAYS` by an exponentially forgotten mean of ``|echo - u_{k-1-j}|`` and
switches when another ``j`` fits at least :attr:`DelayDetector.RATIO` times better for
:attr:`DelayDetector.HOLD` samples in a row. An exact echo of the assumed delay scores 0,
so a matched loop never switches (``d = 0`` stays bit-identical); quantisation of the echo
(a drive's torque resolution) adds the same floor to every hypothesis and cannot make a
wrong one ten times better.

The PSO (:mod:`ulel_pso.pso`) runs its own :class:`DelayPredictor` on the same stream of
states and commands; both call :func:`predict_ahead`, so they predict the same bits.
``d = 0`` does not build a predictor at all: the law is bit-identical to the one without.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ulel_sim.integrate import DEFAULT_SUBSTEPS, rk4_sample

#: ``controller.disturbance_estimate`` names; the index is the kernel's code.
ESTIMATES = ('observer', 'integral')
#: delays (samples) the predictor covers
DELAYS = (0, 1, 2)
#: layout of the predictor memory: d^ (2), q^' one sample ahead (2), valid flag
MEM_SIZE = 5


@njit(cache=True)
def predict_ahead(p, q1, q2, qd1, qd2, ub, n, mem, gain, est, zp1, zp2, dt, n_sub):
    """Observer update, then ``n`` nominal samples from the measured state.

    Parameters
    ----------
    p : ndarray, shape (N_PARAMS,)
        Nominal model.
    q1, q2, qd1, qd2 : float
        Measured state at sample ``k`` (rad, rad/s).
    ub : ndarray, shape (>= n, 2)
        Commands (N m) to act over samples ``k .. k + n - 1``, oldest first.
    n : int
        Samples to predict (the delay ``d``).
    mem : ndarray, shape (MEM_SIZE,)
        Predictor memory (updated in place): ``d^`` (rad/s^2), the velocity predicted for
        this sample at the last one, and whether that prediction exists.
    gain : float
        Observer gain ``L``.
    est : int
        Estimate code (:data:`ESTIMATES`): 0 observer, 1 integral (``d^ = -z_prev``).
    zp1, zp2 : float
        The law's integral before this sample (rad/s^2).
    dt : float
        Sample time (s).
    n_sub : int
        RK4 substeps per sample.

    Returns
    -------
    tuple of float
        The predicted ``(q1, q2, qd1, qd2)`` at sample ``k + n``.
    """
    if est == 1:
        mem[0] = -zp1
        mem[1] = -zp2
    elif mem[4] != 0.0:
        mem[0] = mem[0] + gain * (qd1 - mem[2]) / dt
        mem[1] = mem[1] + gain * (qd2 - mem[3]) / dt
    a1, a2, b1, b2 = q1, q2, qd1, qd2
    for i in range(n):
        a1, a2, b1, b2 = rk4_sample(p, a1, a2, b1, b2, ub[i, 0], ub[i, 1], mem[0], mem[1],
                                    dt, n_sub)
        if i == 0:
            mem[2] = b1
            mem[3] = b2
    mem[4] = 1.0
    return a1, a2, b1, b2


@njit(cache=True)
def predict_into(out, p, q, qd, ref, ub, n, mem, gain, est, zp, dt, n_sub):
    """:func:`predict_ahead` on arrays, with the reference at ``k + n``: writes
    ``out[0:2]`` = q, ``out[2:4]`` = q', ``out[4:10]`` = the (3, 2) reference rows
    ``q_d, q_d', q_d''`` by their second-order Taylor expansion over ``n dt``."""
    a1, a2, b1, b2 = predict_ahead(p, q[0], q[1], qd[0], qd[1], ub, n, mem, gain, est,
                                   zp[0], zp[1], dt, n_sub)
    out[0], out[1], out[2], out[3] = a1, a2, b1, b2
    tau = n * dt
    for j in range(2):
        out[4 + j] = ref[0, j] + ref[1, j] * tau + 0.5 * ref[2, j] * tau * tau
        out[6 + j] = ref[1, j] + ref[2, j] * tau
        out[8 + j] = ref[2, j]


@njit(cache=True)
def push_command(ub, n, u1, u2):
    """Append the newest command to the buffer ``ub`` (oldest first, ``n`` entries)."""
    for i in range(n - 1):
        ub[i, 0] = ub[i + 1, 0]
        ub[i, 1] = ub[i + 1, 1]
    ub[n - 1, 0] = u1
    ub[n - 1, 1] = u2


def estimate_code(name: str) -> int:
    """Kernel code of a ``controller.disturbance_estimate`` name (``ValueError`` if unknown)."""
    if name not in ESTIMATES:
        raise ValueError(f'controller.disturbance_estimate: must be one of {ESTIMATES}, '
                         f'got {name!r}')
    return ESTIMATES.index(name)


#: layout of a :class:`DelayDetector`'s state vector: the last three commands sent, newest
#: first (6, N m), the score of each delay of :data:`DELAYS` (3), the samples in a row
#: another delay fitted better, the delay, the switches so far
DET_SIZE = 12
_DET_SCORE, _DET_RUN, _DET_DELAY, _DET_SWITCHES = 6, 9, 10, 11


@njit(cache=True)
def detector_observe(st, e1, e2, alpha, ratio, hold):
    """:meth:`DelayDetector.observe` on its state vector ``st`` (updated in place): score
    the echo ``(e1, e2)`` (N m) against the commands sent; returns the (possibly new)
    delay."""
    delay = int(st[_DET_DELAY])
    if not (np.isfinite(e1) and np.isfinite(e2)):
        return delay
    s0 = st[6] + alpha * (abs(e1 - st[0]) + abs(e2 - st[1]) - st[6])
    s1 = st[7] + alpha * (abs(e1 - st[2]) + abs(e2 - st[3]) - st[7])
    s2 = st[8] + alpha * (abs(e1 - st[4]) + abs(e2 - st[5]) - st[8])
    st[6] = s0
    st[7] = s1
    st[8] = s2
    cur = st[6 + delay]
    best = 0 if s0 <= s1 and s0 <= s2 else (1 if s1 <= s2 else 2)   # the first lowest
    if best != delay and st[6 + best] * ratio < cur:
        st[_DET_RUN] += 1.0
        if st[_DET_RUN] >= hold:
            st[_DET_DELAY] = best
            st[_DET_RUN] = 0.0
            st[_DET_SWITCHES] += 1.0
            return best
    else:
        st[_DET_RUN] = 0.0
    return delay


@njit(cache=True)
def detector_push(st, u1, u2):
    """:meth:`DelayDetector.push` on its state vector: the command sent at this sample
    (non-finite counts as zero, as the plant does)."""
    st[4] = st[2]
    st[5] = st[3]
    st[2] = st[0]
    st[3] = st[1]
    st[0] = u1 if np.isfinite(u1) else 0.0
    st[1] = u2 if np.isfinite(u2) else 0.0


class DelayDetector:
    """The command delay the plant applies, from its echo of the applied torque.

    Call :meth:`observe` once per sample with the echo (the torque applied over the previous
    sample, N m, shape (2,)) *before* the law's step, and :meth:`push` with the command sent
    after it. :attr:`delay` is the delay that fits (it starts at the assumed one). The state
    is one vector (:data:`DET_SIZE`) that compiled kernels update in place, so the law's
    step can score and push in the same compiled call as the law
    (:func:`ulel_control.st_smc.st_smc_detect`): O(1) work per sample.

    Parameters
    ----------
    delay : int
        The assumed delay (samples) in :data:`DELAYS`.
    hold : int
        Samples in a row another delay must fit :attr:`RATIO` times better before it is
        taken (:attr:`HOLD` in lockstep; in real time a command that missed its SYNC makes
        one sample look like one more delay, so the node asks for :attr:`HOLD_REALTIME`).
    """

    #: forgetting factor of the scores (per sample)
    ALPHA = 0.2
    #: a delay is taken when its score is this many times below the current one's
    RATIO = 10.0
    #: ... for this many samples in a row (lockstep, batch)
    HOLD = 3
    #: ... in real time (0.2 s at 250 Hz: longer than a spell of late commands)
    HOLD_REALTIME = 50

    def __init__(self, delay: int, hold: int = HOLD):
        self.hold = int(hold)
        self.state = np.zeros(DET_SIZE)
        self.state[_DET_DELAY] = int(delay)

    @property
    def delay(self) -> int:
        """The delay (samples) that fits the echo so far."""
        return int(self.state[_DET_DELAY])

    def assume(self, delay: int) -> None:
        """Take ``delay`` as the current one (told, not measured: the plant side declared
        it); the history of commands and the scores stay."""
        self.state[_DET_DELAY] = int(delay)
        self.state[_DET_RUN] = 0

    @property
    def run(self) -> int:
        """Samples in a row another delay has fitted :attr:`RATIO` times better."""
        return int(self.state[_DET_RUN])

    @property
    def switches(self) -> int:
        """How often the delay followed changed."""
        return int(self.state[_DET_SWITCHES])

    @property
    def hist(self) -> np.ndarray:
        """The last commands sent, newest first, shape (3, 2) (N m)."""
        return self.state[0:6].reshape(3, 2).copy()

    @property
    def score(self) -> np.ndarray:
        """The score of each delay of :data:`DELAYS` (a forgetting mean of the echo's misfit)."""
        return self.state[_DET_SCORE:_DET_SCORE + 3].copy()

    def observe(self, echo) -> int:
        """Score the echo against the commands sent; returns the (possibly new) delay."""
        return detector_observe(self.state, float(echo[0]), float(echo[1]), self.ALPHA,
                                self.RATIO, self.hold)

    def push(self, u) -> None:
        """The command sent at this sample (non-finite counts as zero, as the plant does)."""
        detector_push(self.state, float(u[0]), float(u[1]))

    def replace_last(self, u) -> None:
        """Replace the command of this sample (the node sent another one)."""
        u1, u2 = float(u[0]), float(u[1])
        self.state[0] = u1 if math.isfinite(u1) else 0.0
        self.state[1] = u2 if math.isfinite(u2) else 0.0

    def commands(self, n: int) -> np.ndarray:
        """The last ``n`` commands sent, oldest first, shape (n, 2)."""
        return self.state[0:2 * n].reshape(n, 2)[::-1].copy()


class DelayPredictor:
    """The state ``d`` samples ahead for one stream of (state, command) samples.

    Parameters
    ----------
    nominal_p : ndarray, shape (N_PARAMS,)
        Nominal model (``ModelParams.as_array()``).
    delay : int
        ``d`` in :data:`DELAYS`, >= 1 (0 needs no predictor).
    dt : float
        Sample time (s).
    gain : float
        Observer gain ``L`` in (0, 1].
    estimate : {'observer', 'integral'}
    substeps : int
        RK4 substeps per sample (the plant's).
    """

    def __init__(self, nominal_p, delay: int, dt: float, gain: float = 1.0,
                 estimate: str = 'observer', substeps: int = DEFAULT_SUBSTEPS):
        if isinstance(delay, bool) or delay not in DELAYS[1:]:
            raise ValueError(f'controller.delay_samples: the predictor needs 1 or 2, '
                             f'got {delay!r}')
        if not (math.isfinite(gain) and 0.0 < gain <= 1.0):
            raise ValueError(f'controller.observer_gain: must be in (0, 1], got {gain!r}')
        self.p = np.asarray(nominal_p, dtype=np.float64)
        self.delay = int(delay)
        self.dt = float(dt)
        self.gain = float(gain)
        self.est = estimate_code(estimate)
        self.substeps = int(substeps)
        # one buffer (the swarm's compiled sample takes it as one argument): the output
        # (10), the memory (MEM_SIZE), the commands sent (delay, 2; the plant applies zero
        # before the first)
        self.buf = np.zeros(10 + MEM_SIZE + 2 * self.delay)
        self._out = self.buf[0:10]
        self.mem = self.buf[10:10 + MEM_SIZE]
        self.ub = self.buf[10 + MEM_SIZE:].reshape(self.delay, 2)
        self._q, self._qd = self._out[0:2], self._out[2:4]
        self._ref = self._out[4:10].reshape(3, 2)

    @property
    def disturbance(self) -> np.ndarray:
        """The estimate ``d^`` used by the last prediction (rad/s^2), shape (2,)."""
        return self.mem[:2].copy()

    def predict(self, q, qd, ref, z_prev):
        """Predicted ``(q, q', ref)`` at ``k + d`` from the measured state at ``k``.

        ``q``, ``qd``, ``z_prev`` shape (2,), ``ref`` (3, 2) rows ``q_d, q_d', q_d''``;
        returns views of arrays of shapes (2,), (2,), (3, 2) that the next call
        overwrites. Call once per sample, then :meth:`push` with the command sent.
        """
        predict_into(self._out, self.p, np.asarray(q, dtype=np.float64),
                     np.asarray(qd, dtype=np.float64), np.asarray(ref, dtype=np.float64),
                     self.ub, self.delay, self.mem, self.gain, self.est,
                     np.asarray(z_prev, dtype=np.float64), self.dt, self.substeps)
        return self._q, self._qd, self._ref

    def push(self, u) -> None:
        """The command sent at this sample (N m, shape (2,)); non-finite counts as zero
        (what the plant's last line applies)."""
        u1, u2 = float(u[0]), float(u[1])
        if self.delay == 1:
            self.ub[0, 0] = u1 if math.isfinite(u1) else 0.0
            self.ub[0, 1] = u2 if math.isfinite(u2) else 0.0
            return
        push_command(self.ub, self.delay, u1 if math.isfinite(u1) else 0.0,
                     u2 if math.isfinite(u2) else 0.0)

    def replace_last(self, u) -> None:
        """Replace the command of this sample (the node sent another one: zero on a stop)."""
        self.ub[self.delay - 1] = [float(x) if math.isfinite(float(x)) else 0.0 for x in u]

    @classmethod
    def following(cls, old: 'DelayPredictor | None', nominal_p, delay: int, dt: float,
                  commands, gain: float = 1.0, estimate: str = 'observer',
                  substeps: int = DEFAULT_SUBSTEPS) -> 'DelayPredictor | None':
        """The predictor for a newly detected ``delay`` (None for 0), holding ``commands``
        (the last ``delay`` sent, oldest first); the disturbance estimate starts again from
        zero (under the wrong delay the observer took the misplaced command for one)."""
        if delay == 0:
            return None
        if old is not None:
            gain, est, substeps = old.gain, ESTIMATES[old.est], old.substeps
        else:
            est = estimate
        new = cls(nominal_p, delay, dt, gain, est, substeps)
        new.ub[:] = np.asarray(commands, dtype=np.float64).reshape(delay, 2)
        return new

    def reset(self) -> None:
        """Forget the commands and the estimate (a new session)."""
        self.ub[:] = 0.0
        self.mem[:] = 0.0
