"""The one tuned MuJoCo camera renderer every MuJoCo source (MetaWorld, Franka Kitchen) uses.

Rendering on the CPU (Mesa llvmpipe through EGL) is the bottleneck of data making and of RL with a
visual reward. What buys speed, measured at 128x128 on MetaWorld: shadows and reflections off, no
multisampling, and an offscreen buffer exactly the size of the image (~7 fps with MetaWorld's
defaults, ~40 fps tuned). Frames come out upright: MetaWorld's fixed "corner" cameras look at the
table upside down, so their images are turned by 180 degrees (as LeRobot's MetaWorld env does).

Render profiles (part of the data contract: recorded in meta/stdr.json and in the reward checkpoint):
- `full`: the model as the simulator has it.
- `fast`: llvmpipe is vertex-bound on the Sawyer arm's 68k mesh faces (~80 % of a 128x128 frame),
  so the frame is drawn from a *render copy* of the model whose large meshes are quadric-decimated
  (`fast-simplification`, cached on disk keyed by the source mesh's content hash). The simulated
  model is never touched, so physics is bit-identical under both profiles; the copy takes every
  body, geom, site, camera and light pose from the simulator's MjData before each frame.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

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


RENDER_PROFILES = ("full", "fast")
# fast: meshes of at least FAST_MIN_FACES faces lose FAST_REDUCTION of their faces (Sawyer: 67.9k -> 7.9k
# faces); chosen from results/bench_render.md (ms/frame and held-out reward accuracy per setting).
FAST_REDUCTION = 0.9
FAST_MIN_FACES = 1000
_DECIMATION_VERSION = "fqms-1"  # bump when the decimation recipe changes: old cache entries stop matching


def check_profile(profile: str) -> str:
    if profile not in RENDER_PROFILES:
        raise ValueError(f"unknown render profile {profile!r}; choose one of {', '.join(RENDER_PROFILES)}")
    return profile


def mesh_cache_dir() -> Path:
    """Where decimated meshes live: $STDR_CACHE_DIR/render_meshes (default ~/.cache/stdr/render_meshes)."""
    root = os.environ.get("STDR_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "stdr"
    return Path(root) / "render_meshes"


def mesh_key(vertices: np.ndarray, faces: np.ndarray, reduction: float) -> str:
    """Content hash of a source mesh (its compiled vertices and faces) and the decimation asked for."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, np.float32).tobytes())
    h.update(np.ascontiguousarray(faces, np.int32).tobytes())
    h.update(f"|{reduction:.4f}|{_DECIMATION_VERSION}".encode())
    return h.hexdigest()[:24]


def decimated_mesh(vertices: np.ndarray, faces: np.ndarray, reduction: float,
                   cache_dir: Path | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
    """(vertices, faces, from_cache): `reduction` of the faces removed by quadric decimation, reused
    from the on-disk cache when this exact source mesh was decimated before (written atomically)."""
    cache = Path(cache_dir or mesh_cache_dir())
    path = cache / f"{mesh_key(vertices, faces, reduction)}.npz"
    if path.exists():
        with np.load(path) as z:
            return z["vertices"], z["faces"], True
    import fast_simplification

    v, f = fast_simplification.simplify(np.asarray(vertices, np.float32), np.asarray(faces, np.int32),
                                        target_reduction=reduction)
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int32)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, vertices=v, faces=f)
    tmp.replace(path)
    return v, f, False


def _quat_mats(quats: np.ndarray) -> np.ndarray:
    out = np.zeros((len(quats), 9))
    for i, q in enumerate(quats):
        mujoco.mju_quat2Mat(out[i], q)
    return out.reshape(-1, 3, 3)


