"""daqp's C solver called through ctypes (rcmqp.solvers.compiled.daqp_c): its layout check, its answers against the
daqp Python package (a separate build) on random QPs solved in sequence from the last working set, its iteration cap,
a relaxed stage it calls infeasible from its working set solved again, and the casadi conic taking over where the
installed headers are not the verified ones."""

from __future__ import annotations

import daqp
import numpy as np
import pytest

from rcmqp.runtime.controller import Controller
from rcmqp.solvers.compiled import daqp_c
from rcmqp.solvers.compiled.qp import CompiledQP
from rcmqp.solvers.qp.casadi_backend import CasadiBackend
from tests.test_compiled_qp import REL, _stack, _state

VERIFIED = daqp_c.headers_digest() == daqp_c.VERIFIED
LIB = daqp_c.library()
needs_lib = pytest.mark.skipif(not VERIFIED, reason="casadi's daqp headers are not the verified ones")


def _qp(rng, n: int = 6, rows: int = 5):
    """A strictly convex QP: x within a box (some bounds tight), one equality row, rows - 1 two-sided rows."""
    r = rng.normal(size=(n, n))
    hess = r @ r.T + n * np.eye(n)
    f = rng.normal(size=n) * 5.0
    a = rng.normal(size=(rows, n))
    box = rng.uniform(0.05, 1.0, n)
    lower = np.concatenate([-box, [0.3], -rng.uniform(0.1, 1.0, rows - 1)])
    upper = np.concatenate([box, [0.3], rng.uniform(0.1, 1.0, rows - 1)])
    return hess, f, a, upper, lower


@needs_lib
def test_the_verified_library_loads_and_passes_its_self_test():
    assert LIB is not None and daqp_c.self_test(LIB)


@needs_lib
def test_random_qps_solved_in_sequence_equal_daqps_python_package():
    """30 QPs on one workspace, each the last one's data perturbed (the working set carried over) or new: x and the
    multipliers equal daqp.solve's (a fresh solve each) to 1e-9."""
    rng = np.random.default_rng(4)
    hess, f, a, upper, lower = _qp(rng)
    n, m = f.size, upper.size
    sense = np.zeros(m, dtype=np.intc)
    sense[n] = 5  # the equality row
    x, lam = np.zeros(n), np.zeros(m)
    solver = daqp_c.DaqpSolver(LIB, hess, f, a, upper, lower, sense, x, lam, 200, 1e-13, 1e-9)
    active = 0
    for k in range(30):
        _, f_new, a_new, upper_new, lower_new = _qp(rng)
        scale = 1.0 if k % 10 == 0 else 0.05  # mostly small changes: the last working set is nearly right
        f[:] += scale * (f_new - f)
        a[:] += scale * (a_new - a)
        upper[n + 1:] += scale * (upper_new[n + 1:] - upper[n + 1:])
        lower[n + 1:] += scale * (lower_new[n + 1:] - lower[n + 1:])
        assert solver.solve(cold=k == 0)
        x_ref, _, flag, info = daqp.solve(hess, f, a, upper, lower, sense)
        assert flag == 1
        np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(lam, info["lam"], rtol=0, atol=1e-9)
        active += int(np.sum(lam[:n] != 0.0) + np.sum(lam[n + 1:] != 0.0))
    assert active > 30  # inequalities were active, not only the equality


@needs_lib
def test_the_iteration_cap_is_kept():
    rng = np.random.default_rng(9)
    hess, f, a, upper, lower = _qp(rng)
    sense = np.zeros(upper.size, dtype=np.intc)
    x, lam = np.zeros(f.size), np.zeros(upper.size)
    capped = daqp_c.DaqpSolver(LIB, hess, f * 100.0, a, upper, lower, sense, x, lam, 2, 1e-13, 1e-9)
    assert not capped.solve(cold=True) and capped.result.exitflag == daqp_c.ITERATION_LIMIT
    assert daqp_c.DaqpSolver(LIB, hess, f * 100.0, a, upper, lower, sense, x, lam, 200, 1e-13, 1e-9).solve(cold=True)


@needs_lib
@pytest.mark.parametrize(("seed", "scale"), [(34, 0.28), (30, 0.18)])
def test_a_relaxed_stage_called_infeasible_from_the_working_set_is_solved_again(robot, seed, scale):
    """Box x scale, joint seed mod 7 1 mm from its lower limit moving towards it at 2.5 rad/s: at the second step daqp
    calls the relaxed stage (feasible by construction) infeasible from the first step's working set; solved again from
    the equality rows, the step relaxes as the numpy daqp QP does: same status, same torque (to REL; measured 4e-12)."""
    q, dq, trocar, target, elbow = _state(robot, seed)
    q[seed % 7], dq[seed % 7] = robot.limits.q_min[seed % 7] + 1e-3, -2.5
    limits, stack = robot.limits.scaled_torque(scale), _stack("paper", trocar, target, elbow)
    compiled = Controller(robot, stack, CompiledQP("daqp", limits=limits, jit=False))
    numpy = Controller(robot, stack, CasadiBackend("daqp", limits=limits, sticky=False))
    for ctrl in (compiled, numpy):
        ctrl.reset(q, check_trocar=False)  # q moved after placing the trocar
    for t in (0.0, 1e-3):
        if t > 0.0:  # the relaxed stage's solves logged: (from the equality rows only, daqp's flag)
            solver, flags = compiled.backend._qp.stages["relaxed"].daqp, []

            def logged(cold: bool, solver=solver, solve=solver.solve, flags=flags) -> bool:
                ok = solve(cold)
                flags.append((cold, solver.result.exitflag))
                return ok
            solver.solve = logged
        tau_c, tau_n = compiled.step(q, dq, t), numpy.step(q, dq, t)
        assert compiled.backend.status == numpy.backend.status == "relaxed:rcm+tip+joint_braking"
        assert np.linalg.norm(tau_c - tau_n) <= REL * np.linalg.norm(tau_n)
        dq = dq + 1e-3 * np.linalg.solve(numpy.problem.M, tau_n - numpy.problem.h)
        q = q + 1e-3 * dq
    assert flags == [(False, daqp_c.INFEASIBLE), (True, daqp_c.OPTIMAL)]


def test_other_headers_leave_the_qp_to_casadis_conic(robot, monkeypatch):
    """Headers other than the verified ones: no C solver, the compiled QP solves through casadi's conic('daqp') and
    gives the C solver's torque and status (limits binding)."""
    q, dq, trocar, target, elbow = _state(robot, 5)
    stack = _stack("paper", trocar, target, elbow)
    limits = robot.limits.scaled_torque(0.3)
    direct = Controller(robot, stack, CompiledQP("daqp", limits=limits, jit=False, closed_form_first=False))
    direct.reset(q)
    tau = direct.step(q, dq, 0.0)
    monkeypatch.setattr(daqp_c, "VERIFIED", "0" * 64)
    daqp_c.library.cache_clear()
    try:
        assert daqp_c.library() is None
        conic = Controller(robot, stack, CompiledQP("daqp", limits=limits, jit=False, closed_form_first=False))
        conic.reset(q)
        tau_conic = conic.step(q, dq, 0.0)
    finally:
        monkeypatch.undo()
        daqp_c.library.cache_clear()
    assert conic.backend._qp.stages["weighted"].lib is None
    assert (direct.backend._qp.stages["weighted"].daqp is not None) == VERIFIED  # set up by the first solve
    assert conic.backend.status == direct.backend.status and conic.backend.status.startswith(("solved", "relaxed"))
    assert np.abs(tau_conic - tau).max() <= 1e-8 * max(1.0, np.abs(tau).max())
