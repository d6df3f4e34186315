"""PNG figures of runs: tip error, RCM residual, torques, energy, the platform's arms, the 3D task-space view
(Fig. 5 top row), runs overlaid, and joint motion under interaction (Fig. 6)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rcmqp.runtime.metrics import lateral_rcm, role

LINE_STYLES = ("-", "--", ":", "-.")
MARKERS = ("", "o", "s", "^", "v", "D")
COINCIDE_RTOL = 5e-3
"""Curves coincide (indistinguishable as drawn) when they differ by at most this share of the panel's range."""

LOG_DECADES = 6
"""Depth of a log axis below the panel's peak: start-up transients near zero do not squash the rest."""


def run_style(i: int, samples: int) -> dict:
    """Line style of the i-th run of an overlay: colour, dash pattern and (from the fifth run on) sparse markers."""
    marker = MARKERS[(i // len(LINE_STYLES)) % len(MARKERS)]
    style = {"color": f"C{i % 10}", "linestyle": LINE_STYLES[i % len(LINE_STYLES)], "lw": 1.1 if i == 0 else 0.9}
    if marker:
        style.update(marker=marker, markevery=max(1, samples // 12), ms=4, mfc="none")
    return style


def coincidence_labels(series: dict[str, np.ndarray], rtol: float = COINCIDE_RTOL) -> dict[str, str]:
    """Legend label of each curve, saying which earlier curve it coincides with, e.g. ``"P (= Z)"``."""
    names = list(series)
    finite = [v[np.isfinite(v)] for v in series.values() if np.isfinite(v).any()]
    span = max((float(v.max() - v.min()) for v in finite), default=0.0)
    labels = {}
    for k, name in enumerate(names):
        same = [
            other for other in names[:k]
            if series[other].shape == series[name].shape
            and np.nanmax(np.abs(series[other] - series[name]), initial=0.0) <= rtol * span
        ]
        labels[name] = f"{name} (= {', '.join(same)})" if same else name
    return labels


def overlay(ax, t: dict[str, np.ndarray], series: dict[str, np.ndarray], log_scale: bool = False) -> None:
    """Plot one panel of several runs: distinct styles, coinciding curves named in the legend; a log axis leaves
    out t = 0 and non-positive values and spans at most :data:`LOG_DECADES` decades below the peak."""
    start = 1 if log_scale else 0
    shown = {name: np.asarray(y[start:], dtype=float) for name, y in series.items()}
    if log_scale:
        shown = {name: np.where(y > 0, y, np.nan) for name, y in shown.items()}
    labels = coincidence_labels(shown)
    for i, (name, y) in enumerate(shown.items()):
        ax.plot(t[name][start:], y, label=labels[name], **run_style(i, len(y)))
    values = np.concatenate([y[np.isfinite(y)] for y in shown.values()] + [np.zeros(0)])
    if log_scale and values.size:
        ax.set_yscale("log")
        low, high = float(values.min()), float(values.max())
        ax.set_ylim(max(low, high * 10.0 ** -LOG_DECADES) / 1.5, high * 1.5)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7)


def save(fig, path: str | Path, dpi: int = 110) -> Path:
    """Lay out, write (creating the folder) and close ``fig``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def norms(logs: dict[str, dict], key: str, scale: float = 1.0) -> dict[str, np.ndarray]:
    """Row norm of one logged quantity (the lateral RCM residual for ``rcm_residual``) per run."""
    pick = lateral_rcm if key == "rcm_residual" else (lambda log: log[key])
    return {name: scale * np.linalg.norm(pick(log), axis=1) for name, log in logs.items()}


def _figure(t: np.ndarray, panels: list[tuple], path: Path, title: str = "", size: tuple | None = None) -> Path:
    """``panels`` (y (k, m), labels, ylabel, scale[, own times]) stacked over times t [s] in one figure at ``path``."""
    fig, axs = plt.subplots(len(panels), 1, figsize=size or (9, 2.5 * len(panels)), sharex=True)
    axs = np.atleast_1d(axs)
    for ax, (y, labels, ylabel, scale, *own) in zip(axs, panels, strict=True):
        for i in range(y.shape[1]):
            ax.plot(own[0] if own else t, y[:, i] * scale, lw=0.9, label=labels[i])
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=min(len(labels), 7))
    axs[-1].set_xlabel("time [s]")
    axs[0].set_title(title)
    return save(fig, path)


def plot_run(log: dict[str, np.ndarray], out: str | Path, title: str = "") -> list[Path]:
    """Write tip_error.png, rcm_residual.png (for a log with those tasks), torques.png and overview.png."""
    out = Path(out)
    t = log["t"]
    tip = role(log, "tip")
    panels = [] if tip is None else [("tip_error", tip, list("xyz")[:tip.shape[1]], "tip error [mm]", 1e3)]
    if role(log, "rcm") is not None:
        panels.append(("rcm_residual", lateral_rcm(log), ["$x_{c,x}$", "$x_{c,y}$"], "RCM residual (lateral) [mm]",
                       1e3))
    panels.append(("torques", log["tau"], [f"τ{i + 1}" for i in range(log["tau"].shape[1])],
                   "torque w/o gravity [N m]", 1.0))
    written = [_figure(t, [panel], out / f"{name}.png", f"{title} {name.replace('_', ' ')}".strip(), (8, 2.8))
               for name, *panel in panels]
    written.append(_figure(t, [panel for _, *panel in panels], out / "overview.png", title))
    if "work:nullspace" in log:
        written.append(plot_energy(log, out / "energy.png", title))
    return written


NOT_SHARES = ("work:potential", "work:injected", "work:nullspace_damping", "work:storage")
"""Energy series that are not shares of the command (they do not add up to it)."""


def plot_energy(log: dict[str, np.ndarray], path: Path, title: str = "") -> Path:
    """energy.png: the arm's energy balance (audit), the command's work by share, the null-space compliance's
    work, potential and injection, and the tank's level and scale where the run has one [J]."""
    t = log["t"][:len(log["work:nullspace"])]
    tank = "tank_level" in log
    fig, axs = plt.subplots(3 + tank, 1, figsize=(9, 2.6 * (3 + tank)), sharex=True)
    panels = (("audit:", (), "arm's energy balance [J]"), ("work:", NOT_SHARES, "command's work by share [J]"),
              ("work:nullspace", (), "null-space compliance [J]"))
    for ax, (prefix, skip, ylabel) in zip(axs, panels, strict=False):
        for key, y in log.items():
            if key.startswith(prefix) and key not in skip and (prefix != "work:" or key != "work:other" or
                                                                np.abs(y).max() > 0):
                ax.plot(t, y[:len(t)], lw=0.9, label=key.partition(":")[2])
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7, ncol=4)
    for key in NOT_SHARES[:2]:
        axs[2].plot(t, log[key][:len(t)], lw=0.9, label=key.partition(":")[2])
    axs[2].legend(loc="upper left", fontsize=7, ncol=4)
    if tank:
        ax = axs[3]
        ax.plot(t, log["tank_level"][:len(t)], lw=0.9, label="tank level [J]")
        ax.set_ylabel("tank level [J]")
        scale = ax.twinx()
        scale.plot(t, log["tank_scale"][:len(t)], lw=0.9, color="C1", label="stiffness scale s")
        scale.set(ylabel="stiffness scale s [1]", ylim=(-0.05, 1.05))
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("time [s]")
    axs[0].set_title(f"{title} energy".strip())
    return save(fig, path)


def plot_platform(log: dict[str, np.ndarray], out: str | Path, arms: dict[str, slice], d_min: float | None = None,
                  title: str = "") -> list[Path]:
    """``<arm>.png`` per arm (``error:rcm_<arm>``, ``error:tip_<arm>``, its joints' torques) and, when
    logged, ``shaft_distance.png`` (``sim_distance`` against ``d_min`` [m])."""
    out, t, written = Path(out), log["t"], []
    for arm, joints in arms.items():
        rcm, tip, tau = log[f"error:rcm_{arm}"], log[f"error:tip_{arm}"], log["tau"][:, joints]
        written.append(_figure(t, [(rcm, list("xyz")[:rcm.shape[1]], "RCM residual [mm]", 1e3),
                                   (tip, list("xyz")[:tip.shape[1]], "tip error [mm]", 1e3),
                                   (tau, [f"τ{i + 1}" for i in range(tau.shape[1])], "torque w/o gravity [N m]", 1.0)],
                               out / f"{arm}.png", f"{title} {arm}".strip()))
    if "sim_distance" in log:
        fig, ax = plt.subplots(figsize=(8, 2.8))
        ax.plot(t, log["sim_distance"] * 1e3, lw=0.9, label="shaft distance (MuJoCo)")
        if d_min is not None:
            ax.axhline(d_min * 1e3, color="r", ls="--", lw=0.8, label="d_min")
        ax.set(xlabel="time [s]", ylabel="distance [mm]", title=f"{title} shaft-to-shaft distance".strip())
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
        written.append(save(fig, out / "shaft_distance.png"))
    return written


def plot_overlay(logs: dict[str, dict], path: str | Path, title: str = "", torques: bool = False) -> Path | None:
    """Tip error and lateral RCM residual norms [mm] of the runs that have steps, overlaid (coinciding runs are named
    in the legend; None: no run to draw); ``torques``: also the torque and torque-rate norms, all on log axes."""
    logs = {name: log for name, log in logs.items() if len(log["t"])}
    if not logs:
        return None
    panels = [("|tip error| [mm]", norms(logs, "tip_error", 1e3)),
              ("|RCM residual| [mm]", norms(logs, "rcm_residual", 1e3))]
    if torques:
        rates = {name: np.linalg.norm(np.diff(log["tau"], axis=0, prepend=log["tau"][:1]), axis=1)
                 / np.diff(log["t"]).mean() for name, log in logs.items()}
        panels += [("|τ| w/o gravity [N m]", norms(logs, "tau")), ("|τ̇| [N m/s]", rates)]
    fig, axs = plt.subplots(len(panels), 1, figsize=(9, 9) if torques else (8.5, 5), sharex=True)
    for ax, (label, series) in zip(axs, panels, strict=True):
        overlay(ax, {name: log["t"] for name, log in logs.items()}, series, log_scale=torques)
        ax.set_ylabel(label)
    axs[0].set_title(title)
    axs[-1].set_xlabel("time [s]")
    return save(fig, path)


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


def plot_interaction(log: dict[str, np.ndarray], path: str | Path, force: Callable[[float], np.ndarray] | None = None,
                     observer: dict[str, np.ndarray] | None = None, title: str = "") -> Path:
    """Paper Fig. 6 layout: applied force [N], joint motion q − q(0) [rad], commanded torques
    [N m], observed external torque (if given) [N m], tip error and RCM residual [mm]."""
    t = log["t"]
    rows = [(log["q"] - log["q"][0], "q", "q − q(0) [rad]"), (log["tau"], "τ", "torque w/o gravity [N m]")]
    if observer is not None and len(observer.get("r", [])):
        rows.append((observer["r"], "r", "observed τ_ext [N m]", observer["t"]))
    rows += [(log["tip_error"] * 1e3, "e", "tip error [mm]"), (lateral_rcm(log) * 1e3, "x_c", "RCM residual [mm]")]
    if force is not None:
        rows.insert(0, (np.array([force(ti) for ti in t]), "F", "push [N]"))
    panels = [(y, [f"{sym}{i + 1}" if y.shape[1] > 3 else f"{sym} {'xyz'[i]}" for i in range(y.shape[1])], ylabel, 1.0,
               *own) for y, sym, ylabel, *own in rows]
    return _figure(t, panels, path, title, (9, 1.9 * len(rows)))
