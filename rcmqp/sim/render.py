"""Offscreen MP4 video of a run: the logged states replayed from a named camera with an overlay of time, tip
error and RCM residual (headless: OSMesa or EGL, see :func:`rcmqp.sim.gl.default_gl_backend`)."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import mujoco
import numpy as np
from matplotlib import font_manager
from PIL import Image, ImageDraw, ImageFont
from tqdm import tqdm

from rcmqp.exceptions import DisplayError, InvalidInputError
from rcmqp.io import atomic_path
from rcmqp.sim.gl import NO_GL_HINT
from rcmqp.sim.scene import TROCAR_BODY
from rcmqp.tasks.rcm import PointTrajectory

VIDEO_FPS = 30
REFERENCE_MARKER_RGBA = np.array([1.0, 0.8, 0.0, 1.0], dtype=np.float32)
"""Colour of the sphere drawn at the current tip reference point."""


@dataclass(frozen=True)
class VideoSettings:
    """Where and how to record: ``path`` (.mp4), a camera of the scene (``overview``, ``side``,
    ``closeup``), frame size [px] (even numbers, at most 1920×1080), frames per second, shadows
    (slow with software OpenGL)."""

    path: Path
    camera: str = "overview"
    width: int = 960
    height: int = 540
    fps: int = VIDEO_FPS
    shadows: bool = False

    def __post_init__(self) -> None:
        if Path(self.path).suffix.lower() != ".mp4":
            raise InvalidInputError(f"video file must end in .mp4, got {self.path}")
        if self.width % 2 or self.height % 2 or not (16 <= self.width <= 1920 and 16 <= self.height <= 1080):
            raise InvalidInputError(
                f"video size must be even, between 16 and 1920×1080, got {self.width}×{self.height}")
        if not self.fps > 0:
            raise InvalidInputError(f"video fps must be positive, got {self.fps}")

    def with_suffix(self, name: str) -> VideoSettings:
        """The same settings writing ``<stem>_<name>.mp4`` (one video per case of an experiment)."""
        path = Path(self.path)
        return replace(self, path=path.with_name(f"{path.stem}_{name}{path.suffix}"))


def add_marker(scene: mujoco.MjvScene, position: np.ndarray, rgba: np.ndarray, radius: float = 0.004) -> None:
    """Append a sphere (not part of the model) to a visual scene, if it has room."""
    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([radius, 0.0, 0.0]),
                        np.asarray(position, dtype=float), np.eye(3).ravel(), rgba)
    scene.ngeom += 1


def frame_steps(t: np.ndarray, fps: float) -> np.ndarray:
    """Indices of the logged samples nearest to the frame times t0, t0 + 1/fps, ... up to the last."""
    if len(t) == 1:
        return np.zeros(1, dtype=int)
    frames = t[0] + np.arange(0.0, t[-1] - t[0] + 1e-12, 1.0 / fps)
    after = np.clip(np.searchsorted(t, frames), 1, len(t) - 1)
    before = after - 1
    return np.where(np.abs(t[before] - frames) <= np.abs(t[after] - frames), before, after)


def overlay_lines(arrays: dict[str, np.ndarray], k: int) -> list[str]:
    """The overlay text at sample k: time, tip error and RCM residual (Euclidean norms in mm, 3 digits)."""
    tip, rcm = (np.format_float_positional(np.linalg.norm(arrays[key][k]) * 1e3, precision=3, fractional=False,
                                           trim="-") for key in ("tip_error", "rcm_residual"))
    return [f"t = {arrays['t'][k]:6.2f} s", f"tip error    {tip} mm", f"RCM residual {rcm} mm"]


class FrameRenderer:
    """Offscreen frames of ``model`` from one named camera; close it (or use ``with``) to free the
    OpenGL context."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int, camera: str, shadows: bool = False) -> None:
        names = [model.camera(i).name for i in range(model.ncam)]
        if camera not in names:
            raise InvalidInputError(f"unknown camera {camera!r}; the scene has: {', '.join(names) or 'none'}")
        limit = (model.vis.global_.offwidth, model.vis.global_.offheight)
        if width > limit[0] or height > limit[1]:
            raise InvalidInputError(f"frame {width}×{height} is larger than the scene's offscreen buffer "
                                    f"{limit[0]}×{limit[1]}")
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except Exception as err:  # the GL backends fail with ImportError, RuntimeError or mujoco.FatalError
            backend = os.environ.get("MUJOCO_GL", "default (GLFW)")
            raise DisplayError(f"cannot create an OpenGL context (MUJOCO_GL={backend}): {err}; {NO_GL_HINT}") from err
        self.model = model
        self.data = mujoco.MjData(model)
        self.camera = camera
        self.shadows = shadows
        self._mocap = model.body(TROCAR_BODY).mocapid[0]
        self._font = ImageFont.truetype(font_manager.findfont("DejaVu Sans Mono"), size=max(12, height // 30))

    def frame(self, q: np.ndarray, trocar: np.ndarray, reference: np.ndarray | None = None,
              lines: list[str] | None = None) -> np.ndarray:
        """RGB image (height, width, 3) of the arm at ``q`` [rad] with the trocar at ``trocar`` [m],
        a marker at the current ``reference`` tip point and the text ``lines`` in the top-left."""
        self.data.qpos[:] = q
        self.data.mocap_pos[self._mocap] = trocar
        mujoco.mj_forward(self.model, self.data)
        self._renderer.update_scene(self.data, camera=self.camera)
        scene = self._renderer.scene
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        if reference is not None:
            add_marker(scene, reference, REFERENCE_MARKER_RGBA)
        pixels = self._renderer.render()
        if not lines:
            return pixels
        image = Image.fromarray(pixels)
        draw = ImageDraw.Draw(image)
        step = int(self._font.size * 1.3)
        box = (8, 8, 16 + int(self._font.size * 0.62 * max(len(s) for s in lines)), 14 + step * len(lines))
        draw.rectangle(box, fill=(0, 0, 0))
        for i, text in enumerate(lines):
            draw.text((12, 10 + step * i), text, fill=(255, 255, 255), font=self._font)
        return np.asarray(image)

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def render_video(model: mujoco.MjModel, arrays: dict[str, np.ndarray], settings: VideoSettings,
                 reference: PointTrajectory | None = None, title: str = "", progress: bool = True) -> Path:
    """Replay a run's log (``t``, ``q``, ``trocar``, ``tip_error``, ``rcm_residual``) in ``model`` as a video, a
    marker on the ``reference`` tip point (t -> (p, v, a)), ``title`` heading the overlay; returns the path."""
    import imageio_ffmpeg

    if len(arrays["t"]) == 0:
        raise InvalidInputError("the run has no recorded steps to render")
    path = Path(settings.path)
    steps = frame_steps(arrays["t"], settings.fps)
    with (FrameRenderer(model, settings.width, settings.height, settings.camera, settings.shadows) as renderer,
          atomic_path(path) as partial):  # an interrupted render leaves no unplayable file at ``path``
        writer = imageio_ffmpeg.write_frames(str(partial), (settings.width, settings.height), fps=settings.fps,
                                             codec="libx264", pix_fmt_out="yuv420p", quality=7, macro_block_size=2,
                                             output_params=["-f", "mp4"])
        writer.send(None)
        try:
            for k in tqdm(steps, disable=not progress, unit="frame", desc=f"video {path.name}"):
                lines = ([title] if title else []) + overlay_lines(arrays, int(k))
                t = float(arrays["t"][k])
                marker = None if reference is None else reference(t)[0]
                writer.send(renderer.frame(arrays["q"][k], arrays["trocar"][k], marker, lines))
        finally:
            writer.close()
    return path
