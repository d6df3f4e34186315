"""The level algebra of a k-level stack and the prioritized (P-law) acceleration, written once in ``ops``
(the recursion and its damping: docs/math.md, "k levels")."""

from __future__ import annotations

from typing import Any

ILL_CONDITIONED = 1e-4
"""Default threshold [1]: a level's smallest Cholesky pivot, relative to its unprojected scale, under
which it is damped (measured ratios: docs/concepts.md, "Numbers behind the constants")."""


MAX_DAMPING = 1e-2
"""Damping μ/s [1] of a singular level's Λ⁻¹, relative to its scale s, reached where its smallest
pivot is zero."""


def project_level(ops, minv: Any, free_minv: Any, jacobian: Any, acc_ff: Any, pd_force: Any,
                  threshold: float = ILL_CONDITIONED, exact_inverse=None, last: bool = False
                  ) -> tuple[tuple, Any]:
    """The level projected into what the levels above leave free (``free_minv`` = P_{i−1}): (Λ⁻¹, Λ (possibly
    damped), X = P_{i−1} Aᵀ, its desired acceleration, whether Λ⁻¹ was ill-conditioned), and P_i (None with
    ``last``); ``exact_inverse`` (numpy only) replaces the damped inverse (e.g. a pseudo-inverse)."""
    x = ops.matmul(free_minv, jacobian.T)
    inertia_inv = ops.matmul(jacobian, x)
    if exact_inverse is not None:
        inertia, ill = exact_inverse(inertia_inv), False
    else:
        # the first level's Λ⁻¹ is unprojected: its diagonal is the scale
        scale = ops.max_diagonal(inertia_inv) if free_minv is minv else ops.max_quadratic_form(jacobian, minv)
        inertia, ill = ops.spd_inverse(inertia_inv, scale, threshold, MAX_DAMPING)
    acc_des = acc_ff + ops.matmul(inertia_inv, pd_force)
    next_free = None if last else free_minv - ops.matmul(x, ops.matmul(inertia, x.T))
    return (inertia_inv, inertia, x, acc_des, ill), next_free


def prioritized_acceleration(ops, levels: list[tuple[Any, Any, Any]], qdd: Any) -> Any:
    """q̈ after every level, from q̈_0: ``levels`` holds (a :class:`~rcmqp.formulation.problem.Level`, A_i, b_i)
    in priority order."""
    matmul = ops.matmul
    for level, jacobian, bias in levels:
        qdd = qdd + matmul(level.projected, matmul(level.inertia, level.acc_des - bias - matmul(jacobian, qdd)))
    return qdd
