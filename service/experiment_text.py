"""results.json and README.md of `fdir report experiments`, written from the runs' numbers.

Every sentence that states a number is a *fact*: a template and the JSON pointers (RFC 6901,
into results.json) of the numbers it is formatted with, kept beside the sentence in its
section's `facts`, so that a reader (and tests/test_experiments.py) can check each sentence
against the results. Comparatives ("lower", "the best") are chosen by code from the same
numbers. The claims table (`claims`) sets each thesis claim beside our number with the rule
that decides "reproduced" or "differs", and by how much.

The thesis's figures are images this report cannot reproduce; each section quotes their
captions and what the thesis's text says they show (THESIS), since the thesis is not shipped
with the project.
"""

from __future__ import annotations

import math
from pathlib import Path

THESIS = {
    "features": {
        "figures": "6.2-6.5",
        "captions": ["Figure 6.2: Local outlier factor during first 2 orbits. The red area is "
                     "when the sun reflection anomaly occurs",
                     "Figure 6.3: Local outlier factor during first 2 orbits. The red area is "
                     "when the magnetic moment disturbance occurs",
                     "Figures 6.4-6.5: Summation of absolute values in the moving average "
                     "during first 2 orbits."],
        "says": "LOF about 1 when nominal, peaks of 16 (reflection) and 12 (dipole).",
    },
    "recovery": {
        "figures": "7.1-7.2",
        "captions": ["Figure 7.1: Comparison of the estimation metric for each recovery "
                     "method during the sun reflection anomaly.",
                     "Figure 7.2: Comparison of the estimation metric for each recovery "
                     "method during the magnetic moment disturbance."],
        "says": "\"In Figure 7.1 it is clear that the EKF-ignore method outperforms both the "
                "EKF-combination and EKF-reset [...] The EKF-ignore method reduces the "
                "estimation metric a similar result of the EKF without any anomaly "
                "occurring.\" (7.1.1); for the dipole \"only ignore the magnetometer during "
                "the measurement update of the EKF does enhance the estimation performance\" "
                "(7.1.2).",
    },
    "detection": {
        "figures": "8.2-8.5, 8.9-8.10, 8.14-8.18",
        "captions": ["Figures 8.2/8.4/8.9/8.14/8.16: Estimation Metric of Decision Tree / "
                     "Random Forest / Support Vector Machines / Isolation Forest / Local "
                     "Outlier Factor at varying isolation percentages.",
                     "Figures 8.3/8.5/8.10/8.15/8.17: Prediction Accuracy of the same.",
                     "Figure 8.18: Comparison of Estimation Metric of Detection Methods with "
                     "an isolation accuracy of 100%."],
        "says": "\"the Decision Tree prediction accuracy can change from 99% to 92% after 30 "
                "orbits, due to an isolation accuracy change of 100% to 70%\" (8.1.2); the "
                "random forest's error rises \"to an estimation error of ±24° at 70% "
                "isolation accuracy from ±2° at 100%\" (8.1.4), the SVM's to about 44° "
                "(the thesis draft's list of headline figures); \"all three supervised learning methods have similar "
                "performances at an isolation accuracy of 100% [...] the Decision Tree is "
                "considered as the best supervised detection method of the three\". The "
                "sections on LOF (8.3) and the comparison (8.4) are headings only.",
    },
    "isolation": {
        "figures": "9.1-9.4",
        "captions": ["Figures 9.1-9.3: Estimation Metric of Decision Trees / Random Forest / "
                     "Support Vector Machines at varying [detection] percentages.",
                     "Figure 9.4: Comparison of Estimation Metric of Isolation Methods with a "
                     "detection accuracy of 100%."],
        "says": "Chapter 9 is headings and captions only; it has no result to compare with.",
    },
    "combined": {
        "figures": "10.1-10.2",
        "captions": ["Figure 10.1: Estimation Metric for Support Vector Machines with "
                     "different detection methods.",
                     "Figure 10.2: Estimation Metric for Support Vector Machines with "
                     "different feature extraction methods."],
        "says": "Chapter 10 is TODOs: \"Provide results of LOF with SVM\", \"Use the best "
                "unsupervised learning algorithm from chapter Detection and the best "
                "supervised learning algorithm from chapter Isolation\", reaction wheels, "
                "\"compare the FIDR methods trained on general sensor anomalies vs the trained "
                "on the practical anomalies\". The thesis draft's list of headline figures: reaction wheel failure: large.",
    },
}


