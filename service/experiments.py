"""`fdir report experiments`: the thesis's chapters 6 to 10, reproduced and finished on this
simulator, as one report (README.md, results.json, one PNG per figure).

What it flies, in order (every run is cached by what it is flown with, under DIR/cache, so an
interrupted report flies only what it had not; `--jobs` runs that many at a time):
1. datasets (service/dataset.py): the training passes, the anomaly scenarios TRAINING with
   seeds 1..N (`--seeds`) of `--train-orbits` each, flown with the oracle 5 steps late in the
   loop (`fdir dataset --fdir oracle --oracle-delay-steps 5`, as bench/learned.py trains);
   and the features passes, the reflection and the dipole over the first 2 orbits without
   FDIR;
2. the models (service/experiment_models.py): every detector with every isolator on the
   features ALL_FEATURES, the feature ablation and the generic / practical training data with
   the SVM for both;
3. the runs (service/experiment_runs.py), each an EVAL_SEED pass at its scenario's own epoch,
   neither of which a training pass has: at `--orbits` the recovery passes (none, the oracle
   and the χ² baseline under every recovery mode) and the detection and isolation sweeps
   (the degraded oracle of models/degraded.py for the accuracies, a learned half in the
   loop); at `--learned-orbits`, which the time budget sets shorter (a learned diagnosis
   flies at about half the oracle's speed), the best learned pair under every recovery mode
   and every combination of chapter 10.
The text and the claims table are written from the numbers (service/experiment_text.py).
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import platform
import shlex
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from tqdm import tqdm

from . import experiment_text
from .dataset import build_dataset
from .experiment_models import LOF_SPEC, Group, train_groups
from .experiment_plots import (plot_accuracy_sweep, plot_bars, plot_feature_pass,
                               plot_recovery)
from .experiment_runs import key, run_cached

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "examples" / "scenarios"
PRACTICAL = ("sun_reflection", "panel_dipole", "moon_in_horizon_fov")
GENERIC = ("magnetometer_bias_3deg", "bias", "noise", "stuck")
# nominal first: the first pass of a dataset keeps its scenario's epoch, which then is no
# evaluation pass's (the reflection's is the reflection scenario's own)
TRAINING = ("nominal", *PRACTICAL, *GENERIC)
RECOVERY_SCENARIOS = {"sun reflection": "sun_reflection", "panel dipole": "panel_dipole",
                      "magnetometer bias 6 deg": "magnetometer_bias"}
RECOVERIES = ("ignore", "reset", "combination")
ACCURACIES = (1.0, 0.9, 0.8, 0.7)
SUPERVISED = ("decision-tree", "random-forest", "svm")
UNSUPERVISED = ("isolation-forest", "extended-isolation-forest", "lof")
LEARNED = (*SUPERVISED, *UNSUPERVISED)
ISOLATORS = SUPERVISED
CHI2 = "innovation-chi2"
ALL_FEATURES = ("lof", "regression", "nis", "window")
ABLATION = {"none (raw measurements)": ("raw",), "LOF": ("lof",),
            "regression innovation": ("regression",), "NIS": ("nis",), "all": ALL_FEATURES}
BOTH = ("svm", "svm")  # the ablation's and the training-data comparison's pair
ISOLATION_DETECTOR = "extended-isolation-forest"  # its bundles carry the isolators of ch 9
EVAL_SEED = 1000
DEGRADE_SEED = 7
LOOP_RECOVERY = "reset"  # the learned sections' recovery (the recovery section says why)
ORACLE_DELAY_STEPS = 5
PERSISTENCE = (3, 5)


@dataclass(frozen=True)
class Config:
    orbits: float = 30.0
    learned_orbits: float = 5.0
    seeds: int = 3
    train_orbits: float = 2.0
    features_orbits: float = 2.0
    timing_samples: int = 1000


def _scenario(name: str) -> str:
    return str(SCENARIOS / f"{name}.toml")


def groups() -> list[Group]:
    """Every model group the report trains."""
    out = [Group("main", ALL_FEATURES, tuple((d, i) for d in (*LEARNED, CHI2)
                                             for i in ISOLATORS), timed=True)]
    out += [Group(f"features-{'-'.join(features)}", features, (BOTH,))
            for features in ABLATION.values() if features != ALL_FEATURES]
    out += [Group("generic", ALL_FEATURES, (BOTH,), ("nominal", *GENERIC)),
            Group("practical", ALL_FEATURES, (BOTH,), ("nominal", *PRACTICAL))]
    return out


class _Runner:
    """Runs cases (experiment_runs.fly_case) `jobs` at a time, cached, with one progress bar."""

    def __init__(self, cache: Path, jobs: int, bar):
        self.cache = cache / "runs"
        self.cache.mkdir(parents=True, exist_ok=True)
        self.bar = bar
        self.pool = multiprocessing.get_context("spawn").Pool(jobs) if jobs > 1 else None
        self.pending: dict = {}
        self.done: dict = {}

    def submit(self, cases: dict):
        for name, case in cases.items():
            if name in self.done or name in self.pending:
                continue
            if self.pool is None or (self.cache / f"{key(case)}.json").exists():
                self.pending[name] = ("now", case)
            else:
                self.pending[name] = ("pool", self.pool.apply_async(
                    run_cached, (case, str(self.cache))))

    def collect(self, names=None) -> dict:
        for name in list(names if names is not None else self.pending):
            if name not in self.pending:
                continue
            how, job = self.pending.pop(name)
            self.done[name] = run_cached(job, str(self.cache)) if how == "now" else job.get()
            self.bar.update(1)
        return self.done

    def close(self):
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()


def _case(scenario: str, orbits: float, detector, recovery: str = LOOP_RECOVERY,
          degraded=None, anomalies: bool = True) -> dict:
    return {"scenario": _scenario(scenario), "seed": EVAL_SEED, "orbits": orbits,
            "detector": None if detector is None else str(detector), "recovery": recovery,
            "degraded": degraded, "anomalies": anomalies}


def _cases_recovery(cfg: Config, best: str | None) -> dict:
    """The recovery section's cases; with `best`, those of the best learned pair."""
    out = {}
    for title, scenario in RECOVERY_SCENARIOS.items():
        if best is not None:
            for mode in RECOVERIES:
                out[f"recovery/{title}/best/{mode}"] = _case(scenario, cfg.learned_orbits, best,
                                                             mode)
            continue
        out[f"recovery/{title}/none"] = _case(scenario, cfg.orbits, None, "ignore")
        for mode in RECOVERIES:
            out[f"recovery/{title}/oracle/{mode}"] = _case(scenario, cfg.orbits, "oracle", mode)
            out[f"recovery/{title}/{CHI2}/{mode}"] = _case(scenario, cfg.orbits, CHI2, mode)
    if best is None:
        out["recovery/anomaly-free"] = _case("sun_reflection", cfg.orbits, None, "ignore",
                                             anomalies=False)
    return out


