"""Labelled datasets: many simulated passes (scenarios x seeds, epochs spread over the year so
that the reflection geometry, the eclipse season and the moon vary), one MCAP file per pass
and an index (index.json) of what each pass holds.

A pass is flown without FDIR by default. With `fdir="oracle"` it is flown in process with
perfect detection and isolation in the loop (service/loop.py; `oracle_delay_steps` late, so
that the passes also show each anomaly's onset with the sensor still in the filter, as a real
diagnosis first sees it), so that the estimate stays
where a working diagnosis keeps it: without it, an anomaly that makes the estimate diverge
leaves every sensor's innovation huge long after the anomaly ends, and a model trained on
those steps learns that large innovations are nominal. The index records how each pass was
flown (`fdir`, `recovery`)."""

from __future__ import annotations

import functools
import json
import logging
import math
import multiprocessing
import signal
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Callable

import numpy as np

from fdir.simulator.scenario import load
from fdir.simulator.simulation import Simulation

from .mcap_io import write_run
from .passes import DATASET_FORMAT

YEAR_DAYS = 365.25

log = logging.getLogger("fdir.dataset")


class DatasetError(ValueError):
    """A destination a dataset cannot be written to, with why."""


@dataclass(frozen=True)
class PassPlan:
    index: int
    scenario: str
    seed: int
    epoch_offset_s: float
    orbits: float | None
    file: str
    fdir: str | None = None
    recovery: str = "reset"
    oracle_delay_steps: int = 0


EPOCH_STRIDE = (math.sqrt(5.0) - 1.0) / 2.0
"""The year fraction a dataset's epochs move by per first seed: the golden ratio's, so that
the shifts of first seeds never repeat (Weyl's equidistribution)."""


def plan(scenarios: list[str], seeds: int, orbits: float | None = None, fdir: str | None = None,
         recovery: str = "reset", first_seed: int = 1,
         oracle_delay_steps: int = 0) -> list[PassPlan]:
    """Every scenario with seeds first_seed .. first_seed + N - 1; pass i of P starts
    (i/P + (first_seed - 1) x EPOCH_STRIDE) of a year (modulo one) after its scenario's epoch,
    in whole seconds: a dataset flown from a later first seed, to be held out, starts at
    another point of the year, so that no pass of it shares an epoch with one of a dataset
    from seed 1, whatever their sizes (i/P and j/Q both start at 0)."""
    combos = [(s, seed) for s in scenarios for seed in range(first_seed, first_seed + seeds)]
    total = len(combos)
    shift = (first_seed - 1) * EPOCH_STRIDE
    return [PassPlan(index=i, scenario=str(s), seed=seed,
                     epoch_offset_s=float(round((i / total + shift) % 1.0
                                                * YEAR_DAYS * 86400.0)),
                     orbits=orbits, file=f"pass-{i:04d}.mcap", fdir=fdir, recovery=recovery,
                     oracle_delay_steps=oracle_delay_steps)
            for i, (s, seed) in enumerate(combos)]


def run_pass(p: PassPlan, out_dir: str) -> dict:
    """Simulate one pass, write its MCAP file; returns its index entry."""
    scenario = load(p.scenario)
    scenario.run.seed = p.seed
    scenario.epoch = scenario.epoch + timedelta(seconds=p.epoch_offset_s)
    duration_s = scenario.duration_s(orbits=p.orbits)
    if p.fdir is None:
        records = Simulation(scenario, duration_s=duration_s).run()
    else:
        from .loop import fly, quiet_services

        with quiet_services():
            records = fly(scenario, p.fdir, p.recovery, duration_s=duration_s,
                          oracle_delay_steps=p.oracle_delay_steps).records
    messages = write_run(Path(out_dir) / p.file, records, scenario.satellite_id, scenario.epoch,
                         p.seed)
    summary = records.summary()
    return {
        "file": p.file,
        "scenario": p.scenario,
        "satellite": scenario.satellite_id,
        "seed": p.seed,
        "epoch": scenario.epoch.isoformat().replace("+00:00", "Z"),
        "steps": len(records),
        "fdir": p.fdir,
        "recovery": p.recovery if p.fdir is not None else None,
        "oracle_delay_steps": p.oracle_delay_steps if p.fdir is not None else None,
        "messages": messages,
        "eclipse_fraction": float(records.eclipse.mean()),
        "anomalies": [{"kind": lab.kind, "affects": lab.affects,
                       "active_fraction": float(np.mean(records.active(lab)))}
                      for lab in records.labels],
        "attitude_error_deg": summary["attitude_error_deg"],
    }


