"""Every numeric, path and name option of run, table, compare, robustness, tune, bench and robot (its dry run),
driven with NaN, inf, 0, -1, 1e12, '', a wrong type and an in-range value: a bad one exits 2 naming the option and
its range before any work, a good one reaches the work (stubbed here, so that the test stays fast)."""

from __future__ import annotations

import pytest

from rcmqp.app import robustness
from rcmqp.app.experiments import Experiment, spiral
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.cli.main import main
from rcmqp.model.catalog import arm_type, ready_q, robots_dir

BAD = ("nan", "inf", "0", "-1", "1e12", "", "abc")

SCENARIO = {
    "--alpha": (0, 1, True, True, False), "--duration": (0, 600, True, False, False),
    "--turns": (0, 100, True, False, False), "--kp-rcm": (0, 1e6, True, False, False),
    "--kp-tip": (0, 1e6, True, False, False), "--kp-null": (0, 1e6, True, False, False),
    "--tissue-stiffness": (0, 1e5, False, False, False), "--tissue-damping": (0, 1e4, False, False, False),
    "--trocar-amplitude": (0, 0.1, False, False, False), "--trocar-frequency": (0, 10, True, False, False),
    "--tool-mass": (0, 5, True, False, False), "--trocar-offset": (0, 0.005, False, False, False),
}
EXPERIMENT = {"--seed": (0, 2**32 - 1, False, False, True), "--observer-gain": (0, 1e4, True, False, False),
              "--push-force": (0, 200, True, False, False)}
NUMERIC = {
    "run": {**SCENARIO, **EXPERIMENT, "--torque-limit-scale": (0, 10, True, False, False),
            "--d-min": (0, 0.1, True, False, False), "--pan": (0, 0.1, False, False, False)},
    "table": {k: v for k, v in {**SCENARIO, **EXPERIMENT}.items()  # the paper's cases fix α and the trocar motion
              if k not in ("--alpha", "--trocar-amplitude", "--trocar-frequency")},
    "compare": SCENARIO,
    "robustness": {"--duration": (0, 600, True, False, False), "--jobs": (1, 256, False, False, True),
                   "--delays": (0, 100, False, False, True), "--noises": (0, 0.01, False, False, False),
                   "--mass-errors": (-1, 1, True, False, False)},
    "tune": {"--trials": (1, 100_000, False, False, True), "--jobs": (1, 256, False, False, True),
             "--alpha": (0, 1, True, True, False), "--alphas": (0, 1, True, True, False),
             "--duration": (0, 600, True, False, False), "--seed": (0, 2**32 - 1, False, False, True),
             "--heartbeat-interval": (1, 3600, False, False, True)},
    "bench": {"--steps": (100, 18000, False, False, True), "--passes": (1, 10, False, False, True),
              "--arms": (1, 4, False, False, True)},
    "robot": {**SCENARIO, "--duration": (0, 1e6, False, False, False),  # 0: until stopped
              "--observer-gain": (0, 1e4, True, False, False), "--ramp-time": (0, 10, False, False, False),
              "--budget-us": (1, 1e6, False, False, False), "--torque-limit-scale": (0, 10, True, False, False),
              "--time-budget-us": (1, 1e6, False, False, False), "--tool-length": (0, 2, True, False, False)},
}
"""Accepted range per option: (low, high, low excluded, high excluded, integer)."""

PREFIX = {"run": ["run", "spiral"], "table": ["table"], "compare": ["compare", "spiral"],
          "robustness": ["robustness"], "tune": ["tune", "spiral", "--grace-period", "86400"], "bench": ["bench"],
          "robot": ["robot", "--dry-run", "--no-pace", "--ramp-time", "0"]}
PANDA_FILE = ["--urdf", str(robots_dir() / arm_type("panda").urdf), "--flange", arm_type("panda").flange,
              "--start-q", ",".join(map(str, ready_q("panda")))]
NEEDS = {"--time-budget-us": ["--backend", "qp"], "--tool-length": PANDA_FILE}
"""Options that only the backend or the arm file these options choose takes."""


RUN = Experiment.__call__


class Started(Exception):
    """The command got past its checks to the long work."""


