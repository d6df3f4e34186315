"""Controller selection by name, torque clipping and the compare command's outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rcmqp.app.controllers import make_controller_backend
from rcmqp.cli.main import main
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.solvers.base import Backend
from rcmqp.solvers.wrappers import Clipped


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


def test_clipped_passes_reset_on():
    calls = []

    class _Counting(_Constant):
        def reset(self) -> None:
            calls.append(1)

    Clipped(_Counting(np.zeros(1)), np.ones(1)).reset()
    assert calls == [1]


def test_controller_names_and_residuals(robot):
    assert make_controller_backend("P")[1] == "2d"
    assert make_controller_backend("UK")[1] == "3d"
    assert make_controller_backend("P", torque_limit_scale=0.5, robot=robot)[0].name == "closed-form+clip"
    with pytest.raises(InvalidInputError, match="available: P, Z, UK"):
        make_controller_backend("X")
    assert make_controller_backend("P", backend="compiled")[0].name == "closed-form-compiled"
    with pytest.raises(InvalidInputError, match="no compiled form"):
        make_controller_backend("UK", backend="compiled")
    with pytest.raises(InvalidInputError, match="no QP form"):
        make_controller_backend("Z", backend="qp")
    with pytest.raises(InvalidInputError, match="qp only"):
        make_controller_backend("P", solver="daqp")


def test_compare_writes_one_block_per_controller(tmp_path):
    out = tmp_path / "cmp"
    code = main(["compare", "spiral", "--controllers", "P,Z", "--duration", "0.5", "--turns", "0.5", "--out", str(out),
                 "--no-progress"])
    assert code == 0
    results = json.loads((out / "comparison.json").read_text())
    assert set(results) == {"P", "Z"}
    assert results["P"]["steps"] == 500 and "torque_high_frequency_energy" in results["Z"]
    assert (out / "comparison.md").read_text().count("\n") == 4
    assert (out / "comparison.png").stat().st_size > 0