def _cases_learned(cfg: Config, models: Path) -> dict:
    """Detection and isolation (`--orbits`, the thesis's "after 30 orbits"), and chapter 10's
    cases (`--learned-orbits`; the best pair's excepted)."""
    o, out = cfg.learned_orbits, {}

    def bundle(group, detector, isolator):
        return str(models / group / f"{detector}+{isolator}")

    for accuracy in ACCURACIES:
        for d in (*LEARNED, CHI2):
            detector = CHI2 if d == CHI2 else bundle("main", d, "svm")
            out[f"detection/{d}/{accuracy:g}"] = _case(
                "sun_reflection", cfg.orbits, detector,
                degraded={"isolation": accuracy, "seed": DEGRADE_SEED})
        for i in ISOLATORS:
            out[f"isolation/{i}/{accuracy:g}"] = _case(
                "sun_reflection", cfg.orbits, bundle("main", ISOLATION_DETECTOR, i),
                degraded={"detection": accuracy, "seed": DEGRADE_SEED})
    for d in LEARNED:
        for i in ISOLATORS:
            out[f"combined/{d}/{i}"] = _case("sun_reflection", o, bundle("main", d, i))
    out[f"combined/{CHI2}"] = _case("sun_reflection", o, CHI2)
    for label, features in ABLATION.items():
        group = "main" if features == ALL_FEATURES else f"features-{'-'.join(features)}"
        out[f"ablation/{label}"] = _case("sun_reflection", o, bundle(group, *BOTH))
    for trained in ("generic", "practical", "main"):
        for tested, scenario in (("practical", "sun_reflection"),
                                 ("generic", "bias")):
            out[f"training/{trained}/{tested}"] = _case(scenario, o, bundle(trained, *BOTH))
    for name, detector in (("none", None), ("oracle", "oracle"), (CHI2, CHI2)):
        out[f"wheel/{name}"] = _case("reaction_wheel_failure", o, detector)
    return out


