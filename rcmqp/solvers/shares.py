"""The closed form's command split by source (each level, the null-space compliance, the dynamics), numpy."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rcmqp.formulation.levels import prioritized_acceleration
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem


class _Targets(NamedTuple):
    """A level's projection (X_i, Λ_i) with a matrix of targets r_i, one column per source."""

    projected: np.ndarray
    inertia: np.ndarray
    acc_des: np.ndarray


def projected_torque(problem: Problem, torque: np.ndarray) -> np.ndarray:
    """``torque`` [N m] as the stack lets it act: carried through every level with a zero target (τ_0 → N_kᵀ τ_0)."""
    free = [(lv, lv.rows.jacobian, lv.acc_des) for lv in problem.levels if lv.size]  # b = acc_des: r = 0
    return problem.M @ prioritized_acceleration(NUMPY, free, problem.Minv @ torque)


def command_shares(problem: Problem, compensate: bool = True) -> dict[str, np.ndarray]:
    """Torques [N m] summing to the closed form's τ − g (``compensate``: its null-space compensation): per level
    ``<level>:feedback`` (target Λ⁻¹ pd_force) and ``<level>:feedforward`` (acc_ff − bias: the references', the
    trocar's and the velocity terms), each carried through the levels below; ``nullspace`` the projected τ_0;
    ``dynamics`` h − g and, without compensation, the projected −h."""
    levels = [lv for lv in problem.levels if lv.size]
    names = ["nullspace", "dynamics"] + [f"{lv.name}:{part}" for lv in levels for part in ("feedback", "feedforward")]
    start = np.zeros((problem.n, len(names)))
    start[:, 0] = problem.Minv @ problem.tau0
    if not compensate:
        start[:, 1] = -(problem.Minv @ problem.h)
    targets = []
    for i, lv in enumerate(levels):
        r = np.zeros((lv.size, len(names)))
        r[:, 2 + 2 * i] = lv.acc_des - lv.rows.acc_ff
        r[:, 3 + 2 * i] = lv.rows.acc_ff - lv.rows.bias
        targets.append(r)
    sources = [(_Targets(lv.projected, lv.inertia, r), lv.rows.jacobian, 0.0) for lv, r in zip(levels, targets,
                                                                                                strict=True)]
    torques = problem.M @ prioritized_acceleration(NUMPY, sources, start)
    torques[:, 1] += problem.h - problem.g
    return dict(zip(names, torques.T, strict=True))
