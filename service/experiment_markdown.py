"""README.md of `fdir report experiments`, rendered from results.json alone: the sections'
thesis quotes, figures, tables of numbers and facts (service/experiment_text.py)."""

from __future__ import annotations

from .experiment_text import fmt, lof_windowed


def _features_text(cfg: dict) -> str:
    lof = cfg.get("lof", {})
    names = [f"lof (against the satellite's last {lof['lof_window']} samples, no reference)"
             if f == "lof" and lof.get("lof_window") and not lof.get("lof_reference", True)
             else f for f in cfg["features"]]
    return ", ".join(names)


def _f(value, spec=".3f"):
    return fmt(value, spec)


def _thesis(section: dict) -> list[str]:
    t = section["thesis"]
    lines = [f"Thesis figures {t['figures']} (the thesis's images are not reproduced here; "
             "their captions and what the thesis says of them):", ""]
    lines += [f"> {caption}" for caption in t["captions"]]
    return lines + ["", f"The thesis: {t['says']}", ""]


def _facts(section: dict) -> list[str]:
    return [f"* {fact['text']}" for fact in section["facts"]] + [""]


def _table(header, rows) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
        ["| " + " | ".join(str(c) for c in row) + " |" for row in rows] + [""]


def _run_row(s: dict) -> list:
    return [_f(s["error_mean_deg"]), _f(s["error_p95_deg"]), _f(s["error_max_deg"], ".1f"),
            _f(s["accuracy"]), _f(s["event_f05"]), _f(s["isolation_f05"]),
            _f(s["delay_median_s"], ".0f"), s["alerts"]]


RUN_HEADER = ["error mean [deg]", "p95", "max", "prediction accuracy", "event F0.5",
              "isolation F0.5", "delay median [s]", "alerts"]


def _features(r: dict) -> list[str]:
    s = r["features"]
    lines = ["## 1. Features (thesis chapter 6)", ""] + _thesis(s)
    lines += [f"Ours: the {s['orbits']:g} first orbits of the sun-reflection and panel-dipole "
              f"passes (seed {s['seed']}, no FDIR), the features fitted on the training "
              "passes' anomaly-free steps (the report's main bundle)."
              + (" The LOF is the window's (`lof_window`): each sample against the "
                 "satellite's own last samples, standardised as the training passes' "
                 "anomaly-free steps are, starting afresh where a sensor's reading is lost or "
                 "back. The thesis's LOF against a reference of nominal samples, learned here "
                 "on the training passes' other epochs, scored this pass's nominal samples far "
                 "above 1 and sent the supervised detectors' false alarms up (docs/"
                 "performance.md, bench/lof_epochs.py)."
                 if lof_windowed(r) else ""), ""]
    for title, p in s["passes"].items():
        lines += [f"![{title}]({p['png']})", ""]
    return lines + _facts(s)


def _recovery(r: dict) -> list[str]:
    s = r["recovery"]
    lines = ["## 2. Recovery (thesis chapter 7)", ""] + _thesis(s)
    lines += [f"Ours: {s['orbits']:g} orbits per pass ({s['learned_orbits']:g} for the best "
              "learned pair); the per-orbit mean of the estimation error (left: perfect "
              "detection and isolation, the in-process oracle; right: the χ² baseline and the "
              "best learned pair of section 5 instead).", ""]
    for title, block in s["scenarios"].items():
        lines += [f"### {title}", "", f"![{title}]({block['png']})", ""]
        rows = [["none", "-", *_run_row(block["none"])]]
        for who in ("oracle", "innovation-chi2", "best"):
            for mode, run in block[who].items():
                rows.append([who if who != "best" else f"best ({s['best_model']})", mode,
                             *_run_row(run)])
        lines += _table(["diagnosis", "recovery", *RUN_HEADER], rows)
    return lines + _facts(s)


