"""Gain tuning with Optuna: a multi-objective study over a simulated experiment with the realism on (docs/tuning.md)."""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import importlib.util
import math
import multiprocessing
import os
import socket
import tempfile
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import optuna
import sqlalchemy
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.trial import FrozenTrial, TrialState
from tqdm import tqdm

from rcmqp.app.experiments import EXPERIMENTS, Realism, base_scenario, case_scenario, paper_speed_turns, simulate_case
from rcmqp.app.gains import GainSchedule, GainSet, save_gains, save_schedule
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.exceptions import InvalidInputError, RcmqpError
from rcmqp.solvers.observer import DEFAULT_GAIN

warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)  # heartbeat, retry, metric
# names and the multivariate sampler are marked experimental; we use them

SCENARIOS = tuple(name for name, e in EXPERIMENTS.items() if e.tune_case is not None)
"""The tunable experiments: each runs its Table I case's spiral at its default α (several: one study each)."""

SEARCH_SPACE: dict[str, tuple[float, float, bool]] = {
    "kp_rcm": (200.0, 20000.0, True),
    "zeta_rcm": (0.4, 2.0, False),
    "kp_tip": (100.0, 10000.0, True),
    "zeta_tip": (0.4, 2.0, False),
    "kp_null": (0.5, 50.0, True),
    "zeta_null": (0.3, 2.0, False),
    "observer_gain": (5.0, 500.0, True),
}
"""name -> (low, high, log-scaled): stiffnesses [N/m, N m/rad] and the observer gain [1/s] on a log
scale, damping ratios ζ (kd = 2·ζ·√kp) linear."""

OBJECTIVES = ("tip_error_mm", "rcm_residual_mm", "torque_rate_nm_s")

DIVERGENCE = {"tip_error_max_abs_m": 0.05, "rcm_residual_max_abs_m": 0.01}
"""A trial whose largest tip error or RCM residual [m] exceeds these has diverged."""

class UnstableTrial(RcmqpError):
    """The gains of a trial made the run stop, blow up or diverge; the message says how."""


@dataclass(frozen=True)
class TuneSettings:
    """One study: scenario (:data:`SCENARIOS`) at ``alpha``, trial ``duration`` [s], observer searched or not, ``seed``,
    ``trials`` for ``jobs`` workers, ``storage``/``study``, heartbeat/grace [s], ``arm``: SpiralScenario fields."""

    scenario: str
    alpha: float
    study: str
    storage: str
    duration: float = 2.0
    observer: bool = True
    seed: int = 0
    trials: int = 40
    jobs: int = 1
    heartbeat_interval: int = 5
    grace_period: int = 20
    arm: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise InvalidInputError(f"tune: unknown scenario {self.scenario!r}; available: {', '.join(SCENARIOS)}")
        scenario_for(self, GainSet())  # refuses an alpha, duration or arm the spiral cannot take
        if self.trials < 1 or self.jobs < 1:
            raise InvalidInputError(f"tune: trials and jobs must be >= 1, got {self.trials} and {self.jobs}")
        if not 0 < self.heartbeat_interval < self.grace_period:
            raise InvalidInputError(f"tune: need 0 < heartbeat interval ({self.heartbeat_interval} s) "
                                    f"< grace period ({self.grace_period} s)")

    def identity(self) -> dict:
        """What must match when a study is resumed (stored in its user attributes)."""
        return {"scenario": self.scenario, "alpha": self.alpha, "duration_s": self.duration,
                "observer": self.observer, "arm": scenario_for(self, GainSet()).arm()}


def scenario_for(settings: TuneSettings, gains: GainSet) -> SpiralScenario:
    """The trial's scenario with ``gains``: the experiments' spiral (tissue on), static or moving trocar."""
    base = base_scenario(settings.duration, turns=paper_speed_turns(settings.duration), **settings.arm,
                         **gains.scenario_fields())
    return replace(case_scenario(EXPERIMENTS[settings.scenario].tune_case, base), alpha=settings.alpha)


