"""Offscreen video (headless through OSMesa or EGL) and the viewer's error without a display."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rcmqp.cli.main import main
from rcmqp.exceptions import InvalidInputError
from rcmqp.model.robot import RobotModel
from rcmqp.sim.render import FrameRenderer, VideoSettings, frame_steps, overlay_lines
from rcmqp.sim.scene import build_scene

ROOT = Path(__file__).resolve().parents[1]
PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos="0 0 1"/><geom size="0.1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
with mujoco.Renderer(m, 32, 32) as r:
    r.update_scene(d)
    assert r.render().max() > 0, "blank image"
"""
FRAMES = """
import sys
import numpy as np
from rcmqp.model.robot import PANDA_READY_Q, RobotModel
from rcmqp.sim.render import FrameRenderer
from rcmqp.sim.scene import build_scene
robot = RobotModel.panda()
with FrameRenderer(build_scene(robot), 320, 240, "overview") as renderer:
    trocar = np.array([0.3, 0.0, 0.3])
    moved = PANDA_READY_Q + np.array([0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.save(sys.argv[1], np.stack([renderer.frame(PANDA_READY_Q, trocar), renderer.frame(moved, trocar)]))
"""


def _headless_env(backend: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(MUJOCO_GL=backend, PYTHONPATH=str(ROOT))
    return env


@pytest.fixture(scope="module")
def gl_backend() -> str:
    """The first headless OpenGL backend that renders here (each tried in a fresh process, as
    MuJoCo reads MUJOCO_GL once at import)."""
    errors = []
    for backend in ("osmesa", "egl"):
        probe = subprocess.run([sys.executable, "-c", PROBE], env=_headless_env(backend), capture_output=True,
                               text=True, timeout=120)
        if probe.returncode == 0:
            return backend
        errors.append(f"{backend}: {probe.stderr.strip().splitlines()[-1] if probe.stderr.strip() else 'failed'}")
    pytest.skip("no headless OpenGL backend works (install libosmesa6 or libegl1): " + "; ".join(errors))


def _not_blank(frame: np.ndarray) -> bool:
    return frame.std() > 20 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 100


def test_frames_headless_show_the_arm_moving(gl_backend, tmp_path):
    out = tmp_path / "frames.npy"
    done = subprocess.run([sys.executable, "-c", FRAMES, str(out)], env=_headless_env(gl_backend),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    first, moved = np.load(out)
    assert first.shape == (240, 320, 3) and first.dtype == np.uint8
    assert _not_blank(first) and _not_blank(moved)
    changed = np.any(first != moved, axis=2).mean()
    assert changed > 0.02, changed  # 0.4 rad on joint 1 swings the whole arm


def test_run_writes_a_30_fps_video_headless(gl_backend, tmp_path):
    import imageio_ffmpeg

    video = tmp_path / "run.mp4"
    command = [sys.executable, "-m", "rcmqp", "run", "spiral", "--duration", "1", "--turns", "1",
               "--trocar-offset", "0.004", "--out", str(tmp_path / "run"), "--video", str(video),
               "--camera", "closeup", "--no-progress"]
    done = subprocess.run(command, env=_headless_env(gl_backend), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    width, height = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader]
    assert (width, height, meta["fps"]) == (960, 540, 30.0)
    assert len(frames) == 30  # 1 s at 30 fps: t = 0, 1/30, ..., 29/30
    assert all(_not_blank(f) for f in frames)
    below_overlay = slice(140, None)
    half_turn = frames[len(frames) // 2]
    changed = np.any(np.abs(frames[0][below_overlay].astype(int) - half_turn[below_overlay]) > 30, axis=2).sum()
    # half a turn of the spiral moves the tip 4 cm: the ~10 px wide shaft sweeps about 2,300 pixels
    assert changed > 1000, changed


def test_video_settings_and_camera_are_checked(robot: RobotModel, tmp_path):
    with pytest.raises(InvalidInputError, match="mp4"):
        VideoSettings(tmp_path / "v.avi")
    with pytest.raises(InvalidInputError, match="even"):
        VideoSettings(tmp_path / "v.mp4", width=961)
    with pytest.raises(InvalidInputError, match="overview"):
        FrameRenderer(build_scene(robot), 64, 64, "nowhere")
    with pytest.raises(InvalidInputError, match="offscreen buffer"):
        FrameRenderer(build_scene(robot), 1920, 1200, "overview")
    assert VideoSettings(tmp_path / "v.mp4").with_suffix("a").path == tmp_path / "v_a.mp4"


def test_frame_steps_sample_the_log_at_the_frame_rate():
    t = np.arange(1000) * 1e-3
    steps = frame_steps(t, 30)
    assert len(steps) == 30
    np.testing.assert_allclose(t[steps], np.arange(30) / 30, atol=5e-4)


def test_viewer_without_display_fails_clearly(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code = main(["run", "spiral", "--duration", "0.1", "--viewer", "--out", str(tmp_path), "--no-progress"])
    assert code == 2
    assert "--viewer needs a display" in capsys.readouterr().err


def test_video_without_gl_fails_clearly(tmp_path):
    command = [sys.executable, "-m", "rcmqp", "run", "spiral", "--duration", "0.05", "--out", str(tmp_path),
               "--video", str(tmp_path / "v.mp4"), "--no-progress"]
    done = subprocess.run(command, env=_headless_env("glfw"), capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert "cannot create an OpenGL context (MUJOCO_GL=glfw)" in done.stderr and "libosmesa6" in done.stderr
    assert (tmp_path / "metrics.json").is_file()  # the run's results are written before the video


def test_overlay_text_uses_readable_units():
    arrays = {"t": np.array([1.5]), "tip_error": np.array([[3e-3, 4e-3, 0.0]]), "rcm_residual": np.array([[3e-8, 0.0]])}
    assert overlay_lines(arrays, 0) == ["t =   1.50 s", "tip error    5 mm", "RCM residual 0.00003 mm"]


def test_viewer_runs_live_on_a_virtual_display(tmp_path):
    """Under Xvfb (if installed) the passive viewer opens, follows the run and closes."""
    import shutil

    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb): no display to open the viewer on")
    display = f":{os.getpid() % 400 + 100}"
    server = subprocess.Popen(["Xvfb", display, "-screen", "0", "640x480x24"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        socket = Path(f"/tmp/.X11-unix/X{display[1:]}")
        for _ in range(100):  # wait for the server to listen (at most 10 s)
            if socket.exists():
                break
            time.sleep(0.1)
        env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
        env.update(DISPLAY=display, PYTHONPATH=str(ROOT))
        command = [sys.executable, "-m", "rcmqp", "run", "spiral", "--duration", "1", "--turns", "1", "--viewer",
                   "--out", str(tmp_path), "--no-progress"]
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "metrics.json").is_file()


def test_an_interrupted_video_leaves_no_file(robot: RobotModel, tmp_path, monkeypatch):
    """Ctrl-C while the frames render (minutes in software): no truncated, unplayable .mp4 is left at the path
    (the frames are stand-ins: what is tested is the file, not the rendering, so no OpenGL is needed)."""
    from rcmqp.model.robot import PANDA_READY_Q
    from rcmqp.sim import render

    n, frames = 100, []

    class Frames:  # FrameRenderer's interface, grey frames, Ctrl-C at the 20th of the first video
        def __init__(self, model, width, height, *args) -> None:
            self.image = np.full((height, width, 3), 128, dtype=np.uint8)

        def __enter__(self):
            return self

        def __exit__(self, *exc) -> None:
            pass

        def frame(self, *args) -> np.ndarray:
            frames.append(None)
            if len(frames) == 20:
                raise KeyboardInterrupt
            return self.image

    monkeypatch.setattr(render, "FrameRenderer", Frames)
    arrays = {"t": np.arange(n) * 1e-2, "q": np.tile(PANDA_READY_Q, (n, 1)), "trocar": np.zeros((n, 3)),
              "tip_error": np.zeros((n, 3)), "rcm_residual": np.zeros((n, 2))}
    settings = VideoSettings(tmp_path / "v.mp4", width=320, height=240)
    with pytest.raises(KeyboardInterrupt):
        render.render_video(build_scene(robot), arrays, settings, progress=False)
    assert list(tmp_path.iterdir()) == []
    assert render.render_video(build_scene(robot), arrays, settings, progress=False).is_file()  # whole, it is written
    assert [p.name for p in tmp_path.iterdir()] == ["v.mp4"] and len(frames) > 20