def resolve(results: dict, pointer: str):
    """The value at a JSON pointer ("/a/b/0") in results."""
    value = results
    for part in pointer.lstrip("/").split("/"):
        part = part.replace("~1", "/").replace("~0", "~")
        value = value[int(part)] if isinstance(value, list) else value[part]
    return value


def pointer(*parts) -> str:
    return "/" + "/".join(str(p).replace("~", "~0").replace("/", "~1") for p in parts)


def fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


class Facts:
    """Sentences written from results (module docstring)."""

    def __init__(self, results: dict):
        self.results = results

    def say(self, into: list, template: str, **refs) -> str:
        """`template` formatted with each ref (pointer, format spec) read from the results;
        appended to `into` as {"text", "refs"}."""
        values = {name: resolve(self.results, p) for name, (p, _) in refs.items()}
        text = template.format(**{name: fmt(values[name], spec)
                                  for name, (_, spec) in refs.items()})
        into.append({"text": text, "refs": {name: {"pointer": p, "format": spec}
                                            for name, (p, spec) in refs.items()}})
        return text


def summary(run: dict, per_orbit: bool = False) -> dict:
    """What the report keeps of a run (experiment_runs.fly_case)."""
    s = run.get("scores") or {}
    out = {"error_mean_deg": run["error_deg"]["mean"], "error_p95_deg": run["error_deg"]["p95"],
           "error_max_deg": run["error_deg"]["max"], "accuracy": s.get("accuracy"),
           "precision": s.get("precision"), "recall": s.get("recall"),
           "event_f05": s.get("event_f05"), "isolation_f05": s.get("isolation_f05"),
           "events": s.get("events"), "delay_median_s": s.get("delay_median_s"),
           "delay_p95_s": s.get("delay_p95_s"), "alerts": run["alerts"],
           "commands": run["commands"], "steps": run["steps"], "wall_s": run["wall_s"],
           "anomalous_fraction": run["anomalous_fraction"]}
    if per_orbit:
        out["per_orbit_mean_deg"] = run["per_orbit_mean_deg"]
    return out


TIE = 0.01  # modes within 1 % of the least error count as equally good


def best_mode(by_mode: dict, order) -> str:
    """The first mode in `order` whose mean error is within TIE of the least."""
    least = min(by_mode[m]["error_mean_deg"] for m in order)
    return next(m for m in order if by_mode[m]["error_mean_deg"] <= (1 + TIE) * least)


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-")