class RenderCopy:
    """A decimated render copy of a MuJoCo model, and the step that poses it like the simulator.

    Built from the model's XML (`mujoco.MjSpec`): each mesh with at least `min_faces` faces (and no
    texture coordinates) is replaced by its decimated copy, given in the asset's own frame so that
    MuJoCo re-centres it like the original. `sync(data)` copies the simulator's poses (not qpos: a
    MjData after mj_step holds the kinematics of the step's start, which is what the full profile
    draws) and re-poses the decimated geoms from their body frames.
    """

    def __init__(self, model: mujoco.MjModel, xml_path: str | Path, *, reduction: float = FAST_REDUCTION,
                 min_faces: int = FAST_MIN_FACES, cache_dir: Path | None = None) -> None:
        if not 0.0 <= reduction < 1.0:
            raise ValueError(f"mesh reduction must be in [0, 1), got {reduction}")
        spec = mujoco.MjSpec.from_file(str(xml_path))
        self.faces_before = int(model.mesh_facenum.sum())
        self.cache_hits = 0
        replaced = []
        for i in range(model.nmesh):
            nface = int(model.mesh_facenum[i])
            if nface < min_faces or model.mesh_texcoordnum[i] > 0:
                continue
            name = model.mesh(i).name
            smesh = spec.mesh(name)
            if smesh is None:
                raise ValueError(f"{xml_path}: mesh {name!r} of the compiled model is not in the XML's spec")
            va, fa = model.mesh_vertadr[i], model.mesh_faceadr[i]
            verts = model.mesh_vert[va: va + model.mesh_vertnum[i]]
            faces = model.mesh_face[fa: fa + nface]
            v, f, hit = decimated_mesh(verts, faces, reduction, cache_dir)
            self.cache_hits += hit
            # compiled vertices are the (scaled) asset's, moved into the mesh's inertial frame: undo that
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, model.mesh_quat[i])
            v_asset = v @ rot.reshape(3, 3).T + model.mesh_pos[i]
            smesh.file = ""
            smesh.uservert = v_asset.ravel().tolist()
            smesh.userface = f.ravel().tolist()
            smesh.scale = [1.0, 1.0, 1.0]
            smesh.refpos = [0.0, 0.0, 0.0]
            smesh.refquat = [1.0, 0.0, 0.0, 0.0]
            replaced.append(i)
        self.model = spec.compile()
        m, r = model, self.model
        for attr in ("nbody", "ngeom", "nsite", "ncam", "nlight", "nmesh", "ntendon", "nskin", "nflex"):
            if getattr(m, attr) != getattr(r, attr):
                raise ValueError(f"{xml_path} does not compile to the simulated model ({attr}: {getattr(r, attr)} "
                                 f"vs {getattr(m, attr)}): the fast render profile needs the env's own XML")
        if m.nskin or m.nflex:
            raise ValueError(f"{xml_path}: the fast render profile does not handle skins or flexes")
        self.faces_after = int(r.mesh_facenum.sum())
        self.data = mujoco.MjData(r)
        is_mesh = m.geom_type == mujoco.mjtGeom.mjGEOM_MESH
        self._geoms = np.flatnonzero(is_mesh & np.isin(m.geom_dataid, replaced))
        self._bodies = m.geom_bodyid[self._geoms]
        self._pos = r.geom_pos[self._geoms].copy()
        self._mat = _quat_mats(r.geom_quat[self._geoms])
        self._keep = np.flatnonzero(~np.isin(np.arange(m.ngeom), self._geoms))

    _POSES = ("xpos", "xmat", "xquat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat",
              "light_xpos", "light_xdir", "subtree_com", "ten_wrapadr", "ten_wrapnum", "wrap_obj", "wrap_xpos")

    def sync(self, model: mujoco.MjModel, data: mujoco.MjData) -> mujoco.MjData:
        """The render copy posed as `data` (the simulator's) is, colours included."""
        d = self.data
        for name in self._POSES:
            np.copyto(getattr(d, name), getattr(data, name))
        d.time = data.time
        r = self.model
        np.copyto(r.geom_rgba, model.geom_rgba)
        np.copyto(r.site_rgba, model.site_rgba)
        np.copyto(r.site_size, model.site_size)
        r.geom_size[self._keep] = model.geom_size[self._keep]
        if len(self._geoms):
            bmat = data.xmat[self._bodies].reshape(-1, 3, 3)
            d.geom_xpos[self._geoms] = data.xpos[self._bodies] + np.einsum("gij,gj->gi", bmat, self._pos)
            d.geom_xmat[self._geoms] = np.matmul(bmat, self._mat).reshape(-1, 9)
        return d


def render_copy(model: mujoco.MjModel, xml_path: str | Path, profile: str, **kwargs) -> RenderCopy | None:
    """The render copy a profile draws from (None for `full`: the simulated model itself)."""
    if check_profile(profile) == "full":
        return None
    return RenderCopy(model, xml_path, **kwargs)


def dataset_render_profile(root: str | Path) -> str:
    """The render profile a dataset's frames were drawn with (meta/stdr.json; `full` before profiles existed)."""
    import json

    from stdr_data.contract import STDR_META_FILE

    path = Path(root) / "meta" / STDR_META_FILE
    meta = json.loads(path.read_text()) if path.exists() else {}
    return check_profile(meta.get("render_profile", "full"))


def check_same_profile(a: str, a_name: str, b: str, b_name: str) -> None:
    """One clear error when two things that must see the same frames were rendered differently."""
    if a != b:
        raise ValueError(f"render profile mismatch: {a_name} uses render profile {a!r}, {b_name} uses {b!r}; "
                         "frames of different profiles differ, so a reward model must be trained, evaluated and "
                         "used on one profile (stdr-data convert ... --render-profile)")


class CameraRenderer:
    """Renders named cameras of one MuJoCo model to upright uint8 images, tuned for the CPU.

    Owns its GL context: use as a context manager (or call close()) so EGL is torn down before the
    interpreter exits.
    """

    def __init__(self, model: mujoco.MjModel, cameras: list[str], height: int, width: int,
                 free_cameras: dict[str, dict] | None = None, *, profile: str = "full",
                 xml_path: str | Path | None = None, reduction: float = FAST_REDUCTION) -> None:
        """`free_cameras`: name -> {lookat, distance, azimuth, elevation}, viewpoints that are not
        cameras of the model (Franka Kitchen's model has none looking at the scene). `profile`:
        a render profile (see the module docstring); `fast` needs `xml_path`, the model's XML, and
        removes `reduction` of the large meshes' faces (the profile's own unless benchmarking)."""
        self.profile = check_profile(profile)
        self.sim_model = model
        self.copy = None
        if profile != "full":
            if xml_path is None:
                raise ValueError(f"render profile {profile!r} needs the model's XML file (xml_path)")
            self.copy = render_copy(model, xml_path, profile, reduction=reduction)
            model = self.copy.model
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
        if self.copy is not None:
            data = self.copy.sync(self.sim_model, data)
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
        # Best effort only; explicit close() is the contract (at interpreter exit even modules are gone).
        try:  # noqa: SIM105  (contextlib itself may be gone at interpreter exit)
            self.close()
        except Exception:
            pass
