"""The closed form's command split by source (each level, the null-space compliance, the dynamics), numpy."""

from __future__ import annotations

import numpy as np

from rcmqp.formulation.levels import prioritized_acceleration
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem


def _sources(problem: Problem) -> list:
    """(level, A_i, b_i) of the levels with rows, in priority order."""
    return [(lv, lv.rows.jacobian, lv.rows.bias) for lv in problem.levels if lv.size]


def projected_torque(problem: Problem, torque: np.ndarray) -> np.ndarray:
    """``torque`` [N m] as the stack lets it act on the free motion: M q̈ with q̈ = M⁻¹ torque carried through
    every level with a zero target (for the posture torque τ_0: N_kᵀ τ_0)."""
    free = [(lv, jacobian, lv.acc_des) for lv, jacobian, _ in _sources(problem)]
    return problem.M @ prioritized_acceleration(NUMPY, free, problem.Minv @ torque)


def command_shares(problem: Problem, compensate: bool = True) -> dict[str, np.ndarray]:
    """Torques [N m] summing to the closed form's τ − g (``compensate``: its null-space compensation): per level
    ``<level>:feedback`` (target Λ⁻¹ pd_force) and ``<level>:feedforward`` (acc_ff − bias: the references', the
    trocar's and the velocity terms), each carried through the levels below; ``nullspace`` the projected τ_0;
    ``dynamics`` h − g and, without compensation, the projected −h."""
    sources = _sources(problem)
    shares = {"nullspace": projected_torque(problem, problem.tau0)}
    dynamics = problem.h - problem.g
    if not compensate:
        dynamics = dynamics - projected_torque(problem, problem.h)
    shares["dynamics"] = dynamics
    start = np.zeros(problem.n)
    for i, (level, _, bias) in enumerate(sources):
        feedback = level.acc_des - level.rows.acc_ff  # Λ⁻¹ pd_force
        for part, target in (("feedback", feedback), ("feedforward", level.acc_des - feedback - bias)):
            # every other level with a zero target (b = acc_des), this one with b = acc_des − target
            only = [(lv, jacobian, lv.acc_des - target if j == i else lv.acc_des)
                    for j, (lv, jacobian, _) in enumerate(sources)]
            shares[f"{level.name}:{part}"] = problem.M @ prioritized_acceleration(NUMPY, only, start)
    return shares
