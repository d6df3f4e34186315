"""Instrument clearance: the minimum distance between two tool shafts stays above d_min (the
formulas: docs/concepts.md, "Task formulas")."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import NUMPY
from rcmqp.limits.viability import viable_acceleration_bounds
from rcmqp.model.terms import FrameState, ModelTerms
from rcmqp.tasks.base import BoundRows, RowTask

PARALLEL = 1e-10
"""Relative |e_A × e_B|² below which the shafts count as parallel (closest point of A clamped)."""

FAR = 1e3
"""Stands for "no upper bound" on the distance [m]."""


def _clamp01(ops, x: Any) -> Any:
    return ops.minimum(ops.maximum(x, 0.0), 1.0)


def closest_parameters(ops, p_a: Any, e_a: Any, p_b: Any, e_b: Any) -> tuple[Any, Any]:
    """Parameters s, u ∈ [0, 1] of the closest points p_a + s e_a, p_b + u e_b of two segments
    (segments of positive length; parallel segments: the closest point of B to A's clamped start
    or end)."""
    r = p_a - p_b
    a, e, b = ops.dot(e_a, e_a), ops.dot(e_b, e_b), ops.dot(e_a, e_b)
    c, f = ops.dot(e_a, r), ops.dot(e_b, r)
    denom = a * e - b * b
    parallel = denom <= PARALLEL * a * e
    s0 = ops.if_else(parallel, 0.0, _clamp01(ops, (b * f - c * e) / ops.if_else(parallel, 1.0, denom)))
    u0 = (b * s0 + f) / e
    s = ops.if_else(u0 < 0.0, _clamp01(ops, -c / a), ops.if_else(u0 > 1.0, _clamp01(ops, (b - c) / a), s0))
    return s, _clamp01(ops, u0)


def segment_distance_rows(ops, a_ref: FrameState, a_tip: FrameState, b_ref: FrameState, b_tip: FrameState,
                          dq: Any) -> tuple[Any, Any, Any, Any]:
    """Distance d [m], its rate ḋ [m/s], Jacobian J_d (1,n) and bias b_d [m/s²] of two shafts
    (see the module docstring)."""
    p_a, p_b = a_ref.position, b_ref.position
    e_a, e_b = a_tip.position - p_a, b_tip.position - p_b
    s, u = closest_parameters(ops, p_a, e_a, p_b, e_b)
    w = p_a + s * e_a - p_b - u * e_b
    dist = ops.norm(w)
    safe = ops.maximum(dist, 1e-12)
    n = w / safe
    jac_a = (1.0 - s) * a_ref.jacobian[:3, :] + s * a_tip.jacobian[:3, :]
    jac_b = (1.0 - u) * b_ref.jacobian[:3, :] + u * b_tip.jacobian[:3, :]
    v_ra, v_ta, v_rb, v_tb = (f.velocity[:3] for f in (a_ref, a_tip, b_ref, b_tip))
    w_m = (1.0 - s) * v_ra + s * v_ta - (1.0 - u) * v_rb - u * v_tb
    de_a, de_b = v_ta - v_ra, v_tb - v_rb
    drift = ((1.0 - s) * a_ref.drift[:3] + s * a_tip.drift[:3]
             - (1.0 - u) * b_ref.drift[:3] - u * b_tip.drift[:3])
    # rates of the interior closest-point parameters, from d/dt (e_Aᵀ w) = d/dt (e_Bᵀ w) = 0
    a, e, b = ops.dot(e_a, e_a), ops.dot(e_b, e_b), ops.dot(e_a, e_b)
    g_a = ops.dot(de_a, w) + ops.dot(e_a, w_m)
    g_b = ops.dot(de_b, w) + ops.dot(e_b, w_m)
    free_s = ops.if_else(s > 0.0, 1.0, 0.0) * ops.if_else(s < 1.0, 1.0, 0.0)
    free_u = ops.if_else(u > 0.0, 1.0, 0.0) * ops.if_else(u < 1.0, 1.0, 0.0)
    det = b * b - a * e
    both = free_s * free_u
    det_safe = ops.if_else(both * ops.abs(det) > PARALLEL * a * e, det, 1.0)
    ds = both * (g_a * e - b * g_b) / det_safe + free_s * (1.0 - free_u) * (-g_a / a)
    du = both * (b * g_a - a * g_b) / det_safe + free_u * (1.0 - free_s) * (g_b / e)
    w_dot = w_m + ds * e_a - du * e_b
    curvature = (ops.dot(w_dot, w_m) - ops.dot(w_dot, n) * ops.dot(n, w_m)) / safe
    jac = n.T @ (jac_a - jac_b)
    bias = ops.dot(n, drift + ds * de_a - du * de_b) + curvature
    rate = ops.dot(n, w_m)
    return dist, rate, jac, bias


class InstrumentClearance(RowTask):
    """Keeps two tool shafts, each a (reference frame, tip frame) pair, at least ``d_min`` [m] apart (one
    bound row); v_max [m/s]: the largest approach speed; brake_acc [m/s²]: the deceleration planned with."""

    size = 0
    bound_size = 1

    def __init__(self, shaft_a: tuple[str, str], shaft_b: tuple[str, str], d_min: float = 0.015,
                 v_max: float = 0.5, brake_acc: float = 1.0, name: str = "clearance") -> None:
        for what, value in (("d_min", d_min), ("v_max", v_max), ("brake_acc", brake_acc)):
            if not (np.isfinite(value) and value > 0):
                raise InvalidInputError(f"{name}: {what} must be positive and finite, got {value}")
        if len(shaft_a) != 2 or len(shaft_b) != 2:
            raise InvalidInputError(f"{name}: each shaft is a (reference frame, tip frame) pair")
        self.name = name
        self.frames = (*shaft_a, *shaft_b)
        self.params = np.array([d_min, v_max, brake_acc], dtype=float)
        """d_min [m], v_max [m/s], brake_acc [m/s²]."""

    def bounds(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any,
               dt: float) -> BoundRows:
        dist, rate, jac, bias = segment_distance_rows(ops, *frames, dq)
        lower, upper = viable_acceleration_bounds(ops, dist, rate, params[0], FAR, params[1], params[2], dt)
        v = ops.vector
        return BoundRows(ops.row(jac), v([bias]), v([lower]), v([upper]), v([dist]), v([rate]))

    def distance(self, terms: ModelTerms) -> float:
        """The shaft-to-shaft distance [m] at ``terms``' state."""
        frames = [terms.frame(i) for i in self.frame_ids]
        return float(segment_distance_rows(NUMPY, *frames, terms.dq)[0])
