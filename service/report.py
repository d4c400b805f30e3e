"""`fdir report anomalies`: thesis chapter 5 rerun. Each anomaly kind flies the same pass
twice, with and without it (same seed, same epoch): the measured vector and the estimation
error are plotted, and a table gives the error and how much of the time the anomaly was
active. The markdown and PNGs are written to the output directory.

The results carry a fingerprint of what determines them (`fingerprint`), so that a test can
tell a committed report from a stale one."""

from __future__ import annotations

import ast
import hashlib
import io
import json
import tokenize
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import fdir.simulator  # noqa: E402
from fdir.simulator import flight_software as fsw  # noqa: E402
from fdir.simulator.scenario import from_dict  # noqa: E402
from fdir.simulator.simulation import Simulation  # noqa: E402

EPOCH = "2026-07-01T00:00:00Z"  # the moon crosses this orbit's view of the limb then
# the reflection's geometry is seasonal (bench/reflection_geometry.py): ten days earlier the
# slew after each eclipse brings the sun into the panels' mirror zone, on 1 July it does not
EPOCHS = {"sun_reflection": "2026-06-21T00:00:00Z"}
SHOWN = {"sun_sensor": (fsw.SUN, fsw.SUN_OK, "sun sensor unit vector"),
         "horizon_sensor": (fsw.HOR, fsw.HOR_OK, "horizon sensor nadir vector"),
         "magnetometer": (fsw.MAG, fsw.MAG_OK, "magnetometer field [T]"),
         "wheel_speed": (fsw.WHEEL, None, "wheel speed [rad/s]")}


REGENERATE = "fdir report anomalies --out docs/reports/anomalies"


def _code(source: str) -> str:
    """The code of a Python source without its docstrings and comments, one non-blank line
    each, right-stripped: what can change a number, read from the text itself (not from an
    AST dump, which differs between Python versions)."""
    lines = source.splitlines(keepends=True)
    starts = [0]
    for line in lines:
        starts.append(starts[-1] + len(line))

    def offset(row, col_bytes):
        return starts[row - 1] + len(lines[row - 1].encode()[:col_bytes].decode())

    spans = []
    for node in ast.walk(ast.parse(source)):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) \
                and body and isinstance(body[0], ast.Expr) \
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
            doc = body[0]
            spans.append((offset(doc.lineno, doc.col_offset),
                          offset(doc.end_lineno, doc.end_col_offset)))
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            spans.append((starts[token.start[0] - 1] + token.start[1],
                          starts[token.end[0] - 1] + token.end[1]))
    kept, at = [], 0
    for start, end in sorted(spans):
        kept.append(source[at:start])
        at = max(at, end)
    kept.append(source[at:])
    return "\n".join(line.rstrip() for line in "".join(kept).splitlines() if line.strip())


def fingerprint() -> str:
    """sha256 over what the report's numbers and text follow from: the code of every
    simulator module (docstrings and comments left out, so editing them does not make the
    committed report stale), this module and the notes it appends. The report flies no
    scenario file, only tables built here. Each file is hashed under its name, in name
    order."""
    here = Path(__file__).resolve().parent
    files = sorted(Path(fdir.simulator.__file__).resolve().parent.glob("*.py"))
    parts = [(f"simulator/{f.name}", _code(f.read_text())) for f in files]
    parts += [("service/report.py", _code((here / "report.py").read_text())),
              ("service/report_notes.md", (here / "report_notes.md").read_text())]
    digest = hashlib.sha256()
    for name, text in parts:
        digest.update(f"{name}\n{len(text.encode())}\n".encode())
        digest.update(text.encode())
    return digest.hexdigest()


