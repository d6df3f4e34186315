"""How a person follows a simulated run: live in MuJoCo's viewer, and/or as a video written after it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.sim.render import VideoSettings, render_video
from rcmqp.sim.scene import build_scene
from rcmqp.sim.simulation import Simulation


@dataclass(frozen=True)
class Watch:
    """``viewer``: show the run live (needs a display); ``video``: record it afterwards."""

    viewer: bool = False
    video: VideoSettings | None = None

    def for_case(self, name: str) -> Watch:
        """The settings for one of several runs: its own video file ``<stem>_<name>.mp4``."""
        return replace(self, video=self.video.with_suffix(name) if self.video else None)


@contextmanager
def watched(io, simulation: Simulation, scenario: SpiralScenario, watch: Watch | None) -> Iterator:
    """``io`` itself, or wrapped in the live viewer (window open for the ``with`` block)."""
    if watch is None or not watch.viewer:
        yield io
        return
    from rcmqp.sim.viewer import ViewedRobot

    with ViewedRobot(io, simulation, scenario.reference(simulation.robot)) as viewed:
        yield viewed


def record(scenario: SpiralScenario, arrays: dict[str, np.ndarray], watch: Watch | None, title: str = "",
           progress: bool = True) -> Path | None:
    """Write the video of a finished run (if ``watch`` asks for one); returns its path."""
    if watch is None or watch.video is None:
        return None
    robot = scenario.robot()
    model = build_scene(robot, scenario.dt, reference=scenario.reference_points(robot))
    return render_video(model, arrays, watch.video, scenario.reference(robot), title, progress)
