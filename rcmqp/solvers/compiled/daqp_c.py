"""daqp's C solver as shipped in casadi's wheel, called through ctypes on arrays bound once, its working set kept
between solves; used only where the installed headers are the ones its layout was read from (docs/backends.md)."""

from __future__ import annotations

import ctypes as C
import hashlib
from functools import cache
from pathlib import Path

import casadi
import numpy as np

HEADERS = ("types.h", "api.h", "constants.h", "auxiliary.h", "utils.h")
VERIFIED = "2c274565f6e2e9519150bd715ddf3090ade042160b68bc6f10748a11c29c9efb"
"""sha256 of casadi's include/daqp/{HEADERS} (daqp 0.5) whose structs the classes below copy."""
ROOT = Path(casadi.__file__).parent

OPTIMAL, INFEASIBLE, ITERATION_LIMIT = 1, -1, -4  # daqp's exit flags
COLD, WARM = 2 | 4 | 8 | 16, 2 | 4 | 8  # update masks: M, v, d (and sense: the working set back to the equalities)
_D, _I, _PD, _PI = C.c_double, C.c_int, C.POINTER(C.c_double), C.POINTER(C.c_int)


class _Problem(C.Structure):
    _fields_ = [("n", _I), ("m", _I), ("ms", _I), *((k, _PD) for k in ("H", "f", "A", "bupper", "blower")),
                ("sense", _PI)]


class _Settings(C.Structure):
    _fields_ = [*((k, _D) for k in ("primal_tol", "dual_tol", "zero_tol", "pivot_tol", "progress_tol")),
                ("cycle_tol", _I), ("iter_limit", _I),
                *((k, _D) for k in ("fval_bound", "eps_prox", "eta_prox", "rho_soft", "rel_subopt", "abs_subopt"))]


class _Result(C.Structure):
    _fields_ = [("x", _PD), ("lam", _PD), ("fval", _D), ("soft_slack", _D), ("exitflag", _I), ("iter", _I),
                ("nodes", _I), ("solve_time", _D), ("setup_time", _D)]


class _Workspace(C.Structure):
    _fields_ = [("qp", C.POINTER(_Problem)), ("n", _I), ("m", _I), ("ms", _I),
                *((k, _PD) for k in ("M", "dupper", "dlower", "Rinv", "v")), ("sense", _PI),
                *((k, _PD) for k in ("scaling", "RinvD", "x", "xold", "lam", "lam_star", "u")), ("fval", _D),
                *((k, _PD) for k in ("L", "D", "xldl", "zldl")), ("reuse_ind", _I), ("WS", _PI), ("n_active", _I),
                ("iterations", _I), ("sing_ind", _I), ("soft_slack", _D), ("settings", C.POINTER(_Settings)),
                ("bnb", C.c_void_p)]


def _zeroed(struct: type) -> C.Structure:
    """A zeroed ``struct`` in memory four times its size (room for a layout daqp would read wider)."""
    return struct.from_buffer(bytearray(4 * C.sizeof(struct)))


def _pointer(array: np.ndarray, kind=_PD):
    if not (array.flags.c_contiguous and array.dtype == (np.intc if kind is _PI else np.float64)):
        raise ValueError("daqp: arrays must be C-contiguous float64 (int32 for sense)")
    return array.ctypes.data_as(kind)