def evaluate(settings: TuneSettings, gains: GainSet, realism: Realism | None = None) -> tuple[tuple[float, ...], dict]:
    """Run the scenario with ``gains``; (objectives, metrics). Raises :class:`UnstableTrial`."""
    try:
        result = simulate_case("trial", scenario_for(settings, gains), realism or Realism(), gains.observer_gain,
                               progress=False)
    except RcmqpError as err:  # a safety stop (non-finite state/command) or gains the tasks reject
        raise UnstableTrial(str(err)) from None
    m = result.metrics
    if m.get("stop_reason"):  # the safety layer (e.g. the RCM monitor) stopped the run early
        raise UnstableTrial(f"safety stop: {m['stop_reason']} at step {m['stop_step']}")
    values = (1e3 * float(np.mean(m["tip_error_mean_abs_m"])), 1e3 * float(np.mean(m["rcm_residual_mean_abs_m"])),
              float(m["torque_rate_mean_abs_nm_s"]))
    if not all(math.isfinite(v) for v in values):
        raise UnstableTrial(f"non-finite objectives {values}")
    for key, bound in DIVERGENCE.items():
        if not m[key] <= bound:
            raise UnstableTrial(f"diverged: {key} = {m[key]:.4g} m > {bound} m")
    return values, m


def sample(trial: optuna.Trial, observer: bool) -> GainSet:
    """A gain set from :data:`SEARCH_SPACE` (observer gain only with ``observer``)."""
    values = {name: trial.suggest_float(name, low, high, log=log)
              for name, (low, high, log) in SEARCH_SPACE.items() if observer or name != "observer_gain"}
    return GainSet(**values)


# --- storage, study, workers ---------------------------------------------------------------------


def storage_url(url: str) -> str:
    """``url`` with a bare ``postgresql://`` on the installed driver (psycopg2 when psycopg 3 is missing)."""
    if url.startswith("postgresql://") and importlib.util.find_spec("psycopg") is None:
        return "postgresql+psycopg2://" + url.removeprefix("postgresql://")
    return url


def storage_for(settings: TuneSettings, attempts: int = 5) -> RDBStorage:
    """The RDB storage with heartbeat and retry of dead workers' trials; a connection that lost the race to
    create the tables of an empty database (integrity error, or "table ... already exists") is repeated."""
    url = storage_url(settings.storage)
    kwargs = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {"pool_pre_ping": True}
    for attempt in range(1, attempts + 1):  # the last one returns or raises
        try:
            return RDBStorage(url, engine_kwargs=kwargs, heartbeat_interval=settings.heartbeat_interval,
                              grace_period=settings.grace_period,
                              heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(max_retry=3))
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.OperationalError, sqlalchemy.exc.ProgrammingError) as err:
            # PostgreSQL reports the lost race as DuplicateTable (a ProgrammingError), SQLite as OperationalError
            lost_race = isinstance(err, sqlalchemy.exc.IntegrityError) or "already exists" in str(err)
            if not lost_race or attempt == attempts:
                raise InvalidInputError(f"--storage {settings.storage!r}: cannot open the database "
                                        f"({str(err.orig or err).splitlines()[0]})") from None
            time.sleep(0.5 * attempt)
        except (sqlalchemy.exc.ArgumentError, ImportError, ValueError) as err:
            raise InvalidInputError(f"--storage {settings.storage!r}: not a database URL that SQLAlchemy can use "
                                    f"(e.g. sqlite:///FILE or postgresql://USER@HOST/DB): {err}") from None


@contextlib.contextmanager
def _lease(settings: TuneSettings, exclusive: bool = False) -> Iterator[bool]:
    """This host's lease on the study, a lock file every worker holds shared while it runs; ``exclusive``: yields
    whether no worker on this host holds it (so none of its trials still runs), without waiting."""
    key = hashlib.sha256(f"{storage_url(settings.storage)}\0{settings.study}".encode()).hexdigest()[:20]
    with open(Path(tempfile.gettempdir()) / f"rcmqp-tune-{key}.lock", "a") as file:
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB if exclusive else fcntl.LOCK_SH)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(file, fcntl.LOCK_UN)


