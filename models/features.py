"""The learned diagnosis's feature table: which features, their parameters, the columns' names
and order, computed in batch over dataset passes and streaming one step at a time.

Feature groups (thesis chapter 6 and the EKF's own consistency test):
* `lof`: the rolling LOF of the measurement vector (magnetometer, sun sensor, horizon sensor)
  against a nominal reference (thesis 6.1, models/lof.py), column `lof`; with a window also
  `lof_window`, against the satellite's own last `lof_window` samples, which is 1 (nominal)
  until the window holds more than k samples, so that every row is finite, and starts
  afresh where a sensor's reading is lost or comes back (a reading that is back after an
  eclipse is far from the zeros before it, which is no anomaly); with
  `lof_reference` false only `lof_window` (raw measurements depend on the epoch, so a
  reference learned on other epochs scores nominal samples far above 1, which the window
  does not);
* `regression`: the regression innovation (thesis 6.2, models/regression_innovation.py): SAVMA
  and the norm of each sensor's block of the standardised innovation (`regression_savma`,
  `regression_e_<sensor>`, `regression_e_wheels`), the latter so that an isolator can tell
  whose measurement departs from the dynamics;
* `nis`: each sensor's EKF NIS (models/nis.py), 0 without a reading and capped at `NIS_CAP`
  (a covariance that is not positive definite has an infinite NIS), with `has_<sensor>`, 1
  where the sensor has a reading;
* `window`: each sensor's EKF innovations over the last steps (models/innovation_window.py):
  the mean NIS over `window_nis` steps and the mean-innovation χ² statistic over
  `window_bias` steps (`window_nis_<sensor>`, `window_bias_<sensor>`), which show a small
  lasting bias that the one-step NIS hides in its noise;
* `raw`: the measurements themselves (magnetometer in tesla, unit vectors, wheel speeds).

Feature parameters (the LOF reference, A and B of the regression) are fitted on the
anomaly-free steps of nominal passes by `FittedFeatures.fit` and exported as JSON and arrays.
The streaming state (the regression's innovation window, the LOF window) starts afresh with
each pass: `table` computes each pass on its own and stacks the rows, and `FeatureStream`
equals it row for row over one pass.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from fdir.telemetry import SENSORS

from .innovation_window import InnovationWindow
from .lof import RollingLOF
from .nis import SensorNIS
from .regression_innovation import RegressionInnovation, control_torque_nm

GROUPS = ("lof", "regression", "nis", "window", "raw")
NIS_CAP = 1e6
_LOF_SENSORS = ("magnetometer", "sun_sensor", "horizon_sensor")
_REGRESSION_BLOCKS = ("magnetometer", "sun_sensor", "horizon_sensor", "wheels")
_SENSOR_INDEX = [SENSORS.index(s) for s in _LOF_SENSORS]
_RAW = ("magnetometer_T", "sun_sensor", "horizon_sensor", "wheel_speed_rad_s")


@dataclass(frozen=True)
class FeatureSpec:
    """Which feature groups, in the order of GROUPS, and their parameters."""

    features: tuple = ("lof", "regression", "nis")
    lof_k: int = 20
    lof_window: int | None = None
    lof_reference: bool = True
    lof_max_reference: int = 4000
    regression_gain: float = 0.001
    regression_window: int = 30
    window_nis: int = 10
    window_bias: int = 60

    def __post_init__(self):
        unknown = [f for f in self.features if f not in GROUPS]
        if unknown or not self.features:
            raise ValueError(f"unknown feature group(s) {', '.join(unknown) or '(none given)'}; "
                             f"choose from {', '.join(GROUPS)}")
        object.__setattr__(self, "features", tuple(g for g in GROUPS if g in self.features))
        if "lof" in self.features and not self.lof_reference and self.lof_window is None:
            raise ValueError("a LOF without its reference needs a window (lof_window)")
        if "lof" in self.features and self.lof_window is not None and \
                self.lof_window <= self.lof_k:
            raise ValueError(f"the LOF window ({self.lof_window}) must exceed its "
                             f"{self.lof_k} neighbours")

    @property
    def names(self) -> list[str]:
        """Column names of the table, in order."""
        names = []
        if "lof" in self.features:
            names += (["lof"] if self.lof_reference else []) + \
                (["lof_window"] if self.lof_window is not None else [])
        if "regression" in self.features:
            names += ["regression_savma"] + [f"regression_e_{b}" for b in _REGRESSION_BLOCKS]
        if "nis" in self.features:
            names += [f"nis_{s}" for s in SENSORS] + [f"has_{s}" for s in SENSORS]
        if "window" in self.features:
            names += [f"window_nis_{s}" for s in SENSORS] + [f"window_bias_{s}" for s in SENSORS]
        if "raw" in self.features:
            names += [f"{field}_{axis}" for field in _RAW for axis in "xyz"]
        return names

    def innovation_window(self) -> InnovationWindow:
        return InnovationWindow(nis_window=self.window_nis, bias_window=self.window_bias)

    def to_json(self) -> dict:
        out = asdict(self)
        if self.lof_reference:  # left out when true, so that earlier bundles keep their version
            del out["lof_reference"]
        out["features"] = list(self.features)
        out["names"] = self.names
        return out

    @classmethod
    def from_json(cls, data: dict) -> "FeatureSpec":
        data = dict(data)
        names = data.pop("names", None)
        spec = cls(**{**data, "features": tuple(data["features"])})
        if names is not None and names != spec.names:
            raise ValueError(f"feature names {names} do not follow from the specification "
                             f"({spec.names})")
        return spec


def _lof_inputs(magnetometer_T, sun_sensor, horizon_sensor) -> np.ndarray:
    return np.hstack([magnetometer_T, sun_sensor, horizon_sensor])


def lof_column(names) -> str:
    """The LOF column a table of these column names carries: `lof` (against the reference)
    where it has one, else `lof_window`."""
    return "lof" if "lof" in names else "lof_window"


def _lof_columns(scores) -> np.ndarray:
    """The `lof` and/or `lof_window` columns (T, c) from RollingLOF.score, the window's NaN
    before it fills given as 1 (nominal); the reference's LOF is never NaN."""
    columns = np.column_stack(scores if isinstance(scores, tuple) else (scores,))
    return np.where(np.isnan(columns), 1.0, columns)


