"""PNG figures of a run, laid out like the paper's: tip error, RCM residual, joint torques."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def _panel(ax, t: np.ndarray, y: np.ndarray, labels: list[str], ylabel: str, scale: float = 1.0) -> None:
    for i in range(y.shape[1]):
        ax.plot(t, y[:, i] * scale, lw=0.9, label=labels[i])
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7, ncol=min(len(labels), 7))


def plot_run(log: dict[str, np.ndarray], out: str | Path, title: str = "") -> list[Path]:
    """Write tip_error.png, rcm_residual.png, torques.png and the combined overview.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t = log["t"]
    axes_xyz = ["x", "y", "z"]
    panels = [
        ("tip_error", log["tip_error"], axes_xyz, "tip error [mm]", 1e3),
        ("rcm_residual", log["rcm_residual"], axes_xyz[: log["rcm_residual"].shape[1]], "RCM residual [mm]", 1e3),
        ("torques", log["tau"], [f"τ{i + 1}" for i in range(log["tau"].shape[1])], "torque w/o gravity [N m]", 1.0),
    ]
    written = []
    for name, y, labels, ylabel, scale in panels:
        fig, ax = plt.subplots(figsize=(8, 2.8))
        _panel(ax, t, y, labels, ylabel, scale)
        ax.set_xlabel("time [s]")
        ax.set_title(f"{title} {name.replace('_', ' ')}".strip())
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    fig, axs = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    for ax, (_, y, labels, ylabel, scale) in zip(axs, panels, strict=True):
        _panel(ax, t, y, labels, ylabel, scale)
    axs[-1].set_xlabel("time [s]")
    axs[0].set_title(title)
    fig.tight_layout()
    path = out / "overview.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written
