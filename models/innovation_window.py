"""Windowed consistency tests of the EKF's innovations, per sensor (not in the thesis): over the
readings of the last W steps,

* the mean NIS, (1/n) sum_k e_k^T S_k^-1 e_k, which smooths the one-step NIS of models/nis.py
  so that a moderate, lasting excess stands out of the χ² noise (Bar-Shalom, Li &
  Kirubarajan, Estimation with Applications to Tracking and Navigation, 5.4.2: the
  time-average NIS test);
* the mean-innovation statistic, (sum_k e_k)^T (sum_k S_k)^-1 (sum_k e_k), which equals
  n * ebar^T Sbar^-1 ebar with the window's mean innovation ebar and mean covariance Sbar:
  the χ² test of a zero-mean innovation (ibid., the time-average innovation test). Noise
  averages out of ebar while a bias does not, so a small lasting bias (a magnetometer turned
  by a few degrees, the panel current's field) that hides in the NIS noise grows with n here.

Under a consistent filter with white innovations the first is about 1 (χ²_3n / n / 3 times 3)
and the second about χ²_3 (mean 3); both are 0 with no reading in the window, and capped at
`CAP` (a covariance sum whose determinant is not positive gives CAP, as the baseline's NIS is
infinite there).

`update` is the streaming form (ring buffers of the last W steps, bounded state), `transform`
the batch form over a pass's arrays; row k of one equals row k of the other (summation order
aside).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fdir.telemetry import SENSORS

from .baseline import InnovationChiSquare

CAP = 1e6


def _inverse_quadratic(v: np.ndarray, S: np.ndarray) -> np.ndarray:
    """v^T S^-1 v for stacks v (..., 3), S (..., 3, 3) (symmetric), by the adjugate: the
    baseline's closed form (`InnovationChiSquare.nis`) over arrays, CAP where the determinant
    is not positive (the baseline's infinity) or the result not finite."""
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    d, e, f = S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]
    adj = np.stack([np.stack([d * f - e * e, c * e - b * f, b * e - c * d], -1),
                    np.stack([c * e - b * f, a * f - c * c, b * c - a * e], -1),
                    np.stack([b * e - c * d, b * c - a * e, a * d - b * b], -1)], -2)
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        q = np.einsum("...i,...ij,...j->...", v, adj, v) / det
    return np.where((det > 0) & np.isfinite(q), np.minimum(np.maximum(q, 0.0), CAP), CAP)


def _mean_nis(n, nis_sum) -> np.ndarray:
    """The window's mean NIS from its reading count and NIS sum; 0 without a reading."""
    return np.where(n > 0, np.minimum(nis_sum / np.maximum(n, 1), CAP), 0.0)


def _mean_innovation(n, e_sum, S_sum) -> np.ndarray:
    """(sum e)^T (sum S)^-1 (sum e) from the window's sums; 0 without a reading."""
    has = n > 0
    S_sum = np.where(has[..., None, None], S_sum, np.broadcast_to(np.eye(3), S_sum.shape))
    return np.where(has, _inverse_quadratic(e_sum, S_sum), 0.0)


def _window_sums(x: np.ndarray, window: int) -> np.ndarray:
    """Row t: the sum of rows max(0, t - window + 1) .. t of x (T, m, ...), added in that
    order, in compiled code a fifth of numpy's time on a pass. For rows of two values or more
    (transform's: a value or more a sensor) those are the bits numpy's sum over a sliding
    window view of the zero-padded rows gives (tested), which the bundles were trained on;
    numpy sums a single column pairwise instead."""
    x = np.asarray(x, dtype=float)
    rows = np.ascontiguousarray(x.reshape(len(x), math.prod(x.shape[1:])))
    return _ordered_window_sums(rows, window).reshape(x.shape)


# the baseline's own closed form compiled, so that the window's one-step NIS is the
# baseline's to the bit (+inf where the determinant is not positive)
nis_one = numba.njit(cache=True, nogil=True)(InnovationChiSquare.nis)


@numba.njit(cache=True, nogil=True)
def capped(q) -> float:
    """A one-step NIS as the window holds it: CAP where it is not finite, else within
    [0, CAP]."""
    if not np.isfinite(q):
        return CAP
    return min(max(q, 0.0), CAP)


