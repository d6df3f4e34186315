"""rcmqp qp-export: the controller's QPs as a qpbenchmark test set that qpbenchmark loads and runs, each
problem the one the backend solved, known solutions the closed form's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import qpsolvers

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.bench.qp_export import MODULE, export, qp_problem
from rcmqp.cli.main import main
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.registry import make_backend

qpbenchmark = pytest.importorskip("qpbenchmark.benchmark", reason="qpbenchmark is not installed")


@pytest.fixture(scope="module")
def test_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("qps")
    return out, export(out, count=2)


def test_the_exported_qp_is_the_one_the_backend_solved():
    """Steps of the tightened spiral: the exported problem, solved through qpsolvers (one-sided G x ≤ h, inf
    bounds), gives the torque the backend's daqp model returned on its two-sided rows (both exact)."""
    scenario = SpiralScenario(duration=4.0)
    robot = scenario.robot()
    limits = robot.limits.scaled_torque(0.28)
    controller = Controller(robot, scenario.stack(robot), make_backend("qp", "daqp", robot=robot, limits=limits))
    controller.reset(scenario.q0)
    rng = np.random.default_rng(1)
    for k in range(3):
        q = scenario.q0 + 0.02 * rng.standard_normal(robot.n)
        controller.command(q, 0.2 * rng.standard_normal(robot.n), 0.5 + 1e-3 * k)
        backend = controller.backend
        stage = [s for s, ok in backend.stage_log if ok][-1]
        solution = qpsolvers.solve_problem(qp_problem(backend.form.stage(stage)), solver="daqp")
        assert solution.found
        tau = backend.raw_torque
        np.testing.assert_allclose(solution.x[:robot.n], tau, atol=1e-9 * (1 + np.abs(tau).max()))


def test_qpbenchmark_loads_the_set_and_known_solutions_are_optimal(test_set):
    out, written = test_set
    assert set(written) == {"spiral_tight", "random", "four_level", "platform_clearance"}
    problems = list(qpbenchmark.load_test_set(str(out / f"{MODULE}.py")))
    assert len(problems) == sum(written.values()) > 0
    known = 0
    for problem in problems:
        data = np.load(out / "data" / f"{problem.name}.npz")
        if "x_known" not in data:
            continue
        known += 1
        x = data["x_known"]
        assert np.all(problem.G @ x <= problem.h + 1e-9) and np.allclose(problem.A @ x, problem.b, atol=1e-9)
        assert np.all(x >= problem.lb - 1e-12) and np.all(x <= problem.ub + 1e-12)
        other = qpsolvers.solve_problem(problem, solver="proxqp", eps_abs=1e-10, eps_rel=0.0)
        np.testing.assert_allclose(other.x, x, atol=1e-6 * (1 + np.abs(x).max()))
    assert known >= 2  # the spiral steps where no limit binds


def test_the_sets_own_script_runs_qpbenchmark(test_set):
    out, written = test_set
    run = subprocess.run([sys.executable, str(out / f"{MODULE}.py"), "run", "--solver", "daqp", "--author",
                          "rcmqp-test"], capture_output=True, text=True, timeout=300, cwd=out)
    assert run.returncode == 0, run.stderr[-2000:]
    import pandas

    results = pandas.read_csv(out / "results" / f"{MODULE}.csv")
    default = results[results["settings"] == "default"]
    assert len(default) == sum(written.values()) and default["found"].all()
    assert (out / "results" / f"{MODULE}.md").is_file()


def test_the_command_names_a_bad_family(tmp_path, capsys):
    assert main(["qp-export", "--out", str(tmp_path), "--families", "nope"]) == 2
    assert "--families" in capsys.readouterr().err


def test_the_command_shows_its_progress_unless_told_not_to(tmp_path, capsys):
    argv = ["qp-export", "--out", str(tmp_path), "--families", "random", "--count", "2"]
    assert main(argv) == 0 and "random QPs: 100%" in capsys.readouterr().err
    assert main([*argv, "--no-progress"]) == 0 and "QPs:" not in capsys.readouterr().err


def test_building_the_parser_imports_no_benchmark():
    code = ("import sys; from rcmqp.cli.main import build_parser; build_parser(); "
            "loaded = sorted(m for m in sys.modules if m.startswith('rcmqp.bench.') or m == 'qpsolvers'); "
            "assert not loaded, loaded")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert run.returncode == 0, run.stderr


def test_an_export_into_an_earlier_one_replaces_its_families_qps(tmp_path):
    """The set holds what the last export wrote: no QP left over from an earlier, larger one of the same family."""
    assert export(tmp_path, count=3, only=("random",)) == {"random": 3}
    assert export(tmp_path, count=2, only=("random",)) == {"random": 2}
    assert len(list((tmp_path / "data").glob("*.npz"))) == 2
