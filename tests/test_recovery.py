"""Recovery as thesis chapter 7 defines it, on the flight software itself: the EKF reset
re-runs its buffer with the commands that were applied, a restore re-runs it with the sensor
back in, lapses do not re-run; the observability guard counts the sensors valid now; a
mid-pass start begins from TRIAD (checked against an independent rotation)."""

import numpy as np
import pytest

from fdir.simulator import flight_software as fsw_layout
from fdir.simulator.frames import quat_angle_deg, quat_to_dcm
from fdir.simulator.satellite import FlightSoftware, Plant
from fdir.simulator.scenario import from_dict
from fdir.simulator.triad import triad


SUNLIT = {"orbit": {"mean_anomaly_deg": 120.0}}  # a start in sunlight: the sun sensor reads


def _fly(scenario, steps, recovery="reset", excluding=None):
    """Plant and flight software in step; `excluding(k, fsw)` may change exclusions between
    steps. Returns (plant, fsw, true attitudes, estimates)."""
    plant = Plant(scenario)
    fsw = FlightSoftware(scenario, plant.env, recovery=recovery)
    truth, estimates = [], []
    for k in range(steps):
        if excluding is not None:
            excluding(k, fsw)
        sample, _, t = plant.sense()
        fsw.step(k, sample)
        truth.append(t["q"])
        estimates.append(fsw.state.x[3:7].copy())
        plant.advance(fsw.state.wheel_cmd, fsw.state.dipole_cmd)
    return plant, fsw, np.array(truth), np.array(estimates)


def test_a_reset_that_changes_nothing_reproduces_the_state_bit_for_bit():
    scenario = from_dict({"run": {"duration_s": 200}})
    _, fsw, _, _ = _fly(scenario, 120)
    before = [a.copy() for a in fsw.state]
    # the star tracker has no readings on this satellite: excluding it changes no update
    assert fsw.set_excluded("star_tracker", True) is True and fsw.resets == 1
    for name, old, new in zip(fsw.state._fields, before, fsw.state):
        if name != "excluded":
            assert np.array_equal(old, new), name


def test_a_reset_keeps_the_commands_that_were_applied():
    scenario = from_dict({**SUNLIT, "run": {"duration_s": 200}})
    _, fsw, _, _ = _fly(scenario, 120)
    wheel, dipole = fsw.state.wheel_cmd.copy(), fsw.state.dipole_cmd.copy()
    x = fsw.state.x.copy()
    assert fsw.set_excluded("sun_sensor", True) is True
    assert not np.array_equal(fsw.state.x, x)  # the estimate of the past changed
    assert np.array_equal(fsw.state.wheel_cmd, wheel)  # what was commanded did not
    assert np.array_equal(fsw.state.dipole_cmd, dipole)


def test_reset_with_the_applied_torques_protects_the_estimate_from_a_reflection():
    """The reset excludes the sun sensor on the first reflected sample and re-runs the last
    30 steps without it: over the next 100 s the error stays under a degree, where a
    re-run that recomputed the torques from its new estimate (the old behaviour) let it
    reach 31.6 deg within 100 s on a reflection pass."""
    scenario = from_dict({"run": {"orbits": 0.2}, "anomaly": [{"kind": "sun_reflection"}]})
    plant = Plant(scenario)
    fsw = FlightSoftware(scenario, plant.env, recovery="reset")
    errors, struck = [], None
    for k in range(plant.n_steps):
        sample, active, t = plant.sense()
        fsw.step(k, sample)
        errors.append(float(quat_angle_deg(t["q"][None], fsw.state.x[None, 3:7])[0]))
        if active[0] and struck is None:
            struck = k
            fsw.set_excluded("sun_sensor", True)  # detected on the sample, effective next
        plant.advance(fsw.state.wheel_cmd, fsw.state.dipole_cmd)
    assert struck is not None, "the reflection never struck"
    after = np.array(errors[struck + 1: struck + 101])
    assert after.max() < 1.0, after.max()


