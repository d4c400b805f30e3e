"""fdir.models: detectors and isolators (the innovation chi-square baseline here; learned
models in later issues) behind one streaming interface."""
