"""The dynamical Udwadia–Kalaba baseline (after Minelli & Secchi 2022), written consistently with
M q̈ + h = τ; derivation and where it departs from the printed law in docs/math.md."""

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
    """τ = τ^# + Q_ic + Q_nic with τ_nic projected (``original=True``: added as is), rtol the truncated SVDs'
    cut-off; the constraint level is the RCM with residual="3d", at most one task level (docs/math.md)."""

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
