"""A backend whose torque is clipped to the torque bounds afterwards (the naive way to limit)."""

from __future__ import annotations

import numpy as np

from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Backend, BackendWrapper


class Clipped(BackendWrapper):
    """Runs ``inner`` and clips each joint torque (gravity included) to ±tau_max [N m], as a closed form
    on a torque-limited robot does; status "clipped" on the steps it changed."""

    def __init__(self, inner: Backend, tau_max: np.ndarray) -> None:
        super().__init__(inner, "clip")
        self.tau_max = np.asarray(tau_max, dtype=float)

    def adjust(self, tau: np.ndarray, terms: ModelTerms | None) -> np.ndarray:
        clipped = np.clip(tau, -self.tau_max, self.tau_max)
        self._status = "clipped" if np.any(clipped != tau) else None
        return clipped