def _sections(done: dict, timings: dict, best: tuple, cfg, recovery_names, accuracies,
              names) -> dict:
    """The sections' numbers from the runs (no text yet)."""
    learned, isolators, chi2 = names["learned"], names["isolators"], names["chi2"]
    acc_keys = [f"{a:g}" for a in accuracies]
    recovery = {"orbits": cfg.orbits, "learned_orbits": cfg.learned_orbits, "scenarios": {},
                "anomaly_free": summary(done["recovery/anomaly-free"], True),
                "best_model": f"{best[0]}+{best[1]}"}
    for title in recovery_names:
        block = {"none": summary(done[f"recovery/{title}/none"], True),
                 "png": f"recovery-{_slug(title)}.png"}
        for who in ("oracle", chi2, "best"):
            block[who] = {m: summary(done[f"recovery/{title}/{who}/{m}"], True)
                          for m in names["recoveries"]}
        block["best_mode_oracle"] = best_mode(block["oracle"], names["recoveries"])
        recovery["scenarios"][title] = block
    detection = {"orbits": cfg.orbits, "scenario": "sun_reflection",
                 "recovery": names["loop_recovery"], "png": "detection.png",
                 "rows": {d: {a: summary(done[f"detection/{d}/{a}"]) for a in acc_keys}
                          for d in (*learned, chi2)}}
    isolation = {"orbits": cfg.orbits, "scenario": "sun_reflection",
                 "recovery": names["loop_recovery"], "png": "isolation.png",
                 "rows": {i: {a: summary(done[f"isolation/{i}/{a}"]) for a in acc_keys}
                          for i in isolators}}
    combined = {
        "orbits": cfg.learned_orbits, "best_pair": {"detector": best[0], "isolator": best[1]},
        "unsupervised_detection": {d: {i: summary(done[f"combined/{d}/{i}"]) for i in isolators}
                                   for d in names["unsupervised"]},
        "supervised": {d: {i: summary(done[f"combined/{d}/{i}"]) for i in isolators}
                       for d in names["supervised"]},
        "baseline": summary(done[f"combined/{chi2}"]),
        "ablation": {label: summary(done[f"ablation/{label}"]) for label in names["ablation"]},
        "reaction_wheel": {n: summary(done[f"wheel/{n}"]) for n in ("none", "oracle", chi2,
                                                                    "best")},
        "training_data": {t: {e: summary(done[f"training/{t}/{e}"])
                              for e in ("practical", "generic")}
                          for t in ("generic", "practical", "main")},
    }
    combined["figures"] = [
        {"png": "combined-detectors.png", "xlabel": "mean estimation error [deg]",
         "title": "sun reflection: every detector with every isolator (thesis Figure 10.1)",
         "labels": [f"{d} + {i}" for d in learned for i in isolators] + [chi2],
         "values": [done[f"combined/{d}/{i}"]["error_deg"]["mean"]
                    for d in learned for i in isolators]
                   + [done[f"combined/{chi2}"]["error_deg"]["mean"]]},
        {"png": "combined-features.png", "xlabel": "mean estimation error [deg]",
         "title": "sun reflection: SVM + SVM on each feature set (thesis Figure 10.2)",
         "labels": list(names["ablation"]),
         "values": [done[f"ablation/{label}"]["error_deg"]["mean"]
                    for label in names["ablation"]]},
    ]
    return {"recovery": recovery, "detection": detection, "isolation": isolation,
            "combined": combined}


def _run_times(timings: dict, section_s: dict, total_s: float, machine: dict, config: dict,
               done: dict) -> dict:
    main = timings["main"]
    walls = {}
    for name, run in done.items():
        walls.setdefault(name.split("/")[0], []).append(run["wall_s"])
    return {"machine": machine, "config": config, "total_s": total_s, "sections_s": section_s,
            "runs_wall_s": {k: {"runs": len(v), "sum_s": sum(v)} for k, v in walls.items()},
            "training": {"samples": main["samples"], "features_fit_s": main["features_fit_s"],
                         "table_s": main["table_s"],
                         "detectors": main["detectors"], "isolators": main["isolators"]},
            "prediction": main["prediction"]}


def _beyond(done: dict, held_out: dict) -> dict:
    rows = []
    for name, run in sorted(done.items()):
        if run.get("scores") is None:
            continue
        s = run["scores"]
        rows.append({"run": name, "event_f05": s["event_f05"],
                     "isolation_f05": s["isolation_f05"], "events": s["events"],
                     "delay_median_s": s["delay_median_s"], "delay_p95_s": s["delay_p95_s"]})
    return {"held_out": held_out, "configurations": rows}


