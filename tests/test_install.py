"""The core install: rcmqp imported and its controller run with every optional package made unimportable,
each command needing an extra naming it (exit 2), and pyproject.toml's extras matching what rcmqp checks."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest
import tomllib

from rcmqp.extras import EXTRAS

ROOT = Path(__file__).resolve().parents[1]

OPTIONAL = ("mujoco", "glfw", "OpenGL", "trimesh", "collada", "matplotlib", "optuna", "sqlalchemy", "alembic",
            "psycopg2", "psycopg", "imageio", "imageio_ffmpeg", "PIL", "pylibfranka", "osqp", "clarabel", "piqp",
            "quadprog", "qpbenchmark", "pandas", "pytest", "hypothesis")
"""Top-level modules the core must not need: those of the extras and of the test tools."""

BLOCK = """
import sys
import pytest

class NotInstalled:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {blocked!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)

sys.meta_path.insert(0, NotInstalled())
"""
"""Code that makes the ``blocked`` top-level modules fail to import, as if they were not installed."""


def _run(blocked: tuple[str, ...], code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", BLOCK.format(blocked=set(blocked)) + code], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


CONTROLLER = """
import importlib, json, pkgutil
import numpy as np
import pinocchio as pin
import rcmqp
from rcmqp import Controller
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.solvers import ClosedForm, make_backend
from rcmqp.solvers.registry import backends
from tests.aba_loop import ROBOT, make_stack

def run(backend, steps=300, dt=1e-3):
    controller = Controller(ROBOT, make_stack(20.0), backend)
    q, dq, data, torques = PANDA_READY_Q.copy(), np.zeros(ROBOT.n), ROBOT.model.createData(), []
    controller.reset(q)
    for k in range(steps):
        torques.append(controller.step(q, dq, k * dt))
        dq = dq + dt * pin.aba(ROBOT.model, data, q, dq, torques[-1])
        q = pin.integrate(ROBOT.model, q, dt * dq)
    return np.array(torques)

reference = run(ClosedForm())
qp = {"limits": ROBOT.limits, "rate_from_zero": False}
gaps = {f"{name}:{solver}": float(np.abs(run(make_backend(name, solver, **options)) - reference).max())
        for name, solver, options in (("compiled", None, {}), ("qp", "proxsuite", qp), ("qp", "daqp", qp),
                                      ("qp", "compiled:daqp", qp))}
unimportable = []
for module in pkgutil.walk_packages(rcmqp.__path__, "rcmqp."):
    if module.name.split(".")[1] in ("exceptions", "extras", "io", "provenance", "formulation", "limits", "model",
                                     "tasks", "solvers", "runtime"):
        try:
            importlib.import_module(module.name)
        except ModuleNotFoundError as err:
            unimportable.append([module.name, err.name])
print(json.dumps({"gaps": gaps, "peak": float(np.abs(reference).max()), "backends": sorted(backends()),
                  "finite": bool(np.isfinite(reference).all()), "unimportable": unimportable}))
"""


def test_the_controller_runs_on_the_core_alone():
    """Closed form, compiled closed form, proxsuite, daqp and the compiled daqp QP on the first 0.3 s of the
    20 s spiral (no limit binds): the QPs give the closed-form torque to their tolerance (1e-7 N m of a
    19.5 N m peak), the compiled law to round-off. Every module below the simulation layer imports, but the
    MJCF reader (MuJoCo's) and the adapters of the solvers extra."""
    done = _run(OPTIONAL, CONTROLLER)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.splitlines()[-1])
    assert result["finite"] and result["peak"] > 10.0
    gaps = result["gaps"]
    assert gaps.pop("compiled:None") < 1e-12, gaps
    assert all(gap < 1e-7 for gap in gaps.values()), gaps
    assert {"closed-form", "qp-proxsuite", "qp-daqp", "qp-compiled-daqp"} <= set(result["backends"])
    assert not {"qp-osqp", "qp-clarabel", "qp-piqp", "qp-quadprog"} & set(result["backends"])
    assert result["unimportable"] == [["rcmqp.model.mjcf", "mujoco"], ["rcmqp.solvers.qp.clarabel_backend", "clarabel"],
                                      ["rcmqp.solvers.qp.osqp_backend", "osqp"]]


