"""The wrist camera: intrinsics and mount in the task config, per-episode visual noise, and one
offscreen renderer per process.

The camera is rigid on the ``tool`` body (the wrist side of the F/T sensor, like a real
flange-mounted camera), so it sees the compliant tip deflect under load. It is not part of the
MJCF: its pose is computed from the tool body's pose every frame and written into the rendered
scene's GL camera, so adding it changes nothing in any compiled model or in physics.

Visual noise, drawn once per episode (:func:`draw_camera_noise`), as the paper's real camera
would have it: a calibration error of the mount (the true mount is off the nominal one by a
small translation and rotation, so what the image shows is shifted against what a calibrated
model predicts) and lighting variation (every light's intensity scaled, with a colour tint).
They are drawn from a generator seeded by the episode seed and the case seed, never from the
episode's observation-noise generator, so ``--obs image`` leaves every low-dim stream
bit-identical to ``--obs lowdim``.

Light rendering (DESIGN.md §8): shadows and reflections off, no multisampling (the scene's
``offsamples=0, shadowsize=0``); a 96×96 frame then costs ~1.6 ms on CPU (EGL over llvmpipe).
"""

from __future__ import annotations

import gc
import math
import os
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "CameraNoise",
    "WristCamera",
    "WristCameraConfig",
    "WristRenderer",
    "draw_camera_noise",
    "get_renderer",
    "look_at",
]

_NOISE_TAG = 0x57C4  # separates the camera's noise stream from anything else seeded by the case


@dataclass(frozen=True)
class WristCameraConfig:
    """Intrinsics, mount and visual noise of the wrist camera.

    Attributes:
        width, height: image size [px] (RGB).
        fovy_deg: vertical field of view [deg] (square pixels, principal point at the centre).
        mount_pos_m: camera origin in the ``tool`` body frame [m] (beside the flange).
        look_at_m: point the camera looks at, tool frame [m]; ``None`` = the TCP at rest.
        near_m, far_m: clipping planes [m].
        mount_jitter_pos_m: per-episode calibration error of the mount, σ per axis [m].
        mount_jitter_rot_deg: per-episode calibration error of the mount, σ per axis [deg].
        light_jitter: per-episode light intensity scale ~ U(1 - j, 1 + j), per-channel tint
            ~ U(1 - j/2, 1 + j/2).
    """

    width: int = 96
    height: int = 96
    fovy_deg: float = 70.0
    mount_pos_m: tuple[float, float, float] = (0.0, 0.06, -0.045)
    look_at_m: tuple[float, float, float] | None = None
    near_m: float = 0.01
    far_m: float = 3.0
    mount_jitter_pos_m: float = 0.002
    mount_jitter_rot_deg: float = 1.0
    light_jitter: float = 0.25

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 8 <= v <= 1024:
                raise ValueError(f"camera {name} must be an int in 8..1024 px, got {v!r}")
        if not (math.isfinite(self.fovy_deg) and 5.0 <= self.fovy_deg <= 150.0):
            raise ValueError(f"camera fovy_deg must be in 5..150, got {self.fovy_deg}")
        if not (0 < self.near_m < self.far_m and math.isfinite(self.far_m)):
            raise ValueError(
                f"camera clipping needs 0 < near_m < far_m, got {self.near_m}, {self.far_m}"
            )
        for name in ("mount_pos_m", "look_at_m"):
            v = getattr(self, name)
            if v is None and name == "look_at_m":
                continue
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise ValueError(f"camera {name} must be 3 finite numbers [m], got {v!r}")
        for name in ("mount_jitter_pos_m", "mount_jitter_rot_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"camera {name} must be >= 0, got {v}")
        if not (math.isfinite(self.light_jitter) and 0 <= self.light_jitter < 1):
            raise ValueError(f"camera light_jitter must be in [0, 1), got {self.light_jitter}")

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, 3)

    def to_json(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class CameraNoise:
    """One episode's visual noise: the mount's calibration error ``T_err`` (4, 4) (true mount =
    nominal @ T_err), the light intensity scale and the RGB tint."""

    T_err: np.ndarray
    light_scale: float
    tint: np.ndarray

    def to_json(self) -> dict[str, Any]:
        return {
            "mount_error_pos_m": self.T_err[:3, 3].tolist(),
            "mount_error_rotvec_rad": _log_so3(self.T_err[:3, :3]).tolist(),
            "light_scale": float(self.light_scale),
            "tint": self.tint.tolist(),
        }


def draw_camera_noise(config: WristCameraConfig, seed: int, case_seed: int) -> CameraNoise:
    """The episode's visual noise from (episode seed, case seed): the same pair, the same noise."""
    from crdagger.control.so3 import exp_so3

    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(case_seed) & 0xFFFFFFFF, _NOISE_TAG])
    T = np.eye(4)
    T[:3, 3] = rng.normal(0.0, config.mount_jitter_pos_m, 3)
    T[:3, :3] = exp_so3(rng.normal(0.0, math.radians(config.mount_jitter_rot_deg), 3))
    j = config.light_jitter
    scale = float(rng.uniform(1 - j, 1 + j))
    tint = rng.uniform(1 - j / 2, 1 + j / 2, 3)
    return CameraNoise(T_err=T, light_scale=scale, tint=tint)