def _held_out(training_data: Path, recovery_names, names) -> dict:
    import json

    from fdir.simulator.scenario import load

    index = json.loads((training_data / "index.json").read_text())["passes"]
    evaluated = {Path(s).stem for s in names["evaluated"]}
    epochs = {s: load(names["scenario_path"](s)).epoch.isoformat().replace("+00:00", "Z")
              for s in sorted(evaluated)}
    training = [(p["seed"], p["epoch"]) for p in index]
    shared = sorted({f"{s} at {e} (training: {Path(p['scenario']).stem} seed {p['seed']})"
                     for s, e in epochs.items() for p in index if p["epoch"] == e})
    return {"eval_seed": names["eval_seed"], "eval_epochs": epochs,
            "training_seeds": sorted({s for s, _ in training}),
            "training_epochs": sorted({e for _, e in training}),
            "eval_epochs_in_training": shared,
            "eval_seed_in_training": names["eval_seed"] in {s for s, _ in training}}


def _claim(out: list, facts: Facts, claim: str, thesis, ours_pointer: str, rule: str,
           tolerance, why, spec: str = ".3g"):
    """One row of the claims table: `rule` is "relative" (reproduced if |ours - thesis| <=
    tolerance x |thesis|), "absolute" (<= tolerance), "at_most" (ours <= thesis), "at_least"
    (ours >= thesis) or "equals". `why` says why it differs: one text, or (when ours is
    below, when ours is above) for a number."""
    ours = resolve(facts.results, ours_pointer)
    result = verdict(thesis, ours, rule, tolerance)
    if isinstance(why, tuple):
        why = "" if ours is None or isinstance(ours, str) else why[0 if ours < thesis else 1]
    out.append({"claim": claim, "thesis": thesis, "ours": ours, "pointer": ours_pointer,
                "rule": rule, "tolerance": tolerance, "format": spec, "verdict": result,
                "difference": difference(thesis, ours, rule),
                "why": why if result == "differs" else ""})


def verdict(thesis, ours, rule: str, tolerance) -> str:
    if ours is None:
        return "not measured"
    ok = {"relative": lambda: abs(ours - thesis) <= tolerance * abs(thesis),
          "absolute": lambda: abs(ours - thesis) <= tolerance,
          "at_most": lambda: ours <= thesis,
          "at_least": lambda: ours >= thesis,
          "equals": lambda: ours == thesis}[rule]()
    return "reproduced" if ok else "differs"


def difference(thesis, ours, rule: str):
    """ours - thesis, and ours / thesis, for numbers; None otherwise."""
    if rule == "equals" or ours is None or isinstance(ours, str):
        return None
    return {"minus": ours - thesis,
            "ratio": ours / thesis if thesis else None}


def lof_windowed(results: dict) -> bool:
    """Whether the report's LOF is against the satellite's own window (`lof_window`)."""
    return any(p.get("lof_column") == "lof_window"
               for p in results["features"]["passes"].values())


