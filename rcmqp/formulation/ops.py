"""The array namespace every formula is written in: numpy per step, casadi SX for tracing, floats for
scalar formulas of time (how to write a formula in it: docs/custom-task.md)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cache, partial
from typing import Any

import casadi as ca
import numpy as np
from scipy.linalg import lapack

_identity = cache(np.eye)


class NumpyOps:
    """The numpy namespace (numerical evaluation)."""

    is_symbolic = False

    matmul = staticmethod(np.ndarray.dot)
    """Matrix product a @ b of 2-D arrays (or matrix-vector), as ``ndarray.dot`` (the fastest on small arrays)."""

    concat = staticmethod(np.concatenate)
    """Vectors one after another: ``concat([a, b])``."""
    vstack = staticmethod(np.vstack)
    """Matrices (or row blocks) stacked vertically."""
    hstack = staticmethod(partial(np.concatenate, axis=1))
    """Matrices side by side."""

    @staticmethod
    def vector(scalars: list) -> np.ndarray:
        """A vector of scalars."""
        return np.array([float(s) for s in scalars])

    @staticmethod
    def row(v: Any) -> np.ndarray:
        """A vector as a one-row matrix (e.g. vᵀ J of a 1-D v)."""
        return np.reshape(v, (1, -1))

    @staticmethod
    def zeros(rows: int, cols: int | None = None) -> np.ndarray:
        return np.zeros(rows) if cols is None else np.zeros((rows, cols))

    @staticmethod
    def skew(d: Any) -> np.ndarray:
        """[d]× with [d]× w = d × w."""
        x, y, z = d.tolist()
        return np.array([0.0, -z, y, z, 0.0, -x, -y, x, 0.0]).reshape(3, 3)

    @staticmethod
    def shift(d: Any) -> np.ndarray:
        """[I [d]×] (3,6): a frame's (v, ω) to v + d × ω, the velocity of the point at −d from it."""
        x, y, z = d.tolist()
        return np.array([1.0, 0.0, 0.0, 0.0, -z, y, 0.0, 1.0, 0.0, z, 0.0, -x, 0.0, 0.0, 1.0, -y, x, 0.0]
                        ).reshape(3, 6)

    @staticmethod
    def cross(a: Any, b: Any) -> np.ndarray:
        ax, ay, az = a.tolist()
        bx, by, bz = b.tolist()
        return np.array([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])

    minimum = staticmethod(np.minimum)
    maximum = staticmethod(np.maximum)
    sqrt = staticmethod(np.sqrt)
    abs = staticmethod(np.abs)
    max_entry = staticmethod(np.maximum.reduce)  # np.max without its Python-level wrapper
    min_entry = staticmethod(np.minimum.reduce)

    @staticmethod
    def dot(a: Any, b: Any) -> Any:
        """Inner product of two vectors (a scalar)."""
        return float(a.dot(b))

    @staticmethod
    def norm(v: Any) -> Any:
        return math.sqrt(v.dot(v))

    @staticmethod
    def max_quadratic_form(rows: np.ndarray, matrix: np.ndarray) -> float:
        """max_i r_iᵀ A r_i over the rows r_i of ``rows`` (the largest diagonal entry of R A Rᵀ)."""
        return max(rows.dot(matrix).dot(rows.T).diagonal().tolist())

    @staticmethod
    def max_diagonal(matrix: np.ndarray) -> float:
        """The largest diagonal entry of a square matrix."""
        return max(matrix.diagonal().tolist())

    if_else = staticmethod(np.where)
    """Element-wise choice ``if_else(condition, then, otherwise)`` (both branches are evaluated)."""
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)

    @staticmethod
    def spd_inverse(matrix: np.ndarray, scale: float, threshold: float, max_damping: float
                    ) -> tuple[np.ndarray, bool]:
        """(A⁻¹, False) of a small symmetric PSD A, or ((A + μ I)⁻¹, True) where its smallest Cholesky
        pivot p < threshold·s, μ = max_damping·s·(1 − p / (threshold·s))² (docs/math.md, "k levels")."""
        n = matrix.shape[0]
        scale = float(scale)
        limit = threshold * scale
        if n == 1 and matrix.item() > 0.0:  # a positive scalar is its own pivot: no LAPACK call
            a = matrix.item()
            if a >= limit:
                return np.array([[1.0 / a]]), False
            if not math.isfinite(scale):
                return np.zeros((1, 1)), True
            return np.array([[1.0 / (a + _damping(a, scale, limit, max_damping))]]), True
        eye = _identity(n)
        factor, inverse, info = lapack.dposv(matrix, eye)
        # info == 0: a complete factor with positive pivots (LAPACK refuses NaN pivots)
        pivot = min(factor.diagonal().tolist()) ** 2 if info == 0 else 0.0
        if pivot >= limit:
            return inverse, False
        if not scale > 0 or not math.isfinite(scale):
            return np.zeros((n, n)), True
        _, inverse, info = lapack.dposv(matrix + _damping(pivot, scale, limit, max_damping) * eye, eye)
        if info != 0:
            return np.linalg.pinv(matrix, rcond=threshold, hermitian=True), True
        return inverse, True


