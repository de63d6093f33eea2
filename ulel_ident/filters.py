"""Zero-phase Butterworth low-pass: :func:`butter` and :func:`filtfilt` (numpy and numba).

The same filters as ``scipy.signal.butter(order, wn)`` and ``scipy.signal.filtfilt(b, a, x,
axis=0)`` (odd extension of ``3 max(len(a), len(b))`` samples at each end, the initial
state of ``lfilter_zi`` scaled by the first sample, forward then backward), equal to them
to rounding (``test/test_identify.py`` compares them). They are written here because
importing ``scipy.signal`` costs more CPU than the whole identification of a 60 s session
(it imports ``scipy.stats``, ``scipy.interpolate`` and ``scipy.spatial``); the recursion
is compiled with numba (``cache=True``), which the model core loads anyway.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


def butter(order: int, wn: float):
    """Digital Butterworth low-pass of ``order`` with cut-off ``wn`` (fraction of the
    Nyquist frequency, in (0, 1)): ``(b, a)``, each of shape (order + 1,), ``a[0] = 1``.

    Analog prototype, pre-warped cut-off and the bilinear transform, as
    ``scipy.signal.butter``.
    """
    if not 0.0 < wn < 1.0:
        raise ValueError(f'butter: cut-off {wn!r} must be in (0, 1) of the Nyquist frequency')
    n = int(order)
    fs = 2.0
    warped = 2.0 * fs * math.tan(math.pi * wn / fs)
    m = np.arange(-n + 1, n, 2)
    p = -np.exp(1j * np.pi * m / (2 * n)) * warped        # analog poles at the cut-off
    k = warped ** n
    fs2 = 2.0 * fs
    pd = (fs2 + p) / (fs2 - p)                              # bilinear transform
    kd = k * np.real(1.0 / np.prod(fs2 - p))
    b = kd * np.real(np.poly(-np.ones(n)))
    a = np.real(np.poly(pd))
    return b / a[0], a / a[0]


def lfilter_zi(b, a) -> np.ndarray:
    """Steady-state initial state of the recursion for a unit step input, shape (order,)."""
    n = len(a)
    comp = np.zeros((n - 1, n - 1))
    comp[0, :] = -a[1:] / a[0]
    comp[1:, :-1] += np.eye(n - 2)
    return np.linalg.solve(np.eye(n - 1) - comp.T, b[1:] - a[1:] * b[0])


@njit(cache=True)
def _lfilter(b, a, x, zi):
    """Direct form II transposed along axis 0 of ``x`` (N, C); ``zi`` (order, C)."""
    n, c = x.shape
    m = len(b) - 1
    z = zi.copy()
    y = np.empty_like(x)
    for k in range(n):
        for j in range(c):
            xk = x[k, j]
            yk = b[0] * xk + z[0, j]
            for i in range(1, m):
                z[i - 1, j] = b[i] * xk + z[i, j] - a[i] * yk
            z[m - 1, j] = b[m] * xk - a[m] * yk
            y[k, j] = yk
    return y


def filtfilt(b, a, x, axis: int = 0) -> np.ndarray:
    """Zero-phase filtering of ``x`` along ``axis`` 0 (any trailing shape), as
    ``scipy.signal.filtfilt(b, a, x, axis=0)`` with its defaults.

    Raises
    ------
    ValueError
        ``axis`` other than 0, or ``x`` no longer than the edge extension.
    """
    if axis != 0:
        raise ValueError('filtfilt: only axis=0')
    x = np.asarray(x, dtype=float)
    shape = x.shape
    x2 = np.ascontiguousarray(x.reshape(shape[0], -1))
    pad = 3 * max(len(a), len(b))
    if shape[0] <= pad:
        raise ValueError(f'filtfilt: {shape[0]} samples, need more than {pad}')
    b = np.asarray(b, dtype=float)
    a = np.asarray(a, dtype=float)
    ext = np.concatenate([2.0 * x2[0] - x2[pad:0:-1], x2,
                          2.0 * x2[-1] - x2[-2:-(pad + 2):-1]])
    zi = lfilter_zi(b, a)[:, None]
    y = _lfilter(b, a, ext, zi * ext[0][None, :])
    y = _lfilter(b, a, np.ascontiguousarray(y[::-1]), zi * y[-1][None, :])[::-1]
    return y[pad:-pad].reshape(shape)
