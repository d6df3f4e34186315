"""Shared fixtures: the FR3-limited Panda with the default tool, and random states inside limits."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
from hypothesis import settings

from rcmqp import RobotModel
from rcmqp.model.terms import ModelTerms

# CI explores the same examples every run (reproducible failures); locally hypothesis explores anew.
settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="session")
def robot() -> RobotModel:
    return RobotModel.panda()


def random_state(robot: RobotModel, rng: np.random.Generator, speed: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """q uniformly inside the joint limits (5 % margin), dq ~ N(0, speed²) [rad/s]."""
    lim = robot.limits
    span = lim.q_max - lim.q_min
    q = lim.q_min + span * rng.uniform(0.05, 0.95, robot.n)
    return q, speed * rng.standard_normal(robot.n)


def tool_points(robot: RobotModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tool reference position, tip position and shaft axis at q."""
    terms = ModelTerms(robot)
    ref, tip = terms.require(robot.ref_frame), terms.require(robot.tip_frame)
    terms.update(q, np.zeros(robot.n), 0.0)
    return terms.frame(ref).position, terms.frame(tip).position, terms.frame(ref).rotation[:, 2]


def pytest_terminal_summary(terminalreporter) -> None:
    """What the franka-sim tests measured (rates, errors, outcomes), when they ran."""
    server = sys.modules.get("tests.franka_server")
    if server is not None and server.SUMMARY:
        terminalreporter.section("rcmqp robot against the franka-sim server")
        for line in server.SUMMARY:
            terminalreporter.write_line(line)

