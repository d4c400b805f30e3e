"""fdir.models: detectors and isolators behind one streaming interface.

A detector is built with keyword parameters and fed one estimate message (fdir.telemetry's
schema: per sensor innovations with valid, applied, residual, covariance; the excluded
sensors; the sample it answers) at a time through `update`, which returns a
`baseline.Decision`: per-sensor statistic, the failing sensors, the isolated one and the
threshold. It names itself with `model_version`. The diagnosis pipeline takes any of
`DETECTORS`; tests/test_detector_contract.py runs over all of them. The oracle
(oracle.py, perfect detection from the truth labels) is a detector for in-process runs only
and is deliberately not among them.
"""

from .baseline import InnovationChiSquare

DETECTORS = {"innovation-chi2": InnovationChiSquare}
ORACLE = "oracle"
IN_PROCESS_DETECTORS = tuple(sorted(DETECTORS)) + (ORACLE,)
"""What an in-process run (`fdir simulate --fdir`, service/loop.py) takes besides a bundle."""
