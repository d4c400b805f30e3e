"""The closed loop: determinism, one code path for step and batch, EKF convergence and the
nominal quality bar of issue 2."""

import numpy as np

from fdir.simulator.scenario import from_dict
from fdir.simulator.simulation import Simulation


def test_quality_bar_over_three_orbits(run_records):
    sim, rec = run_records(orbits=3.0)
    err = rec.attitude_error_deg()
    assert rec.eclipse.any() and (~rec.eclipse).any()
    print(rec.summary())
    assert err.mean() <= 0.5
    assert np.percentile(err, 99) <= 2.0
    # both controller modes ran, and the satellite pointed where it was told
    assert set(np.unique(rec.mode)) == {0.0, 1.0}
    assert np.median(rec.pointing_error_deg()) < 1.0


def test_ekf_converges_from_30_deg_within_one_orbit():
    sim = Simulation(from_dict({"run": {"orbits": 1.0}, "initial": {"attitude_error_deg": 30.0}}))
    # the truth starts aligned with the orbit frame, so the estimate's own angle is its error
    initial_error = np.degrees(2 * np.arccos(abs(sim.fsw.x[6])))
    assert abs(initial_error - 30.0) < 1e-9
    rec = sim.run()
    err = rec.attitude_error_deg()
    last_quarter = err[int(0.75 * len(err)):]
    assert last_quarter.max() < 2.0


def test_same_seed_same_output_and_other_seed_other_output(run_records):
    _, a = run_records(orbits=1.0)
    scenario = from_dict({"run": {"seed": 1, "orbits": 1.0}})
    b = Simulation(scenario).run()
    assert np.array_equal(a.sample, b.sample) and np.array_equal(a.x, b.x)
    c = Simulation(from_dict({"run": {"seed": 2, "orbits": 1.0}})).run()
    assert not np.array_equal(a.sample, c.sample)


def test_step_by_step_gives_the_same_numbers_as_a_batch_run():
    scenario = from_dict({"run": {"duration_s": 120}})
    batch = Simulation(scenario).run()
    stepper = Simulation(scenario)
    for k in range(120):
        out = stepper.step()
        assert np.array_equal(out["sample"], batch.sample[k])
        assert np.array_equal(out["x"], batch.x[k])
        assert np.array_equal(out["truth_q"], batch.truth_q[k])


def test_excluding_a_sensor_stops_its_updates_but_keeps_its_innovation():
    sim = Simulation(from_dict({"run": {"duration_s": 3000}}))
    sim.exclude(2)  # sun sensor
    rec = sim.run()
    assert rec.valid[:, 2].any()
    assert not rec.applied[:, 2].any()
    assert rec.excluded[:, 2].all()
    assert np.abs(rec.innovation[rec.valid[:, 2], 2]).max() > 0


def test_optional_star_tracker_sharpens_the_estimate(run_records):
    _, nominal = run_records(orbits=1.0)
    rec = Simulation(from_dict({"satellite": {"star_tracker_enabled": True},
                                "run": {"orbits": 1.0}})).run()
    assert rec.valid[:, 3].all() and not nominal.valid[:, 3].any()
    assert rec.attitude_error_deg().mean() < 0.25 * nominal.attitude_error_deg().mean()


def test_a_lost_filter_starts_again_from_triad_and_counts_it():
    """An estimate that has become NaN (here put there by hand; in the loop, a tumble with
    the wrong sensors excluded) is not passed on to the controller: the filter starts again
    from TRIAD on the same sample, its innovations of that step unused."""
    sim = Simulation(from_dict({"run": {"duration_s": 400}}))
    before = sim.run(100)
    assert np.isfinite(before.x).all() and sim.fsw.misc[3] == 0.0
    sim.fsw.p[0, 0] = np.nan
    rec = sim.run(300)
    assert sim.fsw.misc[3] == 1.0
    assert np.isfinite(rec.x).all() and np.isfinite(rec.wheel_cmd).all()
    assert np.isfinite(rec.dipole_cmd).all()
    assert not rec.valid[0].any() and rec.valid[1].any()
    err = rec.attitude_error_deg()
    assert err[0] < 3.0 and err[-100:].max() < 2.0, (err[0], err[-100:].max())