def cases(period_s: float) -> list[tuple[str, dict, str]]:
    """(title, [[anomaly]] table, what to plot); generic faults start at orbit 5."""
    o = period_s
    return [
        ("sun_reflection", {"kind": "sun_reflection"}, "sun_sensor"),
        ("moon_in_horizon_fov", {"kind": "moon_in_horizon_fov"}, "horizon_sensor"),
        ("panel_dipole", {"kind": "panel_dipole", "max_current_a": 2.0}, "magnetometer"),
        ("reaction_wheel_failure", {"kind": "reaction_wheel_failure", "wheel": "y",
                                    "start_orbit": 1}, "wheel_speed"),
        ("bias (sun sensor, 2 deg)", {"kind": "bias", "sensor": "sun_sensor", "bias_deg": 2.0,
                                      "start_orbit": 5, "duration_s": 10 * o}, "sun_sensor"),
        ("drift (magnetometer, 0.0005 deg/s)", {"kind": "drift", "sensor": "magnetometer",
                                                "drift_deg_per_s": 0.0005, "start_orbit": 5,
                                                "duration_s": 5 * o}, "magnetometer"),
        ("noise (horizon sensor, x10)", {"kind": "noise", "sensor": "horizon_sensor",
                                         "noise_factor": 10.0, "start_orbit": 5,
                                         "duration_s": 10 * o}, "horizon_sensor"),
        ("stuck (sun sensor)", {"kind": "stuck", "sensor": "sun_sensor", "start_orbit": 5.3,
                                "duration_s": 2 * o}, "sun_sensor"),
        ("dropout (horizon sensor)", {"kind": "dropout", "sensor": "horizon_sensor",
                                      "start_orbit": 5, "duration_s": 5 * o}, "horizon_sensor"),
    ]


def _vector(records, shown):
    cols, ok, _ = SHOWN[shown]
    values = records.sample[:, cols].copy()
    if ok is not None:
        values[records.sample[:, ok] == 0] = np.nan
    return values


def _binned_max(values, width):
    n = len(values) // width * width
    return values[:n].reshape(-1, width).max(axis=1)


