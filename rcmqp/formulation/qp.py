"""A step's :class:`Problem` and limit data as the step QP in x = [τ; p; m], written once in ``ops``: numpy
per step, casadi when traced into the compiled QP (the form and the stages: docs/backends.md)."""

from __future__ import annotations

from functools import cache
from typing import Any, NamedTuple

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.limits.step import BIG, StepLimits


class QP(NamedTuple):
    """min ½ xᵀHx + gᵀx s.t. A x = b, l ≤ C x ≤ u, lb ≤ x ≤ ub in ``stage``; x = [τ (n); p (r); m (r)], s = p − m
    the task rows' violations (equality rows, then inequality rows); C's first n rows are the joint rows; scale:
    per task row 1 + |its target| (equalities) or 1 + |its nearer bound| (inequalities)."""

    H: Any
    g: Any
    A: Any
    b: Any
    C: Any
    l: Any
    u: Any
    lb: Any
    ub: Any
    scale: Any
    stage: str = "weighted"

    @property
    def n(self) -> int:
        """The number of torques (x's first entries)."""
        return self.H.shape[0] - 2 * self.scale.shape[0]


def bound_rows(ops, jacobian: Any, bias: Any, lower: Any, upper: Any, minv: Any, minv_h: Any) -> tuple[Any, Any, Any]:
    """(A, l, u) of inequality rows lower ≤ J q̈ + b ≤ upper in τ (infinite bounds become ±BIG)."""
    shift = jacobian @ minv_h - bias
    return jacobian @ minv, ops.maximum(lower + shift, -BIG), ops.minimum(upper + shift, BIG)


def scaled_violation(ops, value: Any, lower: Any, upper: Any) -> Any:
    """Largest violation of lower ≤ value ≤ upper, each row scaled by 1 + its smaller bound's magnitude
    (≤ 0: all hold)."""
    scale = 1.0 + ops.minimum(ops.abs(lower), ops.abs(upper))
    return ops.max_entry(ops.maximum(lower - value, value - upper) / scale)


def level_pattern(problem: Problem) -> tuple[tuple[int, int], ...]:
    """(equality rows, inequality rows) of each level, in priority order."""
    return tuple((lv.size, 0 if lv.bounds is None else lv.bounds.jacobian.shape[0]) for lv in problem.levels)


def level_slack(pattern: tuple[tuple[int, int], ...]) -> list[np.ndarray]:
    """Per level the indices of its rows in s (its equality rows, then its inequality rows)."""
    out, e0, i0 = [], 0, sum(e for e, _ in pattern)
    for e, i in pattern:
        out.append(np.concatenate([np.arange(e0, e0 + e), np.arange(i0, i0 + i)]).astype(int))
        e0, i0 = e0 + e, i0 + i
    return out


def task_groups(levels: list) -> list[tuple[str, np.ndarray]]:
    """(task name, its rows' indices in s) in priority order: each level's equality tasks, then its bounds."""
    slack = level_slack(tuple((lv.size, sum(sl.stop - sl.start for sl in lv.bound_slices)) for lv in levels))
    return [(name, rows[start + sl.start:start + sl.stop]) for lv, rows in zip(levels, slack, strict=True)
            for names, slices, start in ((lv.task_names, lv.slices, 0), (lv.bound_names, lv.bound_slices, lv.size))
            for name, sl in zip(names, slices, strict=True)]


def relaxed_names(groups: list[tuple[str, np.ndarray]], violated) -> list[str]:
    """The names of the groups flagged in ``violated`` (one flag per group), each once, by priority."""
    return list(dict.fromkeys(name for (name, _), flag in zip(groups, violated, strict=True) if flag))


