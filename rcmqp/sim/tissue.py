"""The trocar as viscoelastic tissue acting laterally on the shaft where it passes the trocar."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from rcmqp.exceptions import InvalidInputError


@dataclass(frozen=True)
class Tissue:
    """Lateral spring-damper of ``stiffness`` [N/m] and ``damping`` [N s/m] (both zero: off) between the trocar
    point and the nearest shaft point, acting on the tool there, perpendicular to the shaft."""

    stiffness: float = 0.0
    damping: float = 0.0

    def __post_init__(self) -> None:
        if self.stiffness < 0 or self.damping < 0:
            raise InvalidInputError(f"Tissue stiffness and damping must be non-negative, got {self}")

    @property
    def active(self) -> bool:
        return self.stiffness > 0 or self.damping > 0


class TissueForce:
    """Evaluates a :class:`Tissue` on a MuJoCo model and data each step and adds it to ``qfrc_applied``."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, tissue: Tissue, tool_body: int, ref_site: int,
                 length: float) -> None:
        self.model = model
        self.data = data
        self.tissue = tissue
        self.body = tool_body
        self.length = length
        self.force = np.zeros(3)
        # views of data (the shaft axis z is the site's third column) and scratch arrays, made once
        self._p_r = data.site_xpos[ref_site]
        self._z = data.site_xmat[ref_site].reshape(3, 3)[:, 2]
        self._qvel, self._qfrc = data.qvel, data.qfrc_applied
        self._jacp = np.zeros((3, model.nv))
        self._point = np.zeros(3)

    def apply(self, p_c: np.ndarray, v_c: np.ndarray) -> None:
        """Add Jᵀ f for trocar position p_c [m] and velocity v_c [m/s] to ``qfrc_applied`` (kinematics current:
        after ``mj_step1``); f = −(I − z zᵀ)(k (p − p_c) + b (v − v_c)) at the nearest shaft point p (docs)."""
        tissue = self.tissue
        if not tissue.active:
            return
        rx, ry, rz = self._p_r.tolist()
        zx, zy, zz = self._z.tolist()
        cx, cy, cz = p_c.tolist()
        along = min(max(zx * (cx - rx) + zy * (cy - ry) + zz * (cz - rz), 0.0), self.length)
        point = self._point
        point[...] = px, py, pz = rx + along * zx, ry + along * zy, rz + along * zz
        jacp = self._jacp
        mujoco.mj_jac(self.model, self.data, jacp, None, point, self.body)
        vx, vy, vz = jacp.dot(self._qvel).tolist()
        ux, uy, uz = v_c.tolist()
        k, b = tissue.stiffness, tissue.damping
        ex, ey, ez = k * (px - cx) + b * (vx - ux), k * (py - cy) + b * (vy - uy), k * (pz - cz) + b * (vz - uz)
        e_z = zx * ex + zy * ey + zz * ez  # zᵀ e
        self.force = force = np.array([zx * e_z - ex, zy * e_z - ey, zz * e_z - ez])
        self._qfrc += force.dot(jacp)  # Jᵀ f (ndarray.dot: the matmul operator costs more on small arrays)
