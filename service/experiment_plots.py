"""The figures of `fdir report experiments` (matplotlib, headless), drawn from the numbers of
results.json, except the features' time series, which are drawn from the passes."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

DPI = 60


def _shade(ax, t, active, colour="red"):
    edges = np.flatnonzero(np.diff(np.concatenate([[0], active.astype(int), [0]])))
    for start, stop in zip(edges[0::2], edges[1::2]):
        ax.axvspan(t[start], t[min(stop, len(t) - 1)], color=colour, alpha=0.25, lw=0)


def plot_feature_pass(path: Path, title: str, t_s, lof, savma, active):
    """LOF and SAVMA over the pass, anomaly active shaded red (thesis Figures 6.2-6.5)."""
    t_h = np.asarray(t_s) / 3600.0
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), dpi=DPI, sharex=True)
    for ax, values, label in ((axes[0], lof, "local outlier factor"),
                              (axes[1], savma, "SAVMA (regression innovation)")):
        _shade(ax, t_h, active)
        ax.plot(t_h, values, lw=0.6)
        ax.set_ylabel(label, fontsize=9)
        ax.set_yscale("log")
    axes[0].set_title(f"{title}: red = anomaly active", fontsize=10)
    axes[1].set_xlabel("time since epoch [h]")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_recovery(out_dir: Path, recovery: dict):
    """Per scenario: per-orbit mean estimation error of each recovery mode with the oracle,
    with no FDIR (and the anomaly-free pass), then with the χ² baseline and the best model."""
    free = recovery["anomaly_free"]["per_orbit_mean_deg"]
    for title, block in recovery["scenarios"].items():
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=DPI, sharey=True)
        for ax, who in ((axes[0], ("oracle",)), (axes[1], ("innovation-chi2", "best"))):
            ax.plot(np.arange(1, len(block["none"]["per_orbit_mean_deg"]) + 1),
                    block["none"]["per_orbit_mean_deg"], "k-", lw=1.2, label="none")
            ax.plot(np.arange(1, len(free) + 1), free, color="0.6", ls=":",
                    label="anomaly-free (reflection pass)")
            for w, style in zip(who, ("-", "--")):
                for mode, colour in zip(("ignore", "reset", "combination"), ("C0", "C1", "C2")):
                    values = block[w][mode]["per_orbit_mean_deg"]
                    ax.plot(np.arange(1, len(values) + 1), values, color=colour, ls=style,
                            marker=".", label=f"{w}: {mode}")
            ax.set_yscale("log")
            ax.set_xlabel("orbit")
            ax.legend(fontsize=7)
        axes[0].set_ylabel("mean estimation error of the orbit [deg]")
        axes[0].set_title(f"{title}: perfect detection and isolation", fontsize=10)
        axes[1].set_title(f"{title}: chi2 baseline (solid), best model (dashed)", fontsize=10)
        fig.tight_layout()
        fig.savefig(out_dir / block["png"])
        plt.close(fig)


def plot_accuracy_sweep(path: Path, section: dict, half: str):
    """Estimation error and prediction accuracy of each method against the other half's
    accuracy (thesis Figures 8.2-8.18, 9.1-9.4)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=DPI)
    for name, rows in section["rows"].items():
        x = [100 * float(a) for a in rows]
        axes[0].plot(x, [r["error_mean_deg"] for r in rows.values()], marker="o", label=name)
        axes[1].plot(x, [np.nan if r["accuracy"] is None else 100 * r["accuracy"]
                         for r in rows.values()], marker="o", label=name)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("mean estimation error [deg]")
    axes[1].set_ylabel("prediction accuracy [%]")
    for ax in axes:
        ax.set_xlabel(f"{half} accuracy [%]")
        ax.invert_xaxis()
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_bars(path: Path, figure: dict):
    """One bar a configuration: its mean estimation error."""
    fig, ax = plt.subplots(figsize=(9, 0.35 * len(figure["labels"]) + 1.5), dpi=DPI)
    y = np.arange(len(figure["labels"]))
    ax.barh(y, figure["values"], color="C0")
    ax.set_yticks(y, figure["labels"], fontsize=8)
    ax.set_xscale("log")
    ax.invert_yaxis()
    ax.set_xlabel(figure["xlabel"])
    ax.set_title(figure["title"], fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
