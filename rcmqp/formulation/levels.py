"""The level algebra of a k-level stack and the prioritized (P-law) acceleration, written once in ``ops``.

Levels i = 1..k with rows A_i q̈ + b_i, desired accelerations a_i and P_0 = M⁻¹::

    Λ_i⁻¹ = A_i P_{i−1} A_iᵀ                (projected task inertia inverse)
    a_i   = a_ff,i + Λ_i⁻¹ f_pd,i            (force-level PD of each level)
    X_i   = P_{i−1} A_iᵀ,  P_i = P_{i−1} − X_i Λ_i X_iᵀ     (P_i = N_i M⁻¹)
    q̈    ← q̈ + X_i Λ_i (a_i − b_i − A_i q̈),  from q̈_0 = M⁻¹ (τ_ref − h)
    τ     = M q̈ + h

X_i Λ_i is the dynamically consistent inverse of A_i N_{i−1}, so a lower level never moves a higher
one; for k = 2 this is the paper's projected law. A level whose Λ_i⁻¹ is ill-conditioned (its
smallest Cholesky pivot below ``ILL_CONDITIONED`` times s, the largest diagonal entry of the
unprojected A_i M⁻¹ A_iᵀ: the levels above, or the arm, left it almost no mobility in some
direction) gets the
damped inverse (Λ_i⁻¹ + μ I)⁻¹, μ rising continuously to ``MAX_DAMPING``·s at a singular level
(:meth:`rcmqp.formulation.ops.NumpyOps.spd_inverse`): the damped least-squares violation of that
level, with bounded torques and the levels above untouched.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

ILL_CONDITIONED = 1e-4
"""Default threshold: a level's smallest Cholesky pivot, relative to its unprojected scale, under
which it is damped. Along the paper's scenarios the tip level's ratio stays above 9e-4 (its minimum,
at α = 0.25, where the RCM takes much of the tip's lateral mobility); over random states inside
the FR3 limits about 3 % fall below 1e-4 (next to arm singularities); a 1-row elbow-height level
at the ready pose, which the RCM and tip leave immobile, has 2e-14."""


MAX_DAMPING = 1e-2
"""Damping μ/s of a singular level's Λ⁻¹ (relative to the scale s above), reached where its
smallest pivot is zero (e.g. the tip level of a trocar at the tip: rank 1 of 3). The undamped
inverse gave 7e10 N m there."""


@dataclass(slots=True)
class ProjectedLevel:
    """One level after projection: Λ⁻¹, Λ (possibly damped), X = P_{i−1} Aᵀ, its desired acceleration
    and whether its Λ⁻¹ was ill-conditioned."""

    inertia_inv: Any
    inertia: Any
    projected: Any
    acc_des: Any
    ill_conditioned: Any


def project_level(ops, minv: Any, free_minv: Any, jacobian: Any, acc_ff: Any, pd_force: Any,
                  threshold: float = ILL_CONDITIONED, exact_inverse=None, last: bool = False
                  ) -> tuple[ProjectedLevel, Any]:
    """The level projected into what the levels above leave free (``free_minv`` = P_{i−1}; ``minv``
    = M⁻¹ gives the unprojected scale of the conditioning test), and P_i for the next level (None
    with ``last``: no level follows). ``exact_inverse`` (numpy only) replaces the checked inverse,
    e.g. a rank-revealing pseudo-inverse for a structurally rank-deficient level."""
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
    return ProjectedLevel(inertia_inv, inertia, x, acc_des, ill), next_free


def prioritized_acceleration(ops, levels: list[tuple[ProjectedLevel, Any, Any]], qdd: Any) -> Any:
    """q̈ after every level, from q̈_0: ``levels`` holds (projected level, A_i, b_i) in priority order."""
    matmul = ops.matmul
    for level, jacobian, bias in levels:
        qdd = qdd + matmul(level.projected, matmul(level.inertia, level.acc_des - bias - matmul(jacobian, qdd)))
    return qdd
