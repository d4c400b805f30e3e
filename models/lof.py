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

With `window=N` the sample is also scored against the satellite's own previous N samples,
which follows the current neighbourhood rather than the training one; NaN until the window
holds more than k samples. With `reference=False` against the window only (the training set
then gives the standardisation). The window is a ring buffer with its pairwise distances and
each sample's k nearest others, kept from step to step by a compiled kernel (a new sample
joins the neighbour lists it is nearer than; only the lists that held the evicted sample
are searched again), so a step costs tens of microseconds; the batch `score` runs the same
kernel row after row and equals the stream exactly. It equals scikit-learn's LOF on the same
window except where distances tie exactly at the k-th neighbour (readings on a grid), where
which of the tied samples is kept depends on the stream's history.
"""

from __future__ import annotations

import functools

import numpy as np

from fdir.simulator._jit import bind, njit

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


@njit
def _k_nearest(distances, k, indices_out, distances_out):
    """The k smallest of `distances` (+inf where no point is) into the out arrays, in no
    particular order; returns the largest of them (the k-distance)."""
    worst, worst_at = -1.0, 0
    for j in range(k):
        indices_out[j] = j
        distances_out[j] = distances[j]
        if distances[j] > worst:
            worst, worst_at = distances[j], j
    for j in range(k, distances.shape[0]):
        if distances[j] < worst:
            indices_out[worst_at] = j
            distances_out[worst_at] = distances[j]
            worst, worst_at = _largest(distances_out)
    return worst


@njit
def _largest(values) -> tuple:
    worst, worst_at = -1.0, 0
    for m in range(values.shape[0]):
        if values[m] > worst:
            worst, worst_at = values[m], m
    return worst, worst_at


@njit
def _window_step(ring, pairwise, count, slot, z, k, ready, k_distance, neighbours,
                 neighbour_distance):
    """The LOF (eq 6.1-6.3) of z against the `count` samples of the ring (NaN unless
    count > k), then z stored in ring slot `slot` with its distances in `pairwise` (+inf on
    the diagonal and where no sample is). Returns (LOF, ready).

    Each ring sample's k nearest others (`neighbours`, their distances and the k-distance)
    are kept from step to step while `ready`: a new sample joins the lists it is nearer
    than, and only the samples that had the evicted one among their neighbours search the
    ring again (about k of them), rather than every sample at every step."""
    length, d = ring.shape
    to_ring = np.full(length, np.inf)
    for i in range(count):
        s = 0.0
        for j in range(d):
            diff = ring[i, j] - z[j]
            s += diff * diff
        to_ring[i] = np.sqrt(s)
    own = np.nan
    if count > k:
        if not ready:
            for i in range(count):
                k_distance[i] = _k_nearest(pairwise[i, :count], k, neighbours[i],
                                           neighbour_distance[i])
            ready = True
        nearest = np.empty(k, np.int64)
        near = np.empty(k)
        _k_nearest(to_ring[:count], k, nearest, near)
        reach = 0.0
        for m in range(k):
            reach += max(near[m], k_distance[nearest[m]])
        lrd_query = 1.0 / (reach / k + _LRD_EPSILON)
        lrd_sum = 0.0
        for m in range(k):
            o = nearest[m]
            reach = 0.0
            for n in range(k):
                reach += max(neighbour_distance[o, n], k_distance[neighbours[o, n]])
            lrd_sum += 1.0 / (reach / k + _LRD_EPSILON)
        own = lrd_sum / k / lrd_query
    evicting = count == length
    to_ring[slot] = np.inf
    ring[slot] = z
    pairwise[slot, :] = to_ring
    pairwise[:, slot] = to_ring
    if ready:
        members = length if evicting else count + 1
        for i in range(members):
            if i == slot:
                continue
            stale = False
            if evicting:
                for n in range(k):
                    if neighbours[i, n] == slot:
                        stale = True
            if stale:
                k_distance[i] = _k_nearest(pairwise[i, :members], k, neighbours[i],
                                           neighbour_distance[i])
            elif to_ring[i] < k_distance[i]:
                _, worst_at = _largest(neighbour_distance[i])
                neighbours[i, worst_at] = slot
                neighbour_distance[i, worst_at] = to_ring[i]
                k_distance[i] = _largest(neighbour_distance[i])[0]
        k_distance[slot] = _k_nearest(pairwise[slot, :members], k, neighbours[slot],
                                      neighbour_distance[slot])
    return own, ready


def _distances(points: np.ndarray, z: np.ndarray) -> np.ndarray:
    diff = points - z
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


@functools.cache
def _bound_step():
    """`_window_step` compiled once for its argument types, which are the same for every
    window (binding it took about 0.2 ms, at every reset)."""
    return bind(_window_step, np.zeros((2, 1)), np.zeros((2, 2)), 0, 0, np.zeros(1), 1, False,
                np.zeros(2), np.zeros((2, 1), dtype=np.int64), np.zeros((2, 1)))


class _Window:
    """The last `length` standardised samples, their pairwise distances and the kernel's work
    arrays; `push` scores a sample against them (NaN until they are more than k) and keeps it
    in place of the oldest."""

    def __init__(self, length: int, dimension: int, k: int):
        self.k, self.length = k, length
        self.ring = np.zeros((length, dimension))
        self.pairwise = np.full((length, length), np.inf)
        self.k_distance = np.empty(length)
        self.neighbours = np.zeros((length, k), dtype=np.int64)
        self.neighbour_distance = np.empty((length, k))
        self.count = self.next = 0
        self.ready = False

    def push(self, z: np.ndarray) -> float:
        own, self.ready = _bound_step()(self.ring, self.pairwise, self.count, self.next, z,
                                     self.k, self.ready, self.k_distance, self.neighbours,
                                     self.neighbour_distance)
        self.next = (self.next + 1) % self.length
        self.count = min(self.count + 1, self.length)
        return float(own)


class RollingLOF:
    """LOF of each measurement vector against a nominal reference, against the last `window`
    samples, or both.

    `k`: neighbours; `window`: length of the rolling window (None: reference only);
    `max_reference`: at most this many reference samples, evenly spaced through the
    training set, which bounds the cost of a query; `reference`: score against the
    reference (False needs a window: the training set then gives the standardisation only)."""

    def __init__(self, k: int = 20, window: int | None = None, max_reference: int = 4000,
                 reference: bool = True):
        self.k = k
        self.window = window
        self.max_reference = max_reference
        self.reference = reference

    def _check(self):
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")
        if self.window is not None and self.window <= self.k:
            raise ValueError(f"window must exceed k = {self.k}, got {self.window}")
        if not self.reference and self.window is None:
            raise ValueError("a LOF without its reference needs a window")

    def fit(self, X_nominal) -> "RollingLOF":
        """Learn the standardisation (the mean and standard deviation of X_nominal; a constant
        column is only centred) and, against the reference, every reference point's
        k-distance and LRD."""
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
        if self.reference:
            self.reference_ = (X - self.mean_) / self.scale_
            self.k_distance_, self.lrd_ = _density(*_knn(self.reference_, self.reference_,
                                                         self.k, exclude_self=True))
        self._prepare()
        return self

    def _prepare(self):
        if self.reference:
            self._reference_sq = np.einsum("ij,ij->i", self.reference_, self.reference_)
        self.reset()

    def reset(self):
        """Forget the rolling window (a new pass, a gap in the stream, a sensor's reading
        lost or back)."""
        if self.window is not None:
            self._window = _Window(self.window, len(self.mean_), self.k)

    def _standardise(self, X) -> np.ndarray:
        return (np.asarray(X, dtype=float) - self.mean_) / self.scale_

    def score_one(self, x):
        """LOF of one measurement vector against the reference, against the window (NaN
        until it holds more than k samples), or the pair (reference, window); x then joins
        the window."""
        z = self._standardise(x)
        if self.reference:
            nearest = np.argpartition(self._reference_sq - 2.0 * (self.reference_ @ z),
                                      self.k - 1)[:self.k]
            distances = _distances(self.reference_[nearest], z)
            reference = float(_lof(distances[None, :], nearest[None, :], self.k_distance_,
                                   self.lrd_)[0])
            if self.window is None:
                return reference
            return reference, self._window.push(z)
        return self._window.push(z)

    def score(self, X, restart=None):
        """Batch over a pass, from a fresh window: as `score_one` row after row, (T,) arrays;
        `restart` (T,) bool: the window is forgotten before these rows, as `reset` does."""
        Z = self._standardise(X)
        reference = None
        if self.reference:
            distances, indices = _knn(Z, self.reference_, self.k)
            reference = _lof(distances, indices, self.k_distance_, self.lrd_)
            if self.window is None:
                return reference
        restart = np.zeros(len(Z), bool) if restart is None else np.asarray(restart, bool)
        own = np.empty(len(Z))
        for t, z in enumerate(np.ascontiguousarray(Z)):
            if t == 0 or restart[t]:
                window = _Window(self.window, Z.shape[1], self.k)
            own[t] = window.push(z)
        return own if reference is None else (reference, own)

    def to_arrays(self) -> tuple[dict, dict]:
        """(JSON-able parameters, numpy arrays) of the fitted model; `from_arrays` inverts."""
        params = {"k": self.k, "window": self.window, "max_reference": self.max_reference}
        if not self.reference:  # left out when true, so that earlier bundles keep their version
            params["reference"] = False
        arrays = {"mean": self.mean_, "scale": self.scale_}
        if self.reference:
            arrays.update(reference=self.reference_, k_distance=self.k_distance_,
                          lrd=self.lrd_)
        return params, arrays

    @classmethod
    def from_arrays(cls, params: dict, arrays: dict) -> "RollingLOF":
        """A card written before `reference` existed scored against its reference."""
        model = cls(k=int(params["k"]), window=params["window"],
                    max_reference=int(params["max_reference"]),
                    reference=bool(params.get("reference", True)))
        model._check()
        model.mean_, model.scale_ = np.asarray(arrays["mean"]), np.asarray(arrays["scale"])
        d = model.mean_.shape[0] if model.mean_.ndim == 1 else -1
        fits = model.mean_.ndim == 1 and model.scale_.shape == (d,)
        if model.reference:
            model.reference_ = np.asarray(arrays["reference"])
            model.k_distance_ = np.asarray(arrays["k_distance"])
            model.lrd_ = np.asarray(arrays["lrd"])
            n = len(model.reference_)
            fits = fits and model.reference_.shape == (n, d) and n > model.k and \
                model.k_distance_.shape == (n,) and model.lrd_.shape == (n,)
        if not fits:
            raise ValueError("LOF arrays do not fit together (reference n x d, mean and scale "
                             "d, k_distance and lrd n, n > k)")
        model._prepare()
        return model