def _claims(results: dict, facts: Facts, names) -> list:
    out = []
    f, r, d = "/features/passes", "/recovery", "/detection/rows"
    ekf = ("this simulator's EKF has the corrections the thesis's equations need (process "
           "noise in the prediction, the Joseph form with its transpose, a proper RK4), which "
           "keeps its estimate far closer than the thesis's")
    if lof_windowed(results):
        lof_size = ("the LOF scores each sample against the satellite's own last samples, not "
                    "against a reference: once an anomaly lasts, its samples are each other's "
                    "neighbours, and a slow one such as the dipole never stands out",
                    "the LOF scores each sample against the satellite's own last samples, not "
                    "against a reference: a reading that jumps stands out against all of them")
    else:
        lof_size = ("the LOF reference holds the anomaly-free steps of the training passes, "
                    "flown at other epochs: a held-out pass's nominal LOF is already above 1 "
                    "there, and the anomaly stands out less against it",
                    "the LOF reference holds the anomaly-free steps of the training passes, "
                    "flown at other epochs: part of a held-out pass's nominal readings lie "
                    "outside it")
    _claim(out, facts, "nominal LOF is about 1 (Figures 6.2-6.3)", 1.0,
           f"{f}/sun reflection/lof_nominal_median", "relative", 0.5, lof_size)
    _claim(out, facts, "LOF peaks at 16 during the sun reflection (Figure 6.2)", 16.0,
           f"{f}/sun reflection/lof_peak_anomalous", "relative", 0.5, lof_size)
    _claim(out, facts, "LOF peaks at 12 during the panel dipole (Figure 6.3)", 12.0,
           f"{f}/panel dipole/lof_peak_anomalous", "relative", 0.5, lof_size)
    _claim(out, facts, "the nominal estimation error stays below about 6 deg", 6.0,
           f"{r}/anomaly_free/error_max_deg", "at_most", None,
           (ekf, "the anomaly-free pass's estimate is worse than the thesis's bound"))
    _claim(out, facts, "without recovery the sun reflection drives the error up to about "
           "150 deg", 150.0, f"{r}/scenarios/sun reflection/none/error_max_deg", "relative",
           0.5, ("the reflection strikes when this simulator's panel geometry and attitude "
                 "let it, and the estimate that diverges is pulled back by the other sensors "
                 "between strikes", "the estimate diverges further than the thesis's"))
    _claim(out, facts, "EKF-ignore is the best recovery with perfect detection and isolation "
           "(sun reflection, Figure 7.1; a mode within 1 % of the least error counts as best, "
           "ignore first)", "ignore",
           f"{r}/scenarios/sun reflection/best_mode_oracle", "equals", None,
           "the one reflected sample that enters the filter before the exclusion lands (one "
           "step later, as in lock-step) turns the estimate by tens of degrees: EKF-reset "
           "re-runs the buffer without it, EKF-ignore cannot undo it")
    _claim(out, facts, "EKF-ignore is the best recovery for the panel dipole (Figure 7.2; "
           "likewise)",
           "ignore", f"{r}/scenarios/panel dipole/best_mode_oracle", "equals", None,
           "with perfect isolation the magnetometer is out whenever the dipole acts, and "
           "the modes differ only in the steps before the exclusion lands")
    _claim(out, facts, "with perfect detection and isolation EKF-ignore is close to the "
           "anomaly-free run (sun reflection): ratio of mean errors at most 1.5", 1.5,
           "/claims_inputs/ignore_over_free", "at_most", None,
           ("", "EKF-ignore keeps the reflected sample's update that entered before the "
                "exclusion (see the row before)"))
    accuracy_why = ("the accuracy here is that of the alerts in the loop, step by step, "
                    "against \"some anomaly is active\": a wrong isolation lets reflected "
                    "samples into the filter, and once the estimate has diverged the alerts on "
                    "its innovations no longer follow the anomaly", "the accuracy here is that of "
                    "the alerts in the loop against \"some anomaly is active\", on a pass "
                    "where the anomaly is active a small part of the time: staying quiet "
                    "scores high")
    _claim(out, facts, "decision-tree detection accuracy 99 % at 100 % isolation accuracy",
           0.99, f"{d}/decision-tree/1/accuracy", "absolute", 0.03, accuracy_why)
    _claim(out, facts, "decision-tree detection accuracy 92 % at 70 % isolation accuracy",
           0.92, f"{d}/decision-tree/0.7/accuracy", "absolute", 0.03, accuracy_why)
    orbits = results["detection"]["orbits"]
    shorter = "" if orbits >= 30 else \
        f"; and the passes here are {orbits:g} orbits, not the thesis's 30"
    for name, at_100, at_70 in (("random-forest", 2.0, 24.0), ("svm", 2.0, 44.0)):
        for accuracy, value in (("1", at_100), ("0.7", at_70)):
            _claim(out, facts, f"{name} detection: mean estimation error about {value:g} deg "
                   f"at {100 * float(accuracy):g} % isolation accuracy", value,
                   f"{d}/{name}/{accuracy}/error_mean_deg", "relative", 0.5,
                   (f"{ekf}; with EKF-reset, the guard that keeps one vector sensor in the "
                    "filter and exclusions that end 30 calm steps later, a wrong isolation "
                    f"costs little{shorter}",
                    "this detector misses reflected samples in the loop (its "
                    "prediction accuracy in the table), and each one let into the filter "
                    "turns the estimate by tens of degrees: the pass's error is that of the "
                    "diverged estimate, as without FDIR"))
    _claim(out, facts, "the decision tree is the best supervised detector at isolation "
           "accuracies below 100 % (lowest mean error over 90, 80 and 70 %)", "decision-tree",
           "/claims_inputs/best_supervised_below_100", "equals", None,
           "the detectors alarm on nearly the same steps of this pass, so the isolation's "
           "draws, not the detector, set the differences")
    _claim(out, facts, "the three supervised detectors perform alike at 100 % isolation "
           "accuracy (largest / smallest mean error at most 2)", 2.0,
           "/claims_inputs/supervised_spread_at_100", "at_most", None,
           ("", "one of them alarms where the others do not (false alerts or missed "
                "reflections), and each reflected sample let in costs the estimate"))
    _claim(out, facts, "a reaction-wheel failure has a large effect on the estimate without "
           "FDIR (mean error at least 10 x the anomaly-free pass's)", 10.0,
           "/claims_inputs/wheel_over_free", "at_least", None,
           ("the estimator's model update goes on using the commanded torque, but the sensors "
            "keep correcting it every step: the attitude control suffers more than the "
            "estimate", ""))
    return out


