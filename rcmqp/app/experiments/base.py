"""What an experiment is: a name, what it is given (:class:`Setup`) and what it returns (:class:`Outcome`, written by
:func:`write_summary`)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from rcmqp.app.backend_choice import BackendChoice
from rcmqp.app.experiments.common import CaseResult, Failures, Realism, comparison_md, mm_list
from rcmqp.app.plots import plot_overlay
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import Watch
from rcmqp.exceptions import InvalidInputError
from rcmqp.io import write_json
from rcmqp.solvers.observer import DEFAULT_GAIN

BACKEND_OPTIONS = ("controller", "backend", "solver", "torque_limit_scale")
"""The options of the backend choice, refused by an experiment that runs the closed form."""
REALISM_OPTIONS = ("ideal", "no_friction", "no_mismatch", "no_noise", "no_delay", "no_rate_limit", "seed")
"""The switches of the simulated robot's realism (:attr:`Setup.realism`)."""
PLATFORM_OPTIONS = ("d_min", "no_clearance", "no_compare", "pan", "realism", "robots")
"""The three-arm platform's own options (:attr:`Setup.options`), refused by default."""


@dataclass(frozen=True)
class Setup:
    """What a run is given: the base spiral, output folder, realism, backend, and the options the user set."""

    base: SpiralScenario
    out: Path
    realism: Realism = field(default_factory=Realism)
    backend: BackendChoice = field(default_factory=BackendChoice)
    compensation: float | None = None
    """Observer gain K_O [1/s] compensating in every case (None: none)."""
    observer_gain: float = DEFAULT_GAIN
    """K_O [1/s] of an experiment's "with observer" case."""
    push_force: float | None = None
    """Peak push [N] (None: the experiment's default)."""
    given: dict[str, object] = field(default_factory=dict)
    """The options the user set off their defaults, by destination (e.g. alpha, push_force)."""
    options: dict = field(default_factory=dict)
    """Settings only one experiment reads (e.g. the platform's clearance), by name."""
    progress: bool = True
    watch: Watch | None = None

    @property
    def trocar_motion(self) -> dict[str, float]:
        """The trocar amplitude [m] and frequency [Hz] the user set, as scenario fields."""
        return {k: v for k, v in self.given.items() if k in ("trocar_amplitude", "trocar_frequency")}


@dataclass
class Outcome:
    """Metrics per run name (a stop is read from them) and the report the command prints."""

    runs: dict[str, dict]
    report: str


@dataclass(frozen=True)
class Experiment:
    """A named experiment: ``run(setup) -> Outcome``; ``refuses`` names the options it cannot use (default the
    platform's), ``uses_backend`` whether it runs the chosen backend (else the closed form); ``tune_case``: the
    Table I case whose spiral ``rcmqp tune`` runs for it (None: not tunable), at ``tune_alphas``."""

    name: str
    help: str
    run: Callable[[Setup], Outcome]
    refuses: tuple[str, ...] = PLATFORM_OPTIONS
    uses_backend: bool = False
    tune_case: str | None = None
    tune_alphas: tuple[float, ...] = ()

    def __call__(self, setup: Setup) -> Outcome:
        """Run on ``setup``, first refusing the options (by name) this experiment cannot use."""
        backend = () if self.uses_backend else BACKEND_OPTIONS
        refused = [f"--{n.replace('_', '-')}" for n in (*self.refuses, *backend) if n in setup.given]
        if "observer_gain" in setup.given and "with_observer" not in (*self.refuses, *setup.given):
            refused.append("--observer-gain without --with-observer")  # its only use here is the compensation
        if refused:
            raise InvalidInputError(f"{self.name} ({self.help}) does not take {', '.join(refused)}")
        return self.run(setup)


def write_summary(out: Path, results: dict[str, CaseResult], title: str, extra: str = "",
                  failures: Failures | None = None, report: dict | None = None) -> Outcome:
    """summary.md (then the markdown ``extra``), summary.json and comparison.png of the cases run; raise if any case
    failed, else the Outcome reporting ``report`` (default per run the tip and RCM errors [mm] and its stop)."""
    runs = {k: r.metrics for k, r in results.items()}
    extra = "\n" + extra if extra and results else ""
    (out / "summary.md").write_text(comparison_md(results, title, failures) + extra)
    write_json(out / "summary.json", runs | ({"failed_cases": dict(failures)} if failures else {}))
    plot_overlay({k: r.arrays for k, r in results.items()}, out / "comparison.png", title)
    if failures:
        failures.raise_any(out)
    if report is None:
        report = {}
        for k, m in runs.items():
            peak = m["rcm_residual_max_abs_m"]
            report[k] = {"tip_error_mean_abs_mm": mm_list(m["tip_error_mean_abs_m"]),
                         "rcm_residual_mean_abs_mm": mm_list(m["rcm_residual_mean_abs_m"]),
                         "rcm_residual_max_abs_mm": None if peak is None else round(peak * 1e3, 4)}
            if m.get("stop_reason"):
                report[k]["stopped"] = f"at step {m['stop_step']}: {m['stop_reason']}"
    return Outcome(runs, json.dumps(report, indent=1)
                   + f"\nwrote {out}/summary.md, summary.json, comparison.png and one directory per run")
