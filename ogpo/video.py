"""Rollout videos: an offscreen OpenGL backend for MuJoCo, MP4 files and TensorBoard clips of evaluation episodes.

Frames come from the tasks' render envs (`Task.make_render_env`, whose `render()` returns [H, W, 3] uint8), which
`VecEnv(render=True)` builds and `evaluate(..., video=...)` records; this module only encodes what it is given.
MP4s are H.264 through imageio's bundled ffmpeg (`imageio-ffmpeg`); TensorBoard gets an animated GIF (its own
video format), encoded with Pillow.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ogpo import OGPOError

FPS = 20
"""Playback rate of written videos (robomimic's control rate; other suites play at the same rate)."""

_PROBE = """
import mujoco
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
renderer = mujoco.Renderer(model, 16, 16)
renderer.update_scene(mujoco.MjData(model))
assert renderer.render().shape == (16, 16, 3)
"""


MUJOCO_SUITES = ("robomimic", "ogbench", "kitchen", "adroit", "gymnasium")
"""Suites whose render envs draw with MuJoCo's OpenGL renderer (Push-T and the toys draw without OpenGL; a `gym:`
task may be a MuJoCo env)."""


def prepare_rendering(task) -> None:
    """Make sure `task`'s render envs can draw here: choose MuJoCo's GL backend where the suite needs one."""
    if task.make_render_env is None:
        raise OGPOError(f"task {task.name!r} cannot render (its Task has no make_render_env); videos are available "
                        "for the robomimic, OGBench, Kitchen, Adroit, Push-T, gym: and toy-pointmaze tasks")
    if task.suite in MUJOCO_SUITES:
        select_gl_backend()


def select_gl_backend() -> str:
    """Choose MuJoCo's OpenGL backend before any simulator is imported: `MUJOCO_GL` if set, the default (GLFW) with
    a display, else the first of egl and osmesa that renders in a probe process. Sets `MUJOCO_GL` and
    `PYOPENGL_PLATFORM` (inherited by env workers); raises an OGPOError naming the fix when none works."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return "glfw"
    if "mujoco" in sys.modules:
        raise OGPOError("MuJoCo was imported before a rendering backend was chosen; set MUJOCO_GL=egl (or osmesa) in "
                        "the environment, or choose the backend first with ogpo.video.select_gl_backend()")
    errors = {}
    for backend in ("egl", "osmesa"):
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        probe = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
        if probe.returncode == 0:
            os.environ["MUJOCO_GL"] = os.environ["PYOPENGL_PLATFORM"] = backend
            return backend
        errors[backend] = (probe.stderr.strip().splitlines() or ["no output"])[-1]
    raise OGPOError("no offscreen OpenGL backend renders on this machine (no display; "
                    + "; ".join(f"{b}: {e}" for b, e in errors.items())
                    + "). Install EGL (libegl1 with a GPU driver, or Mesa's libegl-mesa0) or OSMesa (libosmesa6), "
                      "or set MUJOCO_GL to a backend that works")


def video_name(index: int, success: bool, length: int) -> str:
    """`ep003_success_142steps.mp4`: the episode's index in the evaluation, its outcome and step count."""
    return f"ep{index:03d}_{'success' if success else 'failure'}_{length}steps.mp4"


def write_mp4(path: Path, frames: list[np.ndarray], fps: int = FPS) -> Path:
    """Encode frames [H, W, 3] uint8 as an H.264 MP4 (yuv420p, plays in browsers)."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio's writer runs)
    except ModuleNotFoundError as err:
        raise OGPOError(f"writing videos needs imageio and imageio-ffmpeg ({err.name} is missing): "
                        "pip install 'ogpo[video]'") from err
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = imageio.get_writer(path, fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=16,
                                ffmpeg_log_level="error")
    try:
        for frame in frames:
            writer.append_data(np.asarray(frame, dtype=np.uint8))
    finally:
        writer.close()
    return path


def gif_bytes(frames: list[np.ndarray], fps: int = FPS) -> bytes:
    from PIL import Image

    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return buffer.getvalue()


def log_tensorboard_video(writer, tag: str, frames: list[np.ndarray], step: int, fps: int = FPS) -> None:
    """Add an animated clip to a TensorBoard SummaryWriter (shown under Images, as `add_video` does), without the
    moviepy dependency `add_video` needs."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    height, width = np.asarray(frames[0]).shape[:2]
    image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif_bytes(frames, fps))
    writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)


@dataclass
class VideoRequest:
    """Which evaluation episodes to film and where: the first `episodes` (numbered as `VecEnv.film_episodes`
    numbers them) go to `out` as MP4s named by `video_name`, and the first of them to TensorBoard when
    `tensorboard` is (SummaryWriter, tag, step)."""

    out: Path
    episodes: int = 4
    tensorboard: tuple | None = None
    written: list[Path] = field(default_factory=list)
    """The files `save` wrote."""

    def save(self, filmed: list[tuple[int, bool, int, list[np.ndarray]]]) -> None:
        """Write (index, success, length, frames) of the filmed episodes."""
        for index, success, length, frames in sorted(filmed, key=lambda clip: clip[0]):
            if not frames or any(frame is None for frame in frames):
                raise OGPOError("the render env returned no frame from render(); its Task.make_render_env must build "
                                "the env with render_mode='rgb_array'")
            self.written.append(write_mp4(self.out / video_name(index, success, length), frames))
        if self.tensorboard is not None and filmed:
            writer, tag, step = self.tensorboard
            log_tensorboard_video(writer, tag, min(filmed, key=lambda clip: clip[0])[3], step)
