"""casadi ``conic`` (qpoases, daqp, ...) built once and called through a preallocated buffer; the
work cap is the plugin's iteration limit (qpoases ``nWSR``, daqp ``iter_limit``), fixed at build."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager, redirect_stdout

import casadi as ca
import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.qp import QP
from rcmqp.solvers.qp.backend import QPBackend
from rcmqp.solvers.qp.budget import Allowance

PLUGINS = ("qpoases", "daqp", "osqp", "proxqp", "highs", "qrqp")
"""conic plugins this backend knows options for (others get only ``error_on_fail``)."""


ITERATIONS = {"qpoases": 100, "osqp": 20000}
"""Default work cap per plugin (else 200; the iterations measured: docs/backends.md)."""


def installed_plugins() -> list[str]:
    """casadi conic plugins that load on this machine (from :data:`PLUGINS`)."""
    return [p for p in PLUGINS if ca.has_conic(p)]


@contextmanager
def quiet_stdout() -> Iterator[None]:
    """Python's standard output sent to /dev/null: casadi prints qpOASES's licence banner through
    it whenever it creates qpOASES's memory (a conic, a buffer), whatever ``printLevel``."""
    with open(os.devnull, "w") as devnull, redirect_stdout(devnull):
        yield


def _default_options(plugin: str, max_iter: int) -> dict:
    if plugin == "qpoases":
        # equality rows kept active from the start: the homotopy then adds only the inequalities
        return {"printLevel": "none", "nWSR": max_iter, "sparse": False, "enableEqualities": True}
    if plugin == "daqp":
        # daqp treats values below zero_tol as 0; its default (1e-11) left answers 2e-7 off the
        # closed form on some states of this problem's scale (penalty weights up to 1e5)
        return {"daqp": {"iter_limit": max_iter, "zero_tol": 1e-13}}
    if plugin == "osqp":
        return {"osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": max_iter, "verbose": False, "polishing": True}}
    if plugin == "proxqp":
        return {"proxqp": {"eps_abs": 1e-10, "max_iter": max_iter}}
    if plugin == "highs":
        return {"highs": {"qp_iteration_limit": max_iter, "output_flag": False}}
    if plugin == "qrqp":
        return {"print_iter": False, "print_header": False, "max_iter": max_iter}
    return {}


class CasadiBackend(QPBackend):
    """``casadi.conic(plugin)`` on dense patterns, once per QP size; the work cap is the plugin's iteration limit
    (:data:`ITERATIONS`, else 200), a deadline kept between stages; ``plugin_options`` merged in (docs/backends.md)."""

    def __init__(self, plugin: str = "qpoases", plugin_options: dict | None = None, **options) -> None:
        if not ca.has_conic(plugin):
            raise InvalidInputError(f"casadi conic plugin {plugin!r} not available; available: {installed_plugins()}")
        if plugin == "qpoases" and "CPUtime" in (plugin_options or {}):
            raise InvalidInputError("casadi:qpoases: plugin option 'CPUtime' has no effect (casadi's qpOASES has no "
                                    "clock); bound a solve with budget=Budget(iterations=...) (nWSR)")
        self.default_iterations = ITERATIONS.get(plugin, 200)
        super().__init__(**options)
        self.plugin = plugin
        self.name = f"qp-casadi-{plugin}"
        self.plugin_options = plugin_options or {}
        self._conic: tuple | None = None

    def _setup(self, qp: QP) -> None:
        nx, nc = qp.H.shape[0], qp.A.shape[0] + qp.C.shape[0]
        # the conic's inputs (Aᵀ row-major: A column-major, as casadi reads it) and outputs
        inputs = [np.zeros(shape) for shape in ((nx, nx), nx, (nx, nc), nc, nc, nx, nx, nx)]
        self._H, self._g, self._At, self._lba, self._uba, self._lbx, self._ubx, self._x0 = inputs
        self._x, self._cost = np.zeros(nx), np.zeros(1)
        structure = {"h": ca.Sparsity.dense(nx, nx), "a": ca.Sparsity.dense(nc, nx)}
        opts = {"error_on_fail": False, **_default_options(self.plugin, self.budget.iterations), **self.plugin_options}
        with quiet_stdout():
            fn = ca.conic("rcmqp_step", self.plugin, structure, opts)  # keep referenced: the buffer uses it
            buf, call = fn.buffer()
        for i, arr in enumerate(inputs):
            buf.set_arg(i, memoryview(arr))
        buf.set_res(0, memoryview(self._x))
        buf.set_res(1, memoryview(self._cost))
        self._conic = (fn, buf, call)

    def _solve_qp(self, qp: QP, allowance: Allowance) -> tuple[np.ndarray | None, str]:
        m = qp.A.shape[0]
        self._H[:] = qp.H
        self._g[:] = qp.g
        self._At[:, :m] = qp.A.T
        self._At[:, m:] = qp.C.T
        np.concatenate([qp.b, qp.l], out=self._lba)
        np.concatenate([qp.b, qp.u], out=self._uba)
        self._lbx[:] = qp.lb
        self._ubx[:] = qp.ub
        if self.plugin == "qpoases":  # rows equilibrated: qpOASES refuses some relaxed stages on the raw rows
            norm = np.sqrt(np.einsum("ij,ij->j", self._At, self._At))
            scale = 1.0 / np.where(norm > 0.0, norm, 1.0)
            self._At *= scale
            self._lba *= scale
            self._uba *= scale
        warm = self.warm_start
        if warm is not None:
            self._x0[:] = warm
        _, buf, call = self._conic
        call()
        stats = buf.stats()
        if not stats.get("success", False):
            return None, "iterations" if "iter" in str(stats.get("return_status", "")).lower() else "failed"
        return self._x.copy(), "solved"
