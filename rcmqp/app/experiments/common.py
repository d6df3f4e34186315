"""What the experiments share: realism, force profiles, one simulated case, its outputs and Table I."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import mujoco
import numpy as np

from rcmqp.app.kept import written_on_stop
from rcmqp.app.plots import plot_interaction, plot_rcm_3d
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import Watch, metrics_table, run_simulation, write_run
from rcmqp.exceptions import RcmqpError
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot
from rcmqp.sim.scene import JointRealism
from rcmqp.sim.sensing import FR3_SENSING, IDEAL_SENSING, SensedRobot, Sensing
from rcmqp.sim.simulation import ExternalForce
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.observer import DEFAULT_GAIN, ObservedBackend, state_gain_for_noise

FR3_JOINTS = JointRealism(
    viscous=0.03,
    coulomb=np.array([0.05, 0.05, 0.05, 0.05, 0.03, 0.03, 0.03]),
    armature=np.array([0.03, 0.03, 0.03, 0.03, 0.01, 0.01, 0.01]),
)
"""Default joint friction and armature of the simulated arm, an assumption (docs/experiments.md)."""

PAPER_TABLE_I: dict[str, tuple[float, ...]] = {
    "a": (0.5066, 0.2504, 0.8444, 0.4152, 0.6824),
    "b": (0.9992, 0.9972, 0.9155, 0.7336, 0.7079),
    "c": (3.0231, 3.0567, 0.9449, 2.7085, 1.6267),
    "d": (0.9440, 0.9854, 0.9369, 0.7995, 0.7276),
}
"""The paper's FR3 hardware values [1e-3 m]: tip error e_x, e_y, e_z | RCM residual x_c,x, x_c,y."""

CASE_ALPHA = {"a": 0.75, "b": 0.50, "c": 0.25, "d": 0.25}
TROCAR_AMPLITUDE, TROCAR_FREQUENCY = 0.04, 0.2
"""Moving-trocar amplitude [m] along z and frequency [Hz] of case d."""


@dataclass(frozen=True)
class Realism:
    """What the simulated robot does that the controller's model does not: joint friction/armature (None: off),
    the controller model's link and tool masses relative to the simulated ones (1: exact), sensing effects."""

    joints: JointRealism | None = field(default_factory=lambda: FR3_JOINTS)
    link_mass_scale: float = 1.10
    tool_mass_scale: float = 1.10
    sensing: Sensing = FR3_SENSING

    @classmethod
    def ideal(cls) -> Realism:
        """Everything off: the controller's model is the simulated arm, perfect sensing."""
        return cls(None, 1.0, 1.0, IDEAL_SENSING)

    @property
    def active(self) -> bool:
        return (self.joints is not None or self.link_mass_scale != 1.0 or self.tool_mass_scale != 1.0
                or self.sensing.active)

    def describe(self) -> dict:
        """JSON-ready description."""
        s, j = self.sensing, self.joints
        return {
            "joints": None if j is None else {k: np.atleast_1d(getattr(j, k)).tolist()
                                              for k in ("viscous", "coulomb", "armature")},
            "link_mass_scale": self.link_mass_scale, "tool_mass_scale": self.tool_mass_scale,
            "sensing": {"noise_std_rad": s.noise_std, "velocity_cutoff_hz": s.velocity_cutoff_hz,
                        "delay_steps": s.delay_steps, "torque_rate_limit_nm_s": s.torque_rate_limit, "seed": s.seed},
        }


# --- disturbances --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pulses:
    """Force profile [N]: a sum of sin² bumps, each (start [s], duration [s], peak force (3,) [N])."""

    pulses: tuple[tuple[float, float, tuple[float, float, float]], ...]

    def __call__(self, t: float) -> np.ndarray:
        f = np.zeros(3)
        for start, duration, peak in self.pulses:
            if start <= t <= start + duration:
                f += np.asarray(peak, dtype=float) * np.sin(np.pi * (t - start) / duration) ** 2
        return f