def stage_slack(pattern: tuple[tuple[int, int], ...], settings, stage: str, fixed: dict[int, np.ndarray] | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lb, ub, g, diag H) of the slacks [p; m] in ``stage`` (hard, weighted, level:<i>, fixed, relaxed; ``settings``
    a QPSettings); ``fixed`` maps a level to the violation its rows are held at (stages level:<i> and fixed).
    Read-only arrays, shared by the calls of a stage that holds no level fixed."""
    s, held = settings, stage == "fixed" or stage.startswith("level:")
    key = (pattern, stage, s.level_l1, s.level_l2, s.level_ratio, s.relaxed_l1, s.relaxed_l2, s.cascade_reg)
    cached = None if held else _STAGE_SLACK.get(key)
    if cached is None:
        cached = _stage_slack(pattern, s, stage, fixed)
        for a in cached:
            a.setflags(write=False)
        if not held:
            _STAGE_SLACK[key] = cached
    return cached


_STAGE_SLACK: dict[tuple, tuple] = {}


def _stage_slack(pattern: tuple[tuple[int, int], ...], settings, stage: str, fixed: dict[int, np.ndarray] | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    s, k, slack, fixed = settings, len(pattern), level_slack(pattern), fixed or {}
    r = sum(e + i for e, i in pattern)
    lo, hi, w1, w2 = np.zeros(2 * r), np.zeros(2 * r), np.zeros(2 * r), np.zeros(2 * r)

    def level(i: int, upper: float, l1: float, l2: float, held: bool = False) -> None:
        p, m = slack[i], r + slack[i]
        if held:
            if i not in fixed or np.shape(fixed[i]) != p.shape:
                raise InvalidInputError(f"QP stage: level {i} needs its fixed violation ({p.size} rows)")
            lo[p] = hi[p] = np.maximum(fixed[i], 0.0)
            lo[m] = hi[m] = np.maximum(-fixed[i], 0.0)
        else:
            hi[p] = hi[m] = upper
        w1[p] = w1[m] = l1
        w2[p] = w2[m] = l2

    if stage in ("hard", "fixed"):
        for i in range(k):
            level(i, 0.0, 0.0, 1.0, held=stage == "fixed")
    elif stage == "weighted":
        level(0, 0.0, 0.0, 1.0)
        for i in range(1, k):
            level(i, BIG, *s.level_weights(i))
    elif stage.startswith("level:"):
        j = int(stage[len("level:"):])
        for i in range(k):
            level(i, *((0.0, 0.0, 1.0) if i < j else (BIG, 0.0, 1.0) if i == j else (BIG, 0.0, s.cascade_reg)),
                  held=i < j)
    elif stage == "relaxed":
        level(0, BIG, s.relaxed_l1, s.relaxed_l2)
        for i in range(1, k):
            level(i, BIG, 0.0, s.level_weights(i)[1])  # quadratic only: moderate magnitudes for ALM/ADMM
    else:
        raise InvalidInputError(f"unknown QP stage {stage!r}; stages: hard, weighted, level:<i>, fixed, relaxed")
    return lo, hi, w1, w2


def qp_data(ops, problem: Problem, limits: StepLimits, settings) -> QP:
    """The step QP of ``problem`` in its weighted stage (``settings`` a QPSettings): the task rows in τ, the
    joint rows M⁻¹ τ within the bounds of ``limits`` shifted by M⁻¹ h, the torque box, and the slacks."""
    n, minv = problem.q.shape[0], problem.Minv
    minv_h = minv @ problem.h
    eq = [(lv.jacobian @ minv, lv.target + lv.jacobian @ minv_h) for lv in problem.levels if lv.size]  # J q̈ = r in τ
    ineq = [bound_rows(ops, bd.jacobian, bd.bias, bd.lower, bd.upper, minv, minv_h)
            for bd in (lv.bounds for lv in problem.levels) if bd is not None]
    pattern = level_pattern(problem)
    m_eq, m_in = sum(e for e, _ in pattern), sum(i for _, i in pattern)
    lo_s, hi_s, w1, w2 = stage_slack(pattern, settings, "weighted")
    s_eq, s_in, z_tau, w_rows = _slack_blocks(n, m_eq, m_in, w2.tobytes())
    z = np.zeros
    a_eq = ops.vstack([a for a, _ in eq]) if eq else z((0, n))
    a_in = ops.vstack([a for a, _, _ in ineq]) if ineq else z((0, n))
    b = ops.concat([b for _, b in eq]) if eq else z(0)
    in_lo = ops.concat([lo for _, lo, _ in ineq]) if ineq else z(0)
    in_hi = ops.concat([hi for _, _, hi in ineq]) if ineq else z(0)
    joint = ops.hstack([minv, z_tau])
    A = ops.hstack([a_eq, s_eq])
    C = ops.vstack([joint, ops.hstack([a_in, s_in])])
    H = ops.vstack([joint, w_rows])
    free = problem.tau0 + problem.h if settings.null_space_compensation else problem.tau0  # as the closed form's q̈_0
    g = ops.concat([-(minv @ free), w1])
    row_lo = ops.minimum(ops.maximum(limits.acc_lo + minv_h, -BIG), BIG)
    row_hi = ops.minimum(ops.maximum(limits.acc_hi + minv_h, -BIG), BIG)
    scale = ops.concat([1.0 + ops.abs(b), 1.0 + ops.minimum(ops.abs(in_lo), ops.abs(in_hi))])
    return QP(H, g, A, b, C, ops.concat([row_lo, in_lo]), ops.concat([row_hi, in_hi]),
              ops.concat([limits.tau_lo, lo_s]), ops.concat([limits.tau_hi, hi_s]), scale)


def stage_qp(qp: QP, pattern: tuple[tuple[int, int], ...], settings, stage: str,
             fixed: dict[int, np.ndarray] | None = None, out: QP | None = None) -> QP:
    """The numpy ``qp`` of :func:`qp_data` in ``stage`` (:func:`stage_slack`; a cascade level's torque cost times
    ``settings.cascade_reg``), in ``out``'s arrays if given, else new ones; ``qp`` itself if already in ``stage``."""
    if stage == qp.stage and not fixed:
        return qp
    lo, hi, w1, w2 = stage_slack(pattern, settings, stage, fixed)
    n, cost = qp.n, settings.cascade_reg if stage.startswith("level:") else 1.0
    if out is None or out.H.shape != qp.H.shape:
        out = qp._replace(H=qp.H.copy(), g=np.empty_like(qp.g), lb=np.empty_like(qp.lb), ub=np.empty_like(qp.ub))
    np.multiply(qp.H[:n, :n], cost, out=out.H[:n, :n])  # the rest of H: zeros and the slack diagonal
    np.fill_diagonal(out.H[n:, n:], w2)
    np.multiply(qp.g[:n], cost, out=out.g[:n])
    out.g[n:], out.lb[:n], out.lb[n:], out.ub[:n], out.ub[n:] = w1, qp.lb[:n], lo, qp.ub[:n], hi
    return qp._replace(H=out.H, g=out.g, lb=out.lb, ub=out.ub, stage=stage)


@cache
def _slack_blocks(n: int, m_eq: int, m_in: int, w2: bytes) -> tuple[np.ndarray, ...]:
    """The constant blocks of x = [τ; p; m]: the slack columns of the equality and inequality rows
    (s = p − m enters as −s), the zero slack columns of the joint rows, and H's slack rows [0, diag(w2)]."""
    r, z, eye_eq, eye_in = m_eq + m_in, np.zeros, np.eye(m_eq), np.eye(m_in)
    s_eq = np.hstack([-eye_eq, z((m_eq, m_in)), eye_eq, z((m_eq, m_in))])
    s_in = np.hstack([z((m_in, m_eq)), -eye_in, z((m_in, m_eq)), eye_in])
    return s_eq, s_in, z((n, 2 * r)), np.hstack([z((2 * r, n)), np.diag(np.frombuffer(w2))])
