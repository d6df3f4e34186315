"""The dynamical Udwadia–Kalaba baseline of the seed paper, Sec. III-C (after Minelli & Secchi 2022).

Written consistently with M q̈ + h = τ (perfect model), the U–K decomposition is

    M q̈ = Q + Q_ic + Q_nic,   τ = M q̈ + h = τ^# + Q_ic + Q_nic,

with (Π = J_c M^{-1/2}, ⁺ a truncated-SVD pseudo-inverse, since the 3D RCM Jacobian has rank 2):

- Q = τ^# − h, the free-motion generalized force of a Cartesian PD+ that ignores the constraint:
  τ^# = Jᵀ f^# + h + N_Jᵀ τ_0, f^# = Λ (ẍ_d − J̇ q̇) + K_D ė + K_P e, N_Jᵀ = I − Jᵀ Λ J M⁻¹,
  Λ = (J M⁻¹ Jᵀ)⁻¹ the *unconstrained* tip inertia (h fully compensated in joint space, so
  Q = Jᵀ f^# + N_Jᵀ τ_0);
- Q_ic = M^{1/2} Π⁺ (b_ic − J_c M⁻¹ Q), the ideal constraint force enforcing J_c q̈ = b_ic;
- Q_nic = M^{1/2} (I − Π⁺ Π) M^{-1/2} τ_nic, τ_nic = J_cᵀ (Λ_c ẍ_c,d − K_D ẋ̃_c − K_P x̃_c).

Where the paper's printed law is inconsistent, this module uses:

- the paper writes M q̈ = Q + Q_ic + Q_nic + h with Q = τ^# − h; that double-counts h. Here
  M q̈ = Q + Q_ic + Q_nic (Udwadia–Kalaba) and τ = M q̈ + h.
- the paper's b_ic = Λ_c ẍ_c,d − K_D ẋ̃ − K_P x̃ is a force [N] but enters an acceleration equation
  (J_c q̈ = b_ic). Here b_ic = a_c − b_c [m/s²] with a_c = ẍ_c,d + Λ_c⁻¹ pd_force (the constraint
  level's ``target``, the same desired residual dynamics as the P-law).
- Since M^{-1/2} τ_nic = Πᵀ(...) lies in range(Πᵀ), (I − Π⁺Π) annihilates it: the paper's
  "consistently projected" Q_nic is identically zero (computed anyway, for fidelity).

Consequently the reformulated U–K torque equals N_cᵀ τ^# + J_cᵀΛ_c(a_c − b_c + J_c M⁻¹ h): the
RCM rows are exact, but the tip task is designed with the unconstrained Λ and bias, so the
constraint force disturbs the tip (unlike the P-law, whose tip force uses Λ_f and N_c).

``original=True`` is the variant of Minelli & Secchi that adds τ_nic unprojected:
τ = τ^# + Q_ic + τ_nic. The ideal constraint force already imposes the residual dynamics, so τ_nic
is an extra constraint-direction force (it also reaches the tip through M⁻¹).

M^{1/2}, M^{-1/2} come from eigh of the symmetrized SPD M (real, no complex round-off).
Requires the RCM task with residual="3d" (raises otherwise, as the paper evaluates U–K with the 3D
residual). Torques [N m], forces [N], gains as in the tasks [N/m, N s/m].
"""

from __future__ import annotations

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.solvers.base import Backend, Capabilities


def spd_sqrt(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M^{1/2}, M^{-1/2}) of a symmetric positive-definite M by its eigendecomposition."""
    w, v = np.linalg.eigh(0.5 * (M + M.T))
    if w[0] <= 0:
        raise InvalidInputError(f"U–K: the inertia matrix is not positive definite (eigenvalue {w[0]:.3e})")
    s = np.sqrt(w)
    return (v * s) @ v.T, (v / s) @ v.T


def truncated_pinv(A: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """Moore–Penrose inverse by SVD, dropping singular values below ``rtol`` · σ_max (rank-revealing)."""
    u, s, vt = np.linalg.svd(A, full_matrices=False)
    keep = s > rtol * (s[0] if s.size else 0.0)
    return (vt[keep].T / s[keep]) @ u[:, keep].T


class UdwadiaKalaba(Backend):
    """U–K controller τ = τ^# + Q_ic + Q_nic (paper's constraint-consistent reformulation).

    original: False (default) projects τ_nic (Q_nic); True adds τ_nic as is (Minelli & Secchi).
    rtol: relative cut-off of the truncated SVDs. The constraint level must be the RCM with
    residual="3d"; at most one task level (the tip), whose PD+ ignores the constraint.
    """

    name = "udwadia-kalaba"
    capabilities = Capabilities(levels=2)

    def __init__(self, original: bool = False, rtol: float = 1e-9) -> None:
        if not 0 < rtol < 1:
            raise InvalidInputError(f"U–K: rtol must be in (0, 1), got {rtol}")
        self.original = bool(original)
        self.rtol = rtol
        self.name = "udwadia-kalaba-original" if self.original else "udwadia-kalaba"
        self.parts: dict[str, np.ndarray] = {}

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        constraint = stack.levels[0]
        if len(constraint) != 1 or getattr(constraint[0], "residual", None) != "3d":
            raise InvalidInputError(
                "U–K: the constraint level must be a single RCM task with residual='3d' "
                "(the paper evaluates the U–K baseline with the 3D RCM residual)"
            )

    def free_torque(self, problem: Problem) -> np.ndarray:
        """τ^# [N m]: unconstrained operational-space PD+ of the task level, h and the posture torque."""
        if len(problem.levels) == 1:
            return problem.h + problem.tau0
        task = problem.levels[1]
        J, rows, Minv, h = task.jacobian, task.rows, problem.Minv, problem.h
        JM = J @ Minv
        lam = np.linalg.inv(JM @ J.T)
        f = lam @ (rows.acc_ff - rows.bias) + rows.pd_force
        tau0 = problem.tau0
        return J.T @ f + h + tau0 - J.T @ (lam @ (JM @ tau0))

    def solve(self, problem: Problem) -> np.ndarray:
        con = problem.levels[0]
        Jc, Minv, h = con.jacobian, problem.Minv, problem.h
        M_half, M_ihalf = spd_sqrt(problem.M)
        Pi = Jc @ M_ihalf
        Pi_p = truncated_pinv(Pi, self.rtol)
        tau_free = self.free_torque(problem)
        Q = tau_free - h
        b_ic = con.target  # a_c − b_c [m/s²]
        Q_ic = M_half @ (Pi_p @ (b_ic - Jc @ (Minv @ Q)))
        lam_c = truncated_pinv(Jc @ Minv @ Jc.T, self.rtol)
        tau_nic = Jc.T @ (lam_c @ con.rows.acc_ff + con.rows.pd_force)
        if self.original:
            Q_nic = tau_nic
        else:
            Q_nic = M_half @ (M_ihalf @ tau_nic - Pi_p @ (Pi @ (M_ihalf @ tau_nic)))
        self.parts = {"tau_free": tau_free, "Q_ic": Q_ic, "Q_nic": Q_nic, "tau_nic": tau_nic}
        return tau_free + Q_ic + Q_nic
