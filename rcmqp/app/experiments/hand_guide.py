"""``rcmqp run hand-guide``: a hand pushes the tool tip and the tip follows an admittance (docs/energy.md),
in each mode on the observer's estimate, and in 3D on a force sensor and with the estimate off."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from rcmqp.app.admittance import MODES, GuideScenario, HandGuide, admittance_response, guided
from rcmqp.app.experiments.base import PLATFORM_OPTIONS, Experiment, Outcome, Setup, write_summary
from rcmqp.app.experiments.common import BodyPush, CaseResult, Pulses, Realism, run_cases, simulate_case
from rcmqp.app.plots import save
from rcmqp.app.session import Watch
from rcmqp.model.description import TOOL_LINK, TOOL_TIP_FRAME
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.observer import DEFAULT_GAIN

DEFAULT_FORCE = 5.0
"""Peak push [N]."""

GUIDE_OBSERVER_GAIN = 500.0
"""K_O [1/s] of the runs unless ``--observer-gain`` gives another than the CLI's default (docs/energy.md)."""


def hand_push(force: float = DEFAULT_FORCE, duration: float = 20.0) -> Pulses:
    """sin² bumps of ``force`` [N] along +x over 10–30 % of a ``duration`` [s] run, −y over 40–60 %, −z over 70–90 %."""
    s = duration / 20.0
    return Pulses(((2.0 * s, 4.0 * s, (force, 0.0, 0.0)), (8.0 * s, 4.0 * s, (0.0, -force, 0.0)),
                   (14.0 * s, 4.0 * s, (0.0, 0.0, -force))))


def guide_metrics(result: CaseResult, guide: HandGuide, force: Callable[[float], np.ndarray]) -> dict:
    """The tip against the admittance driven by the applied force [mm], the estimate against the applied
    force [N], the RCM residual [mm] and how far the tip left the mode's line or sphere [mm]."""
    t, tip = result.arrays["t"], result.arrays["p_tip"]
    history = guide.arrays()
    k = min(len(t), len(history["t"]))
    t, tip, estimate = t[:k], tip[:k], history["force"][:k]
    reference = guide.reference
    ideal = admittance_response(reference, t, force)
    applied = np.array([force(ti) for ti in t])
    offset = tip - reference.rest
    radial = tip - reference.trocar
    lateral = offset - np.outer(offset @ reference.axis, reference.axis)
    mm = 1e3
    return {
        "mode": reference.mode, "mass_kg": reference.mass, "damping_n_s_m": reference.damping,
        "stiffness_n_m": reference.stiffness,
        "tip_vs_admittance_max_mm": float(np.linalg.norm(tip - ideal, axis=1).max() * mm),
        "tip_vs_admittance_rms_mm": float(np.sqrt(np.mean(np.sum((tip - ideal) ** 2, axis=1))) * mm),
        "admittance_peak_mm": float(np.linalg.norm(ideal - reference.rest, axis=1).max() * mm),
        "tip_excursion_max_mm": float(np.linalg.norm(offset, axis=1).max() * mm),
        "admittance_speed_max_m_s": float((np.linalg.norm(np.diff(ideal, axis=0), axis=1) / np.diff(t)).max()),
        "force_error_max_n": float(np.linalg.norm(estimate - applied, axis=1).max()),
        "force_error_rms_n": float(np.sqrt(np.mean(np.sum((estimate - applied) ** 2, axis=1)))),
        "force_applied_max_n": float(np.linalg.norm(applied, axis=1).max()),
        "rcm_residual_max_mm": result.metrics["rcm_residual_max_abs_m"] * mm,
        "off_shaft_line_max_mm": float(np.linalg.norm(lateral, axis=1).max() * mm),
        "off_sphere_max_mm": float(np.abs(np.linalg.norm(radial, axis=1) - reference.radius).max() * mm),
        "series": {"t": t, "tip": tip, "ideal": ideal, "estimate": estimate, "applied": applied,
                   "rest": reference.rest},
    }


