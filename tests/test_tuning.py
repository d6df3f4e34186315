"""``rcmqp tune``: workers sharing a study on SQLite and on a real PostgreSQL server, a killed worker
and a crashed run, unstable trials, the seed, and the selection of best_gains.json."""

from __future__ import annotations

import csv
import glob
import json
import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import optuna
import pytest
import sqlalchemy
from optuna.storages import RetryHeartbeatStaleTrialCallback
from optuna.trial import TrialState

from rcmqp.app.gains import GainSet, load_gains, load_schedule
from rcmqp.app.tuning import OBJECTIVES, TuneSettings, finished, open_study, optimize, select
from rcmqp.cli.main import main
from rcmqp.exceptions import InvalidInputError
from rcmqp.solvers.observer import DEFAULT_GAIN

pytestmark = pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")  # retried_trial_number
ROOT = Path(__file__).resolve().parents[1]
FAST = ["--duration", "0.25", "--heartbeat-interval", "1", "--grace-period", "2", "--no-progress"]
STUDY = "rcmqp-spiral"


def _tune_command(out: Path, trials: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "rcmqp", "tune", "spiral", "--trials", str(trials), "--jobs", "2",
            "--out", str(out), *FAST, *extra]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def _load(storage: str, name: str = STUDY, lock_timeout: float = 60) -> optuna.Study | None:
    """The study, or None while it is not there yet (the run is still making the SQLite file, its tables or the
    study) or SQLite stays locked for ``lock_timeout`` [s]; the test never creates the tables itself."""
    try:
        if storage.startswith("sqlite:///"):
            if not Path(storage.removeprefix("sqlite:///")).exists():
                return None
            storage = optuna.storages.RDBStorage(storage, engine_kwargs={"connect_args": {"timeout": lock_timeout}},
                                                 skip_table_creation=True, skip_compatibility_check=True)
        return optuna.load_study(study_name=name, storage=storage)
    except (KeyError, sqlalchemy.exc.SQLAlchemyError, optuna.exceptions.StorageInternalError):
        return None  # no study yet, tables half made, or locked (optuna re-raises SQLAlchemy's errors as its own)


def _complete(storage: str) -> int:
    study = _load(storage, lock_timeout=5)
    return 0 if study is None else len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))


def _frozen_while(run: subprocess.Popen, condition):
    """condition() checked with the whole run frozen (SIGSTOP to its process group): left frozen when it holds,
    else let go on (a trial takes ~0.3 s: the run must not finish while the test is still looking)."""
    os.killpg(run.pid, signal.SIGSTOP)
    if value := condition():
        return value
    os.killpg(run.pid, signal.SIGCONT)
    return None


