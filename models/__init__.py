"""fdir.models: detectors and isolators behind one streaming interface.

A detector is built with keyword parameters and fed one estimate message's `innovations`
(per sensor: valid, applied, residual, covariance) at a time through `update`, which returns
a `baseline.Decision`: per-sensor statistic, the failing sensors, the isolated one and the
threshold. It names itself with `model_version`. The diagnosis pipeline takes any of
`DETECTORS`; tests/test_detector_contract.py runs over all of them.
"""

from .baseline import InnovationChiSquare

DETECTORS = {"innovation-chi2": InnovationChiSquare}