COMMANDS = """
import contextlib, io, json
from rcmqp.cli.main import main

results = []
for argv in {argvs!r}:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = main(argv)
        except SystemExit as stop:
            code = stop.code
    results.append([code, out.getvalue(), err.getvalue()])
print(json.dumps(results))
"""


def _commands(blocked: tuple[str, ...], *argvs: list[str]) -> list[tuple[int, str, str]]:
    done = _run(blocked, COMMANDS.format(argvs=list(argvs)))
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def test_each_command_names_the_extra_it_needs_on_the_core(tmp_path):
    config = tmp_path / "config.toml"
    config.write_text("duration = 2.0\n")
    out = str(tmp_path / "out")
    sim = "needs the 'sim' extra: pip install 'rcmqp[sim]'"
    expected = {
        ("run", "spiral", "--out", out): f"rcmqp run {sim}",
        ("robot", "--dry-run", "--duration", "1"): f"rcmqp robot --dry-run {sim}",
        ("robot", "--duration", "1"): f"rcmqp robot without --ip (a dry run) {sim}",
        ("robustness", "--out", out): f"rcmqp robustness {sim}",
        ("--config", str(config), "table", "--out", out): f"rcmqp table {sim}",
        ("tune", "spiral", "--out", out): "rcmqp tune needs the 'sim' and 'tune' extras: pip install 'rcmqp[sim,tune]'",
    }
    results = _commands(OPTIONAL, ["--help"], *map(list, expected))
    code, usage, _ = results[0]
    assert code == 0 and re.search(r"needing an extra not installed: run \(sim\), .*tune \(sim\+tune\)",
                                   " ".join(usage.split()))
    for (code, _, err), message in zip(results[1:], expected.values(), strict=True):
        assert (code, err) == (2, f"rcmqp: error: {message}\n")
    assert not Path(out).exists()


ROBOT = '''
import numpy as np
import pinocchio as pin
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.runtime import franka
from tests.test_franka import LIBRARY, FakeFrankaRobot

class AbaTwin:
    """The fake FR3's physics without MuJoCo: pin.aba of the command plus the gravity the robot adds."""

    def __init__(self, robot, q0, dt=1e-3):
        self.model, self.data, self.dt = robot.model, robot.model.createData(), dt
        self.q, self.dq, self.t = np.array(q0, dtype=float), np.zeros(robot.n), 0.0

    def state(self):
        return self.q.copy(), self.dq.copy(), self.t

    def step(self, tau):
        g = pin.computeGeneralizedGravity(self.model, self.data, self.q)
        self.dq = self.dq + self.dt * pin.aba(self.model, self.data, self.q, self.dq, tau + g)
        self.q, self.t = pin.integrate(self.model, self.q, self.dt * self.dq), self.t + self.dt

scenario = SpiralScenario()
fake = FakeFrankaRobot(AbaTwin(scenario.robot(), scenario.q0), scenario.robot())
real = franka.FrankaRobot
franka.FrankaRobot = lambda ip, realtime=True, dt=1e-3: real(robot=fake, library=LIBRARY, dt=dt)
'''
"""The fake FR3 of tests/test_franka.py as pylibfranka's Robot, its physics pin.aba instead of MuJoCo."""