def _plot(path, title, with_a, without, active, shown, period_s):
    t_h = with_a.t_s / 3600.0
    first = int(np.argmax(active)) if active.any() else 0
    lo = max(0, first - int(0.5 * period_s))
    hi = min(len(t_h), lo + int(2 * period_s))
    window = slice(lo, hi)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), dpi=60)
    v_a, v_n = _vector(with_a, shown), _vector(without, shown)
    for i, colour in enumerate(("C0", "C1", "C2")):
        axes[0].plot(t_h[window], v_n[window, i], color=colour, lw=2.0, alpha=0.35)
        axes[0].plot(t_h[window], v_a[window, i], color=colour, lw=0.7)
    axes[0].set_ylabel(SHOWN[shown][2], fontsize=9)
    axes[0].set_title(f"{title}: thin = with, wide = without (x, y, z)", fontsize=10)
    e_a, e_n = with_a.attitude_error_deg(), without.attitude_error_deg()
    for ax, sl in ((axes[1], window), (axes[2], slice(None))):
        in_view = active[sl]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], in_view.astype(int), [0]])))
        times = t_h[sl]
        for start, stop in zip(edges[0::2], edges[1::2]):
            ax.axvspan(times[start], times[min(stop, len(times) - 1)], color="orange",
                       alpha=0.25, lw=0)
        ax.set_yscale("log")
        ax.set_ylabel("estimation error [deg]", fontsize=9)
    axes[1].plot(t_h[window], e_n[window], lw=0.7, color="0.4", label="without")
    axes[1].plot(t_h[window], e_a[window], lw=0.7, color="C3", label="with")
    axes[1].legend(fontsize=8, loc="upper right")
    width = 60
    t_bins = t_h[: len(t_h) // width * width : width]
    axes[2].plot(t_bins, _binned_max(e_n, width), lw=0.7, color="0.4")
    axes[2].plot(t_bins, _binned_max(e_a, width), lw=0.7, color="C3")
    axes[2].set_xlabel("time since epoch [h] (orange: anomaly active; bottom: whole run, "
                       "max per minute)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _vector_change(with_a, without, active, shown):
    """Largest angle between the measured vectors with and without the anomaly while it is
    active (both readings valid); None for the wheel speed, which is no direction."""
    if shown == "wheel_speed":
        return None
    a, b = _vector(with_a, shown), _vector(without, shown)
    both = active & ~np.isnan(a[:, 0]) & ~np.isnan(b[:, 0])
    if not both.any():
        return None
    cos = np.sum(a[both] * b[both], 1) / (np.linalg.norm(a[both], axis=1) * np.linalg.norm(b[both], axis=1))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())


def _stats(err):
    return {"mean": float(err.mean()), "p99": float(np.percentile(err, 99)), "max": float(err.max())}


def anomaly_report(out_dir: str | Path, orbits: float = 30.0, seed: int = 1,
                   quiet: bool = False) -> Path:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # taken before the runs: an edit made while they fly must not be vouched for
    inputs = fingerprint()
    nominal = {}

    def base(epoch):
        return {"orbit": {"epoch": epoch}, "run": {"orbits": orbits, "seed": seed}}

    def without_at(epoch):
        if epoch not in nominal:
            nominal[epoch] = Simulation(from_dict(base(epoch))).run()
        return nominal[epoch]

    without = without_at(EPOCH)
    period = Simulation(from_dict(base(EPOCH))).orbit.period_s
    rows = []
    for title, table, shown in tqdm(cases(period), desc="anomaly report", disable=quiet):
        name = table["kind"]
        epoch = EPOCHS.get(name, EPOCH)
        with_a = Simulation(from_dict({**base(epoch), "anomaly": [table]})).run()
        label = with_a.labels[0]
        active = with_a.active(label)
        _plot(out_dir / f"{name}.png", title, with_a, without_at(epoch), active, shown, period)
        rows.append({"title": title, "kind": name, "epoch": epoch, "affects": label.affects,
                     "active_fraction": float(active.mean()),
                     "vector_change_deg": _vector_change(with_a, without_at(epoch), active,
                                                         shown),
                     "with": _stats(with_a.attitude_error_deg()),
                     "without": _stats(without_at(epoch).attitude_error_deg()),
                     "png": f"{name}.png"})
    (out_dir / "results.json").write_text(json.dumps(
        {"fingerprint": inputs, "regenerate": REGENERATE,
         "orbits": orbits, "seed": seed, "epoch": EPOCH, "steps": len(without),
         "eclipse_fraction": float(without.eclipse.mean()), "rows": rows}, indent=2) + "\n")
    path = out_dir / "README.md"
    path.write_text(_markdown(rows, orbits, seed, len(without), float(without.eclipse.mean())))
    return path


def _markdown(rows, orbits, seed, steps, eclipse_fraction) -> str:
    lines = [
        "# Anomalies and their effect on the estimate (thesis chapter 5, rerun)",
        "",
        f"Generated by `fdir report anomalies` ({orbits:g} orbits = {steps} steps from "
        f"{EPOCH}, seed {seed}; eclipse {100 * eclipse_fraction:.0f} % of the time; the sun "
        f"reflection from {EPOCHS['sun_reflection']}, when its seasonal geometry has it "
        "strike). Each row flies the same pass with and without one anomaly. Estimation "
        "error: angle between the true and the estimated attitude over the whole run.",
        "",
        "| anomaly | affects | active | largest change of the reading [deg] | "
        "error without: mean / p99 / max [deg] | error with: mean / p99 / max [deg] |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        w, a = r["without"], r["with"]
        lines.append(
            f"| {r['title']} | {', '.join(r['affects'])} | {100 * r['active_fraction']:.2f} % | "
            f"{'-' if r['vector_change_deg'] is None else format(r['vector_change_deg'], '.4g')} | "
            f"{w['mean']:.3f} / {w['p99']:.3f} / {w['max']:.2f} | "
            f"{a['mean']:.3f} / {a['p99']:.3f} / {a['max']:.2f} |")
    lines += ["", "The reading's change compares the two runs step by step, so after the estimate "
              "has diverged it includes the different attitude the satellite then flies; for "
              "the moon and the dipole, which barely move the attitude, it is the anomaly's "
              "own size.", "", "Plots (top: the affected measurement over two orbits from the first "
              "activity; middle: estimation error there; bottom: the whole run):", ""]
    for r in rows:
        lines += [f"## {r['title']}", "", f"![{r['kind']}]({r['png']})", ""]
    by = {r["kind"]: r for r in rows}
    nominal = by["sun_reflection"]["without"]
    lines += [(Path(__file__).parent / "report_notes.md").read_text().format(
        nominal_mean=nominal["mean"], nominal_p99=nominal["p99"],
        reflection_max=by["sun_reflection"]["with"]["max"],
        reflection_active=100 * by["sun_reflection"]["active_fraction"],
        dipole_change=by["panel_dipole"]["vector_change_deg"] or 0.0,
        dipole_ratio=by["panel_dipole"]["with"]["mean"] / by["panel_dipole"]["without"]["mean"])]
    return "\n".join(lines) + "\n"
