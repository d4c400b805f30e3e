"""ONNX export of the scikit-learn estimators (skl2onnx) and their inference through
onnxruntime, so that a bundle holds no pickle and the served model is the exported one.

ONNX tree and SVM operators compute in float32: inputs are cast to float32 on both sides of a
comparison (scikit-learn's trees do so themselves), and scores agree to float32 precision.
"""

from __future__ import annotations

import copy
import warnings

import numpy as np

_OPSET = 17


def to_onnx(estimator, n_features: int) -> bytes:
    """The serialised ONNX graph of a fitted estimator with one float input `X` (n, f);
    classifiers return probabilities as a tensor (no ZipMap). The same fitted estimator gives
    the same bytes."""
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType

    from .signed_log import register_onnx_converter

    register_onnx_converter()

    estimator = _without_bootstrap_indices(estimator)
    final = estimator.steps[-1][1] if hasattr(estimator, "steps") else estimator
    options = {id(final): {"zipmap": False}} if hasattr(final, "classes_") else None
    with warnings.catch_warnings():
        # the converter reads SVC's deprecated probA_/probB_ even without probabilities
        warnings.simplefilter("ignore", FutureWarning)
        # named, not skl2onnx's random graph name: the same model gives the same bytes
        model = convert_sklearn(estimator, name=type(final).__name__,
                                initial_types=[("X", FloatTensorType([None, n_features]))],
                                target_opset={"": _OPSET, "ai.onnx.ml": 3}, options=options)
    return model.SerializeToString()


def _without_bootstrap_indices(estimator):
    """The estimator, or for a bagged forest a shallow copy of it marked as not bootstrapped.
    skl2onnx walks a model's attributes with dir(), which evaluates a forest's
    `estimators_samples_`: every tree's bootstrap draw made again, weighted by the class
    weights (about 12 s per walk for 50 trees on 400 000 rows here, two walks a conversion).
    Unbootstrapped, the property is a range; the converter reads the fitted trees only, so the
    graph is the same (tested)."""
    if getattr(estimator, "bootstrap", False) and hasattr(estimator, "estimators_"):
        estimator = copy.copy(estimator)
        estimator.bootstrap = False
    return estimator


class OnnxModel:
    """An onnxruntime session over one exported graph; `run(X)` gives its outputs by name."""

    def __init__(self, serialized: bytes):
        import onnxruntime

        options = onnxruntime.SessionOptions()
        # one thread: the diagnosis scores one sample at a time beside other processes
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(serialized, options,
                                                    providers=["CPUExecutionProvider"])
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 2:
            raise ValueError("expected one 2-D input")
        self.n_features = inputs[0].shape[1]
        self.output_names = [o.name for o in self.session.get_outputs()]

    def run(self, X) -> dict:
        X = np.ascontiguousarray(X, dtype=np.float32)
        return dict(zip(self.output_names, self.session.run(None, {"X": X})))