def _warn_never_struck(entry: dict) -> None:
    for anomaly in entry["anomalies"]:
        if anomaly["active_fraction"] == 0.0:
            log.warning("%s (%s, seed %d): the %s anomaly never struck in this pass "
                        "(active_fraction 0.0): a longer run (--orbits) or an earlier onset in "
                        "the scenario would give it some steps",
                        entry["file"], entry["scenario"], entry["seed"], anomaly["kind"],
                        extra={"pass": entry["file"], "anomaly": anomaly["kind"]})


def _worker_ignores_sigint():
    # a terminal's Ctrl-C reaches the workers too; the parent alone stops the pool
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def clear_destination(out_dir) -> None:
    """Make `out_dir` a place for a new dataset, as `fdir dataset` does once its arguments
    are checked: a folder that does not exist or is empty is taken, a dataset written there
    before is replaced (its index and the pass files it lists are removed, so none is left
    outside the new index), anything else is refused (DatasetError) with nothing removed."""
    out_dir = Path(out_dir)
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise DatasetError(f"{out_dir}: exists and is not a directory")
    index = out_dir / "index.json"
    if not index.exists():
        if any(out_dir.iterdir()):
            raise DatasetError(f"{out_dir}: not empty and not a dataset; choose a new --out "
                               f"directory")
        return
    refused = DatasetError(f"{index}: not an index fdir dataset wrote; choose a new --out "
                           f"directory")
    try:
        written = json.loads(index.read_text())
        names = [entry["file"] for entry in written["passes"]]
    except (ValueError, KeyError, TypeError):
        raise refused from None
    # only pass files by their own name, each checked before any is removed
    if written.get("format") != DATASET_FORMAT or not all(
            isinstance(n, str) and n == Path(n).name and n.endswith(".mcap")
            and not (out_dir / n).is_dir() and not (out_dir / n).is_symlink() for n in names):
        raise refused
    log.warning("replacing the dataset in %s (%d passes)", out_dir, len(names))
    for name in names:
        (out_dir / name).unlink(missing_ok=True)
    index.unlink()


def build_dataset(scenarios: list[str], seeds: int, out_dir: str | Path, jobs: int = 1,
                  orbits: float | None = None, fdir: str | None = None,
                  recovery: str = "reset", first_seed: int = 1, oracle_delay_steps: int = 0,
                  progress: Callable[[dict], None] | None = None) -> dict:
    """Run every planned pass (in `jobs` processes) and write index.json; returns the index.
    Warns of every anomaly that never struck in its pass."""
    if not scenarios or seeds < 1 or (orbits is not None and not orbits > 0):
        raise ValueError("an empty dataset: give at least one scenario, seeds >= 1 and "
                         "orbits > 0")
    for path in scenarios:
        load(path)  # refuse a bad scenario before any pass starts
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if fdir not in (None, "oracle"):
        raise ValueError(f"a dataset is flown without FDIR or with the oracle, not {fdir!r}")
    passes = plan(scenarios, seeds, orbits, fdir, recovery, first_seed, oracle_delay_steps)
    entries = []

    def done(entry):
        entries.append(entry)
        _warn_never_struck(entry)
        if progress:
            progress(entry)

    if jobs <= 1:
        for p in passes:
            done(run_pass(p, str(out_dir)))
    else:
        # leaving the block terminates the workers, also when interrupted
        with multiprocessing.get_context("spawn").Pool(
                jobs, initializer=_worker_ignores_sigint) as pool:
            for entry in pool.imap_unordered(functools.partial(run_pass, out_dir=str(out_dir)),
                                             passes):
                done(entry)
    entries.sort(key=lambda e: e["file"])
    index = {"format": DATASET_FORMAT, "passes": entries}
    (out_dir / "index.json").write_text(json.dumps(index, indent=2) + "\n")
    return index
