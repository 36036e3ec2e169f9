"""The one tuned MuJoCo camera renderer every MuJoCo source (MetaWorld, Franka Kitchen) uses.

Rendering on the CPU (Mesa llvmpipe through EGL) is the bottleneck of data making and of RL with a
visual reward. What buys speed, measured at 128x128 on MetaWorld: shadows and reflections off, no
multisampling, and an offscreen buffer exactly the size of the image (~7 fps with MetaWorld's
defaults, ~40 fps tuned). Frames come out upright: MetaWorld's fixed "corner" cameras look at the
table upside down, so their images are turned by 180 degrees (as LeRobot's MetaWorld env does).
"""

from __future__ import annotations

import contextlib

import mujoco  # the GL backend (EGL unless MUJOCO_GL says otherwise) is chosen in stdr_data/__init__
import numpy as np

MIN_SIZE, MAX_SIZE = 16, 1024
# Cameras whose raw image is upside down (rotated by 180 degrees).
ROTATED_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})


def check_size(size: int) -> int:
    if not isinstance(size, int) or not MIN_SIZE <= size <= MAX_SIZE:
        raise ValueError(f"image size must be an integer in [{MIN_SIZE}, {MAX_SIZE}] pixels, got {size!r}")
    return size


def camera_names(model: mujoco.MjModel) -> list[str]:
    return [model.camera(i).name for i in range(model.ncam)]


def check_cameras(model: mujoco.MjModel, cameras: list[str], where: str) -> list[str]:
    available = camera_names(model)
    unknown = [c for c in cameras if c not in available]
    if not cameras or unknown:
        raise ValueError(f"unknown camera(s) {unknown or cameras} for {where}; available: {', '.join(available)}")
    return cameras


class CameraRenderer:
    """Renders named cameras of one MuJoCo model to upright uint8 images, tuned for the CPU.

    Owns its GL context: use as a context manager (or call close()) so EGL is torn down before the
    interpreter exits.
    """

    def __init__(self, model: mujoco.MjModel, cameras: list[str], height: int, width: int,
                 free_cameras: dict[str, dict] | None = None) -> None:
        """`free_cameras`: name -> {lookat, distance, azimuth, elevation}, viewpoints that are not
        cameras of the model (Franka Kitchen's model has none looking at the scene)."""
        self.free = {}
        for name, view in (free_cameras or {}).items():
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            cam.lookat[:] = view["lookat"]
            cam.distance, cam.azimuth, cam.elevation = view["distance"], view["azimuth"], view["elevation"]
            self.free[name] = cam
        named = [c for c in cameras if c not in self.free]
        if named or not cameras:
            check_cameras(model, named, "this model")
        self.cameras = list(cameras)
        self.height, self.width = check_size(height), check_size(width)
        model.vis.global_.offwidth = width
        model.vis.global_.offheight = height
        model.vis.quality.offsamples = 0
        self._renderer = None
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except mujoco.FatalError as e:
            raise RuntimeError(
                f"MuJoCo could not create an offscreen GL context ({e}). MuJoCo picks its GL backend when "
                "first imported: on a headless machine set MUJOCO_GL=egl in the environment, or import "
                "stdr_data before mujoco/metaworld so it can choose EGL for you."
            ) from e
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One upright HxWx3 uint8 image per camera (fresh arrays, safe to keep)."""
        images = {}
        for cam in self.cameras:
            self._renderer.update_scene(data, camera=self.free.get(cam, cam))
            img = self._renderer.render()
            images[cam] = np.ascontiguousarray(img[::-1, ::-1]) if cam in ROTATED_CAMERAS else img.copy()
        return images

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> CameraRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        # Best effort only; explicit close() is the contract.
        with contextlib.suppress(Exception):
            self.close()
