"""Regression innovation: how far the sensors depart from a linear model of their response to
the control torques (thesis 6.2, eq 6.4-6.8, after the dynamic mode decomposition with
control of Proctor, Brunton & Kutz, "Dynamic Mode Decomposition with Control", SIAM J. Appl.
Dyn. Syst. 15, 2016).

x_k is every sensor measurement at sample k (standardised with the nominal mean and standard
deviation learned at `fit`, so that channels in tesla and in rad/s weigh alike in SAVMA;
the draft mixes raw units), y_k the control torques commanded after sample k (wheels and
magnetorquers, `control_torque_nm`).

* Model (eq 6.6): x_{k+1} = A x_k + B y_k + c. A, B and the offset c are fitted together by
  least squares on nominal passes, [A B c] = X' [X; Y; 1]^+ with X' the samples one step
  later. The draft's eq 6.5 writes A = X X^+, which is the identity; the shifted X' is meant
  (eq 6.4). The offset c is not in the draft: the measurements have non-zero nominal means
  that a model through the origin would have to absorb into A.
* Prediction with correction (eq 6.7): x^_{k+1} = A x_k + B y_k + c + K e_k with K = 0.001,
  read as the draft writes it: the prediction starts from the measurement x_k (an
  observer propagating its own x^_k with so small a gain would drift away from the
  measurements), and e_k = x_k - x^_k is the innovation of the previous prediction.
* Innovation e_k = x_k - x^_k, per channel, zero where the channel's sensor has no valid
  reading at k or at k - 1: a reading that appears or vanishes (the sun sensor at an
  eclipse boundary) is not a departure from the dynamics. The first sample of a pass has
  no prediction and so a zero innovation.
* Moving innovation covariance (eq 6.8): V_k = (1/n) sum of e_i e_i^T over the last N
  samples i = k-N+1 .. k (the draft's bounds k-N .. k hold N+1 terms), n = min(k+1, N) at
  the start of a pass.
* SAVMA: the sum of the absolute values of V_k's entries (thesis 6.2.1).

Fitting each output channel uses only the pairs (k, k+1) at which its sensor has a valid
reading at both samples; a channel with fewer such pairs than regressors keeps a zero row,
that is, it is predicted at its nominal mean.
"""

from __future__ import annotations

import numba
import numpy as np


def control_torque_nm(wheel_torque_nm, magnetorquer_dipole_am2, magnetometer_T) -> np.ndarray:
    """(T, 6) control torques: the wheel torque N_w as commanded, and the magnetorquers'
    m x B with B the measured field (the only field a ground diagnosis has)."""
    wheel = np.asarray(wheel_torque_nm, dtype=float)
    dipole = np.asarray(magnetorquer_dipole_am2, dtype=float)
    return np.concatenate([wheel, np.cross(dipole, np.asarray(magnetometer_T, float))], axis=-1)