def _claims_inputs(results: dict, names) -> dict:
    rec = results["recovery"]
    refl = rec["scenarios"]["sun reflection"]
    det = results["detection"]["rows"]
    below = [a for a in det["decision-tree"] if a != "1"]

    def mean_below(d):
        values = [det[d][a]["error_mean_deg"] for a in below]
        return sum(values) / len(values) if values else math.inf

    at_100 = [det[d]["1"]["error_mean_deg"] for d in names["supervised"]]
    return {
        "ignore_over_free": refl["oracle"]["ignore"]["error_mean_deg"]
        / rec["anomaly_free"]["error_mean_deg"],
        "best_supervised_below_100": min(names["supervised"], key=mean_below),
        "supervised_spread_at_100": max(at_100) / min(at_100),
        "wheel_over_free": results["combined"]["reaction_wheel"]["none"]["error_mean_deg"]
        / rec["anomaly_free"]["error_mean_deg"],
    }


def assemble(done, timings, best, features, training_data, cfg, section_s, total_s, machine,
             config, names) -> dict:
    """results.json: the sections' numbers, their facts and the claims."""
    results = {"features": features}
    results.update(_sections(done, timings, best, cfg, names["recovery_scenarios"],
                             names["accuracies"], names))
    results["run_times"] = _run_times(timings, section_s, total_s, machine, config, done)
    results["beyond"] = _beyond(done, _held_out(training_data, names["recovery_scenarios"],
                                                names))
    results["claims_inputs"] = _claims_inputs(results, names)
    facts = Facts(results)
    for section in THESIS:
        results[section]["thesis"] = THESIS[section]
    _write_facts(results, facts, names)
    claims = _claims(results, facts, names)
    results["claims"] = {"inputs": results.pop("claims_inputs"), "rows": claims}
    for row in claims:
        row["pointer"] = row["pointer"].replace("/claims_inputs/", "/claims/inputs/")
    return results


def _best_of(rows: dict, key="error_mean_deg"):
    return min(rows, key=lambda k: rows[k][key])


