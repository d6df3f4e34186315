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


def plot_platform(log: dict[str, np.ndarray], out: str | Path, arms: dict[str, slice], d_min: float | None = None,
                  title: str = "") -> list[Path]:
    """One figure per arm (``<arm>.png``: its RCM residual, tip error and joint torques, from the
    ``error:rcm_<arm>`` / ``error:tip_<arm>`` records and its joints' slice of ``tau``) and
    ``shaft_distance.png`` (the simulated shaft-to-shaft distance ``sim_distance`` against
    ``d_min``) when the log has it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t, written = log["t"], []
    for arm, joints in arms.items():
        rcm, tip = log[f"error:rcm_{arm}"], log[f"error:tip_{arm}"]
        fig, axs = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
        _panel(axs[0], t, rcm, ["x", "y", "z"][: rcm.shape[1]], "RCM residual [mm]", 1e3)
        _panel(axs[1], t, tip, ["x", "y", "z"][: tip.shape[1]], "tip error [mm]", 1e3)
        tau = log["tau"][:, joints]
        _panel(axs[2], t, tau, [f"τ{i + 1}" for i in range(tau.shape[1])], "torque w/o gravity [N m]", 1.0)
        axs[-1].set_xlabel("time [s]")
        axs[0].set_title(f"{title} {arm}".strip())
        fig.tight_layout()
        path = out / f"{arm}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    if "sim_distance" in log:
        fig, ax = plt.subplots(figsize=(8, 2.8))
        ax.plot(t, log["sim_distance"] * 1e3, lw=0.9, label="shaft distance (MuJoCo)")
        if d_min is not None:
            ax.axhline(d_min * 1e3, color="r", ls="--", lw=0.8, label="d_min")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("distance [mm]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
        ax.set_title(f"{title} shaft-to-shaft distance".strip())
        fig.tight_layout()
        path = out / "shaft_distance.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
