"""The energy balance of the simulated arm closes with MuJoCo's own energies: on the ideal spiral and
on the moving trocar with tissue, friction and damping, to the accuracy of the integrator."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.loop import SimulatedRobot, run_loop
from rcmqp.sim.energy import FLOWS
from rcmqp.sim.scene import JointRealism
from rcmqp.sim.simulation import Simulation
from rcmqp.sim.tissue import Tissue
from rcmqp.solvers import ClosedForm

VISCOUS = 0.4  # [N m s/rad]


def _audited_run(scenario: SpiralScenario, dt: float):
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

    run_loop(controller, Recorded(simulation), scenario.steps, RunLog(), progress=False)
    return simulation.energy.series(), np.array(commands), np.array(velocities)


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
    coarse, commands, velocities = _audited_run(CASES[case], 1e-3)
    fine, _, _ = _audited_run(CASES[case], 5e-4)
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
