"""Rolling local outlier factor of the current measurement vector (thesis 6.1, eq 6.1-6.3;
Breunig, Kriegel, Ng & Sander, "LOF: Identifying Density-Based Local Outliers", SIGMOD 2000).

With d(p, o) the Euclidean distance of standardised vectors and N_k(p) the k nearest
neighbours of p:
* k-distance d_k(o): the distance from o to its k-th nearest neighbour;
* reachability distance (eq 6.1) reach_k(p, o) = max(d_k(o), d(p, o)). The draft writes
  max(d(p_o, p_i), d_k) without saying whose k-distance; Breunig et al. use the neighbour
  o's, and so does this module;
* local reachability density (eq 6.2) LRD_k(p) = 1 / mean over o in N_k(p) of reach_k(p, o),
  with 1e-10 added to the mean (as scikit-learn does) so duplicated points give a large finite
  density rather than a division by zero;
* LOF (eq 6.3) LOF_k(p) = mean over o in N_k(p) of LRD_k(o) / LRD_k(p).

The reference is a set of nominal samples learned at `fit`: their k-distances and LRDs
(among themselves, each point excluding itself) are computed there once, so scoring a new
sample costs one k-nearest-neighbour search over the reference. This is scikit-learn's
`LocalOutlierFactor(novelty=True)`, whose `-score_samples` it equals. Nominal samples score
about 1; the thesis calls a sample an outlier above 2. The draft's N_min is k here. Raw
measurement vectors depend on where the satellite is and on the season, so the reference
must cover the geometry it will meet: a reference from one stretch of orbit scores nominal
samples of another epoch far above 2.

With `window=N` the sample is also scored against the satellite's own previous N samples
(a ring buffer with its pairwise distances, one row of which changes per sample; the
window's k-distances and LRDs are recomputed from them at each sample), which follows the
current neighbourhood rather than the training one; NaN until the window holds more than k
samples.
"""

from __future__ import annotations

import numpy as np

_LRD_EPSILON = 1e-10
_BLOCK_ROWS = 512  # rows of a blocked distance computation: 512 x 4000 doubles is 16 MB


def _knn(queries: np.ndarray, points: np.ndarray, k: int, exclude_self: bool = False):
    """(distances, indices), each (len(queries), k), of the k nearest points to each query, in
    no particular order (LOF needs the set and its largest distance only). Candidates come
    from the expanded squared distance (one matrix product); the chosen ones' distances are
    then recomputed from the differences, which the expansion loses to cancellation."""
    points_sq = np.einsum("ij,ij->i", points, points)
    distances = np.empty((len(queries), k))
    indices = np.empty((len(queries), k), dtype=np.int64)
    for start in range(0, len(queries), _BLOCK_ROWS):
        block = queries[start:start + _BLOCK_ROWS]
        # the query's own squared norm is left out: it does not change the ranking of a row
        sq = points_sq[None, :] - 2.0 * block @ points.T
        if exclude_self:
            rows = np.arange(len(block))
            sq[rows, start + rows] = np.inf
        nearest = np.argpartition(sq, k - 1, axis=1)[:, :k]
        diff = points[nearest] - block[:, None, :]
        distances[start:start + len(block)] = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        indices[start:start + len(block)] = nearest
    return distances, indices