def _sweep(r: dict, name: str, number: str, half: str) -> list[str]:
    s = r[name]
    lines = [f"## {number} (thesis chapter {'8' if name == 'detection' else '9'})", ""]
    lines += _thesis(s)
    lines += [f"Ours: the sun-reflection pass, {s['orbits']:g} orbits, EKF-{s['recovery']}; "
              f"the {half} is read off the truth and right with the probability given "
              "(models/degraded.py, fixed seed). Prediction accuracy: the per-step alarms of "
              "the alerts in the loop against \"some anomaly is active\".", "",
              f"![{name}]({s['png']})", ""]
    rows = []
    for method, by in s["rows"].items():
        for accuracy, run in by.items():
            rows.append([method, f"{100 * float(accuracy):g} %", *_run_row(run)])
    return lines + _table(["method", f"{half} accuracy", *RUN_HEADER], rows) + _facts(s)


def _combined(r: dict) -> list[str]:
    s = r["combined"]
    lines = ["## 5. Combined (thesis chapter 10)", ""] + _thesis(s)
    lines += [f"Ours: {s['orbits']:g} orbits per pass, EKF-reset, both halves learned.", ""]
    for figure in s["figures"]:
        lines += [f"![{figure['title']}]({figure['png']})", ""]
    rows = [[f"{d} + {i}", *_run_row(run)]
            for group in ("unsupervised_detection", "supervised")
            for d, by in s[group].items() for i, run in by.items()]
    rows.append(["innovation-chi2 (baseline)", *_run_row(s["baseline"])])
    lines += ["### 10.1 / 10.2: unsupervised and supervised detection with supervised "
              "isolation (sun reflection)", ""] + _table(["detector + isolator", *RUN_HEADER],
                                                        rows)
    lines += ["### Feature ablation (SVM + SVM, sun reflection)", ""]
    lines += _table(["features", *RUN_HEADER],
                    [[label, *_run_row(run)] for label, run in s["ablation"].items()])
    lines += ["### 10.3: reaction-wheel failure", ""]
    lines += _table(["diagnosis", *RUN_HEADER],
                    [[n, *_run_row(run)] for n, run in s["reaction_wheel"].items()])
    lines += ["### 10.4: generic against practical anomalies as training data (SVM + SVM)",
              "", "Practical: the sun reflection; generic: the 2 deg sun-sensor bias.", ""]
    lines += _table(["trained on", "tested on", *RUN_HEADER],
                    [[t if t != "main" else "both", e, *_run_row(run)]
                     for t, by in s["training_data"].items() for e, run in by.items()])
    return lines + _facts(s)


P99_MIN_SAMPLES = 1000
"""The fewest timed rows a p99 is given from: the 10th largest of 1 000."""


def _timed_rows(s: dict) -> int:
    """The rows every model's prediction was timed over (the fewest, if they differ)."""
    p = s["prediction"]
    return min(t[way]["samples"] for kind in ("detectors", "isolators")
               for t in p[kind].values() for way in ("in_process", "served"))


def _p99(timing: dict) -> float | None:
    return timing["p99_ms"] if timing["samples"] >= P99_MIN_SAMPLES else None


def _run_times(r: dict) -> list[str]:
    s = r["run_times"]
    m = s["machine"]
    timed = _timed_rows(s)
    few = "" if timed >= P99_MIN_SAMPLES else \
        f" (too few for a p99: it is given from {P99_MIN_SAMPLES})"
    lines = ["## 6. Run times", "",
             f"Machine: {m['processor']}, {m['cpus']} CPUs, Python {m['python']}, "
             f"{m['system']}; shared with other work while it ran. Training on "
             f"{s['training']['samples']} samples (features fitted in "
             f"{s['training']['features_fit_s']:.1f} s, table built in "
             f"{s['training']['table_s']:.1f} s). Prediction: one row at a time, as the "
             f"service feeds it, over the same {timed} rows of a validation pass (with one "
             f"seed, a training pass) for every model{few}; in process = the fitted "
             "scikit-learn / isotree object, "
             "served = the bundle read back, as `fdir diagnose` serves it.", ""]
    rows = []
    for kind in ("detectors", "isolators"):
        for name, t in s["training"][kind].items():
            p = s["prediction"][kind][name]
            rows.append([kind[:-1], name, _f(t["training_s"], ".2f"),
                         _f(p["in_process"]["p50_ms"]), _f(_p99(p["in_process"])),
                         _f(p["served"]["p50_ms"]), _f(_p99(p["served"])),
                         p["served_as"]])
    lines += _table(["kind", "model", "training [s]", "in process p50 [ms]", "p99",
                     "served p50 [ms]", "p99", "served as"], rows)
    lines += _table(["part of the report", "seconds"],
                    [[k, f"{v:.0f}"] for k, v in s["sections_s"].items()]
                    + [["total", f"{s['total_s']:.0f}"]])
    lines += _table(["runs", "passes", "flying time, summed over the workers [s]"],
                    [[k, v["runs"], f"{v['sum_s']:.0f}"] for k, v in s["runs_wall_s"].items()])
    return lines + _facts(s)


