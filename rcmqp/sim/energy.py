"""The energy balance of the simulated arm: the work [J] each generalized force does on it, step by
step, against MuJoCo's own mechanical energy (kinetic + gravitational potential)."""

from __future__ import annotations

import mujoco
import numpy as np

FLOWS = ("command", "gravity_compensation", "damping", "constraint", "external")
"""The works recorded: the controller's command (the motors), the arm's own gravity compensation,
joint damping, constraint forces (Coulomb friction, joint limits) and applied forces (tissue, pushes)."""


class EnergyAudit:
    """Works of :data:`FLOWS` and the energy, per simulation step, from MuJoCo's forces and
    ``mjENBL_ENERGY`` (enabled on ``model``; the dynamics do not change)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
        self.model, self.data = model, data
        self._forces = (data.qfrc_actuator, data.qfrc_gravcomp, data.qfrc_constraint, data.qfrc_applied)
        self._v_before = np.zeros(model.nv)
        self._v_mid = np.zeros(model.nv)
        self._damping = model.dof_damping  # MuJoCo's Euler step applies it implicitly: −D q̇ at the step's end
        self.reset()

    def reset(self) -> None:
        """Forget the history (a new run starts at the next step)."""
        self._work = [0.0] * len(FLOWS)
        self._energies: list[float] = []
        self._works: list[tuple[float, ...]] = []

    def before_step(self) -> None:
        """Called before each ``mj_step``: keeps q̇ of the step's start."""
        self._v_before[...] = self.data.qvel

    def after_step(self, dt: float) -> None:
        """Called after each ``mj_step``: the energy at the step's start and the works done over it,
        each force as the step applied it (damping at the step's end velocity, the rest at its start)
        times the mean of the velocities before and after."""
        data = self.data
        self._energies.append(float(data.energy[0] + data.energy[1]))
        self._works.append(tuple(self._work))  # the works up to this step's start
        v = np.add(self._v_before, data.qvel, out=self._v_mid)
        actuator, gravcomp, constraint, applied = self._forces
        work, half = self._work, 0.5 * dt
        grav = half * float(v.dot(gravcomp))
        work[0] += half * float(v.dot(actuator))
        work[1] += grav
        work[2] -= half * float(v.dot(self._damping * data.qvel))
        work[3] += half * float(v.dot(constraint))
        work[4] += half * float(v.dot(applied))

    def series(self) -> dict[str, np.ndarray]:
        """Per recorded step k, at its start: ``energy`` E_k − E_0 [J] and each flow's work since
        step 0 [J]; ``residual`` = energy − Σ works (the balance's integration error) [J]."""
        energy = np.asarray(self._energies)
        out = {"energy": energy - energy[0] if energy.size else energy}
        works = np.asarray(self._works).reshape(-1, len(FLOWS))
        for i, name in enumerate(FLOWS):
            out[name] = works[:, i]
        out["residual"] = out["energy"] - works.sum(axis=1)
        return out

    def summary(self) -> dict[str, float]:
        """Totals over the run [J]: the change of energy, each work, the residual and the residual
        relative to the largest work (dimensionless)."""
        s = self.series()
        if s["energy"].size == 0:
            return {}
        totals = {name: float(s[name][-1]) for name in ("energy", *FLOWS)}
        totals["residual"] = float(s["residual"][-1])
        largest = max(abs(totals[name]) for name in FLOWS)
        totals["relative_residual"] = abs(totals["residual"]) / largest if largest > 0 else 0.0
        return totals