@dataclass(frozen=True)
class PushPull:
    """Force [N]: amplitude (3,) · sin(2π f (t − start)) between start and stop [s], faded over ``ramp`` [s]."""

    amplitude: tuple[float, float, float]
    frequency: float
    start: float
    stop: float
    ramp: float = 0.5

    def __call__(self, t: float) -> np.ndarray:
        if not self.start <= t <= self.stop:
            return np.zeros(3)
        fade = min(1.0, (t - self.start) / self.ramp, (self.stop - t) / self.ramp)
        return np.asarray(self.amplitude) * fade * np.sin(2 * np.pi * self.frequency * (t - self.start))


@dataclass
class BodyPush:
    """An :data:`~rcmqp.sim.simulation.ExternalForce`: force(t) [N] on ``body`` applied at the origin of
    ``at_body`` (default ``body`` itself) or at the site ``at_site``, world axes."""

    body: str
    force: Callable[[float], np.ndarray]
    at_body: str | None = None
    at_site: str | None = None
    _ids: tuple[int, int] | None = None

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> None:
        if self._ids is None:
            at = model.site(self.at_site).id if self.at_site else model.body(self.at_body or self.body).id
            self._ids = (model.body(self.body).id, at)
        body, at = self._ids
        f = np.asarray(self.force(t), dtype=float)
        if np.any(f):
            point = (data.site_xpos if self.at_site else data.xpos)[at].copy()
            mujoco.mj_applyFT(model, data, f, np.zeros(3), point, body, data.qfrc_applied)


# --- running -------------------------------------------------------------------------------------


@dataclass
class CaseResult:
    """One simulated run: its log arrays, metrics, the observer's history (if used) and the figures it adds."""

    name: str
    scenario: SpiralScenario
    arrays: dict[str, np.ndarray]
    metrics: dict
    observer: dict[str, np.ndarray] | None = None
    disturbances: list[ExternalForce] = field(default_factory=list)
    figures: list[Callable[[Path], Path]] = field(default_factory=list)


def simulate_case(
    name: str, scenario: SpiralScenario, realism: Realism, observer_gain: float | None = None,
    disturbances: Sequence[ExternalForce] = (), backend: Backend | None = None, progress: bool = True,
    watch: Watch | None = None, state_estimate: bool = False,
) -> CaseResult:
    """One case: ``scenario`` with ``realism``, an observer of gain K_O [1/s] compensating (None: none), extra
    disturbances; ``state_estimate``: on its state estimate, uncompensated. A safety stop keeps the log so far."""
    scenario = replace(scenario, realism=realism.joints)
    scales = (realism.link_mass_scale, realism.tool_mass_scale)
    model = scenario.robot().with_scaled_masses(*scales) if scales != (1.0, 1.0) else None
    backend = backend or ClosedForm()
    delay = realism.sensing.delay_steps
    if observer_gain:
        backend = ObservedBackend(backend, observer_gain, delay_steps=delay)
    elif state_estimate:
        gain = state_gain_for_noise(realism.sensing.noise_std, scenario.dt)
        backend = ObservedBackend(backend, DEFAULT_GAIN, 0.0, 0.0, delay_steps=delay, state_gain=gain)
    controller, simulation = scenario.build(backend, model)
    simulation.external.extend(disturbances)
    io = SimulatedRobot(simulation)
    if realism.sensing.active:
        io = SensedRobot(io, realism.sensing)
    if progress:
        print(f"[{name}] α={scenario.alpha} T={scenario.duration} s", flush=True)
    arrays, metrics = run_simulation(controller, io, simulation, scenario, progress, watch, name=name)
    observed, q = isinstance(backend, ObservedBackend), arrays.get("q", ())  # none if stopped at step 0
    metrics.update(
        case=name, realism=realism.describe(), observer_gain=observer_gain,
        state_estimate_gain=backend.state_gain if observed and backend.estimate_state else None,
        trocar_amplitude_m=scenario.trocar_amplitude, trocar_frequency_hz=scenario.trocar_frequency,
        trocar_feed_forward=scenario.trocar_feed_forward,
        tissue={"stiffness_n_m": scenario.tissue_stiffness, "damping_n_s_m": scenario.tissue_damping},
        joint_excursion_max_rad=np.abs(q - q[0]).max(axis=0).tolist() if len(q) else None,
    )
    return CaseResult(name, scenario, arrays, metrics, backend.arrays() if observed else None, list(disturbances))