def _density(distances: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """k-distance and LRD (eq 6.2) of every point of a set, from each one's k nearest others."""
    k_distance = distances.max(axis=1)
    reach = np.maximum(distances, k_distance[indices])
    return k_distance, 1.0 / (reach.mean(axis=1) + _LRD_EPSILON)


def _lof(distances, indices, k_distance, lrd) -> np.ndarray:
    """eq 6.1-6.3 for queries with their k nearest points of a set of known density."""
    reach = np.maximum(distances, k_distance[indices])
    lrd_query = 1.0 / (reach.mean(axis=1) + _LRD_EPSILON)
    return lrd[indices].mean(axis=1) / lrd_query


def _window_lof(pairwise: np.ndarray, to_query: np.ndarray, k: int) -> float:
    """LOF of a query against a set given by its pairwise distances (+inf on the diagonal)
    and the query's distances to it."""
    indices = np.argpartition(pairwise, k - 1, axis=1)[:, :k]
    k_distance, lrd = _density(np.take_along_axis(pairwise, indices, axis=1), indices)
    nearest = np.argpartition(to_query, k - 1)[:k]
    return float(_lof(to_query[nearest][None, :], nearest[None, :], k_distance, lrd)[0])


def _distances(points: np.ndarray, z: np.ndarray) -> np.ndarray:
    diff = points - z
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


class RollingLOF:
    """LOF of each measurement vector against a nominal reference, and optionally against the
    last `window` samples.

    `k`: neighbours; `window`: length of the rolling window (None: reference only);
    `max_reference`: at most this many reference samples, evenly spaced through the
    training set, which bounds the cost of a query."""

    def __init__(self, k: int = 20, window: int | None = None, max_reference: int = 4000):
        self.k = k
        self.window = window
        self.max_reference = max_reference

    def _check(self):
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")
        if self.window is not None and self.window <= self.k:
            raise ValueError(f"window must exceed k = {self.k}, got {self.window}")

    def fit(self, X_nominal) -> "RollingLOF":
        """Learn the reference: standardise with its mean and standard deviation (a constant
        column is only centred), then every reference point's k-distance and LRD."""
        self._check()
        X = np.asarray(X_nominal, dtype=float)
        if X.ndim != 2 or not np.isfinite(X).all():
            raise ValueError("X_nominal must be a finite 2-D array (samples x features)")
        if len(X) > self.max_reference:
            X = X[np.linspace(0, len(X) - 1, self.max_reference).round().astype(int)]
        if len(X) <= self.k:
            raise ValueError(f"need more than k = {self.k} reference samples, got {len(X)}")
        self.mean_ = X.mean(axis=0)
        std = X.std(axis=0)
        self.scale_ = np.where(std > 0.0, std, 1.0)
        self.reference_ = (X - self.mean_) / self.scale_
        self.k_distance_, self.lrd_ = _density(*_knn(self.reference_, self.reference_, self.k,
                                                     exclude_self=True))
        self.reset()
        return self

    def reset(self):
        """Forget the rolling window (a new pass or a gap in the stream)."""
        self._reference_sq = np.einsum("ij,ij->i", self.reference_, self.reference_)
        if self.window is not None:
            self._ring = np.empty((self.window, self.reference_.shape[1]))
            self._pairwise = np.full((self.window, self.window), np.inf)  # between ring slots
            self._count = 0
            self._next = 0

    def _standardise(self, X) -> np.ndarray:
        return (np.asarray(X, dtype=float) - self.mean_) / self.scale_

    def score_one(self, x):
        """LOF of one measurement vector against the reference; with a window, the pair
        (reference LOF, window LOF), after which x joins the window."""
        z = self._standardise(x)
        nearest = np.argpartition(self._reference_sq - 2.0 * (self.reference_ @ z), self.k - 1)
        nearest = nearest[:self.k]
        distances = _distances(self.reference_[nearest], z)
        reference = float(_lof(distances[None, :], nearest[None, :], self.k_distance_,
                               self.lrd_)[0])
        if self.window is None:
            return reference
        count, slot = self._count, self._next  # slot: the oldest sample's once the ring is full
        to_ring = _distances(self._ring[:count], z)
        own = _window_lof(self._pairwise[:count, :count], to_ring, self.k) \
            if count > self.k else np.nan
        row = np.full(self.window, np.inf)
        row[:count] = to_ring
        row[slot] = np.inf
        self._ring[slot] = z
        self._pairwise[slot, :] = row
        self._pairwise[:, slot] = row
        self._next = (slot + 1) % self.window
        self._count = min(count + 1, self.window)
        return reference, own

    def score(self, X):
        """Batch over a pass: the reference LOF of every row (T,), and with a window also the
        window LOF of every row against the `window` rows before it, (T,) each."""
        Z = self._standardise(X)
        distances, indices = _knn(Z, self.reference_, self.k)
        reference = _lof(distances, indices, self.k_distance_, self.lrd_)
        if self.window is None:
            return reference
        own = np.full(len(Z), np.nan)
        for t in range(self.k + 1, len(Z)):
            points = Z[max(0, t - self.window):t]
            diff = points[:, None, :] - points[None, :, :]
            pairwise = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
            np.fill_diagonal(pairwise, np.inf)
            own[t] = _window_lof(pairwise, _distances(points, Z[t]), self.k)
        return reference, own

    def to_arrays(self) -> tuple[dict, dict]:
        """(JSON-able parameters, numpy arrays) of the fitted model; `from_arrays` inverts."""
        params = {"k": self.k, "window": self.window, "max_reference": self.max_reference}
        arrays = {"mean": self.mean_, "scale": self.scale_, "reference": self.reference_,
                  "k_distance": self.k_distance_, "lrd": self.lrd_}
        return params, arrays

    @classmethod
    def from_arrays(cls, params: dict, arrays: dict) -> "RollingLOF":
        model = cls(k=int(params["k"]), window=params["window"],
                    max_reference=int(params["max_reference"]))
        model._check()
        model.mean_, model.scale_ = np.asarray(arrays["mean"]), np.asarray(arrays["scale"])
        model.reference_ = np.asarray(arrays["reference"])
        model.k_distance_, model.lrd_ = np.asarray(arrays["k_distance"]), np.asarray(arrays["lrd"])
        n, d = model.reference_.shape
        if model.mean_.shape != (d,) or model.scale_.shape != (d,) or \
                model.k_distance_.shape != (n,) or model.lrd_.shape != (n,) or n <= model.k:
            raise ValueError("LOF arrays do not fit together (reference n x d, mean and scale "
                             "d, k_distance and lrd n, n > k)")
        model.reset()
        return model
