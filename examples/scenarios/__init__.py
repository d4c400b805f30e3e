"""The example scenarios, installed as the package data of `fdir.scenarios` so that a wheel
can fly them by name (`fdir demo --scenario nominal`); see simulator/scenario.py."""