def recover(settings: TuneSettings, study: optuna.Study) -> list[int]:
    """The numbers of the trials queued again: those running on this host's dead workers when none of its workers runs
    (with SQLite also the unclaimed ones), and those failed as stale but never queued again."""
    host, local = socket.gethostname(), storage_url(settings.storage).startswith("sqlite")

    def mine(t) -> bool:
        return t.user_attrs.get("worker", "").rpartition(":")[0] == host or ("worker" not in t.user_attrs and local)

    with _lease(settings, exclusive=True) as alone:
        if not alone:
            return []
        trials = study.get_trials(deepcopy=False)
        retried = {n for t in trials for n in RetryHeartbeatStaleTrialCallback.retry_history(t)}
        dead = [t for t in trials if t.state == TrialState.RUNNING and mine(t)]
        orphans = [t for t in trials if t.state == TrialState.FAIL and "failure" not in t.user_attrs
                   and t.number not in retried and mine(t)]
        retry = RetryHeartbeatStaleTrialCallback(max_retry=3)
        for trial in dead:
            with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError):
                if study._storage.set_trial_state_values(trial._trial_id, state=TrialState.FAIL):
                    retry(study, study._storage.get_trial(trial._trial_id))
        for trial in orphans:
            retry(study, trial)
    return sorted(t.number for t in dead + orphans)


def _waiting(study: optuna.Study) -> bool:
    return bool(study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))


def finished(study: optuna.Study) -> int:
    """Trials that count towards the target: complete ones and those failed as unstable."""
    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.FAIL))
    return sum(t.state == TrialState.COMPLETE or "failure" in t.user_attrs for t in trials)


def _advance(bar: tqdm, study: optuna.Study, count: int, target: int) -> None:
    unstable = sum("failure" in t.user_attrs for t in study.get_trials(deepcopy=False, states=(TrialState.FAIL,)))
    bar.set_postfix(unstable=unstable, refresh=False)
    bar.update(min(count, target) - bar.n)


def open_study(settings: TuneSettings, seed: int | None = None) -> optuna.Study:
    """Create the study, or load it and check it was made with the same settings."""
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # failures go to trials.csv
    study = optuna.create_study(storage=storage_for(settings), study_name=settings.study, load_if_exists=True,
                                directions=["minimize"] * len(OBJECTIVES),
                                sampler=optuna.samplers.TPESampler(seed=settings.seed if seed is None else seed,
                                                                   n_startup_trials=10, multivariate=True))
    stored = study.user_attrs.get("settings")
    if stored is None:
        study.set_metric_names(list(OBJECTIVES))
        study.set_user_attr("settings", settings.identity())
    elif stored != settings.identity():
        raise InvalidInputError(f"study {settings.study!r} in {settings.storage} was made with {stored}, not "
                                f"{settings.identity()}; choose another --study or --out")
    return study


def reference(settings: TuneSettings, study: optuna.Study) -> list[float]:
    """Objectives of the default gains without observer, evaluated once and kept in the study."""
    if "reference" not in study.user_attrs:
        values, _ = evaluate(settings, GainSet())
        study.set_user_attr("reference", list(values))
        if settings.observer:  # the default stiffness with the experiments' observer starts the search
            study.enqueue_trial({**GainSet().scenario_fields(), "observer_gain": DEFAULT_GAIN}, skip_if_exists=True)
    return list(study.user_attrs["reference"])