def _beyond(r: dict) -> list[str]:
    s = r["beyond"]
    h = s["held_out"]
    lines = ["## 7. Beyond the thesis", "",
             "Event-wise F0.5 (ESA-ADB corrected), channel-aware isolation F0.5 and the "
             "detection delay of the alerts each diagnosis raised in the loop, for every "
             "configuration above (models/scoring.py, as `fdir evaluate` scores them). "
             f"Evaluation epochs: {', '.join(f'{k} {v}' for k, v in h['eval_epochs'].items())}; "
             f"training epochs: {len(h['training_epochs'])} ("
             f"{', '.join(h['training_epochs'][:3])}, ...); evaluation epochs also in training: "
             f"{', '.join(h['eval_epochs_in_training']) or 'none'}; "
             f"{'a' if h['eval_seed_in_training'] else 'no'} training pass has the "
             f"evaluation seed {h['eval_seed']}.", ""]
    lines += _table(["run", "events", "event F0.5", "isolation F0.5", "delay median [s]",
                     "delay p95 [s]"],
                    [[c["run"], c["events"], _f(c["event_f05"]), _f(c["isolation_f05"]),
                      _f(c["delay_median_s"], ".0f"), _f(c["delay_p95_s"], ".0f")]
                     for c in s["configurations"]])
    return lines + _facts(s)


def _claims(r: dict) -> list[str]:
    rows = []
    for c in r["claims"]["rows"]:
        ours = c["ours"] if isinstance(c["ours"], str) else fmt(c["ours"], c["format"])
        thesis = c["thesis"] if isinstance(c["thesis"], str) else fmt(c["thesis"], c["format"])
        diff = c["difference"]
        by = "-" if diff is None else (
            f"{fmt(diff['minus'], '+.3g')} (x {fmt(diff['ratio'], '.3g')})")
        rows.append([c["claim"], thesis, ours, c["verdict"], by,
                     c["why"] if c["verdict"] == "differs" else ""])
    return ["## 8. Claims", "",
            "Each thesis claim beside our number; the rule (results.json `claims`: relative, "
            "absolute, at most, at least, equals) decides the verdict.", ""] + \
        _table(["thesis claim", "thesis", "ours", "verdict", "by (ours - thesis, ratio)",
                "why it differs"], rows)


def render(results: dict) -> str:
    cfg = results["run_times"]["config"]
    lines = ["# The thesis's experiments, chapters 6 to 10, reproduced and finished", "",
             f"Generated by `{cfg['regenerate']}` (recovery passes and the detection and "
             f"isolation sweeps {cfg['orbits']:g} orbits, the best pair's recovery and "
             f"chapter 10 {cfg['learned_orbits']:g} orbits; training: "
             f"{len(cfg['training_scenarios'])} scenarios x {cfg['seeds']} seeds x "
             f"{cfg['train_orbits']:g} orbit{'' if cfg['train_orbits'] == 1 else 's'} each, flown "
             f"with the oracle "
             f"{cfg['oracle_delay_steps']} steps late; features {_features_text(cfg)}; "
             f"persistence {cfg['persistence'][0]}/{cfg['persistence'][1]}). Every number "
             "below is in results.json; every sentence with a number names its source there "
             "(its section's `facts`). Estimation error: the angle between the true and the "
             "estimated attitude.", ""]
    lines += _features(results) + _recovery(results)
    lines += _sweep(results, "detection", "3. Detection", "isolation")
    lines += _sweep(results, "isolation", "4. Isolation", "detection")
    lines += _combined(results) + _run_times(results) + _beyond(results) + _claims(results)
    return "\n".join(lines) + "\n"
