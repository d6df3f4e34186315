"""The trocar as viscoelastic tissue acting laterally on the shaft where it passes the trocar."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from rcmqp.exceptions import InvalidInputError


@dataclass(frozen=True)
class Tissue:
    """Lateral spring-damper between the trocar point and the shaft point nearest to it.

    stiffness [N/m], damping [N s/m]; both zero turns the tissue off. The force acts on the tool
    body at that shaft point, perpendicular to the shaft.
    """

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
        self.ref_site = ref_site
        self.length = length
        self.force = np.zeros(3)
        # views of data (the shaft axis z is the site's third column) and scratch arrays, made once
        self._p_r = data.site_xpos[ref_site]
        self._z = data.site_xmat[ref_site].reshape(3, 3)[:, 2]
        self._qvel, self._qfrc = data.qvel, data.qfrc_applied
        self._jacp = np.zeros((3, model.nv))
        self._point = np.zeros(3)
        self._eye = np.eye(3)

    def apply(self, p_c: np.ndarray, v_c: np.ndarray) -> None:
        """Add the tissue's generalized force for trocar position p_c [m] and velocity v_c [m/s]
        (the data's kinematics must be current: after ``mj_step1`` or ``mj_kinematics`` + ``mj_comPos``)."""
        tissue = self.tissue
        if not tissue.active:
            return
        p_r, z, point, jacp = self._p_r, self._z, self._point, self._jacp
        along = min(max(float(z @ (p_c - p_r)), 0.0), self.length)
        np.add(p_r, along * z, out=point)
        mujoco.mj_jac(self.model, self.data, jacp, None, point, self.body)
        lateral = self._eye - z[:, None] * z  # I − z zᵀ
        velocity = jacp @ self._qvel
        self.force = -lateral @ (tissue.stiffness * (point - p_c) + tissue.damping * (velocity - v_c))
        self._qfrc += jacp.T @ self.force
