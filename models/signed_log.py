"""The signed logarithm y = sign(x) ln(1 + |x|), feature by feature, as a scikit-learn
transformer with its own ONNX converter, so that a pipeline holding it exports as one graph.

Why the SVM needs it: the feature table's columns are heavy-tailed (an LOF of 1 when nominal and
10 during the dipole, a SAVMA of 0.04 and 168, an NIS of 1 and thousands). Standardised as
they are, nominal samples crowd near the mean and a held-out anomaly often lies beyond every
training sample; an RBF kernel (thesis eq 8.10) is then near zero at all support vectors and
the decision function falls back to its intercept, which class weighting leaves on the nominal
side: the SVM missed every sun-reflection event in the loop. The logarithm keeps the order of
the values and brings those extremes back among the training anomalies (Box & Cox 1964 for
variance-stabilising transforms; the signed form is John & Draper's 1980 modulus transform at
lambda = 0)."""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin


class SignedLog(TransformerMixin, BaseEstimator):
    """sign(x) ln(1 + |x|) of every entry; nothing is learned (`fit` records the width)."""

    def fit(self, X, y=None):
        self.n_features_in_ = np.asarray(X).shape[1]
        return self

    def transform(self, X):
        X = np.asarray(X, dtype=float)
        return np.sign(X) * np.log1p(np.abs(X))


def _shape(operator):
    from skl2onnx.common.data_types import FloatTensorType

    # as wide as its input: the transform is entry by entry
    operator.outputs[0].type = FloatTensorType(list(operator.inputs[0].type.shape))


def _convert(scope, operator, container):
    """ln(1 + a) as Kahan computes it in float32 (Goldberg 1991, "What every computer
    scientist should know about floating-point arithmetic", theorem 4, proved there for
    0 <= a < 3/4 and accurate above it, where ln(1 + a) loses nothing): with u = 1 + a
    rounded, ln(u) a / (u - 1), or a where u rounds to 1. ln(1 + a) itself loses the whole of
    a column of values near 1e-13 (a regression innovation), which the scaler after it then
    magnifies. The quotient is formed before the product so that it cannot overflow, and a is
    clipped to float32's largest: an input beyond it (a float64 cast to float32, or an
    infinity) gives ln(FLT_MAX), 88.7, rather than inf or NaN."""
    from skl2onnx.algebra.onnx_ops import (OnnxAbs, OnnxAdd, OnnxDiv, OnnxEqual, OnnxLog,
                                           OnnxMin, OnnxMul, OnnxSign, OnnxSub, OnnxWhere)

    opv = container.target_opset
    one = np.array([1], np.float32)
    x = operator.inputs[0]
    a = OnnxMin(OnnxAbs(x, op_version=opv), np.array([np.finfo(np.float32).max], np.float32),
                op_version=opv)
    u = OnnxAdd(a, one, op_version=opv)
    # where u = 1 the quotient is 0/0, not selected
    kahan = OnnxMul(OnnxLog(u, op_version=opv),
                    OnnxDiv(a, OnnxSub(u, one, op_version=opv), op_version=opv),
                    op_version=opv)
    magnitude = OnnxWhere(OnnxEqual(u, one, op_version=opv), a, kahan, op_version=opv)
    y = OnnxMul(OnnxSign(x, op_version=opv), magnitude, op_version=opv,
                output_names=operator.outputs[:1])
    y.add_to(scope, container)


def register_onnx_converter() -> None:
    """Teach skl2onnx the transformer (idempotent)."""
    from skl2onnx import update_registered_converter

    update_registered_converter(SignedLog, "FdirSignedLog", _shape, _convert, overwrite=True)