class RegressionInnovation:
    """`gain`: K of eq 6.7; `window`: N of eq 6.8."""

    def __init__(self, gain: float = 0.001, window: int = 30):
        self.gain = gain
        self.window = window

    def _check(self):
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")

    def fit(self, passes) -> "RegressionInnovation":
        """Least squares over nominal passes, each a tuple (X (T, n) measurements,
        Y (T, m) torques, valid (T, n) bool or None for all valid)."""
        self._check()
        triples = [(np.asarray(X, float), np.asarray(Y, float),
                    np.ones(np.shape(X), bool) if valid is None else np.asarray(valid, bool))
                   for X, Y, valid in passes]
        if not triples:
            raise ValueError("need at least one nominal pass")
        X_all = np.concatenate([t[0] for t in triples])
        V_all = np.concatenate([t[2] for t in triples])
        n = X_all.shape[1]
        self.mean_ = np.array([X_all[V_all[:, j], j].mean() if V_all[:, j].any() else 0.0
                               for j in range(n)])
        std = np.array([X_all[V_all[:, j], j].std() if V_all[:, j].any() else 0.0
                        for j in range(n)])
        self.scale_ = np.where(std > 0.0, std, 1.0)
        regressors, targets, pair_valid = [], [], []
        for X, Y, valid in triples:
            Z = self._standardise(X, valid)
            regressors.append(np.hstack([Z[:-1], Y[:-1], np.ones((len(Z) - 1, 1))]))
            targets.append(Z[1:])
            pair_valid.append(valid[:-1] & valid[1:])
        R, T, M = np.concatenate(regressors), np.concatenate(targets), np.concatenate(pair_valid)
        coefficients = np.zeros((R.shape[1], n))
        # one solve per distinct validity pattern (a sensor's channels share one)
        patterns, group = np.unique(M.T, axis=0, return_inverse=True)
        for pattern, columns in ((p, np.flatnonzero(group == g)) for g, p in enumerate(patterns)):
            if pattern.sum() > R.shape[1]:
                coefficients[:, columns] = np.linalg.lstsq(R[pattern], T[pattern][:, columns],
                                                           rcond=None)[0]
        self.A_ = coefficients[:n].T
        self.B_ = coefficients[n:-1].T
        self.c_ = coefficients[-1].copy()
        self.reset()
        return self

    def _standardise(self, X, valid) -> np.ndarray:
        """Standardised measurements; a channel without a valid reading is set to its nominal
        mean (0), a neutral regressor, rather than the wire's raw zeros."""
        return np.where(valid, (np.asarray(X, float) - self.mean_) / self.scale_, 0.0)

    def reset(self):
        """Start a new pass (or resume after a gap in the stream)."""
        n = self.A_.shape[0]
        self._ring = np.zeros((self.window, n))
        self._state = np.zeros(3, dtype=np.int64)  # samples in the ring, next slot, predicted
        self._prediction = np.zeros(n)  # x^_{k+1} from the last sample
        self._valid = np.zeros(n, dtype=bool)

    def update(self, x_measurements, y_torques, valid=None):
        """One sample: (innovation e_k (n,), SAVMA), in compiled code."""
        x, y = np.asarray(x_measurements, float), np.asarray(y_torques, float)
        valid = np.ones(x.shape, bool) if valid is None else np.asarray(valid, bool)
        n, m = self.B_.shape
        # the kernel does not check bounds: a wrong shape is refused before it runs
        if x.shape != (n,) or valid.shape != (n,) or y.shape != (m,):
            raise ValueError(f"one sample is {n} measurements, {n} valid flags and {m} "
                             f"torques, got {x.shape}, {valid.shape} and {y.shape}")
        e = np.empty(n)
        savma = _step(self.A_, self.B_, self.c_, self.mean_, self.scale_, self.gain, self._ring,
                      self._state, self._prediction, self._valid, x, y, valid, e)
        return e, savma

    def transform(self, X, Y, valid=None):
        """Batch over a pass: innovations (T, n) and SAVMA (T,)."""
        X, Y = np.asarray(X, float), np.asarray(Y, float)
        valid = np.ones(X.shape, bool) if valid is None else np.asarray(valid, bool)
        Z = self._standardise(X, valid)
        model = Z @ self.A_.T + Y @ self.B_.T + self.c_  # A x_k + B y_k + c, for k+1
        both = np.zeros_like(valid)
        both[1:] = valid[1:] & valid[:-1]
        innovations = np.zeros_like(Z)
        for k in range(1, len(Z)):
            innovations[k] = np.where(both[k], Z[k] - model[k - 1] - self.gain * innovations[k - 1],
                                      0.0)
        padded = np.concatenate([np.zeros((self.window - 1, Z.shape[1])), innovations])
        windows = np.lib.stride_tricks.sliding_window_view(padded, self.window, axis=0)
        counts = np.minimum(np.arange(1, len(Z) + 1), self.window)
        covariance = np.einsum("tiw,tjw->tij", windows, windows) / counts[:, None, None]
        return innovations, np.abs(covariance).sum(axis=(1, 2))

    def to_arrays(self) -> tuple[dict, dict]:
        """(JSON-able parameters, numpy arrays) of the fitted model; `from_arrays` inverts."""
        return ({"gain": self.gain, "window": self.window},
                {"mean": self.mean_, "scale": self.scale_, "A": self.A_, "B": self.B_,
                 "c": self.c_})

    @classmethod
    def from_arrays(cls, params: dict, arrays: dict) -> "RegressionInnovation":
        model = cls(gain=float(params["gain"]), window=int(params["window"]))
        model._check()
        model.mean_, model.scale_ = np.asarray(arrays["mean"]), np.asarray(arrays["scale"])
        model.A_, model.B_, model.c_ = (np.asarray(arrays[k]) for k in ("A", "B", "c"))
        n = model.A_.shape[0]
        if model.A_.shape != (n, n) or model.B_.ndim != 2 or model.B_.shape[0] != n or \
                model.c_.shape != (n,) or model.mean_.shape != (n,) or model.scale_.shape != (n,):
            raise ValueError("regression arrays do not fit together (A n x n, B n x m, c, mean "
                             "and scale n)")
        model.reset()
        return model


@numba.njit(cache=True, nogil=True)
def _step(A, B, c, mean, scale, gain, ring, state, prediction, last_valid, x, y, valid, e):
    """`RegressionInnovation.update` of one sample: its innovation into e, the prediction
    of the next sample and the ring of innovations (state: count, next slot, whether a
    prediction exists) updated; returns SAVMA. The products are numpy's (np.dot), the
    covariance summed by entry."""
    n = len(x)
    z = np.empty(n)
    for i in range(n):
        z[i] = (x[i] - mean[i]) / scale[i] if valid[i] else 0.0
    for i in range(n):
        e[i] = z[i] - prediction[i] if state[2] and valid[i] and last_valid[i] else 0.0
    prediction[:] = np.dot(A, z) + np.dot(B, y) + c + gain * e
    last_valid[:] = valid
    state[2] = 1
    window = ring.shape[0]
    ring[state[1]] = e
    state[1] = (state[1] + 1) % window
    state[0] = min(state[0] + 1, window)
    count = state[0]
    rows = ring[:count]
    covariance = np.dot(rows.T.copy(), rows) / count
    return _pairwise_sum(np.abs(covariance).ravel())


@numba.njit(cache=True, nogil=True)
def _pairwise_sum(a) -> float:
    """The sum of a (1-d), added in numpy's pairwise order (numpy/_core/src/umath/
    loops_utils.h.src, pairwise_sum: blocks of up to 128 in eight running sums, halves
    above that), so that SAVMA has the bits numpy's `sum` gives it."""
    n = len(a)
    if n < 8:
        total = 0.0
        for i in range(n):
            total += a[i]
        return total
    if n <= 128:
        r = a[:8].copy()
        i = 8
        while i < n - n % 8:
            for j in range(8):
                r[j] += a[i + j]
            i += 8
        total = (r[0] + r[1] + (r[2] + r[3])) + (r[4] + r[5] + (r[6] + r[7]))
        while i < n:
            total += a[i]
            i += 1
        return total
    half = n // 2
    half -= half % 8
    return _pairwise_sum(a[:half]) + _pairwise_sum(a[half:])
