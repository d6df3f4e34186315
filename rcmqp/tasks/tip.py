"""Tool-tip position tracking of a reference trajectory."""

from __future__ import annotations

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks.base import RowTask, TaskRows, gains
from rcmqp.tasks.rcm import PointTrajectory


class TipTracking(RowTask):
    """Tracks p_d(t) with the tip frame's origin: e = x_d − x, pd_force = K_D ė + K_P e.

    reference: callable t -> (p_d, ṗ_d, p̈_d); kp [N/m], kd [N s/m] (default 2·sqrt(kp)).
    """

    size = 3

    def __init__(
        self,
        reference: PointTrajectory,
        kp: float | np.ndarray = 1000.0,
        kd: float | np.ndarray | None = None,
        frame: str = "tool_tip",
        name: str = "tip",
    ) -> None:
        if not callable(reference):
            raise InvalidInputError(f"{name}: reference must be callable t -> (p, v, a)")
        self.name = name
        self.reference = reference
        self.kp, self.kd = gains(name, kp, kd, 3)
        self.frame = frame
        self._fid = -1

    def bind(self, terms: ModelTerms) -> None:
        self._fid = terms.require(self.frame)

    def rows(self, terms: ModelTerms) -> TaskRows:
        f = terms.frame(self._fid)
        p_d, v_d, a_d = self.reference(terms.t)
        error = f.position - p_d
        error_rate = f.velocity[:3] - v_d
        pd = -(self.kd * error_rate + self.kp * error)
        return TaskRows(f.jacobian[:3], f.drift[:3], np.asarray(a_d, dtype=float), pd, error, error_rate)
