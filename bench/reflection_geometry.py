"""How often the panels would mirror the sun onto the sun sensor at nominal pointing.

    python bench/reflection_geometry.py [--orbits 10] [--cants 30 40 44 45 50 60]

For each epoch (one per season), a nominal pass is flown (no anomaly: the estimate is correct,
so the pointing is nominal); along its true attitude the reflection test of the plant
(simulator/reflection.py) is evaluated for each panel cant, and the share of sunlit steps on
which it would strike is printed. The default cant is the satellite's (spacecraft.py).
"""

from __future__ import annotations

import argparse

import numpy as np

from fdir.simulator import anomalies
from fdir.simulator.records import _dcm_rows
from fdir.simulator.reflection import panel_reflection
from fdir.simulator.scenario import from_dict
from fdir.simulator.simulation import Simulation
from fdir.simulator.spacecraft import Spacecraft

EPOCHS = ("2026-03-20T00:00:00Z", "2026-06-21T00:00:00Z", "2026-07-01T00:00:00Z",
          "2026-09-22T00:00:00Z", "2026-12-21T00:00:00Z")


def reflected_share(records, spacecraft: Spacecraft, period_s: float) -> tuple[float, int]:
    """(share of sunlit steps on which a panel mirrors the sun into the aperture, sunlit steps)."""
    params, _, _ = anomalies.build([anomalies.parse({"kind": "sun_reflection"}, "bench")],
                                   spacecraft, records.step_s, period_s)
    sun_b = np.einsum("nij,nj->ni", _dcm_rows(records.truth_q), records.sun_orbit)
    boresight = np.asarray(spacecraft.sun_sensor_boresight, float)
    cos_half_fov = np.cos(np.deg2rad(spacecraft.sun_sensor_fov_deg / 2))
    sunlit = np.flatnonzero(~records.eclipse)
    hits = 0
    for k in sunlit:
        for i in range(params.panel_normals.shape[0]):
            hit, apparent = panel_reflection(
                sun_b[k], params.panel_corners[i], params.panel_normals[i],
                params.aperture_centre, params.aperture_axes[0], params.aperture_axes[1],
                params.aperture_half[0], params.aperture_half[1], params.aperture_normal)
            if hit and apparent @ boresight > cos_half_fov:
                hits += 1
                break
    return (hits / sunlit.size if sunlit.size else 0.0), int(sunlit.size)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--orbits", type=float, default=10.0)
    parser.add_argument("--cants", type=float, nargs="+", default=[30, 40, 44, 45, 50, 60])
    args = parser.parse_args()
    default = Spacecraft().panel_cant_deg
    print(f"share of sunlit steps reflected at nominal pointing, {args.orbits:g} orbits per "
          f"epoch (default cant {default:g} deg)")
    print("| epoch | sunlit steps | " + " | ".join(f"cant {c:g} deg" for c in args.cants) + " |")
    print("|---|---|" + "---|" * len(args.cants))
    for epoch in EPOCHS:
        scenario = from_dict({"orbit": {"epoch": epoch}, "run": {"orbits": args.orbits}})
        sim = Simulation(scenario)
        records = sim.run()
        shares = []
        for cant in args.cants:
            craft = from_dict({"satellite": {"panel_cant_deg": cant}}).spacecraft
            share, sunlit = reflected_share(records, craft, sim.orbit.period_s)
            shares.append(f"{100 * share:.2f} %")
        print(f"| {epoch[:10]} | {sunlit} | " + " | ".join(shares) + " |")


if __name__ == "__main__":
    main()