def _regression_inputs(magnetometer_T, sun_sensor, horizon_sensor, wheel_speed_rad_s,
                       sensor_valid, wheel_torque_nm, magnetorquer_dipole_am2):
    """X: every sensor measurement with each column's validity, Y: the control torques."""
    X = np.hstack([magnetometer_T, sun_sensor, horizon_sensor, wheel_speed_rad_s])
    valid = np.hstack([np.repeat(sensor_valid[:, _SENSOR_INDEX], 3, axis=1),
                       np.ones((len(X), 3), bool)])
    Y = control_torque_nm(wheel_torque_nm, magnetorquer_dipole_am2, magnetometer_T)
    return X, Y, valid


def _pass_inputs(p):
    return _regression_inputs(p.magnetometer_T, p.sun_sensor, p.horizon_sensor,
                              p.wheel_speed_rad_s, p.sensor_valid, p.wheel_torque_nm,
                              p.magnetorquer_dipole_am2)


def _block_norms(innovations: np.ndarray) -> np.ndarray:
    """(T, 4): the norm of each 3-channel block of the innovation."""
    return np.linalg.norm(innovations.reshape(len(innovations), -1, 3), axis=2)


def _nis_columns(nis: np.ndarray) -> np.ndarray:
    has = ~np.isnan(nis)
    return np.hstack([np.where(has, np.minimum(np.nan_to_num(nis, nan=0.0), NIS_CAP), 0.0),
                      has.astype(float)])