@pytest.fixture(autouse=True)
def _no_long_work(monkeypatch):
    def start(*args, **kwargs):
        raise Started

    monkeypatch.setattr(Experiment, "__call__", start)
    monkeypatch.setattr("rcmqp.cli.experiments.compare", start)
    monkeypatch.setattr(robustness, "run_grid", start)
    monkeypatch.setattr("rcmqp.cli.tune.tune", start)
    monkeypatch.setattr("rcmqp.bench.suite.run_benchmarks", start)


@pytest.fixture
def _no_robot_session(monkeypatch):
    """The robot command's long work starts with building the controller and its simulation."""
    monkeypatch.setattr(SpiralScenario, "build", lambda *args, **kwargs: (_ for _ in ()).throw(Started()))


def _accepted(value: str, low, high, low_open, high_open, integer) -> bool:
    try:
        x = int(value) if integer else float(value)
    except ValueError:
        return False
    return (x > low if low_open else x >= low) and (x < high if high_open else x <= high) and abs(x) < float("inf")


def _run(argv: list[str], capsys) -> tuple[str, str]:
    """("started" | "exit 2", stderr) of ``rcmqp ARGV``; any other outcome fails."""
    try:
        code = main(argv)  # argparse's usage errors are returned, not raised
    except Started:
        return "started", capsys.readouterr().err
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, (argv, code, err)
    return "exit 2", err


