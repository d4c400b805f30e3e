"""A fitted scikit-learn isolation forest as plain arrays, scored in compiled code.

The score is Liu, Ting and Zhou's s(x, n) = 2^(-E[h(x)] / c(n)) (Isolation Forest, ICDM 2008,
eq. 1), computed as scikit-learn's `IsolationForest.score_samples` computes it (negated
there): each tree's leaf is found with the reading cast to float32, as its trees compare;
the leaf's path length is its depth plus c(samples in the leaf) - 1, summed over the trees
in their order and divided by n_trees c(max_samples). skl2onnx's graph of the same forest
took about 2 ms a row in onnxruntime (a tree ensemble operator per tree and the path-length
arithmetic around them); these arrays take microseconds, and equal scikit-learn's scores.
"""

from __future__ import annotations

import io

import numba
import numpy as np

_ARRAYS = ("feature", "threshold", "left", "right", "leaf_path", "roots")


@numba.njit(cache=True, nogil=True)
def _scores(X, feature, threshold, left, right, leaf_path, roots, denominator):
    out = np.empty(X.shape[0])
    for i in range(X.shape[0]):
        depth = 0.0
        for r in range(roots.shape[0]):
            node = roots[r]
            while left[node] != -1:
                if np.float64(np.float32(X[i, feature[node]])) <= threshold[node]:
                    node = left[node]
                else:
                    node = right[node]
            depth += leaf_path[node]
        out[i] = 2.0 ** (-(depth / denominator)) if denominator != 0 else 0.5
    return out


class IsolationTrees:
    """The trees of one fitted forest laid end to end: node arrays, each tree's root, and the
    denominator n_trees c(max_samples)."""

    def __init__(self, arrays: dict, denominator: float):
        self.arrays = {name: np.ascontiguousarray(arrays[name]) for name in _ARRAYS}
        self.denominator = float(denominator)
        n = len(self.arrays["feature"])
        for name in ("threshold", "left", "right", "leaf_path"):
            if len(self.arrays[name]) != n:
                raise ValueError(f"isolation trees: {name} has {len(self.arrays[name])} "
                                 f"nodes, feature {n}")
        feature = self.arrays["feature"]
        if len(feature) and feature.min() < 0:
            raise ValueError("isolation trees: a negative feature index")
        self.n_features = int(feature.max()) + 1 if len(feature) else 0
        for name in ("left", "right", "roots"):
            a = self.arrays[name]
            if len(a) and (a.max() >= n or a.min() < (-1 if name != "roots" else 0)):
                raise ValueError(f"isolation trees: {name} points outside the {n} nodes")

    @classmethod
    def of(cls, forest) -> "IsolationTrees":
        from sklearn.ensemble._iforest import _average_path_length

        parts = {name: [] for name in _ARRAYS}
        offset = 0
        for tree, depths, average in zip(forest.estimators_, forest._decision_path_lengths,
                                         forest._average_path_length_per_tree):
            t = tree.tree_
            inner = t.children_left != -1
            parts["feature"].append(np.where(inner, t.feature, 0))
            parts["threshold"].append(t.threshold)
            parts["left"].append(np.where(inner, t.children_left + offset, -1))
            parts["right"].append(np.where(inner, t.children_right + offset, -1))
            parts["leaf_path"].append(depths + average - 1.0)  # as score_samples adds them
            parts["roots"].append([offset])
            offset += t.node_count
        arrays = {name: np.concatenate(v).astype(np.float64 if name in
                                                 ("threshold", "leaf_path") else np.int64)
                  for name, v in parts.items()}
        denominator = len(forest.estimators_) * _average_path_length([forest._max_samples])[0]
        return cls(arrays, denominator)

    def score(self, X) -> np.ndarray:
        """s(x, n) of each row of X (n, features): scikit-learn's -score_samples."""
        a = self.arrays
        X = np.ascontiguousarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] < self.n_features:
            raise ValueError(f"isolation trees split on {self.n_features} features, got rows "
                             f"of shape {X.shape[1:]}")
        return _scores(X, a["feature"],
                       a["threshold"], a["left"], a["right"], a["leaf_path"], a["roots"],
                       self.denominator)

    def to_npz(self) -> bytes:
        buffer = io.BytesIO()
        np.savez(buffer, denominator=np.array(self.denominator), **self.arrays)
        return buffer.getvalue()

    @classmethod
    def from_npz(cls, data: bytes) -> "IsolationTrees":
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            missing = [name for name in (*_ARRAYS, "denominator") if name not in z.files]
            if missing:
                raise ValueError(f"isolation trees: no {', '.join(missing)} in the file")
            return cls({name: z[name] for name in _ARRAYS}, float(z["denominator"]))