def write_case(result: CaseResult, out: str | Path, watch: Watch | None = None, progress: bool = True) -> Path:
    """Write log.npz, metrics.json, table.md, the time-series plots, rcm_3d.png and (with a push
    or observer) interaction.png into ``out``, and the video ``watch`` asks for."""
    out, title = Path(out), f"{result.name} α={result.scenario.alpha}"
    write_run(out, result.name, result.scenario, result.arrays, result.metrics, title, watch, progress)
    if result.observer is not None:
        RunLog.save_arrays(result.observer, out / "observer.npz")
    if not result.metrics["steps"]:  # stopped before its first step: nothing to draw
        return out
    plot_rcm_3d(result.arrays, result.scenario.robot().tool.length, out / "rcm_3d.png", title)
    forces = [d.force for d in result.disturbances if isinstance(d, BodyPush)]
    if forces or result.observer is not None:
        force = (lambda t: sum((f(t) for f in forces), np.zeros(3))) if forces else None
        plot_interaction(result.arrays, out / "interaction.png", force, result.observer, title)
    for draw in result.figures:
        draw(out)
    return out


def base_scenario(duration: float = 20.0, **overrides) -> SpiralScenario:
    """The paper's spiral (r 0.02 m, pitch 0.015 m, T [s]) with the trocar tissue on (300 N/m, 5 N s/m)."""
    settings = {"tissue_stiffness": 300.0, "tissue_damping": 5.0, **overrides}
    return SpiralScenario(duration=duration, **settings)


def paper_speed_turns(duration: float) -> float:
    """Turns of a ``duration`` [s] spiral at Table I's path speed (4 turns in 20 s): the start of the same motion."""
    return SpiralScenario.turns * duration / SpiralScenario.duration


def case_scenario(case: str, base: SpiralScenario, feed_forward: bool = True, **trocar) -> SpiralScenario:
    """Scenario of Table I case a–d derived from ``base`` (α and trocar motion set by the case; ``trocar``: a given
    trocar_amplitude [m] or trocar_frequency [Hz] instead)."""
    motion = {"trocar_amplitude": TROCAR_AMPLITUDE if case == "d" else 0.0, "trocar_frequency": TROCAR_FREQUENCY}
    return replace(base, alpha=CASE_ALPHA[case], trocar_feed_forward=feed_forward, **(motion | trocar))


def case_dir(case: str, alpha: float, suffix: str = "") -> str:
    return f"{case}_alpha{alpha:.2f}{suffix}"


def mm_list(values: Sequence[float] | None) -> list[float] | None:
    """[m] to [mm], 4 decimals; None (a run stopped before its first step) stays None."""
    return None if values is None else [round(float(v) * 1e3, 4) for v in values]


