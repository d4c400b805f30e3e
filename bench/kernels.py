"""Per-step time of the batch loop (Simulation.run) against the Python-driven one
(Plant.sense, FlightSoftware.step, Plant.advance), median of 3 runs each.

    python bench/kernels.py [steps]
"""

import statistics
import sys
import time

from fdir.simulator.satellite import FlightSoftware, Plant
from fdir.simulator.scenario import from_dict
from fdir.simulator.simulation import Simulation

STEPS = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
REPEATS = 3
SCENARIO = from_dict({"run": {"duration_s": 2 * STEPS + 200}})


def batch_us() -> float:
    sim = Simulation(SCENARIO)
    sim.run(100)
    started = time.perf_counter()
    sim.run(STEPS)
    return (time.perf_counter() - started) / STEPS * 1e6


def driven_us(recovery: str) -> dict:
    """Per-step microseconds of each call and of the whole step."""
    plant = Plant(SCENARIO)
    fsw = FlightSoftware(SCENARIO, plant.env, recovery=recovery)
    clock = time.perf_counter
    spent = {"sense": 0.0, "step": 0.0, "advance": 0.0}
    for k in range(100 + STEPS):
        if k == 100:
            spent = dict.fromkeys(spent, 0.0)
            started = clock()
        t0 = clock()
        sample, _, _ = plant.sense()
        t1 = clock()
        fsw.step(k, sample)
        t2 = clock()
        plant.advance(fsw.state.wheel_cmd, fsw.state.dipole_cmd)
        t3 = clock()
        spent["sense"] += t1 - t0
        spent["step"] += t2 - t1
        spent["advance"] += t3 - t2
    spent["total"] = clock() - started
    return {name: s / STEPS * 1e6 for name, s in spent.items()}


def main():
    batch, ignore, reset = [], [], []
    for _ in range(REPEATS):
        batch.append(batch_us())
        ignore.append(driven_us("ignore"))
        reset.append(driven_us("reset"))
    b = statistics.median(batch)
    print(f"{STEPS} steps, median of {REPEATS} (us per step)")
    print(f"batch loop         {b:7.1f}")
    for name, runs in (("ignore", ignore), ("reset", reset)):
        med = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
        print(f"driven, {name:6s}     {med['total']:7.1f}   ratio to batch {med['total'] / b:4.2f}"
              f"   (sense {med['sense']:.1f}, step {med['step']:.1f}, "
              f"advance {med['advance']:.1f}, timer and loop included)")


if __name__ == "__main__":
    main()
