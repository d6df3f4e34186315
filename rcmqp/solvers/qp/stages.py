"""The QP stages of a step as data (per priority mode), the one function that walks them, and the sticky choice."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cache

import numpy as np

STICKY_RETRY = 20
"""A stage skipped after it failed is tried again every this many steps all the same."""


@dataclass(frozen=True)
class Stage:
    """name: the :meth:`~rcmqp.solvers.qp.formulation.QPFormulation.stage` stage; exact: how many
    leading levels it holds exact (sticky if > 0); level: the cascade level it minimises; assume: a
    level above it held exact without being solved first (solved only if this stage fails)."""

    name: str
    exact: int = 0
    level: int | None = None
    assume: int | None = None


@cache
def plan(mode: str, levels: int, hard_first: bool = False) -> tuple[Stage, ...]:
    """The stages of a step with ``levels`` priority levels: weighted: [hard if hard_first], weighted,
    relaxed; cascade: hard, one per level (level 1 first with level 0 assumed exact), fixed, relaxed."""
    hard, relaxed = Stage("hard", exact=levels), Stage("relaxed")
    if mode == "weighted":
        return ((hard,) if hard_first else ()) + (Stage("weighted", exact=1), relaxed)
    per_level = [Stage(f"level:{i}", level=i) for i in range(levels)]
    assumed = [Stage("level:1", level=1, assume=0)] if levels > 1 else []
    return (hard, *assumed, *per_level, Stage("fixed"), relaxed)


class StickyChoice:
    """Stages that failed on a recent step: skipped until an answer shows them feasible again, and
    retried every ``retry`` steps all the same (off: nothing is ever skipped)."""

    def __init__(self, enabled: bool = True, retry: int = STICKY_RETRY) -> None:
        self.enabled, self.retry = enabled, retry
        self._failed: dict[str, int] = {}

    def skips(self, name: str) -> bool:
        """Whether ``name`` is skipped on this step (ask once per step)."""
        if not self.enabled or name not in self._failed:
            return False
        self._failed[name] = (self._failed[name] + 1) % self.retry
        return self._failed[name] != 0

    def failed(self, name: str) -> None:
        self._failed.setdefault(name, 0)

    def cleared(self, name: str) -> None:
        self._failed.pop(name, None)

    def reset(self) -> None:
        self._failed.clear()


@dataclass
class Outcome:
    """The walk's answer ``x`` (None: every stage failed), the stage it came from, and per stage
    tried or skipped its name and reason ("solved", "skipped", "time", "infeasible", ...)."""

    x: np.ndarray | None = None
    stage: Stage | None = None
    log: list[tuple[str, str]] = field(default_factory=list)

    @property
    def out_of_time(self) -> bool:
        return any(reason == "time" for _, reason in self.log)


Attempt = Callable[[Stage, dict, bool], tuple["np.ndarray | None", str]]


def walk(stages: Sequence[Stage], attempt: Attempt, violation: Callable[[np.ndarray, int], np.ndarray],
         nearly_met: Callable[[np.ndarray, int], bool], sticky: StickyChoice) -> Outcome:
    """Run ``stages`` in order until one gives the answer: attempt(stage, held, last) -> (x or None, reason), held
    maps a level to the violation it is held at (None: exact); a cascade level's answer holds its level for the
    next stages; a stage failed or skipped on this step that a later answer nearly meets is feasible again."""
    out, held, levels = Outcome(), {}, sum(s.level is not None and s.assume is None for s in stages)
    provisional: tuple[np.ndarray, Stage] | None = None
    levels_done, skipped, failed = False, [], []
    for i, stage in enumerate(stages):
        if stage.level is not None:
            if levels_done or stage.level in held:
                continue
        elif stage.name == "fixed":
            if len(held) < levels:
                continue
        elif provisional is not None:
            break
        if stage.exact and sticky.skips(stage.name):
            skipped.append(stage)
            out.log.append((stage.name, "skipped"))
            continue
        trial = dict(held) if stage.assume is None else {**held, stage.assume: None}
        x, reason = attempt(stage, trial, i == len(stages) - 1)
        out.log.append((stage.name, reason))
        if x is None:
            if reason != "time" and stage.exact:  # not the budget's doing: this stage and stricter ones stuck
                failed.append(stage)
                for s in stages:
                    if s.exact >= stage.exact:
                        sticky.failed(s.name)
            levels_done = levels_done or (stage.level is not None and stage.assume is None)
            continue
        sticky.cleared(stage.name)
        if stage.level is None:
            out.x, out.stage = x, stage
        else:
            held = {**trial, stage.level: violation(x, stage.level).copy()}
            provisional = (x, stage)
        if _recheck(out, stage, x, skipped, failed, attempt, nearly_met, sticky) or out.x is not None:
            return out
    if out.x is None and provisional is not None:
        out.x, out.stage = provisional
    return out


def _recheck(out: Outcome, stage: Stage, x: np.ndarray, skipped: list[Stage], failed: list[Stage],
             attempt: Attempt, nearly_met: Callable[[np.ndarray, int], bool], sticky: StickyChoice) -> bool:
    """The stages skipped or failed on this step that x (``stage``'s answer) nearly meets are feasible again:
    cleared after a stage holding level 1 exact, run at once after a cascade level (and the skipped ones after
    the relaxed stage); True if one ran and succeeded (docs/backends.md)."""
    now = stage.exact == 0
    candidates = skipped if now and stage.level is None else skipped + failed
    for other in sorted(candidates, key=lambda s: -s.exact):
        if not nearly_met(x, other.exact):
            continue
        (skipped if other in skipped else failed).remove(other)
        if not now:
            sticky.cleared(other.name)
            continue
        x_again, reason = attempt(other, {}, False)
        out.log.append((other.name, reason))
        if x_again is not None:
            sticky.cleared(other.name)
            out.x, out.stage = x_again, other
            return True
    return False