def run_worker(settings: TuneSettings, index: int = 0, bar: tqdm | None = None) -> None:
    """Run trials until the study has ``settings.trials`` finished ones (sampler seed + ``index``)."""
    study = open_study(settings, settings.seed + index)

    def objective(trial: optuna.Trial) -> tuple[float, ...]:
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        try:
            values, m = evaluate(settings, sample(trial, settings.observer))
        except UnstableTrial as err:
            trial.set_user_attr("failure", str(err))
            raise
        trial.set_user_attr("tip_error_mean_abs_mm", [1e3 * v for v in m["tip_error_mean_abs_m"]])
        trial.set_user_attr("rcm_residual_mean_abs_mm", [1e3 * v for v in m["rcm_residual_mean_abs_m"]])
        trial.set_user_attr("torque_peak_nm", m["torque_peak_nm"])
        return values

    def stop_when_done(study: optuna.Study, trial: FrozenTrial) -> None:
        count = finished(study)
        if bar is not None:
            _advance(bar, study, count, settings.trials)
        if count >= settings.trials and not _waiting(study):
            study.stop()

    with _lease(settings):
        if finished(study) < settings.trials or _waiting(study):
            study.optimize(objective, callbacks=[stop_when_done], catch=(UnstableTrial,),
                           gc_after_trial=False)


def optimize(settings: TuneSettings, progress: bool = True) -> optuna.Study:
    """Run (or resume, first queuing again the trials of killed workers: :func:`recover`) the study; this process is
    worker 0 (alone: reproducible with the seed), ``jobs − 1`` spawned ones share the storage; raises if unfinished."""
    study = open_study(settings)
    reference(settings, study)
    recover(settings, study)
    context = multiprocessing.get_context("spawn")
    jobs = settings.jobs if finished(study) < settings.trials else 1  # nothing to do: no processes to spawn
    workers = [context.Process(target=run_worker, args=(settings, i), daemon=True) for i in range(1, jobs)]
    for w in workers:
        w.start()
    bar = tqdm(total=settings.trials, initial=min(finished(study), settings.trials), unit="trial",
               desc=f"tune {settings.study}", disable=not progress)
    try:
        run_worker(settings, 0, bar)
        while any(w.is_alive() for w in workers):  # they stop after their current trial
            time.sleep(0.2)
            _advance(bar, study, finished(study), settings.trials)
    finally:
        bar.close()
    failed = [w.exitcode for w in workers if w.exitcode != 0]
    if failed:
        print(f"tune: {len(failed)} of {len(workers)} spawned workers ended with exit codes {failed}", flush=True)
    count = finished(study)
    if count < settings.trials:
        raise RcmqpError(f"study {settings.study!r} has {count} of {settings.trials} trials; run the command "
                         "again to resume it")
    return study


# --- selection and outputs -----------------------------------------------------------------------


def select(study: optuna.Study) -> FrozenTrial:
    """The chosen Pareto-optimal trial (docs/tuning.md: which trial becomes best_gains.json)."""
    ref = np.asarray(study.user_attrs["reference"])
    front = study.best_trials
    if not front:
        raise RcmqpError(f"study {study.study_name!r} has no complete trial to choose from")
    better = [t for t in front if np.all(np.asarray(t.values) <= ref)]
    candidates = better or front
    logs = np.log([t.values for t in candidates])
    span = np.ptp(logs, axis=0)
    scaled = (logs - logs.min(axis=0)) / np.where(span > 0, span, 1.0)
    return candidates[int(np.argmin(np.linalg.norm(scaled, axis=1)))]


def write_trials(study: optuna.Study, path: Path) -> Path:
    """trials.csv: one row per trial (state, worker, objectives, gains, failure reason, retry of)."""
    names = list(SEARCH_SPACE)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["number", "state", "worker", "duration_s", *OBJECTIVES, *names, "failure", "retry_of"])
        for t in study.get_trials(deepcopy=False):
            duration = t.duration.total_seconds() if t.duration is not None else ""
            values = t.values if t.values is not None else [""] * len(OBJECTIVES)
            retry = RetryHeartbeatStaleTrialCallback.retried_trial_number(t)
            w.writerow([t.number, t.state.name, t.user_attrs.get("worker", ""), duration, *values,
                        *(t.params.get(n, "") for n in names), t.user_attrs.get("failure", ""),
                        "" if retry is None else retry])
    return path


