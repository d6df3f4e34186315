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
    """Evaluates a :class:`Tissue` on a MuJoCo model each step and adds it to ``qfrc_applied``."""

    def __init__(self, model: mujoco.MjModel, tissue: Tissue, tool_body: int, ref_site: int, length: float) -> None:
        self.model = model
        self.tissue = tissue
        self.body = tool_body
        self.ref_site = ref_site
        self.length = length
        self._jacp = np.zeros((3, model.nv))
        self.force = np.zeros(3)

    def apply(self, data: mujoco.MjData, p_c: np.ndarray, v_c: np.ndarray) -> None:
        """Add the tissue's generalized force for trocar position p_c [m] and velocity v_c [m/s]."""
        if not self.tissue.active:
            self.force = np.zeros(3)
            return
        p_r = data.site_xpos[self.ref_site]
        z = data.site_xmat[self.ref_site].reshape(3, 3)[:, 2]
        along = float(np.clip(z @ (p_c - p_r), 0.0, self.length))
        point = p_r + along * z
        mujoco.mj_jac(self.model, data, self._jacp, None, point, self.body)
        lateral = np.eye(3) - np.outer(z, z)
        velocity = self._jacp @ data.qvel
        self.force = -lateral @ (self.tissue.stiffness * (point - p_c) + self.tissue.damping * (velocity - v_c))
        data.qfrc_applied += self._jacp.T @ self.force
