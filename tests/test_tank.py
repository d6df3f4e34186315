"""The energy tank keeps the null-space compliance passive on the moving trocar (case d), where the plain
compliance is not, on the numpy closed form, a QP and a compiled backend; it stays within its bounds and
leaves the tracking (Table I's figures) nearly unchanged."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from rcmqp.app.experiments import EXPERIMENTS, Realism, Setup, base_scenario
from rcmqp.app.experiments.energy_release import release_scenario
from rcmqp.app.plots import plot_energy
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.session import simulate
from rcmqp.cli.config import write_config
from rcmqp.cli.main import _commands, _with_config, build_parser
from rcmqp.cli.options import scenario_from
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.stack import TaskStack
from rcmqp.runtime.controller import Controller
from rcmqp.runtime.log import RunLog
from rcmqp.solvers import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.solvers.registry import make_backend
from rcmqp.solvers.tank import EnergyTank, TankSettings

CASE_D = SpiralScenario(duration=3.0, alpha=0.25, trocar_amplitude=0.04, trocar_frequency=0.2)
TIGHT = TankSettings(minimum=0.05, initial=0.1, maximum=1.0)
"""A tank with 0.05 J to spend: less than the plain compliance injects in case d."""

BACKENDS = {
    "closed-form": lambda robot: ClosedForm(),
    "qp-daqp": lambda robot: make_backend("qp", "daqp", robot=robot, limits=robot.limits),
    "closed-form-compiled": lambda robot: CompiledClosedForm(jit=False),
}

ROUND_OFF = 1e-9
"""[J] The tank books each period's injection with the audit's quadrature (the zero-order-held torque times
the mean of the velocities at the period's ends): tank and audit then agree to round-off over the run (measured
5e-15 J numpy, 8e-14 J compiled); the audit itself closes with MuJoCo's energy to 0.15 % (tests/test_energy.py)."""


RELEASE = release_scenario(SpiralScenario(duration=5.0))
"""The trocar sweeps to 4 mm from the tip: the tip level turns ill-conditioned and damped near 3 s."""


@cache
def _run(backend: str, tank: TankSettings | None, case: str = "d") -> tuple[dict, dict]:
    scenario = replace(CASE_D if case == "d" else RELEASE, tank=tank)
    return simulate(scenario, BACKENDS[backend](scenario.robot()), progress=False)


def _mean_errors(arrays: dict) -> np.ndarray:
    tip, rcm = np.abs(arrays["tip_error"]).mean(axis=0), np.abs(arrays["rcm_residual"][:, :2]).mean(axis=0)
    return np.concatenate([tip, rcm])


def test_the_plain_compliance_injects_energy_in_case_d():
    """Its work W_n plus the change of its potential V rises by more than the tight tank holds over some window:
    the levels above load its spring through no work of its own (measured 0.48 J over 3 s)."""
    _, metrics = _run("closed-form", None)
    null = metrics["energy_j"]["nullspace"]
    assert null["injected_worst_window"] > 4 * (TIGHT.initial - TIGHT.minimum), null
    assert "tank" not in metrics["energy_j"]


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_with_the_tank_the_compliance_is_passive_and_the_tank_bounded(backend):
    """Over every window the compliance's work plus the change of its storage (s V + tank level) is ≤ 0; it injects
    at most what the tank held above its minimum (from the start, or at a window's start); the level stays in
    [minimum, maximum]."""
    arrays, metrics = _run(backend, TIGHT)
    energy = metrics["energy_j"]
    tank, null = energy["tank"], energy["nullspace"]
    assert tank["storage_rise_worst_window"] <= ROUND_OFF, tank
    level = arrays["tank_level"]
    assert level.min() >= TIGHT.minimum and level.max() <= TIGHT.maximum
    assert arrays["work:injected"].max() <= TIGHT.initial - TIGHT.minimum + ROUND_OFF  # from the start
    assert null["injected_worst_window"] <= level.max() - TIGHT.minimum + ROUND_OFF, null  # measured 0.047 J
    assert arrays["tank_scale"].min() < 0.2  # the tank acted (measured 0.054)
    # the logged scale is the one the backend applied: the shares explain the command but for the safety layer's
    # three rate-limited steps (measured 1.2e-3 J, as without the tank)
    assert np.abs(arrays["work:other"]).max() < 3e-3
    # tracking: the faded compliance leaves the tip and RCM errors within 15 % (measured 1.1 % and 0.6 %)
    plain = _mean_errors(_run("closed-form", None)[0])
    np.testing.assert_allclose(_mean_errors(arrays), plain, rtol=0.15)
    # the closed forms flag the three rate-limited steps at the start, as without the tank; nothing else
    flagged = arrays["status"] == "over_torque_rate_limit"
    assert set(arrays["status"][~flagged]) <= {"ok", "solved"} and flagged.sum() <= 3