@dataclass
class FittedFeatures:
    """A specification with its fitted parameters."""

    spec: FeatureSpec
    lof: RollingLOF | None = None
    regression: RegressionInnovation | None = None
    nominal_samples: int = field(default=0)

    @classmethod
    def fit(cls, spec: FeatureSpec, passes) -> "FittedFeatures":
        """Fit LOF and regression on the anomaly-free steps of `passes` (a step with an active
        anomaly is left out of the LOF reference and of every regression pair it is in)."""
        passes = list(passes)
        nominal = [~p.anomalous for p in passes]
        count = int(sum(m.sum() for m in nominal))
        if count == 0:
            raise ValueError("no anomaly-free steps to fit the feature parameters on")
        lof = regression = None
        if "lof" in spec.features:
            X = np.vstack([_lof_inputs(p.magnetometer_T, p.sun_sensor, p.horizon_sensor)[m]
                           for p, m in zip(passes, nominal)])
            lof = RollingLOF(k=spec.lof_k, window=spec.lof_window,
                             max_reference=spec.lof_max_reference,
                             reference=spec.lof_reference).fit(X)
        if "regression" in spec.features:
            triples = []
            for p, m in zip(passes, nominal):
                X, Y, valid = _pass_inputs(p)
                triples.append((X, Y, valid & m[:, None]))
            regression = RegressionInnovation(gain=spec.regression_gain,
                                              window=spec.regression_window).fit(triples)
        return cls(spec=spec, lof=lof, regression=regression, nominal_samples=count)

    @property
    def names(self) -> list[str]:
        return self.spec.names

    def _pass_table(self, p) -> np.ndarray:
        columns = []
        if self.lof is not None:
            X = _lof_inputs(p.magnetometer_T, p.sun_sensor, p.horizon_sensor)
            valid = p.sensor_valid[:, _SENSOR_INDEX]
            restart = np.concatenate([[False], (valid[1:] != valid[:-1]).any(axis=1)])
            columns.append(_lof_columns(self.lof.score(X, restart=restart)))
        if self.regression is not None:
            innovations, savma = self.regression.transform(*_pass_inputs(p))
            columns.append(np.column_stack([savma, _block_norms(innovations)]))
        if "nis" in self.spec.features:
            nis, _ = SensorNIS().transform(p.residual, p.covariance, p.innovation_valid,
                                           p.applied)
            columns.append(_nis_columns(nis))
        if "window" in self.spec.features:
            columns.append(np.hstack(self.spec.innovation_window().transform(
                p.residual, p.covariance, p.innovation_valid)))
        if "raw" in self.spec.features:
            columns.append(np.hstack([getattr(p, name) for name in _RAW]))
        return np.hstack(columns)

    def table(self, pass_or_passes) -> tuple[np.ndarray, list[str]]:
        """(X (n, f), column names): every pass's rows, each pass computed from its start."""
        passes = [pass_or_passes] if hasattr(pass_or_passes, "t_s") else list(pass_or_passes)
        if not passes:
            return np.empty((0, len(self.names))), self.names
        return np.vstack([self._pass_table(p) for p in passes]), self.names

    def stream(self) -> "FeatureStream":
        return FeatureStream(self)

    def to_arrays(self) -> tuple[dict, dict]:
        """(JSON-able description, arrays named `<feature>.<array>`); `from_arrays` inverts."""
        params, arrays = {"spec": self.spec.to_json(), "nominal_samples": self.nominal_samples}, {}
        for name, model in (("lof", self.lof), ("regression", self.regression)):
            if model is not None:
                p, a = model.to_arrays()
                params[name] = p
                arrays.update({f"{name}.{key}": value for key, value in a.items()})
        return params, arrays

    @classmethod
    def from_arrays(cls, params: dict, arrays: dict) -> "FittedFeatures":
        spec = FeatureSpec.from_json(params["spec"])

        def part(name):
            return {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(name + ".")}

        lof = RollingLOF.from_arrays(params["lof"], part("lof")) \
            if "lof" in spec.features else None
        regression = RegressionInnovation.from_arrays(params["regression"], part("regression")) \
            if "regression" in spec.features else None
        return cls(spec=spec, lof=lof, regression=regression,
                   nominal_samples=int(params.get("nominal_samples", 0)))

    def to_json(self) -> str:
        return json.dumps(self.to_arrays()[0], sort_keys=True)