def plot_pareto(study: optuna.Study, chosen: FrozenTrial, path: Path) -> Path:
    """pareto.png: tip error vs RCM residual and vs torque rate of the complete trials, front, reference and choice."""
    import matplotlib.pyplot as plt

    from rcmqp.app.plots import save

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    front = {t.number for t in study.best_trials}
    values = np.array([t.values for t in complete])
    on_front = np.array([t.number in front for t in complete])
    ref = np.asarray(study.user_attrs["reference"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, j, label in ((axes[0], 1, "RCM residual [mm]"), (axes[1], 2, "torque rate mean abs [N m/s]")):
        ax.scatter(values[~on_front, 0], values[~on_front, j], c="0.7", s=14, label="complete trials, dominated")
        ax.scatter(values[on_front, 0], values[on_front, j], c="tab:blue", s=22, label="Pareto front")
        ax.scatter([ref[0]], [ref[j]], c="k", marker="x", s=60, label="default gains, no observer")
        ax.scatter([chosen.values[0]], [chosen.values[j]], c="tab:red", marker="*", s=160,
                   label="chosen trial (best_gains.json)")
        ax.set(xscale="log", yscale="log", xlabel="tip error mean abs [mm]", ylabel=label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{study.study_name}: {len(complete)} complete trials, {len(front)} on the Pareto front")
    return save(fig, path)


def write_outputs(study: optuna.Study, settings: TuneSettings, out: Path) -> tuple[GainSet, dict]:
    """trials.csv, pareto.png and best_gains.json in ``out``; returns the chosen gains and summary."""
    out.mkdir(parents=True, exist_ok=True)
    chosen = select(study)
    gains = GainSet(**chosen.params)
    ref = study.user_attrs["reference"]
    summary = {"study": study.study_name, "storage": settings.storage, **settings.identity(),
               "objectives": list(OBJECTIVES), "reference_default_gains": ref, "trial": chosen.number,
               "values": list(chosen.values), "ratio_to_reference": [v / r for v, r in zip(chosen.values, ref,
                                                                                          strict=True)],
               "selection": "Pareto trials no worse than the default gains (else all of the front), log objectives "
                            "scaled to [0, 1]: the one nearest to the ideal point",
               "trials_finished": finished(study)}
    save_gains(out / "best_gains.json", gains, tuning=summary)
    write_trials(study, out / "trials.csv")
    plot_pareto(study, chosen, out / "pareto.png")
    return gains, summary


def schedule_from(alphas: list[float], gain_sets: list[GainSet]) -> GainSchedule:
    """The schedule of per-depth tuned gains: knots sorted by α, interpolated in α; one observer
    gain for the run, the geometric mean of the per-depth ones (None without observer)."""
    order = np.argsort(alphas)
    observer = [g.observer_gain for g in gain_sets if g.observer_gain is not None]
    k_o = float(np.exp(np.mean(np.log(observer)))) if observer else None
    return GainSchedule(tuple(float(alphas[i]) for i in order),
                        tuple(replace(gain_sets[i], observer_gain=None) for i in order), "alpha", k_o)


def tune(settings: TuneSettings, alphas: list[float], out: Path, progress: bool = True) -> dict:
    """Tune at each α (one study each, named ``<study>-alpha<α>`` when there are several); write the
    per-study outputs (in ``out/alpha<α>/`` when several) and, with several α, gain_schedule.json."""
    several = len(alphas) > 1
    studies = [replace(settings, alpha=a, study=f"{settings.study}-alpha{a:.2f}" if several else settings.study)
               for a in alphas]  # every α checked before the first study runs
    results, gain_sets = {}, []
    for s in studies:
        study = optimize(s, progress)
        gains, summary = write_outputs(study, s, out / f"alpha{s.alpha:.2f}" if several else out)
        results[f"{s.alpha:.2f}"] = summary
        gain_sets.append(gains)
    if several:
        schedule = schedule_from(alphas, gain_sets)
        save_schedule(out / "gain_schedule.json", schedule, tuning={"study": settings.study, "per_alpha": results})
    return results
