"""The experiments by name: each is one file defining ``EXPERIMENT``, registered in :data:`EXPERIMENTS` below."""

from rcmqp.app.backend_choice import check_holds_gravity
from rcmqp.app.experiments import (
    energy_release,
    energy_tank,
    flange_push,
    hand_guide,
    insertion,
    moving_trocar,
    nullspace_push,
    platform,
    spiral,
    table,
)
from rcmqp.app.experiments.base import BackendChoice, Experiment, Setup
from rcmqp.app.experiments.common import (
    CASE_ALPHA,
    FR3_JOINTS,
    PAPER_TABLE_I,
    BodyPush,
    Pulses,
    PushPull,
    Realism,
    base_scenario,
    case_scenario,
    paper_speed_turns,
    simulate_case,
)

EXPERIMENTS: dict[str, Experiment] = {m.EXPERIMENT.name: m.EXPERIMENT for m in (
    spiral, insertion, moving_trocar, flange_push, nullspace_push, hand_guide, platform, table, energy_tank,
    energy_release)}
"""Every experiment by name (``rcmqp run NAME``; ``rcmqp table`` runs "table")."""

__all__ = [
    "CASE_ALPHA",
    "EXPERIMENTS",
    "FR3_JOINTS",
    "PAPER_TABLE_I",
    "BackendChoice",
    "BodyPush",
    "Experiment",
    "Pulses",
    "PushPull",
    "Realism",
    "Setup",
    "base_scenario",
    "case_scenario",
    "check_holds_gravity",
    "paper_speed_turns",
    "simulate_case",
]