def _write_facts(results: dict, facts: Facts, names):
    for section in ("features", "recovery", "detection", "isolation", "combined", "run_times",
                    "beyond"):
        results[section]["facts"] = []
    say = facts.say
    out = results["features"]["facts"]
    for title in results["features"]["passes"]:
        p = pointer("features", "passes", title)
        say(out, f"{title}: nominal LOF median {{median}} (p99 {{p99}}), peak while the anomaly "
                 f"is active {{peak}}; SAVMA nominal median {{smed}}, peak while active {{speak}}.",
            median=(f"{p}/lof_nominal_median", ".3g"), p99=(f"{p}/lof_nominal_p99", ".3g"),
            peak=(f"{p}/lof_peak_anomalous", ".3g"), smed=(f"{p}/savma_nominal_median", ".3g"),
            speak=(f"{p}/savma_peak_anomalous", ".3g"))
    out = results["recovery"]["facts"]
    say(out, "The anomaly-free pass: mean estimation error {mean} deg, max {max} deg.",
        mean=("/recovery/anomaly_free/error_mean_deg", ".3f"),
        max=("/recovery/anomaly_free/error_max_deg", ".3f"))
    for title, block in results["recovery"]["scenarios"].items():
        p = pointer("recovery", "scenarios", title)
        errors = [block["oracle"][m]["error_mean_deg"] for m in names["recoveries"]]
        verdict_text = "the three agree within 1 %" if max(errors) <= (1 + TIE) * min(errors) \
            else f"EKF-{block['best_mode_oracle']} is the lowest"
        say(out, f"{title}: without FDIR the mean error is {{none}} deg (max {{nmax}}); with "
                 f"perfect detection and isolation EKF-ignore gives {{ig}}, EKF-reset {{re}}, "
                 f"EKF-combination {{co}} deg: {verdict_text}.",
            none=(f"{p}/none/error_mean_deg", ".3f"), nmax=(f"{p}/none/error_max_deg", ".1f"),
            ig=(f"{p}/oracle/ignore/error_mean_deg", ".3f"),
            re=(f"{p}/oracle/reset/error_mean_deg", ".3f"),
            co=(f"{p}/oracle/combination/error_mean_deg", ".3f"))
        say(out, f"{title}, the same with the χ² baseline: {{ig}} / {{re}} / {{co}} deg; with "
                 f"the best learned pair ({results['recovery']['best_model']}): {{big}} / "
                 f"{{bre}} / {{bco}} deg (ignore / reset / combination).",
            ig=(f"{p}/{names['chi2']}/ignore/error_mean_deg", ".3f"),
            re=(f"{p}/{names['chi2']}/reset/error_mean_deg", ".3f"),
            co=(f"{p}/{names['chi2']}/combination/error_mean_deg", ".3f"),
            big=(f"{p}/best/ignore/error_mean_deg", ".3f"),
            bre=(f"{p}/best/reset/error_mean_deg", ".3f"),
            bco=(f"{p}/best/combination/error_mean_deg", ".3f"))
    for section, half in (("detection", "isolation"), ("isolation", "detection")):
        out = results[section]["facts"]
        rows = results[section]["rows"]
        at_100 = {n: r["1"] for n, r in rows.items()}
        best = _best_of(at_100)
        worst_70 = max(rows, key=lambda n: rows[n]["0.7"]["error_mean_deg"])
        for name in rows:
            p = pointer(section, "rows", name)
            say(out, f"{name}: mean error {{e100}} deg at 100 % {half} accuracy, {{e70}} deg at "
                     f"70 %; prediction accuracy {{a100}} and {{a70}}.",
                e100=(f"{p}/1/error_mean_deg", ".3f"), e70=(f"{p}/0.7/error_mean_deg", ".3f"),
                a100=(f"{p}/1/accuracy", ".3f"), a70=(f"{p}/0.7/accuracy", ".3f"))
        say(out, f"At 100 % {half} accuracy {best} keeps the estimate best ({{e}} deg); at 70 % "
                 f"{worst_70} suffers most ({{w}} deg).",
            e=(pointer(section, "rows", best, "1", "error_mean_deg"), ".3f"),
            w=(pointer(section, "rows", worst_70, "0.7", "error_mean_deg"), ".3f"))
    out = results["combined"]["facts"]
    c = results["combined"]
    bd, bi = c["best_pair"]["detector"], c["best_pair"]["isolator"]
    group = "supervised" if bd in c["supervised"] else "unsupervised_detection"
    say(out, f"The least mean error of every detector-isolator pair: {bd} with the {bi} "
             f"isolator, {{e}} deg (event F0.5 {{f}}, isolation F0.5 {{i}}); the χ² baseline "
             f"{{b}} deg.",
        e=(pointer("combined", group, bd, bi, "error_mean_deg"), ".3f"),
        f=(pointer("combined", group, bd, bi, "event_f05"), ".3f"),
        i=(pointer("combined", group, bd, bi, "isolation_f05"), ".3f"),
        b=("/combined/baseline/error_mean_deg", ".3f"))
    say(out, "LOF detection with SVM isolation (the thesis's TODO of 10.1): mean error {e} deg, "
             "per-step accuracy {a}, event F0.5 {f}.",
        e=("/combined/unsupervised_detection/lof/svm/error_mean_deg", ".3f"),
        a=("/combined/unsupervised_detection/lof/svm/accuracy", ".3f"),
        f=("/combined/unsupervised_detection/lof/svm/event_f05", ".3f"))
    best_features = _best_of(c["ablation"])
    least = c["ablation"][best_features]["error_mean_deg"]
    tied = [label for label, run in c["ablation"].items()
            if run["error_mean_deg"] <= (1 + TIE) * least]
    say(out, f"Feature ablation (SVM + SVM): the least error with {' and '.join(tied)} "
             f"({{e}} deg{' within 1 %' if len(tied) > 1 else ''}); all features {{a}} deg.",
        e=(pointer("combined", "ablation", best_features, "error_mean_deg"), ".3f"),
        a=(pointer("combined", "ablation", "all", "error_mean_deg"), ".3f"))
    say(out, "Reaction-wheel failure: mean error without FDIR {n} deg, with the oracle {o}, the "
             "χ² baseline {c}, the best pair {b} deg (no sensor is at fault: the oracle excludes "
             "nothing).",
        n=("/combined/reaction_wheel/none/error_mean_deg", ".3f"),
        o=("/combined/reaction_wheel/oracle/error_mean_deg", ".3f"),
        c=(pointer("combined", "reaction_wheel", names["chi2"], "error_mean_deg"), ".3f"),
        b=("/combined/reaction_wheel/best/error_mean_deg", ".3f"))
    for tested in ("practical", "generic"):
        p = lambda t: pointer("combined", "training_data", t, tested)  # noqa: E731
        say(out, f"Tested on the {tested} anomaly: trained on generic faults {{g}} deg "
                 f"(event F0.5 {{gf}}), on practical anomalies {{p}} deg (event F0.5 {{pf}}), "
                 f"on both {{b}} deg (event F0.5 {{bf}}).",
            g=(f"{p('generic')}/error_mean_deg", ".3f"), gf=(f"{p('generic')}/event_f05", ".3f"),
            p=(f"{p('practical')}/error_mean_deg", ".3f"),
            pf=(f"{p('practical')}/event_f05", ".3f"),
            b=(f"{p('main')}/error_mean_deg", ".3f"), bf=(f"{p('main')}/event_f05", ".3f"))
    out = results["run_times"]["facts"]
    again = "timing again" in results["run_times"]["sections_s"]
    say(out, "The whole report took {t} s: datasets {d} s, training {tr} s, runs {r} s"
             + (", the trained models timed again over other timing rows {ta} s." if again
                else "."),
        t=("/run_times/total_s", ".0f"), d=("/run_times/sections_s/datasets", ".0f"),
        tr=("/run_times/sections_s/training", ".0f"), r=("/run_times/sections_s/runs", ".0f"),
        **({"ta": ("/run_times/sections_s/timing again", ".0f")} if again else {}))
    out = results["beyond"]["facts"]
    say(out, "Every pass above is flown with seed {s}, which no training pass has "
             "(training seeds {ts}), at its scenario's own epoch.",
        s=("/beyond/held_out/eval_seed", "d"), ts=("/beyond/held_out/training_seeds", ""))


def markdown(results: dict) -> str:
    """README.md: each section's thesis quote, figures, tables and facts."""
    from .experiment_markdown import render

    return render(results)