def _best_pair(done: dict) -> tuple[str, str]:
    """The (detector, isolator) of chapter 10 with the least mean estimation error."""
    pairs = [(d, i) for d in LEARNED for i in ISOLATORS]
    return min(pairs, key=lambda p: done[f"combined/{p[0]}/{p[1]}"]["error_deg"]["mean"])


def _features_data(cfg: Config, cache: Path, jobs: int) -> Path:
    out = cache / f"datasets/features-{cfg.features_orbits:g}"
    if not (out / "index.json").exists():
        build_dataset([_scenario("sun_reflection"), _scenario("panel_dipole")], 1, out,
                      jobs=min(jobs, 2), orbits=cfg.features_orbits, first_seed=EVAL_SEED)
    return out


def _training_data(cfg: Config, cache: Path, jobs: int) -> Path:
    out = cache / f"datasets/train-{cfg.seeds}x{cfg.train_orbits:g}"
    if not (out / "index.json").exists():
        build_dataset([_scenario(s) for s in TRAINING], cfg.seeds, out, jobs=jobs,
                      orbits=cfg.train_orbits, fdir="oracle",
                      oracle_delay_steps=ORACLE_DELAY_STEPS)
    return out


def experiments_report(out_dir, cfg: Config = Config(), jobs: int = 1,
                       quiet: bool = False) -> Path:
    """Write DIR/README.md, DIR/results.json and the PNGs (module docstring); returns the
    README's path."""
    out_dir = Path(out_dir)
    cache = out_dir / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    (out_dir / ".gitignore").write_text("cache/\n")
    recovery_cases = _cases_recovery(cfg, None)
    n_learned = len(_cases_learned(cfg, cache)) + len(RECOVERY_SCENARIOS) * len(RECOVERIES) + 1
    with tqdm(total=3 + len(groups()) + len(recovery_cases) + n_learned, unit="step",
              desc="experiments", disable=True if quiet else None) as bar:
        runner = _Runner(cache, jobs, bar)
        try:
            t = time.perf_counter()
            bar.set_postfix_str("datasets")
            training_data = _training_data(cfg, cache, jobs)
            bar.update(1)
            features_data = _features_data(cfg, cache, jobs)
            bar.update(1)
            section_s = _spent(cache, "datasets", time.perf_counter() - t)
            t = time.perf_counter()
            bar.set_postfix_str("training")
            models = cache / "models" / training_data.name
            timings, retime_s = train_groups(training_data, groups(), models, PERSISTENCE,
                                             cfg.timing_samples,
                                             progress=lambda name: bar.update(1))
            section_s = _spent(cache, "training", time.perf_counter() - t - retime_s)
            if retime_s:  # trained groups timed again for other timing rows: not training
                section_s = _spent(cache, "timing again", retime_s)
            t = time.perf_counter()
            bar.set_postfix_str("runs")
            # the oracle's and the baseline's passes need no model, yet they fly only now: two
            # runs beside the training, two workers on two cores, made its fits slower and
            # its one-row prediction times' p99 4-8 ms (the scheduler's time slices), which
            # the run-time section would have shown as the models'
            runner.submit(recovery_cases)
            learned = _cases_learned(cfg, models)
            runner.submit(learned)
            done = runner.collect()
            best = _best_pair(done)
            best_bundle = models / "main" / f"{best[0]}+{best[1]}"
            final = _cases_recovery(cfg, best_bundle)
            final["wheel/best"] = _case("reaction_wheel_failure", cfg.learned_orbits,
                                        best_bundle)
            runner.submit(final)
            done = runner.collect()
            section_s = _spent(cache, "runs", time.perf_counter() - t)
            bar.set_postfix_str("report")
            features = _features_section(features_data, models, out_dir, cfg)
            results = experiment_text.assemble(
                done, timings, best, features, training_data, cfg, section_s,
                sum(section_s.values()), _machine(),
                config_json(cfg, command(out_dir, cfg, jobs)), _names())
            bar.update(1)
        finally:
            runner.close()
    _plots(out_dir, results)
    (out_dir / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    path = out_dir / "README.md"
    path.write_text(experiment_text.markdown(results))
    return path


def _spent(cache: Path, phase: str, seconds: float) -> dict:
    """Add the seconds a phase took to those of earlier invocations (a resumed report's
    phases are the sum of its parts); returns every phase's total so far."""
    path = cache / "phases.json"
    phases = json.loads(path.read_text()) if path.exists() else {}
    phases[phase] = phases.get(phase, 0.0) + seconds
    path.write_text(json.dumps(phases, indent=1) + "\n")
    return phases


def _machine() -> dict:
    return {"processor": platform.processor() or platform.machine(),
            "cpus": multiprocessing.cpu_count(), "python": platform.python_version(),
            "system": platform.platform()}


def _names() -> dict:
    """What experiment_text needs to know of the report's design."""
    return {"learned": LEARNED, "isolators": ISOLATORS, "chi2": CHI2, "recoveries": RECOVERIES,
            "unsupervised": UNSUPERVISED, "supervised": SUPERVISED, "ablation": list(ABLATION),
            "loop_recovery": LOOP_RECOVERY, "recovery_scenarios": list(RECOVERY_SCENARIOS),
            "accuracies": ACCURACIES, "eval_seed": EVAL_SEED, "scenario_path": _scenario,
            "evaluated": ["sun_reflection", "panel_dipole", "magnetometer_bias", "bias",
                          "reaction_wheel_failure"]}


FEATURE_TITLES = {"sun_reflection": "sun reflection", "panel_dipole": "panel dipole"}


def _features_section(features_data: Path, models: Path, out_dir: Path, cfg: Config) -> dict:
    """LOF and SAVMA over the features passes (the main bundle's fitted features), their
    nominal level and their peak while the anomaly is active; one PNG a pass."""
    import numpy as np

    from fdir.models import bundle as bundles
    from fdir.models.features import lof_column

    from .passes import read_dataset

    fitted = bundles.load(models / "main" / f"{BOTH[0]}+{BOTH[1]}").features
    out = {"orbits": cfg.features_orbits, "seed": EVAL_SEED, "passes": {}}
    for p in read_dataset(features_data):
        title = FEATURE_TITLES[Path(p.scenario).stem]
        X, names = fitted.table(p)
        column = lof_column(names)
        lof, savma = X[:, names.index(column)], X[:, names.index("regression_savma")]
        active = p.anomalous
        png = f"features-{Path(p.scenario).stem.replace('_', '-')}.png"
        plot_feature_pass(out_dir / png, title, p.t_s, lof, savma, active)

        def level(values, q):
            return float(np.percentile(values[~active], q)) if (~active).any() else None

        def peak(values):
            return float(values[active].max()) if active.any() else None

        out["passes"][title] = {
            "png": png, "epoch": p.epoch, "anomalous_fraction": float(active.mean()),
            "lof_column": column,
            "lof_nominal_median": level(lof, 50), "lof_nominal_p99": level(lof, 99),
            "lof_peak_anomalous": peak(lof), "savma_nominal_median": level(savma, 50),
            "savma_peak_anomalous": peak(savma)}
    return out


def _plots(out_dir: Path, results: dict):
    plot_recovery(out_dir, results["recovery"])
    plot_accuracy_sweep(out_dir / results["detection"]["png"], results["detection"],
                        "isolation")
    plot_accuracy_sweep(out_dir / results["isolation"]["png"], results["isolation"],
                        "detection")
    for figure in results["combined"]["figures"]:
        plot_bars(out_dir / figure["png"], figure)


_OPTIONS = {"orbits": "--orbits", "learned_orbits": "--learned-orbits", "seeds": "--seeds",
            "train_orbits": "--train-orbits", "timing_samples": "--timing-samples"}


def command(out_dir, cfg: Config, jobs: int) -> str:
    """The command that writes this report again: its folder, the options that differ from
    their defaults, and its processes."""
    default = Config()
    words = ["fdir report experiments --out", shlex.quote(str(out_dir))]
    words += [f"{option} {getattr(cfg, field):g}" for field, option in _OPTIONS.items()
              if getattr(cfg, field) != getattr(default, field)]
    return " ".join(words + [f"--jobs {jobs}"])


def config_json(cfg: Config, regenerate: str) -> dict:
    return {**asdict(cfg), "training_scenarios": list(TRAINING), "eval_seed": EVAL_SEED,
            "degrade_seed": DEGRADE_SEED, "loop_recovery": LOOP_RECOVERY,
            "oracle_delay_steps": ORACLE_DELAY_STEPS, "persistence": list(PERSISTENCE),
            "features": list(ALL_FEATURES), "lof": LOF_SPEC, "regenerate": regenerate}
