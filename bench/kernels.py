"""Per-step time of the batch loop (Simulation.run) against the Python-driven one
(Plant.sense, FlightSoftware.step, Plant.advance, recovery "ignore" and "reset"): median of 3
runs, each of `steps` steps per path taken in turns of 500, so that a noisy machine slows
all paths alike.

    python bench/kernels.py [steps]
"""

import statistics
import sys
import time

from fdir.simulator.satellite import FlightSoftware, Plant
from fdir.simulator.scenario import from_dict
from fdir.simulator.simulation import Simulation

STEPS = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
TURN = 500
WARM_UP = 100
REPEATS = 3
SCENARIO = from_dict({"run": {"duration_s": STEPS + WARM_UP}})


def batch(steps: int):
    sim = Simulation(SCENARIO)
    sim.run(WARM_UP)
    while True:
        sim.run(steps)
        steps = yield


def driven(recovery: str, steps: int):
    plant = Plant(SCENARIO)
    fsw = FlightSoftware(SCENARIO, plant.env, recovery=recovery)
    steps += WARM_UP
    while True:
        for _ in range(steps):
            sample, _, _ = plant.sense()
            fsw.step(plant.k, sample)
            plant.advance(fsw.state.wheel_cmd, fsw.state.dipole_cmd)
        steps = yield


def one_run() -> dict[str, float]:
    """Microseconds per step of each path."""
    paths = {"batch": batch(0), "ignore": driven("ignore", 0), "reset": driven("reset", 0)}
    for path in paths.values():
        next(path)
    spent = dict.fromkeys(paths, 0.0)
    for _ in range(STEPS // TURN):
        for name, path in paths.items():
            started = time.perf_counter()
            path.send(TURN)
            spent[name] += time.perf_counter() - started
    return {name: s / (STEPS // TURN * TURN) * 1e6 for name, s in spent.items()}


def main():
    runs = [one_run() for _ in range(REPEATS)]
    med = {name: statistics.median(r[name] for r in runs) for name in runs[0]}
    print(f"{STEPS} steps a path, median of {REPEATS} runs (us per step)")
    print(f"batch loop        {med['batch']:7.1f}")
    for name in ("ignore", "reset"):
        ratio = statistics.median(r[name] / r["batch"] for r in runs)
        print(f"driven, {name:6s}    {med[name]:7.1f}   ratio to batch {ratio:4.2f}")


if __name__ == "__main__":
    main()