def _cases():
    for command, options in NUMERIC.items():
        for option, spec in options.items():
            low, high, _, _, integer = spec
            inside = str(int((low + high) // 2) if integer else (low + high) / 2)
            for value in (*BAD, inside):
                yield pytest.param(command, option, value, spec, id=f"{command} {option} {value!r}")


@pytest.mark.usefixtures("_no_robot_session")
@pytest.mark.parametrize(("command", "option", "value", "spec"), list(_cases()))
def test_numeric_options_are_checked_before_any_work(tmp_path, capsys, command, option, value, spec):
    outcome, err = _run([*PREFIX[command], *NEEDS.get(option, []), option, value, "--out", str(tmp_path / "out"),
                         "--no-progress"], capsys)
    if _accepted(value, *spec):
        assert outcome == "started", err
    else:
        low, high, low_open, high_open, _ = spec
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        assert outcome == "exit 2" and option in err and interval in err, err


@pytest.fixture
def files(tmp_path):
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "binary").write_bytes(b"\xff\xfe\x00")
    (tmp_path / "folder").mkdir()
    return tmp_path


NAMES = [
    ("run", "--robot", ["", "abc"], ["ur5"]),
    ("run", "--controller", ["", "abc"], ["UK"]),
    ("run", "--backend", ["", "abc"], ["compiled"]),
    ("run", "--solver", ["", "abc"], []),
    ("run", "--camera", ["", "abc"], ["closeup"]),
    ("run", "--robots", ["", "abc", "panda,panda", "panda,panda,foo"], ["panda,ur5,panda"]),
    ("run", "--gains", ["", "{d}/missing.json", "{d}/folder", "{d}/binary", "{d}/a_file"], []),
    ("run", "--gain-schedule", ["", "{d}/missing.json", "{d}/folder", "{d}/a_file"], []),
    ("run", "--video", ["", "abc", "{d}/no/such/dir/v.mp4", "{d}/folder"], ["{d}/v.mp4"]),
    ("run", "--out", ["", "{d}/a_file"], ["{d}/new"]),
    ("table", "--out", ["", "{d}/a_file"], ["{d}/new"]),
    ("compare", "--controllers", ["", "abc", "P,X", "P,,Z"], ["P,Z", "UK-original"]),
    ("robustness", "--observer", ["", "abc", "on,"], ["raw", "off,on"]),
    ("robustness", "--cases", ["", "e", "a,e"], ["a,b,c,d"]),
    ("robustness", "--delays", ["0,1.5", "0,-1"], ["0,1,2"]),
    ("robustness", "--mass-errors", ["-1,0", "-0.2,nan"], ["-0.2,0,0.2", "-0.5"]),
    ("robustness", "--out", ["", "{d}/a_file"], ["{d}/new"]),
    ("tune", "--storage", [""], []),
    ("tune", "--study", [""], ["mine"]),
    ("tune", "--alphas", ["0.2,0.2", "0.2,1"], ["0.2,0.5"]),
    ("tune", "--out", ["", "{d}/a_file"], ["{d}/new"]),
    ("bench", "--out", ["", "{d}/a_file"], ["{d}/new"]),
    ("robot", "--out", ["", "{d}/a_file"], ["{d}/new"]),
    ("robot", "--ip", ["", "abc def", "http://fr3", "999.1.1.1", "fr3-"], ["192.0.2.1", "fr3.local", "::1"]),
    ("robot", "--scenario", ["", "abc"], ["spiral"]),
    ("robot", "--robot", ["", "abc"], ["ur5"]),
    ("robot", "--backend", ["", "abc"], ["compiled"]),
    ("robot", "--solver", ["", "abc"], []),
    ("robot", "--gains", ["", "{d}/missing.json", "{d}/folder", "{d}/binary", "{d}/a_file"], []),
    ("robot", "--urdf", ["", "{d}/missing.urdf", "{d}/folder"], []),
    ("robot", "--mjcf", ["", "{d}/missing.xml", "{d}/folder"], []),
    ("robot", "--flange", ["", "panda_link8"], []),  # a flange without an arm file is refused too
    ("robot", "--start-q", ["", "abc", "0,nan", "0,1e12"], []),
    ("robot", "--config", ["", "{d}/missing.toml", "{d}/binary", "{d}/folder"], []),
    ("bench", "--config", ["", "{d}/missing.toml", "{d}/binary", "{d}/folder"], []),
]


@pytest.mark.usefixtures("_no_robot_session")
@pytest.mark.parametrize(("command", "option", "bad", "good"), NAMES, ids=[f"{c} {o}" for c, o, _, _ in NAMES])
def test_name_and_path_options_are_checked_before_any_work(files, capsys, command, option, bad, good):
    out = [] if option == "--out" else ["--out", str(files / "out")]
    for value in bad:
        outcome, err = _run([*PREFIX[command], option, value.format(d=files), *out, "--no-progress"], capsys)
        assert outcome == "exit 2" and option in err, (value, err)
    for value in good:
        outcome, err = _run([*PREFIX[command], option, value.format(d=files), *out, "--no-progress"], capsys)
        assert outcome == "started", (value, err)


def test_a_negative_list_parses_without_the_equals_sign(tmp_path, capsys, monkeypatch):
    seen = {}
    monkeypatch.setattr(robustness, "grid", lambda **kwargs: seen.update(kwargs) or [])
    assert _run(["robustness", "--mass-errors", "-0.2,0,0.2", "--noises", "0,1e-5", "--out", str(tmp_path)],
                capsys)[0] == "started"
    assert seen["mass_errors"] == [-0.2, 0.0, 0.2] and seen["noises"] == [0.0, 1e-5]


@pytest.mark.parametrize("argv", [
    ["run", "spiral", "--torque-limit-scale", "0.18"],  # below gravity at the start pose
    ["run", "insertion", "--trocar-amplitude", "0.01"],  # an option the experiment cannot use
    ["run", "flange-push", "--backend", "qp"],  # it runs the closed form
    ["run", "insertion", "--torque-limit-scale", "0.5"],
    ["tune", "spiral", "--alpha", "0.3", "--alphas", "0.3,0.4"],
    ["tune", "spiral", "--heartbeat-interval", "30", "--grace-period", "20"],
    ["robot", "--dry-run", "--torque-limit-scale", "0.18"],  # below gravity at the start pose
    ["robot", "--dry-run", "--observer-gain", "5"],  # the ramp-in would hold the estimate's clock
    ["robot", "--ip", "192.0.2.1", "--robot", "ur5"],  # the adapter drives an FR3
])
@pytest.mark.usefixtures("_no_robot_session")
def test_combinations_are_refused_before_any_work(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.setattr(Experiment, "__call__", RUN)  # the experiment's own checks run, its simulation does not
    monkeypatch.setattr(spiral, "run_and_write", lambda *a, **k: pytest.fail("the simulation started"))
    assert _run([*argv, "--out", str(tmp_path), "--no-progress"], capsys)[0] == "exit 2"


@pytest.mark.parametrize(("argv", "option"), [
    (["compare", "spiral", "--controllers", "P,Z,P"], "--controllers"),
    (["robustness", "--delays", "0,1,1"], "--delays"),
    (["robustness", "--observer", "on,on"], "--observer"),
    (["robustness", "--noises", "0,1e-5,0.00001"], "--noises"),
    (["robustness", "--mass-errors", "-0.2,-0.20"], "--mass-errors"),
    (["robustness", "--cases", "a,d,a"], "--cases"),
    (["qp-export", "--families", "random,random"], "--families"),
    (["tune", "spiral", "--alphas", "0.251,0.252"], "--alphas"),  # one study and folder alpha0.25 for both
])
def test_a_list_naming_a_value_twice_is_refused(tmp_path, capsys, argv, option):
    """A run or a grid cell named twice would be run twice into the same folder or name, counted twice."""
    outcome, err = _run([*argv, "--out", str(tmp_path), "--no-progress"], capsys)
    assert outcome == "exit 2" and option in err and "distinct" in err, err


@pytest.mark.parametrize("argv", [
    ["run", "spiral", "--time-budget-us", "100"],
    ["run", "spiral", "--backend", "compiled", "--time-budget-us", "100"],
    ["robot", "--dry-run", "--time-budget-us", "100"],
    ["run", "spiral", "--solver", "daqp", "--time-budget-us", "100"],
])
@pytest.mark.usefixtures("_no_robot_session")
def test_a_qp_option_without_the_qp_is_refused_by_name(tmp_path, capsys, argv):
    """--solver and --time-budget-us bound nothing but a QP: without --backend qp they are refused, not ignored."""
    outcome, err = _run([*argv, "--out", str(tmp_path), "--no-progress"], capsys)
    named = [o for o in ("--solver", "--time-budget-us") if o in argv]
    assert outcome == "exit 2" and all(o in err for o in named) and "--backend qp only" in err, err


@pytest.mark.parametrize("argv", [
    ["run", "spiral", "--tool-length", "0.4"],  # a catalog arm has its own tool
    ["run", "spiral", "--robot", "ur5", "--tool-length", "0.59"],
    ["run", "insertion", "--velocity-limit", "1"],
    ["compare", "spiral", "--effort-limit", "10,20"],
    ["robot", "--dry-run", "--torque-rate-limit", "500"],
    ["tune", "spiral", "--tool-length", "0.3"],
    ["robustness", "--velocity-limit", "2"],
])
@pytest.mark.usefixtures("_no_robot_session")
def test_an_arm_file_option_without_an_arm_file_is_refused_by_name(tmp_path, capsys, argv):
    """--tool-length and the limit overrides set an arm read from --urdf / --mjcf: on a catalog arm they are refused,
    not ignored."""
    outcome, err = _run([*argv, "--out", str(tmp_path), "--no-progress"], capsys)
    assert outcome == "exit 2" and argv[-2] in err and "--urdf or --mjcf only" in err, err


@pytest.mark.parametrize(("argv", "option"), [
    (["robot", "--ip", "192.0.2.1", "--no-pace", "--yes"], "--no-pace"),  # the robot paces itself
    (["robot", "--dry-run", "--realtime-ignore"], "--realtime-ignore"),  # the simulation has no kernel to ignore
])
@pytest.mark.usefixtures("_no_robot_session")
def test_a_robot_option_of_the_other_kind_of_run_is_refused(tmp_path, capsys, argv, option):
    outcome, err = _run([*argv, "--out", str(tmp_path), "--no-progress"], capsys)
    assert outcome == "exit 2" and f"{option} applies to" in err, err


@pytest.mark.parametrize(("storage", "says"), [
    ("garbage", "not a database URL"),
    ("sqlite:////no/such/dir/x.db", "cannot open the database"),
    ("postgresql://user@127.0.0.1:1/x", "cannot open the database"),
])
def test_a_bad_tune_storage_is_a_named_error(tmp_path, capsys, monkeypatch, storage, says):
    from rcmqp.app.tuning import tune

    monkeypatch.setattr("rcmqp.cli.tune.tune", tune)
    outcome, err = _run(["tune", "spiral", "--storage", storage, "--trials", "1", "--out", str(tmp_path),
                         "--no-progress"], capsys)
    assert outcome == "exit 2" and f"--storage {storage!r}" in err and says in err