def table_one(results: dict[str, CaseResult]) -> tuple[str, dict]:
    """Table I (markdown, JSON-ready dict) of the simulated cases next to the paper's hardware values."""
    lines = [
        "| case | α | source | tip e_x | tip e_y | tip e_z | RCM x_c,x | RCM x_c,y | RCM ≤ paper |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    data: dict = {"units": "1e-3 m (mean absolute value over the run)", "cases": {}}
    for key, result in results.items():
        m, alpha, paper = result.metrics, result.scenario.alpha, PAPER_TABLE_I.get(key)
        tip, rcm = mm_list(m["tip_error_mean_abs_m"]), mm_list(m["rcm_residual_mean_abs_m"])
        stopped = bool(m.get("stop_reason"))  # a stopped run's means are not comparable
        entry = data["cases"][key] = {
            "alpha": alpha, "trocar_feed_forward": result.scenario.trocar_feed_forward,
            "trocar_amplitude_m": result.scenario.trocar_amplitude,
            "simulation": {"tip_error_mean_abs": tip, "rcm_residual_mean_abs": rcm},
            "stop_reason": m.get("stop_reason"), "stop_step": m.get("stop_step")}
        label = (key if paper is not None else f"{key} (extra)") + (
            f" — safety stop at step {m['stop_step']}" if stopped else "")
        below = ""
        if paper is not None:
            entry["paper_fr3"] = {"tip_error_mean_abs": list(paper[:3]), "rcm_residual_mean_abs": list(paper[3:])}
            entry["rcm_at_or_below_paper"] = ([False, False] if stopped else
                                              [bool(s <= p) for s, p in zip(rcm, paper[3:], strict=True)])
            below = "no (stopped)" if stopped else "yes" if all(entry["rcm_at_or_below_paper"]) else "no"
        lines.append(f"| {label} | {alpha:.2f} | simulation | "
                     + " | ".join("—" if v is None else f"{v:.4f}" for v in (tip or [None] * 3) + (rcm or [None] * 2))
                     + f" | {below} |")
        if paper is not None:
            lines.append(f"| {key} | {alpha:.2f} | paper (FR3) | " + " | ".join(f"{v:.4f}" for v in paper) + " | |")
    return "\n".join(lines) + "\n", data


class Failures(dict):
    """The cases of an experiment that raised, by name: their error; the other cases still run."""

    @contextmanager
    def case(self, name: str) -> Iterator[None]:
        """Within: an exception (not Ctrl-C) is noted as case ``name``'s failure instead of raised."""
        try:
            yield
        except Exception as err:
            self[name] = f"{type(err).__name__}: {err}"
            self.first = getattr(self, "first", err)

    def raise_any(self, out: Path) -> None:
        """Raise :class:`~rcmqp.exceptions.RcmqpError` naming the failed cases (from the first error), if any."""
        if self:
            raise RcmqpError(f"{len(self)} case(s) failed: " + "; ".join(f"{k}: {v}" for k, v in self.items())
                             + f" (the other cases and the summary are in {out})") from self.first


def notes_md(runs: dict[str, dict], failures: dict[str, str] | None = None) -> str:
    """Markdown lines on the runs (metrics by name) that failed, were warned of or stopped ('' if none)."""
    lines = [f"- {k}: failed, {v}" for k, v in (failures or {}).items()]
    for k, m in runs.items():
        if (m.get("reference_demand") or {}).get("warning"):
            lines.append(f"- {k}: warning: {m['reference_demand']['warning']}")
        if m.get("stop_reason"):
            lines.append(f"- {k}: safety stop at step {m['stop_step']}: {m['stop_reason']}")
    return "\n**Notes**\n\n" + "\n".join(lines) + "\n" if lines else ""


def _write_stopped(name: str, scenario: SpiralScenario, folder: Path, *ran) -> None:
    """Write what a stopped case ran (its log arrays and metrics) into ``folder``."""
    write_case(CaseResult(name, scenario, *ran), folder)


def run_cases(setup, cases: list[tuple],
              simulate: Callable[..., CaseResult] | None = None) -> tuple[dict[str, CaseResult], Failures]:
    """Each of ``cases``, (name, folder, scenario, keywords of ``simulate``, default :func:`simulate_case`), run on the
    setup's realism and backend and written to its folder under ``setup.out``; a case that raises is noted (written as
    far as it ran), a Ctrl-C stops them after writing the case it interrupted."""
    results, failures = {}, Failures()
    for name, folder, scenario, options in cases:
        with failures.case(name):
            watch = setup.watch.for_case(name) if setup.watch else None
            with written_on_stop(partial(_write_stopped, name, scenario, setup.out / folder)):
                result = (simulate or simulate_case)(name, scenario, setup.realism, backend=setup.backend.build(
                    scenario.robot()), progress=setup.progress, watch=watch, **options)
            write_case(result, setup.out / folder, watch, setup.progress)
            results[name] = result
    return results, failures


def comparison_md(results: dict[str, CaseResult], title: str, failures: dict[str, str] | None = None) -> str:
    runs = {k: r.metrics for k, r in results.items()}
    return f"## {title}\n\n" + (metrics_table(runs) if runs else "") + notes_md(runs, failures)