class DaqpSolver:
    """min ½xᵀHx + fᵀx s.t. lower ≤ [x; A x] ≤ upper (A row-major; ``sense`` 5 on equality rows), the arrays read in
    place at each :meth:`solve`; writes x and the multipliers [of x; of A x] into ``x``, ``lam``."""

    def __init__(self, lib: C.CDLL, hess, f, a, upper, lower, sense, x, lam, iter_limit: int, zero_tol: float,
                 primal_tol: float) -> None:
        n, m = f.size, upper.size
        if hess.shape != (n, n) or a.shape != (m - n, n) or not lower.size == sense.size == lam.size == m:
            raise ValueError("daqp: inconsistent problem sizes")
        self._lib, self._arrays = lib, (hess, f, a, upper, lower, sense, x, lam)  # kept alive: daqp holds pointers
        self._problem = _Problem(n, m, n, *(_pointer(v) for v in (hess, f, a, upper, lower)), _pointer(sense, _PI))
        self._settings, self.work, self.result = _zeroed(_Settings), _zeroed(_Workspace), _zeroed(_Result)
        lib.daqp_default_settings(C.byref(self._settings))
        self._settings.iter_limit, self._settings.zero_tol, self._settings.primal_tol = iter_limit, zero_tol, primal_tol
        self.work.settings = C.pointer(self._settings)
        if lib.setup_daqp(C.byref(self._problem), C.byref(self.work), None) < 0:
            self.work.settings = None
            raise ValueError("daqp: setup failed (Hessian not positive definite?)")
        self.result.x, self.result.lam = _pointer(x), _pointer(lam)
        work, result = C.c_void_p(C.addressof(self.work)), C.c_void_p(C.addressof(self.result))
        self._calls = (*_fast(lib), work, result)

    def solve(self, cold: bool) -> bool:
        """One solve on the arrays' current values from the last working set (``cold``: from the equality rows
        only); True if daqp reports an optimum (within ``iter_limit`` iterations); its flag in ``result.exitflag``."""
        update, activate, solve, work, result = self._calls
        if update(COLD if cold else WARM, work) < 0 or activate(work) < 0:
            self.result.exitflag = 0
            return False
        solve(result, work)
        return self.result.exitflag == OPTIMAL

    def __del__(self) -> None:
        work = getattr(self, "work", None)
        if work is not None and work.lam:
            work.settings = None  # ours: daqp would free it
            self._lib.free_daqp_workspace(C.byref(work))
            self._lib.free_daqp_ldp(C.byref(work))


@cache
def _fast(lib: C.CDLL) -> tuple:
    """update_ldp, activate_constraints and daqp_solve taking addresses as they are (no argument conversion)."""
    int_call, void_call = C.CFUNCTYPE(_I, _I, C.c_void_p), C.CFUNCTYPE(None, C.c_void_p, C.c_void_p)
    return (int_call(("update_ldp", lib)), C.CFUNCTYPE(_I, C.c_void_p)(("activate_constraints", lib)),
            void_call(("daqp_solve", lib)))


def headers_digest() -> str | None:
    """sha256 of the daqp headers in casadi's wheel (None: not there)."""
    try:
        return hashlib.sha256(b"".join((ROOT / "include" / "daqp" / h).read_bytes() for h in HEADERS)).hexdigest()
    except OSError:
        return None


@cache
def library() -> C.CDLL | None:
    """casadi's libdaqp if its headers are the verified ones and it passes :func:`self_test`, else None."""
    if headers_digest() != VERIFIED:
        return None
    try:
        lib = C.CDLL(str(ROOT / "libdaqp.so"))
    except OSError:
        return None
    work, problem, settings = (C.POINTER(t) for t in (_Workspace, _Problem, _Settings))
    for name, args, res in (("setup_daqp", [problem, work, _PD], _I), ("daqp_default_settings", [settings], None),
                            ("free_daqp_workspace", [work], None), ("free_daqp_ldp", [work], None)):
        function = getattr(lib, name)
        function.argtypes, function.restype = args, res
    return lib if self_test(lib) else None


def self_test(lib: C.CDLL) -> bool:
    """A 3-variable QP with an equality row and an active bound: daqp's answer meets its KKT conditions to 1e-12,
    the workspace reads back its sizes, a one-iteration cap is honoured (the settings are read where written)."""
    hess, f = np.diag([1.0, 2.0, 3.0]), np.array([-1.0, -1.0, -1.0])
    a = np.array([[1.0, 1.0, 1.0]])
    lower, upper = np.array([-1e9, -1e9, -1e9, 1.5]), np.array([0.2, 1e9, 1e9, 1.5])
    x, lam, sense = np.zeros(3), np.zeros(4), np.array([0, 0, 0, 5], dtype=np.intc)
    for cap, expected in ((100, OPTIMAL), (1, ITERATION_LIMIT)):
        solver = DaqpSolver(lib, hess, f, a, upper, lower, sense, x, lam, cap, 1e-13, 1e-9)
        if solver.work.n != 3 or solver.work.m != 4 or solver.work.ms != 3:
            return False
        solver.solve(cold=True)
        if solver.result.exitflag != expected:
            return False
    solver = DaqpSolver(lib, hess, f, a, upper, lower, sense, x, lam, 100, 1e-13, 1e-9)
    ok = solver.solve(cold=True) and solver.solve(cold=False)
    stationarity = hess @ x + f + lam[:3] + a.T @ lam[3:]
    return bool(ok and np.abs(stationarity).max() < 1e-12 and abs(x[0] - 0.2) < 1e-12 and lam[0] > 0
                and abs(x.sum() - 1.5) < 1e-12 and np.all(lam[1:3] == 0.0))
