"""The closed form's command split by source (each level, the null-space compliance, the dynamics), numpy."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from rcmqp.formulation.levels import prioritized_acceleration
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem


def projected_torque(problem: Problem, torque: np.ndarray) -> np.ndarray:
    """``torque`` [N m] (n,) or one per column (n, k) as the stack lets it act: τ_0 → N_kᵀ τ_0, through every level."""
    qdd = problem.Minv @ torque
    for lv in problem.levels:
        if lv.size:
            qdd = qdd - lv.projected @ (lv.inertia @ (lv.rows.jacobian @ qdd))
    return problem.M @ qdd


def level_damping(stack) -> list[np.ndarray | None]:
    """Per level of ``stack``, its rows' damping gains K_D / weight [N s/m or N m s/rad], or None where a task keeps
    no gain per row (its feedback is then not split)."""
    out = []
    for level in stack.levels:
        tasks = [t for t in level if t.size]
        gains = [np.asarray(getattr(t, "kd", np.zeros(0)), dtype=float) / t.weight for t in tasks]
        out.append(np.concatenate(gains) if all(g.shape == (t.size,) for g, t in zip(gains, tasks, strict=True))
                   and tasks else None)
    return out


def command_shares(problem: Problem, compensate: bool = True, damping: list | None = None) -> dict[str, np.ndarray]:
    """Torques [N m] summing to the closed form's τ − g: per level its feedback (or, given its ``damping`` gains,
    ``:damping`` and ``:stiffness``) and ``:feedforward``, carried through the levels below; ``nullspace`` the
    projected τ_0; ``dynamics`` h − g (docs/energy.md)."""
    gains = damping or [None] * len(problem.levels)
    levels = [(lv, kd) for lv, kd in zip(problem.levels, gains, strict=True) if lv.size]
    names = ["nullspace", "dynamics"]
    columns = []  # per level: (its targets' columns, their values)
    for lv, kd in levels:
        feedback = lv.acc_des - lv.rows.acc_ff
        parts = {"feedforward": lv.rows.acc_ff - lv.rows.bias}
        if kd is None:
            parts["feedback"] = feedback
        else:
            parts["damping"] = lv.inertia_inv @ (-kd * lv.rows.error_rate)
            parts["stiffness"] = feedback - parts["damping"]
        columns.append([(len(names) + k, value) for k, value in enumerate(parts.values())])
        names += [f"{lv.name}:{part}" for part in parts]
    start = np.zeros((problem.n, len(names)))
    start[:, 0] = problem.Minv @ problem.tau0
    if not compensate:
        start[:, 1] = -(problem.Minv @ problem.h)
    sources = []
    for (lv, _), level_columns in zip(levels, columns, strict=True):
        r = np.zeros((lv.size, len(names)))
        for column, value in level_columns:
            r[:, column] = value
        sources.append((replace(lv, acc_des=r), lv.rows.jacobian, 0.0))  # one column of targets per source
    torques = problem.M @ prioritized_acceleration(NUMPY, sources, start)
    torques[:, 1] += problem.h - problem.g
    return dict(zip(names, torques.T, strict=True))
