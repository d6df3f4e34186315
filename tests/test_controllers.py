"""Controller selection by name, torque clipping and the compare command's outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rcmqp.app.experiments import spiral
from rcmqp.cli.main import build_parser, main
from rcmqp.cli.options import backend_choice
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.limits.joint_limits import FR3_LIMITS
from rcmqp.solvers.base import Backend, Clipped
from rcmqp.solvers.registry import CLASSES, backend_name, backends, make_backend


class _Constant(Backend):
    name = "constant"

    def __init__(self, tau: np.ndarray) -> None:
        self.tau = tau

    def solve(self, problem: Problem) -> np.ndarray:
        return self.tau


def test_clipped_holds_bounds_and_reports_it():
    backend = Clipped(_Constant(np.array([5.0, -5.0, 0.5])), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(backend.solve(None), [1.0, -2.0, 0.5])
    assert backend.status == "clipped" and backend.name == "constant+clip"
    inside = Clipped(_Constant(np.array([0.1, 0.2, 0.3])), np.ones(3))
    np.testing.assert_array_equal(inside.solve(None), [0.1, 0.2, 0.3])
    assert inside.status == "ok"


def test_clipped_needs_a_tau_max_per_joint():
    """A closed form clipped to one value (or any other count than the robot's joints) is refused at bind."""
    from rcmqp import RobotModel
    from rcmqp.app.scenarios import SpiralScenario
    from rcmqp.limits import JointLimits
    from rcmqp.runtime.controller import Controller

    robot = RobotModel.panda()
    backend = make_backend("closed-form", limits=JointLimits(tau_max=np.ones(1)))
    with pytest.raises(InvalidInputError, match=r"tau_max has shape \(1,\), the robot 7 joints"):
        Controller(robot, SpiralScenario().stack(robot), backend)
    for bad in (-1.0, 0.0, np.nan, np.inf):  # clipped to NaN, or to −tau_max whatever the torque
        with pytest.raises(InvalidInputError, match="tau_max must be positive and finite"):
            Controller(robot, SpiralScenario().stack(robot), Clipped(make_backend("closed-form"), np.full(7, bad)))


def test_clipping_needs_a_torque_limit():
    """A closed form given limits without tau_max (or scaled limits without one) is refused, naming tau_max."""
    from rcmqp.limits import JointLimits

    with pytest.raises(InvalidInputError, match="clips to a JointLimits' tau_max"):
        make_backend("closed-form", limits=JointLimits(dq_max=FR3_LIMITS.dq_max))
    with pytest.raises(InvalidInputError, match="these limits have no tau_max"):
        make_backend("closed-form", limits=JointLimits(dq_max=FR3_LIMITS.dq_max), torque_limit_scale=0.5)


def test_clipped_passes_reset_on():
    calls = []

    class _Counting(_Constant):
        def reset(self) -> None:
            calls.append(1)

    Clipped(_Counting(np.zeros(1)), np.ones(1)).reset()
    assert calls == [1]


def _choice(*argv: str):
    return backend_choice(build_parser().parse_args(["run", "spiral", "--out", "x", *argv]))


def test_controller_names_and_residuals(robot):
    assert _choice().residual == "2d"
    assert _choice("--controller", "UK").residual == "3d"
    assert _choice("--torque-limit-scale", "0.5").build(robot).name == "closed-form+clip"
    with pytest.raises(InvalidInputError, match="aliases P, Z, UK"):
        make_backend("X")
    assert _choice("--backend", "compiled").build(robot).name == "closed-form-compiled"
    with pytest.raises(InvalidInputError, match="no compiled form"):
        _choice("--controller", "UK", "--backend", "compiled")
    with pytest.raises(InvalidInputError, match="no QP form"):
        _choice("--controller", "Z", "--backend", "qp")
    with pytest.raises(InvalidInputError, match="qp only"):
        _choice("--solver", "daqp")
    with pytest.raises(InvalidInputError, match="unknown solver 'nosuch'; available: proxsuite"):
        _choice("--backend", "qp", "--solver", "nosuch")


def test_compare_writes_one_block_per_controller(tmp_path):
    out = tmp_path / "cmp"
    code = main(["compare", "spiral", "--controllers", "P,Z", "--duration", "0.5", "--turns", "0.5", "--out", str(out),
                 "--no-progress"])
    assert code == 0
    results = json.loads((out / "comparison.json").read_text())
    assert set(results) == {"P", "Z"}
    assert results["P"]["steps"] == 500 and "torque_high_frequency_energy" in results["Z"]
    assert (out / "comparison.md").read_text().partition("\n**Notes**")[0].count("\n") == 4  # the table; then notes
    assert (out / "comparison.png").stat().st_size > 0


def test_one_registry_keyed_by_backend_name():
    """Every backend of the table builds, under the name it reports; unknown names and options are
    refused naming them."""
    names = list(backends())
    assert {"closed-form", "closed-form-compiled", "qp-proxsuite", "qp-daqp", "qp-compiled-daqp"} <= set(names)
    for name in names:
        assert make_backend(name).name == name
    assert type(make_backend("qp-osqp")).__name__ == "OsqpBackend"  # an own adapter before qpsolvers' wrapper
    assert type(make_backend("qp-clarabel")).__name__ == "ClarabelBackend"
    with pytest.raises(InvalidInputError, match="registered: closed-form"):
        make_backend("no-such-backend")
    with pytest.raises(InvalidInputError, match="no_such_option"):
        make_backend("qp-daqp", no_such_option=1)


@pytest.mark.parametrize(("spelling", "solver", "name"), [
    ("P", None, "closed-form"), ("Z", None, "z-approach"), ("UK", None, "udwadia-kalaba"),
    ("UK-original", None, "udwadia-kalaba-original"), ("compiled", None, "closed-form-compiled"),
    ("compiled:closed-form", None, "closed-form-compiled"), ("qp", "daqp", "qp-daqp"), ("qp-daqp", None, "qp-daqp"),
    ("qp", "compiled:daqp", "qp-compiled-daqp"), ("compiled:qp-daqp", None, "qp-compiled-daqp"),
    ("qp", "casadi:qpoases", "qp-casadi-qpoases"), ("casadi", "daqp", "qp-casadi-daqp"),
    ("proxsuite", None, "qp-proxsuite"), ("qp", "proxsuite", "qp-proxsuite"),
])
def test_every_spelling_is_an_alias_of_a_table_entry(spelling, solver, name):
    assert backend_name(spelling, solver) == name
    assert name in backends()


def test_every_backend_class_is_exported_by_rcmqp_solvers():
    import rcmqp.solvers as solvers

    for cls in CLASSES:
        assert cls in solvers.__all__ and isinstance(getattr(solvers, cls), type)
    from rcmqp.solvers import CompiledClosedForm, CompiledQP, UdwadiaKalaba, ZApproach  # noqa: F401


@pytest.mark.parametrize(("backend", "clipped"), [(["--backend", "qp", "--solver", "daqp"], False), ([], True)])
def test_torque_limit_scale_is_applied_once_on_the_cli_path(tmp_path, monkeypatch, backend, clipped):
    """The backend's torque box, the metrics' limits and the gravity check all see scale × FR3 τ_max."""
    seen = {}
    real = spiral.run_and_write

    def spy(scenario, out, be, *args, limits=None, **kwargs):
        seen.update(backend=be, limits=limits)
        return real(scenario, out, be, *args, limits=limits, **kwargs)

    monkeypatch.setattr(spiral, "run_and_write", spy)
    checked = []
    monkeypatch.setattr(spiral, "check_holds_gravity", lambda robot, tau_max, *a: checked.append(tau_max))
    assert main(["run", "spiral", *backend, "--torque-limit-scale", "0.5", "--duration", "0.05", "--turns", "0.01",
                 "--no-progress", "--out", str(tmp_path)]) == 0
    expected = 0.5 * FR3_LIMITS.tau_max
    box = seen["backend"].tau_max if clipped else seen["backend"].limits.tau_max
    np.testing.assert_allclose(box, expected, rtol=1e-15)
    np.testing.assert_allclose(seen["limits"].tau_max, expected, rtol=1e-15)
    np.testing.assert_allclose(checked[0], expected, rtol=1e-15)


class DaqpAdapter(Backend):
    """A stand-in adapter: one class, registered by one line of QP_ADAPTERS."""

    name = "qp-daqp"

    def __init__(self, limits=None, **options) -> None:
        self.limits, self.options = limits, options

    def solve(self, problem: Problem) -> np.ndarray:
        raise NotImplementedError


def test_a_qp_solver_is_added_by_one_registry_line(monkeypatch, robot):
    from rcmqp.solvers import registry

    monkeypatch.setitem(registry.QP_ADAPTERS, "daqp", f"{__name__}.DaqpAdapter")
    backend = make_backend("qp", solver="daqp", robot=robot, mode="cascade")
    assert isinstance(backend, DaqpAdapter) and backend.options == {"mode": "cascade"}
    assert backend.limits is robot.limits
    assert backends()["qp-daqp"].qp
