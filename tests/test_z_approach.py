"""The projection-Jacobian (Z-approach) baseline: null-space basis, its inverse and derivative, the
closed-loop identities and a perfect-model closed loop integrated with pinocchio's ABA."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest

from rcmqp import Controller, InvalidInputError
from rcmqp.formulation.ops import NUMPY
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.baselines.z_approach import ZApproach, null_basis, project_basis, z_sharp
from rcmqp.solvers.closed_form import ClosedForm
from tests import aba_loop

ROBOT, N = aba_loop.ROBOT, aba_loop.N
make_stack = functools.partial(aba_loop.make_stack, residual="2d")
closed_loop, states = aba_loop.closed_loop, aba_loop.states


@pytest.fixture()
def controller() -> Controller:
    ctrl = Controller(ROBOT, make_stack(), backend=ZApproach())
    ctrl.reset(PANDA_READY_Q)
    return ctrl


def test_basis_spans_null_space_and_zsharp_is_left_inverse(controller: Controller) -> None:
    backend = controller.backend
    for q, dq, t in states(5):
        controller.step(q, dq, t)
        Jc, M = controller.problem.levels[0].jacobian, controller.problem.M
        Z, Zs = backend.Z, backend.Zsharp
        k = Jc.shape[0]
        assert Z.shape == (N, N - k)
        assert np.linalg.matrix_rank(Z, tol=1e-8) == N - k
        assert np.abs(Jc @ Z).max() < 1e-12 * max(1.0, np.abs(Jc).max())
        np.testing.assert_allclose(Z.T @ Z, np.eye(N - k), atol=1e-12)  # orthonormal (Löwdin)
        np.testing.assert_allclose(Zs @ Z, np.eye(N - k), atol=1e-11)
        np.testing.assert_allclose(Zs, z_sharp(Z, M), atol=1e-12)
        # J_E = [J_c; Z^#] is square and its inverse is [M⁻¹J_cᵀΛ_c, Z]
        JE = np.vstack([Jc, Zs])
        inv = np.hstack([controller.problem.Minv @ Jc.T @ controller.problem.levels[0].inertia, Z])
        np.testing.assert_allclose(JE @ inv, np.eye(N), atol=1e-9)


def test_basis_is_smooth_along_a_continuous_trajectory() -> None:
    terms = ModelTerms(ROBOT)
    rcm = make_stack().levels[0][0]
    rcm.bind(terms)
    amplitude = np.array([0.3, -0.2, 0.25, 0.3, -0.4, 0.2, 0.5])
    path = [PANDA_READY_Q + amplitude * np.sin(s) for s in np.linspace(0, 1.5, 1501)]
    ref = None
    bases, svd_bases = [], []
    for q in path:
        terms.update(q, np.zeros(N), 0.0)
        Jc = rcm.evaluate(terms, NUMPY)[0].jacobian
        if ref is None:
            ref = null_basis(Jc)
        bases.append(project_basis(Jc, ref))
        svd_bases.append(null_basis(Jc))
    steps = np.array([np.abs(b - a).max() for a, b in itertools.pairwise(bases)])
    # Lipschitz along the path: step-to-step change ~ ds · |dZ/ds|, with no jumps
    assert steps.max() < 5e-3
    assert steps.max() < 4.0 * np.median(steps) + 1e-6
    second = np.array([np.abs(c - 2 * b + a).max() for a, b, c in zip(bases, bases[1:], bases[2:], strict=False)])
    assert second.max() < 1e-4  # also smooth to second order (ds = 1e-3)
    # a raw SVD basis is only defined up to rotation within the null space: no continuity guarantee
    svd_steps = np.array([np.abs(b - a).max() for a, b in itertools.pairwise(svd_bases)])
    assert svd_steps.max() >= steps.max()


def test_zsharp_rate_matches_a_finite_difference_along_the_motion(controller: Controller) -> None:
    backend = controller.backend
    for q, dq, t in states(3, seed=1):
        controller.step(q, dq, t)
        rate = backend._zsharp_rate(controller.problem, backend.Zsharp)
        h = 1e-4
        Jp, Mp = backend._jc_and_m(q + h * dq, t + h)
        Jm, Mm = backend._jc_and_m(q - h * dq, t - h)
        fd = (z_sharp(backend.basis_at(Jp), Mp) - z_sharp(backend.basis_at(Jm), Mm)) / (2 * h)
        np.testing.assert_allclose(rate, fd, atol=1e-5 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("derivative", ["central", "backward"])
def test_constraint_and_tip_accelerations_are_exact(derivative: str) -> None:
    ctrl = Controller(ROBOT, make_stack(), backend=ZApproach(derivative=derivative))
    ctrl.reset(PANDA_READY_Q)
    for q, dq, t in states(4, seed=2):
        if derivative == "backward":
            ctrl.step(q - 1e-3 * dq, dq, t - 1e-3)  # one previous step for the backward difference
        tau = ctrl.step(q, dq, t)
        p = ctrl.problem
        ddq = p.Minv @ (tau - p.h)
        con, tip = p.levels
        np.testing.assert_allclose(con.jacobian @ ddq + con.bias, con.acc_des, atol=1e-8)
        if derivative == "central":
            np.testing.assert_allclose(tip.jacobian @ ddq + tip.bias, tip.acc_des, atol=1e-6)
            # same constraint and tip accelerations as the P-law
            tau_p = ClosedForm().solve(p)
            ddq_p = p.Minv @ (tau_p - p.h)
            np.testing.assert_allclose(tip.jacobian @ ddq, tip.jacobian @ ddq_p, atol=1e-6)


def test_wrong_residual_and_options_raise() -> None:
    with pytest.raises(InvalidInputError, match="residual='2d'"):
        Controller(ROBOT, make_stack(residual="3d"), backend=ZApproach())
    with pytest.raises(InvalidInputError):
        ZApproach(basis="qr")
    for basis in ("continuation", "svd"):
        with pytest.raises(InvalidInputError):
            ZApproach(basis=basis, derivative="central")


def test_closed_loop_spiral_bounded_with_aba() -> None:
    # 4 s spiral (4 turns, 5x faster than the paper's 20 s): measured max |RCM| 1.7e-3 mm, max |tip| 0.083 mm
    # for both Z variants, the same as the P-law (1.7e-3 mm, 0.083 mm).
    for backend in (ZApproach(), ZApproach(basis="continuation", derivative="backward")):
        rcm, tip = closed_loop(backend, "2d", 4.0)
        assert rcm.max() < 1e-5, rcm.max()
        assert tip.max() < 3e-4, tip.max()
    rcm_p, tip_p = aba_loop.closed_form_loop("2d", 4.0)
    assert rcm.mean() < 2.0 * rcm_p.mean() + 1e-7
    assert tip.mean() < 2.0 * tip_p.mean() + 1e-6
