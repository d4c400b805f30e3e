"""FDIR for small-satellite ADCS: the wire contract every process shares (telemetry.py,
streams.py); the simulator, models, service and API are its subpackages."""

import logging

# A library logs and leaves the printing to whoever configures logging: the processes do
# (fdir.service.cli); an in-process run stays quiet unless its caller asks.
logging.getLogger("fdir").addHandler(logging.NullHandler())