def plot_guide(series: dict, path: str | Path, title: str = "") -> Path:
    """Tip and the admittance driven by the applied force (displacement from rest [mm]) and the estimated
    against the applied force [N], per axis."""
    t = series["t"]
    fig, axs = plt.subplots(2, 1, figsize=(9, 5.2), sharex=True)
    for i, axis in enumerate("xyz"):
        axs[0].plot(t, (series["tip"][:, i] - series["rest"][i]) * 1e3, color=f"C{i}", lw=1.0, label=f"tip {axis}")
        axs[0].plot(t, (series["ideal"][:, i] - series["rest"][i]) * 1e3, color=f"C{i}", ls="--", lw=1.0,
                    label=f"admittance {axis}")
        axs[1].plot(t, series["estimate"][:, i], color=f"C{i}", lw=0.6, alpha=0.6, label=f"estimated {axis}")
        axs[1].plot(t, series["applied"][:, i], color=f"C{i}", ls="--", lw=1.8, label=f"applied {axis}")
    axs[0].set_ylabel("p − p_rest [mm]")
    axs[1].set_ylabel("force at the tip [N]")
    axs[1].set_xlabel("time [s]")
    for ax in axs:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3, loc="upper right")
    axs[0].set_title(title)
    return save(fig, path)


def guide_case(name: str, scenario: GuideScenario, realism: Realism, source: str, force: Callable[[float], np.ndarray],
               observer_gain: float, backend: Backend | None = None, progress: bool = False,
               watch: Watch | None = None) -> CaseResult:
    """One guided run: the hand ``force(t)`` [N] at the tip, the admittance driven by ``source`` (observer, sensor
    or off, see :func:`~rcmqp.app.admittance.guided`); ``result.metrics["guide"]`` holds :func:`guide_metrics`."""
    backend, guide = guided(backend or ClosedForm(), source, force if source == "sensor" else None, observer_gain,
                            realism.sensing.delay_steps)
    push = BodyPush(TOOL_LINK, force, at_site=TOOL_TIP_FRAME)
    result = simulate_case(name, scenario, realism, None, [push], backend, progress, watch)
    metrics = guide_metrics(result, guide, force) if result.metrics["steps"] else None  # none if stopped at step 0
    result.metrics.update(observer_gain=observer_gain, guide_source=source, guide=metrics)
    if metrics:
        series = metrics.pop("series")
        title = f"{name}: tip and admittance, forces"
        result.figures.append(lambda out: plot_guide(series, out / "admittance.png", title))
    return result


CASES = {**{mode: (mode, "observer") for mode in MODES}, "3d_sensor": ("3d", "sensor"), "3d_off": ("3d", "off")}
"""Run name → (mode, force source)."""
COLUMNS = ("tip_vs_admittance_max_mm", "tip_vs_admittance_rms_mm", "admittance_peak_mm", "force_error_rms_n",
           "rcm_residual_max_mm", "off_shaft_line_max_mm", "off_sphere_max_mm")
"""The guide metrics of the summary table and the report."""


def run(setup: Setup) -> Outcome:
    force = hand_push(DEFAULT_FORCE if setup.push_force is None else setup.push_force, setup.base.duration)
    base = GuideScenario(**{f.name: getattr(setup.base, f.name) for f in fields(setup.base)})
    gain = GUIDE_OBSERVER_GAIN if setup.observer_gain == DEFAULT_GAIN else setup.observer_gain
    results, failures = run_cases(setup, [
        (key, key, replace(base, mode=mode, trocar_amplitude=0.0), {"source": source, "force": force,
                                                                     "observer_gain": gain})
        for key, (mode, source) in CASES.items()], guide_case)
    table = {k: {c: r.metrics["guide"][c] for c in COLUMNS} for k, r in results.items() if r.metrics["guide"]}
    extra = ("| run | " + " | ".join(COLUMNS) + " |\n|" + "---|" * (len(COLUMNS) + 1) + "\n"
             + "".join(f"| {k} | " + " | ".join(f"{v:.4g}" for v in m.values()) + " |\n" for k, m in table.items()))
    title = (f"hand guide ({force.pulses[0][2][0]:g} N pushes at the tip), M={base.mass} kg D={base.damping} N s/m "
             f"K={base.stiffness} N/m, K_O={gain:g} 1/s")
    report = {k: {c: round(v, 4) for c, v in m.items()} for k, m in table.items()}
    return write_summary(setup.out, results, title, extra, failures, report)


EXPERIMENT = Experiment("hand-guide", "a hand pushes the tool tip, the tip follows an admittance", run,
                        refuses=(*PLATFORM_OPTIONS, "trocar_amplitude", "trocar_frequency", "with_observer"),
                        uses_backend=True)