def test_a_restore_re_runs_the_buffer_with_the_sensor_back_in_and_a_lapse_does_not():
    scenario = from_dict({**SUNLIT, "run": {"duration_s": 300}})

    def exclude_at_100(k, fsw):
        if k == 100:
            fsw.set_excluded("sun_sensor", True)

    _, restored, _, _ = _fly(scenario, 160, excluding=exclude_at_100)
    _, lapsed, _, _ = _fly(scenario, 160, excluding=exclude_at_100)
    assert restored.set_excluded("sun_sensor", False) is True and restored.resets == 2
    assert lapsed.set_excluded("sun_sensor", False, rerun=False) is False
    assert lapsed.resets == 1
    assert not np.array_equal(restored.state.x, lapsed.state.x)
    _, ignoring, _, _ = _fly(scenario, 160, recovery="ignore", excluding=exclude_at_100)
    assert ignoring.set_excluded("sun_sensor", False) is False and ignoring.resets == 0


def test_combination_resets_only_from_the_nth_exclusion_of_a_sensor():
    scenario = from_dict({"run": {"duration_s": 200}})
    _, fsw, _, _ = _fly(scenario, 60, recovery="combination")
    results = []
    for _ in range(3):
        results.append(fsw.set_excluded("sun_sensor", True))
        fsw.set_excluded("sun_sensor", False)
    assert results == [False, False, True]


def _sample_with(valid_sun: bool) -> np.ndarray:
    s = np.zeros(fsw_layout.SAMPLE_SIZE)
    s[fsw_layout.MAG_OK] = s[fsw_layout.HOR_OK] = 1.0
    s[fsw_layout.SUN_OK] = 1.0 if valid_sun else 0.0
    return s


def test_the_guard_counts_the_sensors_valid_at_the_last_sample():
    scenario = from_dict({"run": {"duration_s": 10}})
    fsw = FlightSoftware(scenario)
    fsw.out.valid[:] = [True, True, False, False]  # eclipse: no sun reading
    ok, why = fsw.observable_without("magnetometer")
    assert not ok and "sun_sensor not valid now" in why and "needs 2" in why
    fsw.out.valid[:] = [True, True, True, False]
    assert fsw.observable_without("magnetometer") == (True, "")
    fsw.set_excluded("sun_sensor", True)
    ok, why = fsw.observable_without("magnetometer")
    assert not ok and "sun_sensor excluded" in why
    # an exclusion that would leave one vector is lifted before such a sample
    fsw.set_excluded("sun_sensor", False)
    fsw.set_excluded("magnetometer", True)
    assert fsw.lift_for_observability(_sample_with(valid_sun=True)) == []
    assert fsw.lift_for_observability(_sample_with(valid_sun=False)) == ["magnetometer"]
    assert fsw.excluded() == []


def test_triad_recovers_a_known_rotation():
    rng = np.random.default_rng(7)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    q = np.concatenate([np.sin(0.6) * axis, [np.cos(0.6)]])
    a = quat_to_dcm(q)
    r1, r2 = rng.standard_normal(3), rng.standard_normal(3)
    r1, r2 = r1 / np.linalg.norm(r1), r2 / np.linalg.norm(r2)
    assert np.allclose(triad(a @ r1, a @ r2, r1, r2), a, atol=1e-12)
    with pytest.raises(ValueError):
        triad(r1, r1, r1, r1)


def test_a_mid_pass_start_begins_from_triad_within_a_degree():
    scenario = from_dict({**SUNLIT, "run": {"duration_s": 2000}})
    plant, _, truth, _ = _fly(scenario, 1500)
    sample, _, t = plant.sense()
    late = FlightSoftware(scenario, plant.env)
    assert late.start_mid_pass(1500, sample)
    late.step(1500, sample)
    error = float(quat_angle_deg(t["q"][None], late.state.x[None, 3:7])[0])
    assert error < 1.0, error
