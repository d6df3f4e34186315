"""The projection-Jacobian baseline (Z-approach, after Kastritsi & Doulgeri 2021 with Ott's null-space
coordinates); derivation and the choices of basis and derivative in docs/math.md."""

from __future__ import annotations

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Backend, Capabilities
from rcmqp.tasks.rcm import RCM


def null_basis(Jc: np.ndarray) -> np.ndarray:
    """Orthonormal basis (n × (n−k)) of the null space of a full-row-rank J_c (k × n), from the SVD."""
    _, _, vt = np.linalg.svd(Jc)
    return vt[Jc.shape[0]:].T.copy()


def project_basis(Jc: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Z = P Z_ref (Z_refᵀ P Z_ref)^{-1/2}: the reference projected on null(J_c), symmetrically
    orthonormalized. Raises if the projection loses rank (reference ⟂ the current null space)."""
    P = np.eye(Jc.shape[1]) - np.linalg.pinv(Jc) @ Jc
    Zt = P @ reference
    gram = Zt.T @ Zt
    w, v = np.linalg.eigh(gram)
    if w[0] < 1e-8:
        raise InvalidInputError(
            f"Z-approach: the reference null-space basis is (nearly) orthogonal to the current null space "
            f"(smallest Gram eigenvalue {w[0]:.2e}); reset the basis"
        )
    return Zt @ (v * (1.0 / np.sqrt(w))) @ v.T


def z_sharp(Z: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Z^# = (ZᵀMZ)⁻¹ ZᵀM ((n−k) × n), the inertia-weighted left inverse of Z."""
    ZtM = Z.T @ M
    return np.linalg.solve(ZtM @ Z, ZtM)


class ZApproach(Backend):
    """τ = J_Eᵀ([f_c; Zᵀ(Jᵀ f_f + N̄ τ_0)] + H_E), J_E = [J_c; Z^#]: basis "reference", "continuation" or "svd",
    derivative "central" or "backward" of Z^# (eps [s]: the central step); one RCM task (residual="2d") as the
    constraint level, at most one task level; keeps the reference basis and the previous Z^# (docs/math.md)."""

    name = "z-approach"
    capabilities = Capabilities(levels=2)

    def __init__(self, basis: str = "reference", derivative: str = "central", eps: float = 1e-6) -> None:
        if basis not in ("reference", "continuation", "svd"):
            raise InvalidInputError(f"Z-approach: basis must be 'reference', 'continuation' or 'svd', got {basis!r}")
        if derivative not in ("central", "backward"):
            raise InvalidInputError(f"Z-approach: derivative must be 'central' or 'backward', got {derivative!r}")
        if basis != "reference" and derivative == "central":
            raise InvalidInputError(f"Z-approach: basis {basis!r} is not a function of q; use derivative='backward'")
        if not eps > 0:
            raise InvalidInputError(f"Z-approach: eps must be positive [s], got {eps}")
        self.basis = basis
        self.derivative = derivative
        self.eps = eps
        self._terms: ModelTerms | None = None
        self._rcm: RCM | None = None
        self.reset_basis()

    def reset_basis(self, reference: np.ndarray | None = None) -> None:
        """Forget the state; the next solve takes ``reference`` (or the SVD null basis there) as Z_ref
        (also the backend's reset before a new run)."""
        self._ref = None if reference is None else np.array(reference, dtype=float)
        self._prev: tuple[float, np.ndarray] | None = None
        self.Z: np.ndarray | None = None
        self.Zsharp: np.ndarray | None = None

    reset = reset_basis

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        constraint = stack.levels[0]
        if len(constraint) != 1 or not isinstance(constraint[0], RCM):
            raise InvalidInputError("Z-approach: the constraint level must be a single RCM task")
        if constraint[0].residual != "2d":
            raise InvalidInputError(
                "Z-approach: needs a full-row-rank constraint Jacobian; use RCM(residual='2d') "
                "(the 3D residual has rank 2 and J_E would not be square)"
            )
        self._rcm = constraint[0]
        self._terms = ModelTerms(robot)
        self._terms.require(self._rcm.frame)
        self.reset_basis(self._ref)

    # -- the basis ---------------------------------------------------------------------------------

    def _jc_and_m(self, q: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """J_c and M at (q, t), evaluated through this backend's own model terms (M copied: the
        terms' M is a view that the next evaluation overwrites)."""
        assert self._terms is not None and self._rcm is not None
        self._terms.update(q, np.zeros_like(q), t)
        return self._rcm.evaluate(self._terms, NUMPY)[0].jacobian, self._terms.M.copy()

    def basis_at(self, Jc: np.ndarray) -> np.ndarray:
        """Z for the constraint Jacobian J_c with the current reference (which the first call sets)."""
        if self.basis == "svd":
            return null_basis(Jc)
        if self._ref is None:
            self._ref = null_basis(Jc)
        return project_basis(Jc, self._ref)

    def _zsharp_rate(self, problem: Problem, Zs: np.ndarray) -> np.ndarray:
        """d/dt Z^# [1/s] at the problem's state."""
        if self.derivative == "central":
            e, q, dq, t = self.eps, problem.q, problem.dq, problem.t
            Jp, Mp = self._jc_and_m(q + e * dq, t + e)
            Jm, Mm = self._jc_and_m(q - e * dq, t - e)
            return (z_sharp(self.basis_at(Jp), Mp) - z_sharp(self.basis_at(Jm), Mm)) / (2.0 * e)
        if self._prev is None or problem.t <= self._prev[0]:
            return np.zeros_like(Zs)
        t_prev, zs_prev = self._prev
        return (Zs - zs_prev) / (problem.t - t_prev)

    # -- the law -----------------------------------------------------------------------------------

    def solve(self, problem: Problem) -> np.ndarray:
        if self._terms is None:
            raise InvalidInputError("Z-approach: not bound; use it through Controller(robot, stack, backend=...)")
        con = problem.levels[0]
        Jc, b_c = con.jacobian, con.bias
        M, Minv, h, dq = problem.M, problem.Minv, problem.h, problem.dq
        Z = self.basis_at(Jc)
        Zs = z_sharp(Z, M)
        lam_n = Z.T @ M @ Z
        zs_dq = self._zsharp_rate(problem, Zs) @ dq  # Ż^# q̇
        if self.basis == "continuation":
            self._ref = Z
        self._prev = (problem.t, Zs)
        self.Z, self.Zsharp = Z, Zs

        lam_c = problem.levels[0].inertia
        X = Minv @ Jc.T  # M⁻¹ J_cᵀ
        f_c = lam_c @ con.rows.acc_ff + con.rows.pd_force
        H_c = lam_c @ (X.T @ h - b_c)
        H_n = Z.T @ h - lam_n @ zs_dq
        tau0 = problem.tau0
        if len(problem.levels) == 1:
            f_n = Z.T @ tau0
        else:
            task = problem.levels[1]
            J, rows = task.jacobian, task.rows
            JZ = J @ Z
            JNM = np.linalg.solve(lam_n, JZ.T).T @ Z.T  # J Z Λ_n⁻¹ Zᵀ = J N_c M⁻¹
            lam_f = np.linalg.inv(JNM @ J.T)
            acc_c = np.linalg.solve(lam_c, f_c)  # ẍ_c = Λ_c⁻¹ f_c
            h_f = lam_f @ (JZ @ zs_dq - rows.bias - J @ (X @ (lam_c @ (acc_c - b_c))))
            f_f = lam_f @ rows.acc_ff + rows.pd_force + h_f
            tau0_free = tau0 - J.T @ (lam_f @ (JNM @ tau0))  # N̄ τ_0
            f_n = Z.T @ (J.T @ f_f + tau0_free)
        return Jc.T @ (f_c + H_c) + Zs.T @ (f_n + H_n)