def test_the_robot_command_drives_the_fr3_on_the_core_and_the_franka_extra(tmp_path):
    """``rcmqp robot --ip`` with every optional package unimportable but pylibfranka and pytest (the fake lives in
    a test module): the parser builds, 0.5 s of a slow spiral runs after a 0.1 s ramp-in with the RCM held within
    1 µm (a perfect model), the reference's demand is in the metrics; the dry run names the sim extra, and the FR3
    without pylibfranka the franka extra."""
    pytest.importorskip("pylibfranka", reason="the franka extra is not installed (a core-only environment)")
    out = tmp_path / "fr3"
    argv = ["robot", "--ip", "172.16.0.2", "--yes", "--duration", "0.5", "--turns", "0.05", "--ramp-time", "0.1",
            "--out", str(out), "--no-progress", "--tissue-stiffness", "0", "--tissue-damping", "0"]
    code = ROBOT + COMMANDS.format(argvs=[["robot", "--help"], argv, ["robot", "--dry-run", "--duration", "1"]])
    done = _run(tuple(m for m in OPTIONAL if m not in ("pytest", "pylibfranka")), code)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    (help_code, usage, _), (code, stdout, stderr), dry = json.loads(done.stdout.splitlines()[-1])
    assert help_code == 0 and "--ip IP" in usage
    assert code == 0 and "FR3 at 172.16.0.2" in stdout, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == 600 and metrics["safety"]["stop_reason"] is None
    assert metrics["rcm_residual_max_abs_m"] < 1e-6 and metrics["reference_demand"]["warning"] is None  # 1.5e-8
    assert dry[::2] == [2, "rcmqp: error: rcmqp robot --dry-run needs the 'sim' extra: pip install 'rcmqp[sim]'\n"]
    (code, _, err), = _commands(tuple(m for m in OPTIONAL if m != "pytest"), argv)
    assert (code, err) == (2, "rcmqp: error: rcmqp robot --ip needs the 'franka' extra: pip install 'rcmqp[franka]'\n")


def test_an_option_names_its_extra_when_the_command_has_its_own(tmp_path):
    """MuJoCo there, the video, solver and tuning packages not: --video, an osqp solver and tune name theirs."""
    run = ["run", "spiral", "--duration", "0.01", "--no-progress", "--out", str(tmp_path / "run")]
    results = _commands(("imageio_ffmpeg", "osqp", "clarabel", "piqp", "quadprog", "optuna"),
                        [*run, "--video", str(tmp_path / "run.mp4")], [*run, "--backend", "qp", "--solver", "osqp"],
                        ["tune", "spiral", "--out", str(tmp_path / "tune")])
    assert [(code, err) for code, _, err in results] == [
        (2, "rcmqp: error: --video needs the 'video' extra: pip install 'rcmqp[video]'\n"),
        (2, "rcmqp: error: solver 'osqp' needs the 'solvers' extra: pip install 'rcmqp[solvers]'\n"),
        (2, "rcmqp: error: rcmqp tune needs the 'tune' extra: pip install 'rcmqp[tune]'\n"),
    ]


def _requirements(extra: str | None, project: dict) -> set[str]:
    """Distribution names (normalised) an extra installs, its references to other extras followed."""
    listed = project["dependencies"] if extra is None else project["optional-dependencies"][extra]
    names = set()
    for requirement in listed:
        name, extras = re.match(r"([A-Za-z0-9_.-]+)(?:\[([^]]*)\])?", requirement).groups()
        if name == project["name"]:
            names |= set().union(*(_requirements(e.strip(), project) for e in extras.split(",")))
        else:
            names.add(re.sub(r"[-_.]+", "-", name).lower())
    return names


def test_pyproject_extras_bring_the_modules_rcmqp_checks_and_the_core_none_of_them():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    providers = metadata.packages_distributions()
    core = _requirements(None, project)
    for extra, modules in EXTRAS.items():
        listed = _requirements(extra, project)
        for module in modules:
            dists = {re.sub(r"[-_.]+", "-", d).lower() for d in providers[module]}
            assert dists & listed, (extra, module, dists)
            assert not dists & core, (module, dists)
    assert set(project["optional-dependencies"]) == {*EXTRAS, "all", "test", "docs"}
    assert _requirements("all", project) == set().union(*(_requirements(e, project) for e in EXTRAS))
    assert _requirements("all", project) <= _requirements("test", project)