@pytest.mark.parametrize("backend", ["closed-form", "closed-form-compiled"])
def test_a_damped_level_lets_the_plain_compliance_give_the_arm_energy_it_never_held(backend):
    """Over some window the compliance's work on the arm exceeds its spring's energy at the window's start: the
    tip level loads the spring through no work of the compliance's own, then, damped, lets it go (measured 0.20 J;
    0.30 J of work over the worst window). A QP solves the level undamped and does not release it."""
    arrays, metrics = _run(backend, None, "release")
    null = metrics["energy_j"]["nullspace"]
    assert null["beyond_storage_worst_window"] > 0.1, null
    assert np.abs(arrays["acc_error:tip"]).max() > 0.05  # the tip level was damped (measured 0.15 m/s²)


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_with_the_tank_a_damped_level_releases_nothing_the_tank_did_not_hold(backend):
    """With the tight tank the compliance delivers over no window more than its storage s V + (T − T_min) held
    at the window's start, its work plus the storage's change is ≤ 0, and the tank stays in its bounds."""
    arrays, metrics = _run(backend, TIGHT, "release")
    tank, null = metrics["energy_j"]["tank"], metrics["energy_j"]["nullspace"]
    assert null["beyond_storage_worst_window"] <= ROUND_OFF, null  # measured −0.049 J
    assert tank["storage_rise_worst_window"] <= ROUND_OFF, tank
    assert arrays["tank_level"].min() >= TIGHT.minimum and arrays["tank_level"].max() <= TIGHT.maximum
    if backend != "qp-daqp":  # the closed forms damp the level as the shares do: the tank's books are exact
        assert np.abs(arrays["work:other"]).max() < 3e-3
    # the QP solves the level without damping (tip error 0.3 mm against 2.9 mm): its command is not the closed
    # form's, the shares leave 2.8 J in ``other`` and the tank's books are approximate there (docs/energy.md)


def test_the_release_experiment_runs_plain_and_with_the_tank(tmp_path):
    setup = Setup(base=base_scenario(duration=0.2), out=tmp_path, realism=Realism(), progress=False)
    outcome = EXPERIMENTS["energy-release"](setup)
    assert set(outcome.runs) == {"plain", "tank"} and "tank" in outcome.runs["tank"]["energy_j"]
    assert outcome.runs["plain"]["realism"] == Realism.ideal().describe()  # run on the ideal arm
    assert "beyond_storage_worst_window" in outcome.report and (tmp_path / "tank" / "energy.png").is_file()


def test_a_tank_that_never_runs_low_changes_nothing():
    """The default tank (0.95 J to spend) on case d: the gains are never scaled, the run is the plain one."""
    arrays, metrics = _run("closed-form", TankSettings())
    assert metrics["energy_j"]["tank"]["scale_min"] == 1.0
    np.testing.assert_array_equal(arrays["tau"], _run("closed-form", None)[0]["tau"])


def test_bad_tank_settings_and_a_stack_without_compliance_are_refused():
    for bad in ({"minimum": 0.2, "initial": 0.1}, {"initial": 3.0}, {"fill": 1.5}, {"band": 0.0},
                {"maximum": float("inf")}):
        with pytest.raises(InvalidInputError, match="energy tank"):
            TankSettings(**bad)
    robot = CASE_D.robot()
    stack = TaskStack(CASE_D.stack(robot).levels)  # the rows without the posture task
    with pytest.raises(InvalidInputError, match="no null-space compliance"):
        Controller(robot, stack, EnergyTank(ClosedForm()))


def test_the_command_line_turns_the_tank_on(tmp_path):
    parser = build_parser()
    base = ["run", "spiral", "--out", str(tmp_path / "out")]
    assert scenario_from(parser.parse_args(base)).tank is None
    assert scenario_from(parser.parse_args([*base, "--tank"])).tank == TankSettings()
    assert scenario_from(parser.parse_args([*base, "--tank", "0.1,0.5,2"])).tank == TankSettings(0.1, 0.5, 2.0)
    for bad in ("0.1,0.5", "0.5,0.1,2"):
        with pytest.raises(InvalidInputError, match="--tank"):
            scenario_from(parser.parse_args([*base, "--tank", bad]))
    for given in (["--tank"], ["--tank", "0.1,0.5,2"]):  # a run's settings file gives the same tank again
        args = parser.parse_args([*base, *given])
        write_config(tmp_path / "config.toml", _commands(parser)["run"], args)
        again = parser.parse_args(_with_config(parser, ["run", "--config", str(tmp_path / "config.toml"), *base[1:]]))
        assert scenario_from(again).tank == scenario_from(args).tank


def test_the_tank_is_logged_with_units_and_plotted(tmp_path):
    arrays, _ = _run("closed-form", TIGHT)
    RunLog.save_arrays(arrays, tmp_path / "log.npz")
    saved = np.load(tmp_path / "log.npz")
    units = json.loads(str(saved["units"]))
    assert units["tank_level"] == "J" and units["tank_scale"] == "1" and units["work:nullspace"] == "J"
    np.testing.assert_array_equal(saved["tank_level"], arrays["tank_level"])
    assert plot_energy(arrays, tmp_path / "energy.png").stat().st_size > 10_000


def test_with_the_tank_a_damped_level_keeps_the_compliances_damping_and_the_tip_near_its_reference():
    """The tank scales the spring only: the compliance's damper keeps its full strength and dissipates (its work
    explains the command: ``work:other`` above), and the tip leaves its reference by less than twice the plain
    drift (measured 4.5 against 2.9 mm; 11.7 mm with both gains scaled and s = (T − T_min)/band). s moves smoothly:
    the command changes less per step than without the tank (measured 0.28 against 0.53 N m/s; 3.9 with that rule,
    which cycles where raising s costs the stretched spring's energy: s falls by up to 0.11 in one step)."""
    plain, tank = _run("closed-form", None, "release")[0], _run("closed-form", TIGHT, "release")[0]
    assert np.abs(tank["tip_error"]).max() < 2.0 * np.abs(plain["tip_error"]).max()
    torque_rate = [np.abs(np.diff(run["tau"], axis=0)).mean() for run in (plain, tank)]
    assert torque_rate[1] < torque_rate[0] and -np.diff(tank["tank_scale"]).min() < 0.01  # measured 7e-4
    damper = np.diff(tank["work:nullspace_damping"])  # the damper's work per period [J]
    assert damper.sum() < -0.1 and damper[damper > 0].sum() < 1e-2 * -damper.sum()  # measured −0.18 J; 0.43 mJ