@numba.njit(cache=True, nogil=True)
def _push(nis_ring, nis_n, e_ring, S_ring, e_n, k, e, S, valid, nis, out):
    """One step into the rings (slot k mod each window), its one-step NIS into nis, then the
    windows' statistics into out: the sums run over the ring's rows in order, as numpy's
    sum over axis 0 adds them."""
    m_count = e.shape[0]
    i, j = k % nis_ring.shape[0], k % e_ring.shape[0]
    nis_ring[i] = 0.0
    nis_n[i] = 0.0
    e_ring[j] = 0.0
    S_ring[j] = 0.0
    e_n[j] = 0.0
    for m in range(m_count):
        nis[m] = np.nan
        if valid[m]:
            nis[m] = nis_one(e[m], S[m])
            e_ring[j, m] = e[m]
            S_ring[j, m] = S[m]
            nis_ring[i, m] = capped(nis[m])
            nis_n[i, m] = 1.0
            e_n[j, m] = 1.0
    e_sum, S_sum = np.zeros(3), np.zeros((3, 3))
    for m in range(m_count):
        n, total = 0.0, 0.0
        for r in range(nis_ring.shape[0]):
            n += nis_n[r, m]
            total += nis_ring[r, m]
        out[m] = min(total / n, CAP) if n > 0 else 0.0
        n = 0.0
        e_sum[:] = 0.0
        S_sum[:] = 0.0
        for r in range(e_ring.shape[0]):
            n += e_n[r, m]
            for a in range(3):
                e_sum[a] += e_ring[r, m, a]
                for b in range(3):
                    S_sum[a, b] += S_ring[r, m, a, b]
        out[m_count + m] = capped(nis_one(e_sum, S_sum)) if n > 0 else 0.0


@numba.njit(cache=True, nogil=True)
def _ordered_window_sums(x, window):
    rows, width = x.shape
    out = np.empty((rows, width))
    total = np.empty(width)
    for t in range(rows):
        total[:] = 0.0
        for k in range(max(0, t - window + 1), t + 1):
            for j in range(width):
                total[j] += x[k, j]
        out[t] = total
    return out


class InnovationWindow:
    """Per sensor (fdir.telemetry.SENSORS order): the mean NIS over the last `nis_window`
    steps and the mean-innovation statistic over the last `bias_window` steps."""

    def __init__(self, nis_window: int = 10, bias_window: int = 60):
        if nis_window < 1 or bias_window < 1:
            raise ValueError("the windows must hold at least one step")
        self.nis_window = nis_window
        self.bias_window = bias_window
        self.reset()

    def reset(self):
        m = len(SENSORS)
        self._nis = np.zeros((self.nis_window, m))
        self._nis_n = np.zeros((self.nis_window, m))
        self._e = np.zeros((self.bias_window, m, 3))
        self._S = np.zeros((self.bias_window, m, 3, 3))
        self._e_n = np.zeros((self.bias_window, m))
        self._k = 0

    @staticmethod
    def _inputs(residual, covariance, valid):
        """The batch form's arrays: readings zeroed where not valid, and their NIS."""
        valid = np.asarray(valid, bool)
        e = np.where(valid[..., None], np.nan_to_num(np.asarray(residual, float)), 0.0)
        S = np.where(valid[..., None, None], np.nan_to_num(np.asarray(covariance, float)), 0.0)
        nis = np.where(valid, _inverse_quadratic(e, np.where(valid[..., None, None], S,
                                                             np.eye(3))), 0.0)
        return e, S, nis, valid.astype(float)

    def update(self, residual, covariance, valid) -> tuple[np.ndarray, np.ndarray]:
        """(mean NIS (4,), mean-innovation statistic (4,)) after one step's residuals (4, 3),
        covariances (4, 3, 3) and valid flags (4,); residual[m] and covariance[m] are read
        only where valid[m]."""
        valid = np.asarray(valid, bool)
        e, S = np.zeros((len(SENSORS), 3)), np.zeros((len(SENSORS), 3, 3))
        e[valid] = np.asarray(residual, float)[valid]
        S[valid] = np.asarray(covariance, float)[valid]
        _, out = self.push(e, S, valid)
        return out[:len(SENSORS)], out[len(SENSORS):]

    def push(self, e: np.ndarray, S: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray,
                                                                               np.ndarray]:
        """`update` over arrays, in compiled code: residuals (4, 3), covariances (4, 3, 3)
        and valid flags (4,) bool. Returns (each sensor's one-step NIS (4,), NaN without a
        reading and +inf where S is not positive definite; the mean NIS then the
        mean-innovation statistic of each sensor (8,))."""
        m = len(SENSORS)
        # the kernel does not check bounds: a wrong shape is refused before it runs
        if np.shape(e) != (m, 3) or np.shape(S) != (m, 3, 3) or np.shape(valid) != (m,):
            raise ValueError(f"one step is ({m}, 3) residuals, ({m}, 3, 3) covariances and "
                             f"{m} valid flags, got {np.shape(e)}, {np.shape(S)} and "
                             f"{np.shape(valid)}")
        nis, out = np.empty(m), np.empty(2 * m)
        _push(self._nis, self._nis_n, self._e, self._S, self._e_n, self._k, e, S, valid, nis,
              out)
        self._k += 1
        return nis, out

    def transform(self, residual, covariance, valid) -> tuple[np.ndarray, np.ndarray]:
        """(mean NIS (T, 4), mean-innovation statistic (T, 4)) over a pass: residuals
        (T, 4, 3), covariances (T, 4, 3, 3), valid flags (T, 4)."""
        e, S, nis, n = self._inputs(residual, covariance, valid)
        return (_mean_nis(_window_sums(n, self.nis_window), _window_sums(nis, self.nis_window)),
                _mean_innovation(_window_sums(n, self.bias_window),
                                 _window_sums(e, self.bias_window),
                                 _window_sums(S, self.bias_window)))
