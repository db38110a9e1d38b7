"""Offscreen rendering of task scenes and recorded episodes (EGL, else OSMesa).

Light settings by default (shadows and reflections off, no multisampling, small frames): on CPU
(llvmpipe) a frame then costs ~2 ms instead of ~50 ms (DESIGN.md §8).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def ensure_gl() -> None:
    """Pick a headless GL backend (EGL unless MUJOCO_GL is set). MuJoCo reads ``MUJOCO_GL`` when
    it is first imported; if it was imported earlier with the windowed default (GLFW, which
    fails without a display), switch its context class to the requested headless one."""
    import sys

    os.environ.setdefault("MUJOCO_GL", "egl")
    want = os.environ["MUJOCO_GL"].lower()
    if want == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if "mujoco" not in sys.modules or want not in ("egl", "osmesa"):
        return
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:
        return
    current = getattr(gl_context, "GLContext", None)
    if current is not None and current.__module__.startswith(f"mujoco.{want}"):
        return
    if want == "egl":
        from mujoco.egl import GLContext
    else:
        from mujoco.osmesa import GLContext
    gl_context.GLContext = GLContext


@dataclass
class CameraSpec:
    """A free camera looking at ``lookat`` [m] from ``distance`` [m], ``azimuth``/``elevation``
    [deg] (MuJoCo's convention)."""

    lookat: tuple[float, float, float] = (0.0, 0.0, 0.1)
    distance: float = 0.5
    azimuth: float = 135.0
    elevation: float = -25.0


class SceneRenderer:
    """Renders one MuJoCo model/data pair; reuse it for every frame of an episode."""

    def __init__(
        self, model, width: int = 320, height: int = 240, camera: CameraSpec | None = None
    ):
        ensure_gl()
        import mujoco

        self._mj = mujoco
        width = min(width, int(model.vis.global_.offwidth))
        height = min(height, int(model.vis.global_.offheight))
        try:
            self._r = mujoco.Renderer(model, height=height, width=width)
        except Exception as e:  # no usable GL
            if os.environ.get("MUJOCO_GL") == "egl":
                raise RuntimeError(
                    f"offscreen rendering failed with EGL ({e}); try MUJOCO_GL=osmesa "
                    "(apt-get install libosmesa6)"
                ) from e
            raise
        self._scene_opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        cam = camera or CameraSpec()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._cam.lookat[:] = cam.lookat
        self._cam.distance = cam.distance
        self._cam.azimuth = cam.azimuth
        self._cam.elevation = cam.elevation
        # Light rendering: no shadows, no reflections.
        self._flags = mujoco.mjtRndFlag

    def render(self, data) -> np.ndarray:
        """RGB frame ``(H, W, 3)`` uint8 of the current state."""
        r = self._r
        r.update_scene(data, camera=self._cam, scene_option=self._scene_opt)
        r.scene.flags[self._flags.mjRND_SHADOW] = 0
        r.scene.flags[self._flags.mjRND_REFLECTION] = 0
        return r.render().copy()

    def close(self) -> None:
        self._r.close()


def save_image(frame: np.ndarray, path: str | Path) -> None:
    from PIL import Image

    Image.fromarray(frame).save(str(path))


def save_clip(frames: list[np.ndarray], path: str | Path, fps: float = 25.0) -> None:
    """Write frames as ``.gif`` or ``.mp4`` (by suffix)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        from PIL import Image

        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(
            str(path), save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0
        )
    elif suffix == ".mp4":
        import imageio.v2 as imageio

        try:
            writer = imageio.get_writer(str(path), fps=fps, macro_block_size=1)
        except ValueError as e:  # no ffmpeg/pyav backend installed
            raise RuntimeError(
                f"cannot write {path.name}: imageio has no video backend "
                "(pip install imageio-ffmpeg, or write a .gif)"
            ) from e
        with writer as w:
            for f in frames:
                w.append_data(f)
    else:
        raise ValueError(f"unsupported clip format {suffix!r}; use .gif or .mp4")
