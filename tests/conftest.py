"""Shared fixtures: small closed-loop runs are cached per session, since the compiled kernels
make the second run of a scenario cheap but the first one pays for compilation."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from fdir.simulator.scenario import from_dict
from fdir.simulator.simulation import Simulation


@functools.lru_cache(maxsize=8)
def _run(orbits: float, seed: int, attitude_error_deg: float):
    scenario = from_dict({"run": {"seed": seed, "orbits": orbits},
                          "initial": {"attitude_error_deg": attitude_error_deg}})
    sim = Simulation(scenario)
    return sim, sim.run()


@pytest.fixture(scope="session")
def run_records():
    """(orbits, seed, initial error) -> (simulation, records), cached."""
    return lambda orbits=1.0, seed=1, attitude_error_deg=10.0: _run(orbits, seed, attitude_error_deg)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = np.atleast_2d(a)
    b = np.atleast_2d(b)
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@pytest.fixture(scope="session")
def postgres():
    """A real PostgreSQL server for the session (tests/postgres_server.py), stopped at the end
    whatever happened."""
    from postgres_server import PostgresServer

    server = PostgresServer()
    try:
        yield server.start()
    finally:
        server.stop()


@pytest.fixture(params=["sqlite", "postgresql"])
def db(request, tmp_path, monkeypatch):
    """The --db of a new, empty store, once a SQLite file and once a PostgreSQL database of
    its own; the test runs in tmp_path, where a PostgreSQL store's registry folder and token
    file go by default."""
    monkeypatch.chdir(tmp_path)
    if request.param == "sqlite":
        return tmp_path / "alerts.db"
    return request.getfixturevalue("postgres").new_database()
