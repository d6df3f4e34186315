"""The Udwadia–Kalaba baseline: symmetric square roots, rank-revealing inverses of the rank-2 3D RCM
Jacobian, the decomposition's identities and a perfect-model closed loop integrated with pinocchio's ABA."""

from __future__ import annotations

import functools

import numpy as np
import pinocchio as pin
import pytest

from rcmqp import Controller, InvalidInputError
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.solvers.baselines.udwadia_kalaba import UdwadiaKalaba, spd_sqrt, truncated_pinv
from tests import aba_loop

ROBOT, N = aba_loop.ROBOT, aba_loop.N
make_stack = functools.partial(aba_loop.make_stack, residual="3d")
closed_loop, states = aba_loop.closed_loop, aba_loop.states


def controller(original: bool = False) -> Controller:
    ctrl = Controller(ROBOT, make_stack(), backend=UdwadiaKalaba(original=original))
    ctrl.reset(PANDA_READY_Q)
    return ctrl


def test_matrix_square_root_is_exact_and_real() -> None:
    data = ROBOT.model.createData()
    for q, _, _ in states(5):
        M = pin.crba(ROBOT.model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        S, Si = spd_sqrt(M)
        assert S.dtype == np.float64 and Si.dtype == np.float64
        np.testing.assert_allclose(S, S.T, atol=1e-14)
        np.testing.assert_allclose(S @ S, M, atol=1e-13 * np.abs(M).max())
        np.testing.assert_allclose(S @ Si, np.eye(N), atol=1e-11)
        np.testing.assert_allclose(Si @ M @ Si, np.eye(N), atol=1e-10)
        assert np.all(np.linalg.eigvalsh(S) > 0)
    with pytest.raises(InvalidInputError):
        spd_sqrt(-np.eye(3))


def test_truncated_pinv_of_the_rank_two_3d_jacobian() -> None:
    ctrl = controller()
    for q, dq, t in states(4, seed=1):
        ctrl.step(q, dq, t)
        p = ctrl.problem
        Jc = p.levels[0].jacobian
        Pi = Jc @ spd_sqrt(p.M)[1]
        Pp = truncated_pinv(Pi)
        assert np.linalg.matrix_rank(Pi, tol=1e-9) == 2  # the along-shaft row vanishes
        # Moore–Penrose conditions hold despite the rank deficiency
        np.testing.assert_allclose(Pi @ Pp @ Pi, Pi, atol=1e-12)
        np.testing.assert_allclose(Pp @ Pi @ Pp, Pp, atol=1e-10 * max(1.0, np.abs(Pp).max()))
        np.testing.assert_allclose(Pi @ Pp, (Pi @ Pp).T, atol=1e-12)
        np.testing.assert_allclose(Pp @ Pi, (Pp @ Pi).T, atol=1e-12)
        assert np.abs(Pp).max() < 1e3  # no blow-up from the zero singular value


def test_reformulated_law_identities() -> None:
    ctrl = controller()
    for q, dq, t in states(4, seed=2):
        tau = ctrl.step(q, dq, t)
        p, parts = ctrl.problem, ctrl.backend.parts
        con = p.levels[0]
        ddq = p.Minv @ (tau - p.h)
        # the ideal constraint force imposes the RCM rows exactly (along-shaft row: 0 = 0)
        np.testing.assert_allclose(con.jacobian @ ddq + con.bias, con.acc_des, atol=1e-8)
        # the projected non-ideal part vanishes: M^{-1/2} τ_nic lies in range(Πᵀ)
        assert np.abs(parts["Q_nic"]).max() < 1e-10 * max(1.0, np.abs(parts["tau_nic"]).max())
        # τ = N_cᵀ τ^# + J_cᵀ Λ_c (a_c − b_c + J_c M⁻¹ h), the P-law's structure with an unconstrained τ^#
        Jc, lam = con.jacobian, p.levels[0].inertia
        X = p.Minv @ Jc.T
        tau_f = parts["tau_free"]
        expected = tau_f - Jc.T @ (lam @ (X.T @ tau_f)) + Jc.T @ (lam @ (con.target + X.T @ p.h))
        np.testing.assert_allclose(tau, expected, atol=1e-9 * max(1.0, np.abs(tau).max()))


def test_original_variant_adds_tau_nic_unprojected() -> None:
    ctrl, ctrl_o = controller(), controller(original=True)
    for q, dq, t in states(3, seed=3):
        tau = ctrl.step(q, dq, t)
        tau_o = ctrl_o.step(q, dq, t)
        np.testing.assert_allclose(tau_o - tau, ctrl_o.backend.parts["tau_nic"], atol=1e-9)
        p = ctrl_o.problem
        con = p.levels[0]
        extra = con.jacobian @ p.Minv @ ctrl_o.backend.parts["tau_nic"]
        np.testing.assert_allclose(con.jacobian @ p.Minv @ (tau_o - p.h) + con.bias, con.acc_des + extra, atol=1e-8)


def test_wrong_residual_raises() -> None:
    with pytest.raises(InvalidInputError, match="residual='3d'"):
        Controller(ROBOT, make_stack(residual="2d"), backend=UdwadiaKalaba())
    with pytest.raises(InvalidInputError):
        UdwadiaKalaba(rtol=0.0)


def test_closed_loop_spiral_bounded_with_aba() -> None:
    # 4 s spiral (4 turns, 5x faster than the paper's 20 s), perfect model: measured for both variants
    # max |RCM| 1.9e-3 mm and max |tip| 18.0 mm (mean 9.0 mm); the P-law gets 1.7e-3 mm and 0.083 mm.
    _, tip_p = aba_loop.closed_form_loop("2d", 4.0)
    for original in (False, True):
        rcm, tip = closed_loop(UdwadiaKalaba(original=original), "3d", 4.0)
        assert rcm.max() < 1e-5, rcm.max()
        assert tip.max() < 0.03, tip.max()
        assert tip.mean() > 10 * tip_p.mean()  # U–K tracks the tip worse than the P-law
