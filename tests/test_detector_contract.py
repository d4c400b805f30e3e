"""One contract every detector/isolator in fdir.models.DETECTORS meets."""

import numpy as np
import pytest

from fdir.models import DETECTORS
from fdir.models.baseline import Decision
from fdir.simulator.scenario import from_dict
from fdir.simulator.simulation import Simulation
from fdir.service.messages import step_messages


def _estimates(seconds, anomaly=None):
    data = {"run": {"duration_s": seconds}}
    if anomaly:
        data["anomaly"] = [anomaly]
    sc = from_dict(data)
    rec = Simulation(sc).run()
    return [step_messages(rec, i, sc.satellite_id, sc.epoch)["estimate"] for i in range(len(rec))]


@pytest.fixture(scope="module")
def passes():
    return {"nominal": _estimates(1500),
            "dropout": _estimates(1500, {"kind": "dropout", "sensor": "horizon_sensor"}),
            "bias": _estimates(1500, {"kind": "bias", "sensor": "magnetometer",
                                        "bias_deg": 8.0, "start_s": 1000})}


@pytest.mark.parametrize("name", sorted(DETECTORS))
def test_detector_contract(name, passes):
    detector = DETECTORS[name]()
    assert isinstance(detector.model_version, str) and detector.model_version
    decisions = [detector.update(i) for i in passes["nominal"]]
    assert all(isinstance(d, Decision) for d in decisions)
    assert not any(d.isolated for d in decisions), "false alarm on a nominal pass"
    assert all(np.isfinite(list(d.statistic.values())).all() for d in decisions if d.statistic)
    # a sensor without readings is never tested, never blamed
    fresh = DETECTORS[name]()
    for i in passes["dropout"]:
        d = fresh.update(i)
        assert "horizon_sensor" not in d.statistic and d.isolated != "horizon_sensor"
    # a gross fault is isolated to its sensor, after it starts
    fresh = DETECTORS[name]()
    verdicts = [fresh.update(i).isolated for i in passes["bias"]]
    blamed = [k for k, v in enumerate(verdicts) if v]
    assert blamed and blamed[0] >= 1000
    assert {verdicts[k] for k in blamed} == {"magnetometer"}
