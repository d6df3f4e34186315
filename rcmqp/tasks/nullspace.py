"""Null-space joint impedance around the initial configuration."""

from __future__ import annotations

from typing import Any

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks.base import Parameter, Task, gains, pack_parameters


class NullSpaceImpedance(Task):
    """τ_0 = −K_n,D q̇ − K_n,P (q − q_ref), acting in what the higher levels leave free: kp [N m/rad],
    kd [N m s/rad] (default 2·sqrt(kp)), q_ref [rad] (default: the configuration given to :meth:`reset`)."""

    kp = Parameter()
    kd = Parameter()
    q_ref = Parameter()

    def __init__(
        self,
        kp: float | np.ndarray = 5.0,
        kd: float | np.ndarray | None = None,
        q_ref: np.ndarray | None = None,
        name: str = "nullspace",
    ) -> None:
        self.name = name
        self._kp_in, self._kd_in = kp, kd
        self._q_ref_in = q_ref
        pack_parameters(self, kp=np.zeros(0), kd=np.zeros(0), q_ref=np.zeros(0))

    def bind(self, terms: ModelTerms) -> None:
        n = terms.robot.n
        kp, kd = gains(self.name, self._kp_in, self._kd_in, n)
        q_ref = np.zeros(n) if self._q_ref_in is None else \
            terms.robot.check_configuration(self._q_ref_in, f"{self.name}: q_ref")
        pack_parameters(self, kp=kp, kd=kd, q_ref=q_ref)

    def set_gains(self, kp: float | np.ndarray, kd: float | np.ndarray | None = None) -> None:
        """Replace kp [N m/rad] and kd [N m s/rad] (default 2·sqrt(kp)); used from the next step on."""
        self._kp_in, self._kd_in = kp, kd
        if self.q_ref.size:
            self.kp, self.kd = gains(self.name, kp, kd, self.q_ref.size)

    def reset(self, q: np.ndarray) -> None:
        if self._q_ref_in is None:
            self.q_ref = q

    def parameters(self) -> np.ndarray:
        """kp, kd, q_ref as one (3n,) vector."""
        if not self.q_ref.size:
            raise InvalidInputError(f"{self.name}: not bound to a robot")
        return self.params

    def torque(self, q: Any, dq: Any, params: Any) -> Any:
        """τ_0 [N m] at q [rad], q̇ [rad/s] with ``params`` = :meth:`parameters` (numpy or casadi)."""
        n = q.shape[0]
        if params.shape[0] != 3 * n:
            raise InvalidInputError(f"{self.name}: not bound to this robot")
        kp, kd, q_ref = params[:n], params[n:2 * n], params[2 * n:]
        return kp * (q_ref - q) - kd * dq
