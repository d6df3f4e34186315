"""Figures of the paper's experiments: 3D task-space view (Fig. 5 top row), run comparisons and
joint motion under interaction (Fig. 6)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rcmqp.app.plots import norms, overlay, save, times
from rcmqp.runtime.metrics import lateral_rcm


def reconstruct_rcm(p_ref: np.ndarray, p_tip: np.ndarray, trocar: np.ndarray, length: float) -> np.ndarray:
    """Instantaneous RCM point [m] per row: p_rcm = p_r + (1/L²)(p_rtᵀ p_rc) p_rt, p_rt = p_t − p_r,
    p_rc = p_c − p_r, L the tool length [m]."""
    p_rt = p_tip - p_ref
    p_rc = trocar - p_ref
    along = np.einsum("ij,ij->i", p_rt, p_rc) / length**2
    return p_ref + along[:, None] * p_rt


def plot_rcm_3d(log: dict[str, np.ndarray], length: float, path: str | Path, title: str = "",
                markers: int = 60) -> Path:
    """3D view: desired trocar p_c (blue crosses), reconstructed p_rcm (magenta circles), tool
    reference trace p_r (green) and tip trace (grey), in mm; ``markers`` samples are marked."""
    p_rcm = reconstruct_rcm(log["p_ref"], log["p_tip"], log["trocar"], length) * 1e3
    p_c, p_r, p_t = log["trocar"] * 1e3, log["p_ref"] * 1e3, log["p_tip"] * 1e3
    idx = np.linspace(0, len(p_c) - 1, min(markers, len(p_c))).astype(int)
    fig = plt.figure(figsize=(6.5, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*p_r.T, color="tab:green", lw=1.0, label="tool reference $p_r$")
    ax.plot(*p_t.T, color="0.5", lw=0.8, label="tip $p_t$")
    ax.scatter(*p_c[idx].T, marker="x", color="tab:blue", s=30, label="desired trocar $p_c$")
    ax.scatter(*p_rcm[idx].T, marker="o", facecolors="none", edgecolors="m", s=22, label="reconstructed $p_{rcm}$")
    for i in idx[:: max(1, len(idx) // 12)]:
        ax.plot(*np.stack([p_r[i], p_t[i]]).T, color="0.75", lw=0.5)
    ax.set(xlabel="x [mm]", ylabel="y [mm]", zlabel="z [mm]")
    pts = np.vstack([p_r, p_t, p_c])
    center, half = pts.mean(axis=0), (pts.max(axis=0) - pts.min(axis=0)).max() / 2
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), center, strict=True):
        setter(c - half, c + half)
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(title, fontsize=9)
    return save(fig, path)


def plot_comparison(runs: dict[str, dict[str, np.ndarray]], path: str | Path, title: str = "") -> Path:
    """Tip error norm and lateral RCM residual norm [mm] of several runs over time, overlaid
    (coinciding runs are named in the legend)."""
    fig, axs = plt.subplots(2, 1, figsize=(8.5, 5), sharex=True)
    overlay(axs[0], times(runs), norms(runs, "tip_error", 1e3))
    overlay(axs[1], times(runs), norms(runs, "rcm_residual", 1e3))
    axs[0].set(ylabel="|tip error| [mm]", title=title)
    axs[1].set(ylabel="|RCM residual| [mm]", xlabel="time [s]")
    return save(fig, path)


def plot_interaction(log: dict[str, np.ndarray], path: str | Path, force: Callable[[float], np.ndarray] | None = None,
                     observer: dict[str, np.ndarray] | None = None, title: str = "") -> Path:
    """Paper Fig. 6 layout: applied force [N], joint motion q − q(0) [rad], commanded torques
    [N m], observed external torque (if given) [N m], tip error and RCM residual [mm]."""
    t = log["t"]
    rows = [("q − q(0) [rad]", log["q"] - log["q"][0], "q"), ("torque w/o gravity [N m]", log["tau"], "τ")]
    if observer is not None and len(observer.get("r", [])):
        rows.append(("observed τ_ext [N m]", observer["r"], "r"))
    rows += [("tip error [mm]", log["tip_error"] * 1e3, "e"), ("RCM residual [mm]", lateral_rcm(log) * 1e3, "x_c")]
    if force is not None:
        rows.insert(0, ("push [N]", np.array([force(ti) for ti in t]), "F"))
    fig, axs = plt.subplots(len(rows), 1, figsize=(9, 1.9 * len(rows)), sharex=True)
    for ax, (ylabel, y, sym) in zip(np.atleast_1d(axs), rows, strict=True):
        t_y = observer["t"] if sym == "r" else t
        for i in range(y.shape[1]):
            ax.plot(t_y, y[:, i], lw=0.8, label=f"{sym}{i + 1}" if y.shape[1] > 3 else f"{sym} {'xyz'[i]}")
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper right", ncol=7)
    axs[-1].set_xlabel("time [s]")
    axs[0].set_title(title)
    return save(fig, path)
