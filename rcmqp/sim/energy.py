"""The energy balance of the simulated arm: the work [J] each generalized force does on it, step by step,
against MuJoCo's own mechanical energy; after a run, the works of the command's shares (docs/energy.md)."""

from __future__ import annotations

import mujoco
import numpy as np

from rcmqp.solvers.base import find_backend
from rcmqp.solvers.shares import command_shares, level_damping, projected_torque
from rcmqp.solvers.tank import tank_of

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
        """Called after each ``mj_step``: the energy at the step's start and the works done over it, each force
        as the step applied it times the mean of the velocities before and after (docs/energy.md)."""
        data = self.data
        self._energies.append(float(data.energy[0] + data.energy[1]))
        self._works.append(tuple(self._work))  # the works up to this step's start
        v = np.add(self._v_before, data.qvel, out=self._v_mid)
        actuator, gravcomp, constraint, applied = self._forces
        work, half = self._work, 0.5 * dt
        work[0] += half * float(v.dot(actuator))
        work[1] += half * float(v.dot(gravcomp))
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


def power_split(controller, arrays: dict[str, np.ndarray], dt: float, scale: np.ndarray | None = None,
                compensate: bool = True) -> dict[str, np.ndarray]:
    """Works [J] up to each logged step of every :func:`~rcmqp.solvers.shares.command_shares` share (``controller``'s
    stack at the logged states, the null-space one's spring part times the tank's ``scale``), ``other`` (what they
    miss), and, not part of the sum, ``nullspace_damping`` and ``potential`` (the compliance's s V) [J]."""
    q, dq, t, command = arrays["q"], arrays["dq"], arrays["t"], arrays["tau"]
    finite = np.isfinite(q).all(axis=1) & np.isfinite(dq).all(axis=1) & np.isfinite(command).all(axis=1)
    steps = int(np.argmin(finite)) if not finite.all() else len(t)  # up to the first non-finite row
    terms, stack, posture = controller.terms, controller.stack, controller.stack.posture
    scale = np.ones(steps) if scale is None else scale[:steps]
    torques = None  # (steps, n, shares): each step's share torques
    damping = level_damping(stack)
    for k in range(steps):
        terms.update(q[k], dq[k], float(t[k]))
        problem = stack.evaluate(terms)
        shares = command_shares(problem, compensate, damping)
        if posture is not None:  # the tank scales the spring only: N_kᵀ(−s K_P (q − q_ref)) + N_kᵀ(−K_D q̇)
            damper = projected_torque(problem, -posture.kd * dq[k])
            shares["nullspace"] = scale[k] * (shares["nullspace"] - damper) + damper
        shares["other"] = command[k] - sum(shares.values())
        if posture is not None:
            shares["nullspace_damping"] = damper
        if torques is None:
            names, torques = list(shares), np.zeros((steps, len(q[k]), len(shares)))
        torques[k] = np.column_stack(list(shares.values()))
    if torques is None:
        return {"nullspace": np.zeros(0)}
    mean = 0.5 * (dq[:steps] + np.vstack([dq[1:steps], dq[steps - 1:steps]]))  # the last step: its start velocity
    work = np.vstack([np.zeros(len(names)), np.cumsum(dt * np.einsum("kn,kns->ks", mean, torques), axis=0)[:-1]])
    works = dict(zip(names, work.T, strict=True))
    if posture is not None:
        e = q[:steps] - posture.q_ref
        works["potential"] = 0.5 * scale * np.einsum("ij,j,ij->i", e, posture.kp, e)
    return works


def worst_window(x: np.ndarray) -> float:
    """The largest rise x[j] − x[i] over i ≤ j (0 for a non-increasing ``x``): over the worst window."""
    return float(np.max(x - np.minimum.accumulate(x))) if len(x) else 0.0


def worst_excess(work: np.ndarray, storage: np.ndarray) -> float:
    """The largest work[j] − work[i] − storage[i] over i ≤ j [J]: what a window delivered beyond the storage
    at its start (≤ 0 for a passive element with that storage ≥ 0)."""
    return float(np.max(work - np.minimum.accumulate(work + storage))) if len(work) else 0.0


def energy_series(controller, audit: EnergyAudit | None, arrays: dict[str, np.ndarray], dt: float
                  ) -> dict[str, np.ndarray]:
    """Per logged step [J]: ``work:<share>`` of :func:`power_split`, ``work:potential`` (the compliance's s V),
    ``work:injected`` (its work plus the change of s V), ``work:storage`` (s V, plus the tank's level above its
    minimum) and the audit's ``audit:<flow>``, ``audit:energy``, ``audit:residual`` (:meth:`EnergyAudit.series`)."""
    if len(arrays.get("t", ())) < 2:
        return {}
    law = find_backend(controller.backend, lambda b: hasattr(b, "null_space_compensation"))
    works = power_split(controller, arrays, dt, arrays.get("tank_scale"), getattr(law, "null_space_compensation", True))
    steps = len(works["nullspace"])
    if steps < 2:
        return {}
    potential = works.setdefault("potential", np.zeros(steps))
    works["injected"] = works["nullspace"] + potential - potential[0]
    tank = tank_of(controller.backend)
    works["storage"] = potential + (arrays["tank_level"][:steps] - tank.settings.minimum if tank else 0.0)
    out = {f"work:{name}": w for name, w in works.items()}
    if audit is not None:
        out.update({f"audit:{name}": w[:steps] for name, w in audit.series().items()})
    return out


def energy_summary(series: dict[str, np.ndarray], arrays: dict[str, np.ndarray]) -> dict:
    """The energy section of a run's metrics [J] from :func:`energy_series`: each series' last value, the
    compliance's injection over the worst window and, with a tank, its level and scale."""
    if not series:
        return {}
    last = {key: float(w[-1]) for key, w in series.items() if len(w)}
    audit = {k[6:]: v for k, v in last.items() if k.startswith("audit:")}
    if audit:
        largest = max(abs(audit[name]) for name in FLOWS)
        audit["relative_residual"] = abs(audit["residual"]) / largest if largest > 0 else 0.0
    out = {"audit": audit,
           "command_split": {k[5:]: v for k, v in last.items() if k.startswith("work:")
                             and k[5:] not in ("potential", "injected", "nullspace_damping", "storage")}}
    injected, potential = series["work:injected"], series["work:potential"]
    out["nullspace"] = {"work": last["work:nullspace"], "damping_work": last.get("work:nullspace_damping", 0.0),
                        "potential_change": float(potential[-1] - potential[0]), "injected": last["work:injected"],
                        "injected_worst_window": worst_window(injected),
                        "beyond_storage_worst_window": worst_excess(series["work:nullspace"], series["work:storage"])}
    scale = arrays.get("tank_scale")
    if scale is not None:
        steps = len(injected)
        level, scale = arrays["tank_level"][:steps], scale[:steps]
        out["tank"] = {"level_min": float(level.min()), "level_max": float(level.max()), "level_end": float(level[-1]),
                       "scale_min": float(scale.min()), "scale_mean": float(scale.mean()),
                       "storage_rise_worst_window": worst_window(injected + level - level[0])}
    return out