def _log_so3(R: np.ndarray) -> np.ndarray:
    from crdagger.control.so3 import log_so3

    return np.asarray(log_so3(R))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``T`` (4, 4) of a camera at ``eye`` looking at ``target`` (MuJoCo's convention: the camera
    looks along its -z, +y is image up)."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    back = eye - target
    n = np.linalg.norm(back)
    if n < 1e-9:
        raise ValueError("camera mount and look-at point coincide")
    z = back / n
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-6:  # looking along the up hint: any perpendicular will do
        x = np.cross((1.0, 0.0, 0.0) if abs(z[0]) < 0.9 else (0.0, 1.0, 0.0), z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack((x, np.cross(z, x), z))
    T[:3, 3] = eye
    return T


class WristRenderer:
    """Offscreen RGB rendering from an arbitrary camera pose.

    One GL context for the process (created on first use; the GL context binds to the thread
    that created it). MuJoCo's render context holds a model's meshes and textures, so it is
    rebuilt when a frame of another model is asked for (a new case compiles a new model).
    """

    def __init__(self):
        from crdagger.sim.render import ensure_gl

        user_chose = "MUJOCO_GL" in os.environ
        ensure_gl()
        try:
            import mujoco
        except Exception as e:  # MuJoCo loads MUJOCO_GL's GL library on import
            raise _no_gl(os.environ["MUJOCO_GL"], f"{type(e).__name__}: {e}") from None

        self._mj = mujoco
        self._gl = _make_gl_context(fallback=not user_chose)
        self._model: Any = None
        self._ctx: Any = None
        self._scene: Any = None
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._free = mujoco.MjvCamera()
        self._buf: np.ndarray | None = None

    def _bind(self, model, width: int, height: int) -> None:
        mj = self._mj
        if model is self._model and self._fits(width, height):
            return
        # The offscreen buffer is sized from the model's visual settings when the context is
        # made; widening them changes nothing in physics.
        g = model.vis.global_
        g.offwidth, g.offheight = max(int(g.offwidth), width), max(int(g.offheight), height)
        self._gl.make_current()
        if self._ctx is not None:
            self._ctx.free()
        self._ctx = mj.MjrContext(model, mj.mjtFontScale.mjFONTSCALE_150)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mj.MjvScene(model, maxgeom=10000)
        self._model = model

    def _fits(self, width: int, height: int) -> bool:
        return (
            self._ctx is not None and width <= self._ctx.offWidth and height <= self._ctx.offHeight
        )

    def render(
        self,
        model,
        data,
        T_world_cam: np.ndarray,
        config: WristCameraConfig,
        light_scale: float = 1.0,
        tint: np.ndarray | None = None,
    ) -> np.ndarray:
        """RGB ``(H, W, 3)`` uint8 of ``data`` seen from ``T_world_cam``."""
        mj = self._mj
        w, h = config.width, config.height
        self._bind(model, w, h)
        self._gl.make_current()
        scn = self._scene
        mj.mjv_updateScene(
            model, data, self._opt, self._pert, self._free, mj.mjtCatBit.mjCAT_ALL, scn
        )
        scn.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
        scn.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        R, p = T_world_cam[:3, :3], T_world_cam[:3, 3]
        top = config.near_m * math.tan(math.radians(config.fovy_deg) / 2)
        for cam in scn.camera:  # both eyes of the (unused) stereo pair
            cam.pos[:] = p
            cam.forward[:] = -R[:, 2]
            cam.up[:] = R[:, 1]
            cam.frustum_near, cam.frustum_far = config.near_m, config.far_m
            cam.frustum_center = 0.0
            cam.frustum_width = top * w / h
            cam.frustum_bottom, cam.frustum_top = -top, top
            cam.orthographic = 0
        scale = np.full(3, light_scale) if tint is None else light_scale * np.asarray(tint)
        for k in range(scn.nlight):
            light = scn.lights[k]
            if light.headlight:  # placed at the free camera by updateScene: move it to ours
                light.pos[:] = p
                light.dir[:] = -R[:, 2]
            light.diffuse[:] = np.clip(np.asarray(light.diffuse) * scale, 0.0, 1.0)
            light.ambient[:] = np.clip(np.asarray(light.ambient) * scale, 0.0, 1.0)
        rect = mj.MjrRect(0, 0, w, h)
        mj.mjr_render(rect, scn, self._ctx)
        if self._buf is None or self._buf.shape != (h, w, 3):
            self._buf = np.empty((h, w, 3), dtype=np.uint8)
        mj.mjr_readPixels(self._buf, None, rect, self._ctx)
        return np.flipud(self._buf).copy()  # GL's rows run bottom-up

    def close(self) -> None:
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None
        self._gl.free()


def _make_gl_context(fallback: bool):
    """A headless GL context of MUJOCO_GL's backend; EGL falls back to OSMesa when MUJOCO_GL
    was not chosen by the user. Failing both says what to set."""
    import mujoco  # noqa: F401  (the backend is picked on import)
    from mujoco.rendering.classic import gl_context

    chosen = os.environ.get("MUJOCO_GL", "egl").lower()
    ctx, first = _try_context(gl_context.GLContext)
    if ctx is not None:
        return ctx
    last = first
    if chosen == "egl" and fallback:
        from mujoco.osmesa import GLContext

        ctx, last = _try_context(GLContext)
        if ctx is not None:
            return ctx
    raise _no_gl(chosen, first if last == first else f"{first}; OSMesa fallback: {last}")


def _no_gl(chosen: str, why: str) -> RuntimeError:
    return RuntimeError(
        f"the wrist camera needs an offscreen OpenGL context and none could be created with "
        f"MUJOCO_GL={chosen} ({why}). Set MUJOCO_GL=egl (a GPU or Mesa's EGL) or "
        "MUJOCO_GL=osmesa (apt-get install libosmesa6), or collect with --obs lowdim"
    )


def _try_context(cls) -> tuple[Any, str]:
    """``(context, "")``, or ``(None, why)`` when ``cls(64, 64)`` fails. A GLContext whose
    ``__init__`` failed is left to the garbage collector, and MuJoCo's OSMesa one then fails again
    in ``__del__`` (no ``_context``), printing "Exception ignored ... Traceback" when its last
    reference goes: let that happen here, with that report silenced, and keep only the message."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _unraisable: None
    try:
        try:
            return cls(64, 64), ""
        except Exception as e:
            why = f"{type(e).__name__}: {e}"
        gc.collect()  # the failed context, if a reference cycle still holds it
    finally:
        sys.unraisablehook = hook
    return None, why


_RENDERER: tuple[int, WristRenderer] | None = None


def get_renderer() -> WristRenderer:
    """The process's renderer, created on first use (a GL context costs tens of ms). A forked
    child makes its own: a GL context does not survive ``fork``."""
    global _RENDERER
    if _RENDERER is None or _RENDERER[0] != os.getpid():
        _RENDERER = (os.getpid(), WristRenderer())
    return _RENDERER[1]


class WristCamera:
    """The wrist camera of one episode: its config, the episode's noise and the tool body."""

    def __init__(self, physics, config: WristCameraConfig, seed: int):
        import mujoco

        self.config = config
        self.noise = draw_camera_noise(config, seed, physics.case.seed)
        self._physics = physics
        model, data = physics.model, physics.data
        self._tool = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "tool")
        if self._tool < 0:
            raise ValueError("the scene has no 'tool' body to mount the wrist camera on")
        if config.look_at_m is None:
            # The TCP at rest, in the tool frame (the tip is compliant: read it before load).
            tcp = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
            R, p = self._tool_pose()
            target = R.T @ (np.asarray(data.site_xpos[tcp]) - p)
        else:
            target = np.asarray(config.look_at_m, dtype=float)
        # Image up = towards the flange (tool +z), so the tool tip is at the image's bottom.
        nominal = look_at(np.asarray(config.mount_pos_m, dtype=float), target, (0.0, 0.0, 1.0))
        self.T_tool_cam = nominal @ self.noise.T_err

    def _tool_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self._physics.data
        return np.asarray(d.xmat[self._tool]).reshape(3, 3), np.asarray(d.xpos[self._tool])

    def pose(self) -> np.ndarray:
        """``T_world_cam`` (4, 4) now (true mount, calibration error included)."""
        R, p = self._tool_pose()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        return T @ self.T_tool_cam

    def render(self) -> np.ndarray:
        """The current frame, RGB ``(H, W, 3)`` uint8."""
        p = self._physics
        return get_renderer().render(
            p.model, p.data, self.pose(), self.config, self.noise.light_scale, self.noise.tint
        )
