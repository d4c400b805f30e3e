"""PNG plots of a run (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _shade_eclipse(ax, t, eclipse):
    edges = np.flatnonzero(np.diff(np.concatenate([[0], eclipse.astype(int), [0]])))
    for start, stop in zip(edges[0::2], edges[1::2]):
        ax.axvspan(t[start], t[min(stop, len(t) - 1)], color="0.85", lw=0)


def plot_run(records, path: str | Path, title: str = "") -> Path:
    """Estimation error, pointing error and wheel momentum over the run; grey = eclipse."""
    t_h = records.t_s / 3600.0
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True, dpi=90)
    series = [
        (records.attitude_error_deg(), "estimation error [deg]", True),
        (records.pointing_error_deg(), "pointing error [deg]", True),
        (np.linalg.norm(records.truth_h, axis=1), "|wheel momentum| [N m s]", False),
    ]
    for ax, (values, label, log) in zip(axes, series):
        _shade_eclipse(ax, t_h, records.eclipse)
        ax.plot(t_h, values, lw=0.7)
        ax.set_ylabel(label)
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time since epoch [h]")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_demo(path: str | Path, step_s: float, with_fdir: dict, without: np.ndarray,
              alerts: list[dict], title: str = "") -> Path:
    """Live estimation error with FDIR against the same pass without it; alert spans shaded."""
    fig, ax = plt.subplots(figsize=(9, 3.5), dpi=90)
    for alert in alerts:
        end = alert["closed_t_s"] if alert["closed_t_s"] is not None else len(without) * step_s
        ax.axvspan(alert["opened_t_s"] / 3600, end / 3600, color="orange", alpha=0.25, lw=0)
    ax.plot(np.arange(len(without)) * step_s / 3600, without, lw=0.6, color="0.5",
            label="without FDIR")
    seqs = np.array(sorted(with_fdir))
    ax.plot(seqs * step_s / 3600, [with_fdir[k] for k in seqs], lw=0.6, color="C3",
            label="with FDIR (live)")
    ax.set_yscale("log")
    ax.set_xlabel("time since epoch [h] (orange: alert open)")
    ax.set_ylabel("estimation error [deg]")
    ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