class FeatureStream:
    """One satellite's features, one step (its sensors, actuators and estimate messages) at a
    time; `reset` at the start of a pass. Row k equals row k of `FittedFeatures.table`."""

    def __init__(self, fitted: FittedFeatures):
        self.fitted = fitted
        self._window = fitted.spec.innovation_window()
        # private copies, so that streams of several satellites do not share state
        params, arrays = fitted.to_arrays()
        self._features = FittedFeatures.from_arrays(params, arrays)
        self._e, self._S = np.zeros((len(SENSORS), 3)), np.zeros((len(SENSORS), 3, 3))
        self.reset()

    def reset(self):
        self._window.reset()
        self._lof_valid = None
        for model in (self._features.lof, self._features.regression):
            if model is not None:
                model.reset()

    def update(self, sensors: dict, actuators: dict, estimate: dict) -> np.ndarray:
        """The feature row (f,) of one step. The batch functions over one-row arrays would give
        the same row; a step's 3-vectors are done in Python floats here, since numpy's
        per-call cost on them was most of the served bundle's time."""
        spec = self.fitted.spec
        magnetometer = sensors["magnetometer_T"]
        sun, horizon = sensors["sun_sensor"], sensors["horizon_sensor"]
        row = []
        if self._features.lof is not None:
            valid = tuple(bool(sensors[f"{s}_valid"]) for s in _LOF_SENSORS)
            if self._lof_valid is not None and valid != self._lof_valid:
                self._features.lof.reset()
            self._lof_valid = valid
            score = self._features.lof.score_one(np.array([*magnetometer, *sun, *horizon],
                                                          dtype=float))
            row += [1.0 if v != v else v  # v != v: NaN, as in _lof_columns
                    for v in (score if isinstance(score, tuple) else (score,))]
        if self._features.regression is not None:
            row += self._regression_row(sensors, actuators)
        if "nis" in spec.features or "window" in spec.features:
            row += self._innovation_row(estimate)
        if "raw" in spec.features:
            row += [*magnetometer, *sun, *horizon, *sensors["wheel_speed_rad_s"]]
        return np.asarray(row, dtype=float)

    def _innovation_row(self, estimate: dict) -> list:
        """The `nis` and `window` columns of one step, each valid sensor's NIS computed once
        for both (SensorNIS's and the window's are the same closed form)."""
        e, S, valid = self._readings(estimate)
        nis, window = self._window.push(e, S, valid)
        nis, row = nis.tolist(), []
        if "nis" in self.fitted.spec.features:
            has = [v == v for v in nis]  # v == v: a reading, and not NaN
            row += [min(v, NIS_CAP) if on else 0.0 for v, on in zip(nis, has)]
            row += [1.0 if on else 0.0 for on in has]
        if "window" in self.fitted.spec.features:
            row += window.tolist()
        return row

    def _readings(self, estimate: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Residuals (4, 3), covariances (4, 3, 3) and valid flags (4,) of an estimate
        message's innovations, zero where a sensor has no valid reading."""
        innovations = estimate["innovations"]
        entries = [innovations.get(s) for s in SENSORS]
        valid = np.array([entry is not None and bool(entry["valid"]) for entry in entries])
        e, S = self._e, self._S
        e[:] = 0.0
        S[:] = 0.0
        for m, entry in enumerate(entries):
            if valid[m]:
                e[m], S[m] = entry["residual"], entry["covariance"]
        return e, S, valid

    def _regression_row(self, sensors: dict, actuators: dict) -> list:
        """SAVMA and the innovation's block norms of one step: `_regression_inputs` and
        `_block_norms` over one row, m x B as numpy's cross product computes it."""
        b = [float(v) for v in sensors["magnetometer_T"]]
        m = [float(v) for v in actuators["magnetorquer_dipole_am2"]]
        by_sensor = {"magnetometer": sensors["magnetometer_valid"],
                     "sun_sensor": sensors["sun_sensor_valid"],
                     "horizon_sensor": sensors["horizon_sensor_valid"]}
        X = np.array([*b, *sensors["sun_sensor"], *sensors["horizon_sensor"],
                      *sensors["wheel_speed_rad_s"]], dtype=float)
        valid = np.array([bool(by_sensor[s]) for s in _LOF_SENSORS for _ in range(3)]
                         + [True] * 3)
        Y = np.array([*actuators["wheel_torque_nm"], m[1] * b[2] - m[2] * b[1],
                      m[2] * b[0] - m[0] * b[2], m[0] * b[1] - m[1] * b[0]], dtype=float)
        e, savma = self._features.regression.update(X, Y, valid)
        e = e.tolist()
        return [savma, *(math.sqrt(e[i] * e[i] + e[i + 1] * e[i + 1] + e[i + 2] * e[i + 2])
                         for i in range(0, len(e), 3))]


def targets(pass_or_passes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels row for row with `table`: anomalous (n,) bool, the sensors an active anomaly
    affects (n, 4) bool in SENSORS order, and the anomaly kind (n,) str, 'none' where no
    anomaly is active (the first active one in the pass's label order where several are)."""
    passes = [pass_or_passes] if hasattr(pass_or_passes, "t_s") else list(pass_or_passes)
    y, sensors, kinds = [], [], []
    for p in passes:
        y.append(p.anomalous)
        sensors.append(p.sensor_anomalous)
        kind = np.full(len(p), "none", dtype=object)
        for j in reversed(range(len(p.labels))):
            kind[p.label_active[:, j]] = p.labels[j][0]
        kinds.append(kind)
    if not passes:
        return np.zeros(0, bool), np.zeros((0, len(SENSORS)), bool), np.zeros(0, object)
    return np.concatenate(y), np.vstack(sensors), np.concatenate(kinds).astype(str)