def _wait(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _running_trial_of_a_frozen_worker(storage: str):
    """Freeze (SIGSTOP) the worker of a running trial, so that trial stays mid-run; None if it just finished."""
    study = _load(storage, lock_timeout=5)  # a worker frozen mid-commit holds the lock: give up, unfreeze, retry
    if study is None or not study.get_trials(states=(TrialState.COMPLETE,)):
        return None
    for trial in study.get_trials(states=(TrialState.RUNNING,)):
        if "worker" in trial.user_attrs and trial.params:  # mid-trial: its gains are sampled
            pid = int(trial.user_attrs["worker"].rsplit(":", 1)[1])
            os.kill(pid, signal.SIGSTOP)
            try:
                if study._storage.get_trial(trial._trial_id).state == TrialState.RUNNING:
                    return trial, pid
            except (sqlalchemy.exc.OperationalError, optuna.exceptions.StorageInternalError):
                pass  # frozen while writing: it holds SQLite's lock (optuna re-raises it as its own error)
            os.kill(pid, signal.SIGCONT)
    return None


def _workers(study: optuna.Study) -> set[str]:
    return {t.user_attrs["worker"] for t in study.trials if "worker" in t.user_attrs}


def _check_outputs(study: optuna.Study, out: Path) -> None:
    """trials.csv lists every trial; best_gains.json is the Pareto trial of the documented rule."""
    with (out / "trials.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["number"]) for r in rows] == [t.number for t in study.trials]
    complete = [r for r in rows if r["state"] == "COMPLETE"]
    values = np.array([[float(r[k]) for k in OBJECTIVES] for r in complete])
    dominated = [bool(np.any(np.all(values <= v, axis=1) & np.any(values < v, axis=1))) for v in values]
    front = values[~np.array(dominated)]
    reference = np.asarray(study.user_attrs["reference"])
    better = front[np.all(front <= reference, axis=1)]
    candidates = better if len(better) else front
    lo, hi = np.log(candidates).min(axis=0), np.log(candidates).max(axis=0)
    distance = np.sqrt((((np.log(candidates) - lo) / np.where(hi > lo, hi - lo, 1.0)) ** 2).sum(axis=1))
    chosen = select(study)
    np.testing.assert_array_equal(chosen.values, candidates[np.argmin(distance)])
    assert load_gains(out / "best_gains.json").kp_rcm == chosen.params["kp_rcm"]
    assert (out / "pareto.png").stat().st_size > 10_000


def test_killed_worker_and_crashed_run_lose_no_trial_and_rerun_resumes(tmp_path):
    out, trials = tmp_path / "tune", 6
    storage = f"sqlite:///{(out / 'study.db').resolve()}"
    run = subprocess.Popen(_tune_command(out, trials), env=_env(), start_new_session=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        victim, pid = _wait(lambda: _running_trial_of_a_frozen_worker(storage), 300, "a trial in progress")
        os.kill(pid, signal.SIGKILL)  # one worker dies mid-trial; the other goes on
        _wait(lambda: _frozen_while(run, lambda: _complete(storage) >= 2), 300, "2 complete trials")
    finally:
        os.killpg(run.pid, signal.SIGKILL)  # then the whole run crashes: main process and the other worker
        run.wait()
    study = _load(storage)
    kept = {t.number: t.values for t in study.get_trials(states=(TrialState.COMPLETE,))}
    first_run = _workers(study)
    assert finished(study) < trials
    assert study.trials[victim.number].state in (TrialState.RUNNING, TrialState.FAIL)  # stale, or failed by the other

    # the rerun comes at once, within the grace period: it fails the dead workers' trials itself
    rerun = subprocess.run(_tune_command(out, trials), env=_env(), capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    study = _load(storage)
    assert {n: study.trials[n].values for n in kept} == kept  # every completed trial kept as it was
    assert trials <= finished(study) <= trials + 1  # two workers may each finish one trial past the target
    assert not study.get_trials(states=(TrialState.RUNNING,)) and not study.get_trials(states=(TrialState.WAITING,))
    with (out / "trials.csv").open() as f:
        assert {row["state"] for row in csv.DictReader(f)} <= {"COMPLETE", "FAIL"}
    killed = [t for t in study.trials if t.state == TrialState.FAIL and "failure" not in t.user_attrs]
    assert victim.number in [t.number for t in killed]
    # each killed trial was queued again with its parameters; a killed retry is retried in turn
    # (Optuna's retry history lists every trial of the chain, "retried trial" only the first)
    retried = {n for t in study.trials for n in RetryHeartbeatStaleTrialCallback.retry_history(t)}
    assert {t.number for t in killed} <= retried
    victim = study.trials[victim.number]
    for t in study.trials:  # a retry takes the gains its trial had sampled (a kill mid-sampling leaves some)
        if RetryHeartbeatStaleTrialCallback.retried_trial_number(t) == victim.number:
            assert victim.params and victim.params.items() <= t.params.items()
    assert _workers(study) - first_run  # the rerun's processes ran the rest
    _check_outputs(study, out)


@pytest.mark.filterwarnings("ignore:Heartbeat of storage")
def test_recover_fails_and_requeues_the_trials_of_dead_workers_of_this_host(tmp_path):
    """Without waiting for heartbeats: a running trial of a worker of this host, or (SQLite) one no worker claimed,
    is failed and queued again with its gains when no worker of this host holds the lease; another host's is kept;
    while a worker runs, nothing is touched."""
    from rcmqp.app.tuning import _lease, recover

    settings = TuneSettings("spiral", 0.5, STUDY, f"sqlite:///{tmp_path / 'study.db'}", heartbeat_interval=1,
                            grace_period=2)
    study = open_study(settings)
    trials = [study.ask() for _ in range(3)]
    trials[0].set_user_attr("worker", f"{socket.gethostname()}:999999")
    trials[0].suggest_float("kp_tip", 100.0, 10000.0, log=True)
    trials[2].set_user_attr("worker", "elsewhere:12")
    with _lease(settings):  # a live worker on this host: its trials may still run
        assert recover(settings, study) == []
    assert recover(settings, study) == [trials[0].number, trials[1].number]
    states = [study._storage.get_trial(t._trial_id).state for t in trials]
    assert states == [TrialState.FAIL, TrialState.FAIL, TrialState.RUNNING]
    queued = study.get_trials(states=(TrialState.WAITING,))
    assert [RetryHeartbeatStaleTrialCallback.retried_trial_number(t) for t in queued] == [0, 1]
    assert queued[0].params == study.trials[0].params and "kp_tip" in queued[0].params
    assert recover(settings, study) == []  # each dead trial once
    # a worker that failed its stale trial and died before queueing it again: queued on resume, once
    orphan = study.ask()
    orphan.set_user_attr("worker", f"{socket.gethostname()}:999998")
    study._storage.set_trial_state_values(orphan._trial_id, state=TrialState.FAIL)
    assert recover(settings, study) == [orphan.number]
    queued = study.get_trials(states=(TrialState.WAITING,))[-1]
    assert orphan.number in RetryHeartbeatStaleTrialCallback.retry_history(queued)
    assert recover(settings, study) == []


def _postgres_binaries() -> tuple[str, str] | None:
    for initdb in [shutil.which("initdb"), *sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))]:
        if initdb and os.access(initdb, os.X_OK):
            pg_ctl = str(Path(initdb).with_name("pg_ctl"))
            if os.access(pg_ctl, os.X_OK):
                return initdb, pg_ctl
    return None


@pytest.fixture
def postgres_url():
    """A throwaway PostgreSQL server on a loopback port (as user postgres when run as root)."""
    pytest.importorskip("psycopg2", reason="psycopg2 (the PostgreSQL driver) is not installed")
    binaries = _postgres_binaries()
    if binaries is None:
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not found; .ci/run installs them "
                    "(apt-get install postgresql)")
    initdb, pg_ctl = binaries
    base = Path(tempfile.mkdtemp(prefix="rcmqp-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:  # the server refuses to run as root
        try:
            user = pwd.getpwnam("postgres")
        except KeyError:
            shutil.rmtree(base)
            pytest.skip("running as root and there is no 'postgres' user to run the server as")
        os.chown(base, user.pw_uid, user.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    data = base / "data"
    subprocess.run([*as_user, initdb, "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8"],
                   check=True, capture_output=True)
    subprocess.run([*as_user, pg_ctl, "-D", str(data), "-l", str(base / "server.log"), "-w", "-t", "120", "-o",
                    f"-p {port} -k {base} -c listen_addresses=127.0.0.1", "start"], check=True, capture_output=True)
    try:
        yield f"postgresql+psycopg2://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*as_user, pg_ctl, "-D", str(data), "-m", "immediate", "stop"], capture_output=True)
        shutil.rmtree(base, ignore_errors=True)


def _start_together(url: str, runs: list[subprocess.Popen]) -> None:
    """Hold optuna's trials table (a SHARE lock: reads go on, no trial is made or finished) from when the runs have
    made the schema until every run waits on it: a run that starts late still shares the study (8 trials of ~0.3 s
    each would otherwise be done by the first one alone)."""
    engine = sqlalchemy.create_engine(url)
    try:
        with engine.connect() as db:
            def schema_made() -> bool:
                made = db.execute(sqlalchemy.text("SELECT to_regclass('alembic_version')")).scalar() is not None
                made = made and db.execute(sqlalchemy.text("SELECT count(*) FROM alembic_version")).scalar() > 0
                db.rollback()
                return made

            def waiting() -> int:  # sessions waiting for a lock (pg_locks is live, unlike pg_stat_activity)
                query = "SELECT count(DISTINCT pid) FROM pg_locks WHERE NOT granted"
                return db.execute(sqlalchemy.text(query)).scalar()

            _wait(schema_made, 300, "the runs to make optuna's tables")
            db.execute(sqlalchemy.text("LOCK TABLE trials IN SHARE MODE"))
            _wait(lambda: waiting() >= len(runs) or any(r.poll() is not None for r in runs), 300,
                  "every run to wait for its trial")
            db.commit()
    finally:
        engine.dispose()


def test_two_machines_share_a_study_on_postgresql(tmp_path, postgres_url):
    """The cluster use: the same command started twice (as on two machines) against one server."""
    command = [sys.executable, "-m", "rcmqp", "tune", "spiral", "--trials", "8", "--storage", postgres_url,
               "--study", "cluster", *FAST]
    logs = [tmp_path / f"{name}.stderr" for name in ("one", "two")]  # a file: a full pipe would stall a run
    runs = []
    for log in logs:
        with log.open("w") as stderr:
            runs.append(subprocess.Popen([*command, "--out", str(tmp_path / log.stem)], env=_env(),
                                         stdout=subprocess.DEVNULL, stderr=stderr))
    _start_together(postgres_url, runs)
    for run, log in zip(runs, logs, strict=True):
        assert run.wait(timeout=300) == 0, log.read_text()[-2000:]
    study = _load(postgres_url, "cluster")
    assert 8 <= finished(study) <= 9
    assert len(_workers(study)) == 2
    assert not (tmp_path / "one" / "study.db").exists()
    assert main(["tune", "spiral", "--trials", "8", "--storage", postgres_url, "--study", "cluster",
                 "--out", str(tmp_path / "three"), *FAST]) == 0  # the target is met: nothing more runs
    assert len(_load(postgres_url, "cluster").trials) == len(study.trials)
    _check_outputs(study, tmp_path / "three")


def _settings(out: Path) -> TuneSettings:
    return TuneSettings("spiral", 0.5, STUDY, f"sqlite:///{out / 'study.db'}", duration=0.4, trials=3, seed=7)


def test_seed_reproduces_a_single_worker_study_and_unstable_trials_are_recorded(tmp_path):
    """Without the observer (with it, its state estimate keeps even these gains stable)."""
    studies = []
    for name in ("one", "two"):
        (tmp_path / name).mkdir()
        settings = replace(_settings(tmp_path / name), observer=False)
        far_too_stiff = {"kp_rcm": 20000.0, "zeta_rcm": 1.0, "kp_tip": 10000.0, "zeta_tip": 1.0}
        open_study(settings).enqueue_trial(far_too_stiff)
        studies.append(optimize(settings, progress=False))
    one, two = ([(t.state, t.params, t.values) for t in s.trials] for s in studies)
    assert one == two
    assert len(one) == 3 and one[0][0] == TrialState.FAIL
    failure = studies[0].trials[0].user_attrs["failure"]
    assert "diverged" in failure or "safety stop" in failure
    assert finished(studies[0]) == 3  # the unstable trial counts


def test_the_default_stiffness_with_the_observer_starts_the_search(tmp_path):
    study = optimize(replace(_settings(tmp_path), trials=1), progress=False)
    (trial,) = study.trials
    assert trial.state == TrialState.COMPLETE and trial.params["observer_gain"] == DEFAULT_GAIN


def test_resuming_with_other_settings_is_refused(tmp_path):
    open_study(_settings(tmp_path))
    with pytest.raises(InvalidInputError, match="was made with"):
        open_study(TuneSettings("spiral", 0.5, STUDY, f"sqlite:///{tmp_path / 'study.db'}", duration=1.0))


def test_alphas_give_one_study_each_and_a_schedule_of_their_best_gains(tmp_path):
    out = tmp_path / "depth"
    assert main(["tune", "insertion", "--alphas", "0.6,0.3", "--trials", "2", "--out", str(out), *FAST]) == 0
    schedule = load_schedule(out / "gain_schedule.json")
    assert schedule.alphas == (0.3, 0.6)
    best = [load_gains(out / f"alpha{a:.2f}" / "best_gains.json") for a in schedule.alphas]
    assert schedule.gains == tuple(replace(g, observer_gain=None) for g in best)
    assert schedule.observer_gain == pytest.approx(np.sqrt(best[0].observer_gain * best[1].observer_gain))
    names = {s.study_name for s in optuna.get_all_study_summaries(f"sqlite:///{out / 'study.db'}")}
    assert names == {"rcmqp-insertion-alpha0.30", "rcmqp-insertion-alpha0.60"}
    _check_outputs(_load(f"sqlite:///{out / 'study.db'}", "rcmqp-insertion-alpha0.30"), out / "alpha0.30")


def test_selection_takes_the_balanced_pareto_trial_no_worse_than_the_defaults():
    study = optuna.create_study(directions=["minimize"] * 3)
    study.set_user_attr("reference", [1.0, 1.0, 1.0])
    distribution = {"kp_rcm": optuna.distributions.FloatDistribution(1.0, 10.0)}
    trials = {"extreme": (0.01, 0.9, 0.99), "balanced": (0.1, 0.3, 0.5), "more torque": (0.03, 0.1, 1.1),
              "dominated": (0.2, 0.4, 0.6)}
    for i, values in enumerate(trials.values()):
        study.add_trial(optuna.trial.create_trial(values=list(values), params={"kp_rcm": 1.0 + i},
                                                  distributions=distribution))
    assert select(study).values == [0.1, 0.3, 0.5]  # "more torque" is off the candidates: worse than default
    worse = optuna.create_study(directions=["minimize"] * 3)
    worse.set_user_attr("reference", [0.001, 0.001, 0.001])  # nothing beats it: the whole front competes
    for i, values in enumerate(trials.values()):
        worse.add_trial(optuna.trial.create_trial(values=list(values), params={"kp_rcm": 1.0 + i},
                                                  distributions=distribution))
    assert select(worse).values == [0.03, 0.1, 1.1]  # log-scaled distances 1.32, 1.12, 1.11 to the ideal


def test_the_pareto_plot_names_each_marker(tmp_path, monkeypatch):
    import matplotlib.figure

    from rcmqp.app.tuning import plot_pareto

    study = optuna.create_study(directions=["minimize"] * 3)
    for values in ([1.0, 2.0, 30.0], [2.0, 1.0, 20.0], [3.0, 3.0, 40.0]):
        study.add_trial(optuna.trial.create_trial(values=values))
    study.set_user_attr("reference", [2.5, 2.5, 35.0])
    legends = []
    save = matplotlib.figure.Figure.savefig
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, *a, **k: (legends.append(
        [t.get_text() for t in fig.axes[0].get_legend().get_texts()]), save(fig, *a, **k)))
    plot_pareto(study, study.trials[0], tmp_path / "pareto.png")
    assert legends == [["complete trials, dominated", "Pareto front", "default gains, no observer",
                        "chosen trial (best_gains.json)"]]


@pytest.mark.parametrize("error", [sqlalchemy.exc.IntegrityError, sqlalchemy.exc.OperationalError,
                                   sqlalchemy.exc.ProgrammingError])
def test_a_worker_that_loses_the_race_to_create_the_tables_opens_the_storage(monkeypatch, tmp_path, error):
    """Two workers started at once on an empty database: the one whose CREATE TABLE fails because the other's
    made it (SQLite: an OperationalError, PostgreSQL: DuplicateTable, a ProgrammingError) opens it again;
    another database error is a named one."""
    from rcmqp.app import tuning

    calls = []

    def storage(*args, message="relation \"studies\" already exists", **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise error("CREATE TABLE studies", {}, Exception(message))
        return "opened"

    monkeypatch.setattr(tuning, "RDBStorage", storage)
    monkeypatch.setattr(tuning.time, "sleep", lambda s: None)
    settings = TuneSettings("spiral", 0.5, STUDY, f"sqlite:///{tmp_path / 'study.db'}")
    assert tuning.storage_for(settings) == "opened" and len(calls) == 2
    if error is not sqlalchemy.exc.IntegrityError:  # any integrity error is the race; these only by their message
        calls.clear()
        monkeypatch.setattr(tuning, "RDBStorage", lambda *a, **k: storage(message="permission denied"))
        with pytest.raises(InvalidInputError, match="cannot open the database"):
            tuning.storage_for(settings)


def test_the_gain_files_say_how_they_were_made(tmp_path):
    """best_gains.json (and a schedule) carry the run section: the version and command that tuned them."""
    argv = ["tune", "spiral", "--trials", "1", "--out", str(tmp_path), *FAST]
    assert main(argv) == 0
    data = json.loads((tmp_path / "best_gains.json").read_text())
    assert data["run"]["command"] == ["rcmqp", *argv] and data["run"]["rcmqp_version"]
    assert load_gains(tmp_path / "best_gains.json") == GainSet(**data["gains"])  # still a gain file
