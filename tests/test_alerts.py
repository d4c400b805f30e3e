"""The alert state machine on synthetic detector decisions: transitions and the number of
emissions, including "nothing changed, nothing emitted"."""

from fdir.models.baseline import Decision, InnovationChiSquare, chi2_3dof_quantile
from fdir.service.alerts import AlertMachine, AlertPolicy, severity_of

T = 10.0


def decision(sun=None, mag=1.0, failing=()):
    stats = {"magnetometer": mag}
    if sun is not None:
        stats["sun_sensor"] = sun
    isolated = max(failing, key=lambda s: stats[s]) if failing else None
    return Decision(statistic=stats, failing=set(failing), isolated=isolated, threshold=T)


def test_chi2_quantile_matches_tables():
    assert abs(chi2_3dof_quantile(0.95) - 7.815) < 1e-3
    assert abs(chi2_3dof_quantile(0.999) - 16.266) < 1e-3


def test_transitions_and_emissions():
    m = AlertMachine("sat-1", "test", AlertPolicy(clear_steps=3, clear_fraction=0.5))
    events, commands = m.step(0, 0, decision(sun=2.0))
    assert events == [] and commands == []  # nothing changed, nothing emitted
    events, commands = m.step(1, 1, decision(sun=25.0, failing=["sun_sensor"]))
    assert [e["event"] for e in events] == ["opened"] and events[0]["severity"] == "WATCH"
    assert commands == []  # WATCH does not exclude
    events, commands = m.step(2, 2, decision(sun=25.0, failing=["sun_sensor"]))
    assert events == [] and commands == []  # still open, same severity: silence
    events, commands = m.step(3, 3, decision(sun=500.0, failing=["sun_sensor"]))
    assert [(e["event"], e["severity"]) for e in events] == [("updated", "DISTRESS")]
    assert [c["action"] for c in commands] == ["exclude"]
    events, commands = m.step(4, 4, decision(sun=None))  # no reading (eclipse): no evidence
    assert events == [] and commands == []
    for k in (5, 6):
        events, commands = m.step(k, k, decision(sun=1.0))
        assert commands == []
        # the peak of the window still holds the severity: no update, no close yet
        assert events == []
    events, commands = m.step(7, 7, decision(sun=1.0))
    assert [e["event"] for e in events] == ["closed"]
    assert [c["action"] for c in commands] == ["restore"]
    events, commands = m.step(8, 8, decision(sun=1.0))
    assert events == [] and commands == []


def test_hysteresis_a_reading_between_clear_and_open_levels_keeps_it_open():
    m = AlertMachine("sat-1", "test", AlertPolicy(clear_steps=2, clear_fraction=0.5))
    m.step(0, 0, decision(sun=40.0, failing=["sun_sensor"]))
    for k in range(1, 10):
        events, _ = m.step(k, k, decision(sun=7.0))  # below the threshold, above half of it
        assert all(e["event"] != "closed" for e in events)
    assert "sun_sensor" in m.open


def test_only_the_isolated_sensor_opens_an_alert():
    m = AlertMachine("sat-1", "test")
    events, _ = m.step(0, 0, decision(sun=1e6, mag=50.0, failing=["sun_sensor", "magnetometer"]))
    assert [(e["event"], e["sensor"], e["severity"]) for e in events] == [
        ("opened", "sun_sensor", "CRITICAL")]


def test_k_of_n_persistence():
    d = InnovationChiSquare(probability=0.999, k=3, n=5)
    big = {"residual": [0.1, 0.0, 0.0], "covariance": [[1e-6, 0, 0], [0, 1e-6, 0], [0, 0, 1e-6]],
           "valid": True}
    small = {"residual": [0.0, 0.0, 0.0], "covariance": big["covariance"], "valid": True}
    verdicts = [d.update({"sun_sensor": e}).isolated for e in (big, small, big, small, big)]
    assert verdicts == [None, None, None, None, "sun_sensor"]
    assert severity_of(2.0) == "WATCH" and severity_of(1e4) == "CRITICAL"
