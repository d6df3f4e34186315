"""The energy balance of the simulated arm closes with MuJoCo's own energies: on the ideal spiral and
on the moving trocar with tissue, friction and damping, to the accuracy of the integrator; the command's
split by source sums to the command, and each share does what its level is for."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.sim.energy import FLOWS, power_split, worst_window
from rcmqp.sim.scene import JointRealism
from rcmqp.sim.simulation import Simulation
from rcmqp.sim.tissue import Tissue
from rcmqp.solvers import ClosedForm
from rcmqp.solvers.shares import command_shares, level_damping

VISCOUS = 0.4  # [N m s/rad]


@cache
def _audited_run(case: str, dt: float):
    scenario = CASES[case]
    scenario.dt = dt
    controller, _ = scenario.build(ClosedForm())
    robot = controller.robot
    simulation = Simulation(robot, scenario.trocar(robot), Tissue(scenario.tissue_stiffness, scenario.tissue_damping),
                            dt, scenario.realism, energy_audit=True)
    simulation.reset(scenario.q0)
    velocities, commands = [], []

    class Recorded(SimulatedRobot):
        def write(self, command):
            super().write(command)
            velocities.append(simulation.data.qvel.copy())
            commands.append(np.array(command))

    log = run_loop(controller, Recorded(simulation), scenario.steps, RunLog(), progress=False)
    return simulation.energy.series(), np.array(commands), np.array(velocities), controller, log.arrays()


CASES = {
    "ideal spiral": SpiralScenario(duration=3.0),
    "moving trocar, tissue, friction": SpiralScenario(duration=3.0, alpha=0.25, trocar_amplitude=0.04,
                                                      tissue_stiffness=200.0, tissue_damping=2.0,
                                                      realism=JointRealism(viscous=VISCOUS, coulomb=0.05)),
}


@pytest.mark.parametrize("case", CASES)
def test_energy_balance_closes_with_mujocos_energies(case):
    """E_k − E_0 = Σ works to the integrator's accuracy: the residual is a small share of the works
    and falls with the time step (semi-implicit Euler: first order)."""
    coarse, commands, velocities, _, _ = _audited_run(case, 1e-3)
    fine = _audited_run(case, 5e-4)[0]
    scale = max(np.abs(coarse[name]).max() for name in FLOWS)
    assert scale > 0.05
    worst = [np.abs(run["residual"]).max() for run in (coarse, fine)]
    # measured: 1.5e-3 (ideal) and 3.3e-3 (moving trocar) of the largest work at
    # 1 ms, halving at 0.5 ms (first order); 1e-2 leaves room, the halving is the real check
    assert worst[0] < 1e-2 * scale, (worst, scale)
    assert worst[1] < 0.7 * worst[0], worst
    # independent of MuJoCo's force arrays: the command's work from the logged command, the damping's
    # from the velocities (each over a step: the mean of its start and end velocity)
    dt = 1e-3
    start = np.vstack([CASES[case].q0 * 0.0, velocities[:-1]])
    mean = 0.5 * (start + velocities)
    command_work = np.concatenate([[0.0], np.cumsum(dt * np.einsum("ij,ij->i", mean, commands))])[:-1]
    np.testing.assert_allclose(coarse["command"], command_work, atol=1e-9 * scale)
    damping_work = -np.cumsum(dt * VISCOUS * np.einsum("ij,ij->i", mean, velocities))  # Euler: implicit damping
    if "friction" in case:
        np.testing.assert_allclose(coarse["damping"][1:], damping_work[:-1], atol=1e-9 * scale)
        assert coarse["external"][-1] != 0.0 and coarse["constraint"][-1] < 0.0  # tissue works; Coulomb dissipates
    else:
        assert np.all(coarse["damping"] == 0.0) and np.all(coarse["external"] == 0.0)


@pytest.mark.parametrize("case", CASES)
def test_the_command_split_sums_to_the_commands_work(case):
    """The shares' works (re-evaluated from the logged states) add up to the command's work the audit measured
    from MuJoCo's actuator force; ``other`` (the safety layer's changes) is a small part of it."""
    audit, _, _, controller, arrays = _audited_run(case, 1e-3)
    works = power_split(controller, arrays, 1e-3)
    potential, damping = works.pop("potential"), works.pop("nullspace_damping")
    assert {"nullspace", "dynamics", "rcm:stiffness", "rcm:damping", "rcm:feedforward", "tip:stiffness", "tip:damping",
            "tip:feedforward"} < set(works)
    scale = max(np.abs(w).max() for w in works.values())
    total = sum(works.values())
    np.testing.assert_allclose(total, audit["command"], rtol=0, atol=1e-9 * scale)
    # measured: |other| 1.2e-3 J (the torque-rate limit at the start), 1 % of the largest share
    assert np.abs(works["other"]).max() < 0.03 * scale
    # the compliance's own spring is loaded by the levels above it, through no work of its own: not passive
    injected = works["nullspace"] + potential - potential[0]
    assert worst_window(injected) > 0.05 and np.abs(works["nullspace"]).max() < 0.5 * worst_window(injected)
    assert damping[-1] < 0.0  # the null-space damping dissipates


def test_each_share_acts_where_its_level_says(robot):
    """At random states: the shares sum to the closed form's τ − g (with and without null-space compensation);
    a lower level's share and the compliance's never accelerate the constraint; the compliance's share is
    N_Aᵀ τ_0 with the dynamically consistent projector of all the rows, formed explicitly."""
    rng = np.random.default_rng(5)
    scenario = SpiralScenario(alpha=0.3, trocar_amplitude=0.04)
    for compensate in (True, False):
        controller, _ = scenario.build(ClosedForm(compensate))
        for _ in range(5):
            q = scenario.q0 + 0.05 * rng.standard_normal(robot.n)
            dq = 0.3 * rng.standard_normal(robot.n)
            tau = controller.step(q, dq, float(rng.uniform(0.0, 5.0)))
            problem = controller.problem
            command = tau - problem.g
            shares = command_shares(problem, compensate)
            size = 1.0 + np.abs(command).max()
            np.testing.assert_allclose(sum(shares.values()), command, rtol=0, atol=1e-10 * size)
            # each level's feedback splits into its stiffness and its damping, which gives that level the
            # acceleration Λ_i⁻¹(−K_D ė_i) of its rows (the tasks' own gains) and the other level none
            split = command_shares(problem, compensate, level_damping(controller.stack))
            for i, level in enumerate(("rcm", "tip")):
                np.testing.assert_allclose(split[f"{level}:stiffness"] + split[f"{level}:damping"],
                                           shares[f"{level}:feedback"], atol=1e-10 * size)
                lv = problem.levels[i]
                wanted = lv.inertia_inv @ (-controller.stack.task(level).kd * lv.rows.error_rate)
                for j, other in enumerate(problem.levels[:2]):
                    acceleration = other.jacobian @ problem.Minv @ split[f"{level}:damping"]
                    np.testing.assert_allclose(acceleration, wanted if i == j else 0.0, atol=1e-8 * size)
                assert np.abs(split[f"{level}:damping"]).max() > 0.1  # [N m] the random velocities make it act
            rcm, tip = (lv.rows.jacobian for lv in problem.levels[:2])
            for name in ("tip:feedback", "tip:feedforward", "nullspace"):
                np.testing.assert_allclose(rcm @ problem.Minv @ shares[name], 0.0, atol=1e-9 * size)
            a = np.vstack([rcm, tip])
            projector = np.eye(robot.n) - problem.Minv @ a.T @ np.linalg.solve(a @ problem.Minv @ a.T, a)
            np.testing.assert_allclose(shares["nullspace"], projector.T @ problem.tau0, atol=1e-9 * size)