def _damping(pivot: float, scale: float, limit: float, max_damping: float) -> float:
    """μ = max_damping·s·(1 − p / limit)² of :meth:`NumpyOps.spd_inverse`."""
    return max_damping * scale * (1.0 - pivot / limit) ** 2


class CasadiOps:
    """The casadi SX namespace (tracing a formula into a Function)."""

    is_symbolic = True

    matmul = staticmethod(ca.mtimes)

    @staticmethod
    def concat(parts: list) -> ca.SX:
        """Vectors one after another, scalars as a vector, or matrices stacked vertically: one ``vertcat``."""
        return ca.vertcat(*parts)

    vector = vstack = concat

    @staticmethod
    def row(v: Any) -> ca.SX:
        return ca.reshape(v, 1, v.numel())

    @staticmethod
    def hstack(parts: list) -> ca.SX:
        return ca.horzcat(*parts)

    @staticmethod
    def zeros(rows: int, cols: int | None = None) -> ca.SX:
        return ca.SX.zeros(rows, 1 if cols is None else cols)

    @staticmethod
    def skew(d: Any) -> ca.SX:
        return ca.vertcat(ca.horzcat(0, -d[2], d[1]), ca.horzcat(d[2], 0, -d[0]), ca.horzcat(-d[1], d[0], 0))

    @staticmethod
    def shift(d: Any) -> ca.SX:
        return ca.horzcat(ca.SX.eye(3), CasadiOps.skew(d))

    cross = staticmethod(ca.cross)
    minimum = staticmethod(ca.fmin)
    maximum = staticmethod(ca.fmax)
    sqrt = staticmethod(ca.sqrt)
    abs = staticmethod(ca.fabs)
    max_entry = staticmethod(ca.mmax)
    min_entry = staticmethod(ca.mmin)

    dot = staticmethod(ca.dot)
    norm = staticmethod(ca.norm_2)

    @staticmethod
    def max_quadratic_form(rows: Any, matrix: Any) -> ca.SX:
        return ca.mmax(ca.sum2((rows @ matrix) * rows))

    @staticmethod
    def max_diagonal(matrix: Any) -> ca.SX:
        return ca.mmax(ca.diag(matrix))

    if_else = staticmethod(ca.if_else)
    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)

    @staticmethod
    def piecewise(cases: Sequence[tuple[Any, tuple]], otherwise: tuple) -> tuple:
        """As :meth:`FloatOps.piecewise`, traced: one ``if_else`` chain per value."""
        values = otherwise
        for condition, case in reversed(cases):  # the first case that holds wins
            values = tuple(ca.if_else(condition, v, w) for v, w in zip(case, values, strict=True))
        return values

    @staticmethod
    def spd_inverse(matrix: ca.SX, scale: Any, threshold: float, max_damping: float) -> tuple[ca.SX, ca.SX]:
        """As :meth:`NumpyOps.spd_inverse`, traced: an unrolled LDLᵀ's pivots give the damping, then one solve."""
        n = matrix.shape[0]
        pivot = ca.fmax(ca.mmin(ca.vertcat(*_ldl_factor(matrix)[1])), 0.0)
        limit = threshold * scale
        ill = pivot < limit
        damping = ca.if_else(ill, max_damping * scale * (1.0 - pivot / limit) ** 2, 0.0)
        return ca.solve(matrix + damping * ca.SX.eye(n), ca.SX.eye(n)), ill


def _ldl_factor(matrix: ca.SX) -> tuple[dict, list]:
    """A = L D Lᵀ unrolled symbolically: the strictly lower entries of the unit L, keyed (i, j), and the pivots d_j."""
    n = matrix.shape[0]
    low: dict[tuple[int, int], Any] = {}
    pivots: list = []
    for j in range(n):
        d = matrix[j, j] - sum((low[j, k] ** 2 * pivots[k] for k in range(j)), ca.SX(0))
        pivots.append(d)
        for i in range(j + 1, n):
            low[i, j] = (matrix[i, j] - sum((low[i, k] * low[j, k] * pivots[k] for k in range(j)), ca.SX(0))) / d
    return low, pivots


class FloatOps:
    """Python floats: the scalar formulas of time (trajectories)."""

    is_symbolic = False
    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)

    @staticmethod
    def if_else(condition: bool, then: float, otherwise: float) -> float:
        """Choice (both branches were evaluated by the caller, as in the array namespaces)."""
        return then if condition else otherwise

    @staticmethod
    def piecewise(cases: Sequence[tuple[bool, tuple]], otherwise: tuple) -> tuple:
        """The values of the first case whose condition holds, else ``otherwise``: ``cases`` holds
        (condition, values) pairs, values a tuple of scalars (all evaluated by the caller)."""
        for condition, values in cases:
            if condition:
                return values
        return otherwise


NUMPY = NumpyOps()
FLOATS = FloatOps()
CASADI = CasadiOps()
