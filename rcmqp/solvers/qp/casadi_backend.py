"""casadi ``conic`` (qpoases, daqp, ...) built once and called through a preallocated buffer."""

from __future__ import annotations

import casadi as ca
import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.solvers.qp.backend import DAQP_TIME_BUDGET, QPBackend
from rcmqp.solvers.qp.formulation import QPFormulation, QPSettings

PLUGINS = ("qpoases", "daqp", "osqp", "proxqp", "highs", "qrqp")
"""conic plugins this backend knows options for (others get only ``error_on_fail``)."""


MAX_ITER = {"qpoases": 100}
"""Default iteration caps per plugin (else 200): qpoases's working-set recalculations cost ~8 µs
each here, and its relaxed stages on fuzzed states took at most 77."""


def installed_plugins() -> list[str]:
    """casadi conic plugins that load on this machine (from :data:`PLUGINS`)."""
    return [p for p in PLUGINS if ca.has_conic(p)]


def _default_options(plugin: str, max_iter: int) -> dict:
    if plugin == "qpoases":
        return {"printLevel": "none", "nWSR": max_iter, "sparse": False}
    if plugin == "daqp":
        # daqp treats values below zero_tol as 0; its default (1e-11) left answers 2e-7 off the
        # closed form on some states of this problem's scale (penalty weights up to 1e5)
        return {"daqp": {"iter_limit": max_iter, "zero_tol": 1e-13}}
    if plugin == "osqp":
        return {"osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000, "verbose": False, "polishing": True}}
    if plugin == "proxqp":
        return {"proxqp": {"eps_abs": 1e-10, "max_iter": max_iter}}
    if plugin == "qrqp":
        return {"print_iter": False, "print_header": False, "max_iter": max_iter}
    return {}


class CasadiBackend(QPBackend):
    """``casadi.conic(plugin)`` on dense sparsity patterns, created once per QP size.

    Inputs and outputs are numpy arrays bound once to the Function's buffer (casadi matrices are
    column-major, so the constraint matrix is kept transposed); each step copies the formulation's
    arrays into them and triggers the call. ``max_iter`` caps active-set iterations (nWSR for
    qpoases; default :data:`MAX_ITER`, else 200); ``plugin_options`` are merged into the conic
    options. The conic options take no per-call limit (qpoases's ``CPUtime`` had no effect through
    casadi: 1e-5 s let 330 µs solves through), so the stages are gated on their recent CPU time
    (:class:`~rcmqp.solvers.qp.backend.QPBackend`); with daqp the budget is 1 ms.
    """

    def __init__(
        self,
        plugin: str = "qpoases",
        limits=None,
        settings: QPSettings | None = None,
        max_iter: int | None = None,
        plugin_options: dict | None = None,
        feas_tol: float = 1e-6,
        **options,
    ) -> None:
        if not ca.has_conic(plugin):
            raise InvalidInputError(f"casadi conic plugin {plugin!r} not available; available: {installed_plugins()}")
        if plugin == "daqp":
            self.default_time_budget = DAQP_TIME_BUDGET
        super().__init__(limits, settings, feas_tol, **options)
        self.plugin = plugin
        self.name = f"qp-casadi-{plugin}"
        self.max_iter = MAX_ITER.get(plugin, 200) if max_iter is None else max_iter
        self.plugin_options = plugin_options or {}
        self._fn = None

    def _setup(self, form: QPFormulation) -> None:
        nx, nc = form.nx, form.m_eq + form.C.shape[0]
        opts = {"error_on_fail": False, **_default_options(self.plugin, self.max_iter), **self.plugin_options}
        structure = {"h": ca.Sparsity.dense(nx, nx), "a": ca.Sparsity.dense(nc, nx)}
        self._fn = ca.conic("rcmqp_step", self.plugin, structure, opts)  # keep referenced: the buffer uses it
        self._H = np.zeros((nx, nx))
        self._g = np.zeros(nx)
        self._At = np.zeros((nx, nc))  # row-major transpose = column-major A
        self._lba = np.zeros(nc)
        self._uba = np.zeros(nc)
        self._lbx = np.zeros(nx)
        self._ubx = np.zeros(nx)
        self._x0 = np.zeros(nx)
        self._x = np.zeros(nx)
        self._cost = np.zeros(1)
        self._buf, self._call = self._fn.buffer()
        for i, arr in enumerate((self._H, self._g, self._At, self._lba, self._uba, self._lbx, self._ubx, self._x0)):
            self._buf.set_arg(i, memoryview(arr))
        self._buf.set_res(0, memoryview(self._x))
        self._buf.set_res(1, memoryview(self._cost))

    def _solve_qp(self, form: QPFormulation) -> np.ndarray | None:
        m = form.m_eq
        self._H[:] = form.H
        self._g[:] = form.g
        self._At[:, :m] = form.A.T
        self._At[:, m:] = form.C.T
        self._lba[:m] = form.b
        self._uba[:m] = form.b
        self._lba[m:] = form.l
        self._uba[m:] = form.u
        self._lbx[:] = form.lb
        self._ubx[:] = form.ub
        warm = self.warm_start
        if warm is not None:
            self._x0[:] = warm
        self._call()
        if not self._buf.stats().get("success", False):
            return None
        return self._x.copy()
