"""Issue 15's levers: the fast render profile (decimated render copy, cached, physics untouched, part
of the data contract), the ONNX Runtime trunk, and the RL bench at tiny sizes."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from stdr_data.render import CameraRenderer, RenderCopy

SPHERE_XML = """<mujoco>
  <asset><mesh name="ball" file="ball.obj"/></asset>
  <worldbody>
    <light pos="0 0 3"/>
    <camera name="cam" pos="0 -2 1" xyaxes="1 0 0 0 0.45 0.9"/>
    <body name="b" pos="0 0 0.5"><freejoint/>
      <geom type="sphere" size="0.3" rgba="0 0 0 0" group="3"/>
      <geom type="mesh" mesh="ball" contype="0" conaffinity="0" rgba="0.8 0.2 0.2 1" pos="0.05 0 0"/>
    </body>
  </worldbody>
</mujoco>"""


def write_sphere(folder, subdivisions: int = 4, scale: float = 0.3) -> None:
    """A UV sphere as an OBJ mesh (a few thousand faces) and an MJCF that shows it."""
    n = 8 * subdivisions
    th, ph = np.meshgrid(np.linspace(0, np.pi, n + 1)[1:-1], np.linspace(0, 2 * np.pi, 2 * n, endpoint=False),
                         indexing="ij")
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    v = np.vstack([v, [[0, 0, 1], [0, 0, -1]]]) * scale
    rows, cols, top, bot = n - 1, 2 * n, len(v) - 2, len(v) - 1
    faces = []
    for i in range(rows - 1):
        for j in range(cols):
            a, b = i * cols + j, i * cols + (j + 1) % cols
            c, d = a + cols, b + cols
            faces += [(a, c, b), (b, c, d)]
    for j in range(cols):
        faces += [(top, j, (j + 1) % cols), (bot, (rows - 1) * cols + (j + 1) % cols, (rows - 1) * cols + j)]
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    (folder / "ball.obj").write_text("\n".join(lines) + "\n")
    (folder / "scene.xml").write_text(SPHERE_XML)


def test_decimated_meshes_are_cached_and_rebuilt_when_the_source_changes(tmp_path):
    import mujoco

    write_sphere(tmp_path)
    cache = tmp_path / "cache"
    xml = tmp_path / "scene.xml"
    model = mujoco.MjModel.from_xml_path(str(xml))
    first = RenderCopy(model, xml, reduction=0.9, min_faces=100, cache_dir=cache)
    assert first.cache_hits == 0 and first.faces_after < 0.2 * first.faces_before
    assert len(list(cache.glob("*.npz"))) == 1
    again = RenderCopy(model, xml, reduction=0.9, min_faces=100, cache_dir=cache)
    assert again.cache_hits == 1 and again.faces_after == first.faces_after
    write_sphere(tmp_path, scale=0.35)  # the source asset changes: a new entry, not the stale one
    stat = (tmp_path / "ball.obj").stat()  # (a new mtime, or MuJoCo's own asset cache serves the old file)
    os.utime(tmp_path / "ball.obj", (stat.st_atime + 10, stat.st_mtime + 10))
    changed = mujoco.MjModel.from_xml_path(str(xml))
    rebuilt = RenderCopy(changed, xml, reduction=0.9, min_faces=100, cache_dir=cache)
    assert rebuilt.cache_hits == 0 and len(list(cache.glob("*.npz"))) == 2
    # the decimated mesh is posed where the original is: same geom frame to float precision
    data = mujoco.MjData(changed)
    data.qpos[3:7] = [0.9, 0.1, 0.3, 0.2] / np.linalg.norm([0.9, 0.1, 0.3, 0.2])
    mujoco.mj_forward(changed, data)
    d = rebuilt.sync(changed, data)
    g = rebuilt._geoms
    assert len(g) == 1
    np.testing.assert_allclose(d.geom_xpos[g], data.geom_xpos[g], atol=5e-3)


def test_render_copy_without_decimation_draws_the_same_pixels():
    """The render copy takes every pose from the simulator: with nothing decimated it must draw the
    very image the simulated model draws (MetaWorld, mid-episode, goal sites and moved bodies)."""
    from stdr_data.sources.metaworld import MetaWorldTaskEnv

    env = MetaWorldTaskEnv("button-press-v3")
    env.reset(seed=3)
    for _ in range(15):
        env.step(env.action_space.sample())
    base = env.unwrapped
    copy = RenderCopy(base.model, base.fullpath, min_faces=10**9)
    with CameraRenderer(base.model, ["corner"], 64, 64) as full, \
            CameraRenderer(copy.model, ["corner"], 64, 64) as same:
        a = full.render(base.data)["corner"]
        b = same.render(copy.sync(base.model, base.data))["corner"]
    env.close()
    assert np.array_equal(a, b)


def test_physics_is_identical_under_both_profiles(tmp_path, monkeypatch):
    """Same seed, same actions: the same states to the bit under full and fast; frames close, not equal."""
    from stdr_data.sources.metaworld import MetaWorldTaskEnv
    from stdr_models.wrappers import FRAME_KEY, CameraFrameWrapper

    monkeypatch.setenv("STDR_CACHE_DIR", str(tmp_path))
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (25, 4)).astype(np.float32)
    runs = {}
    for profile in ("full", "fast"):
        env = CameraFrameWrapper(MetaWorldTaskEnv("button-press-v3"), "corner", 64, profile)
        obs, info = env.reset(seed=7)
        states, frames = [obs], [info[FRAME_KEY]]
        for a in actions:
            obs, _, _, _, info = env.step(a)
            states.append(obs)
            frames.append(info[FRAME_KEY])
        base = env.unwrapped
        runs[profile] = (np.array(states), np.array(frames), base.data.qpos.copy(), base.data.qvel.copy())
        env.close()
    (s0, f0, q0, v0), (s1, f1, q1, v1) = runs["full"], runs["fast"]
    assert np.array_equal(s0, s1) and np.array_equal(q0, q1) and np.array_equal(v0, v1)
    diff = np.abs(f0.astype(int) - f1.astype(int))
    assert diff.max() > 0, "the fast profile should draw other meshes"
    assert diff.mean() < 4.0, f"fast frames should look like full ones, mean abs diff {diff.mean():.2f}"
    assert list(tmp_path.glob("render_meshes/*.npz")), "decimated meshes are cached under STDR_CACHE_DIR"


def test_fast_profile_is_recorded_and_mismatches_are_errors(tiny_model, tmp_path, monkeypatch):
    """The dataset records its profile; a checkpoint trained on one profile refuses an env in another,
    and evaluating it on a dataset of another profile is refused, each naming both profiles."""
    from recipes import eval_reward
    from recipes.train_reward import Args as TrainArgs
    from recipes.train_reward import build_config
    from stdr_data.convert import convert_metaworld
    from stdr_data.sources.metaworld import MetaWorldConfig
    from stdr_models.envs import EnvSpec, make_vec_env

    monkeypatch.setenv("STDR_CACHE_DIR", str(tmp_path / "cache"))
    cfg = MetaWorldConfig("button-press-v3", size=64, negative_length=10, render_profile="fast")
    data = convert_metaworld(cfg, tmp_path / "fast", episodes=1, negatives=1, seed=0, progress=False,
                             background_writer=False)
    assert json.loads((data / "meta" / "stdr.json").read_text())["render_profile"] == "fast"
    config, _, _ = build_config(TrainArgs(dataset=data, labels="truth"), "cpu")
    assert config.render_profile == "fast"

    spec = EnvSpec("metaworld", "pick-place-v3", horizon=5)
    with pytest.raises(ValueError, match=r"'full'.*'fast'"):  # full checkpoint, fast env
        make_vec_env(spec, "stdr", n_envs=1, seed=0, checkpoint=tiny_model[0], device="cpu", vec="dummy",
                     render_profile="fast")
    fast_ckpt = tmp_path / "fast-ckpt"
    shutil.copytree(tiny_model[0], fast_ckpt)
    conf = json.loads((fast_ckpt / "config.json").read_text())
    (fast_ckpt / "config.json").write_text(json.dumps(conf | {"render_profile": "fast"}))
    with pytest.raises(ValueError, match=r"'fast'.*'full'"):
        make_vec_env(spec, "stdr", n_envs=1, seed=0, checkpoint=fast_ckpt, device="cpu", vec="dummy",
                     render_profile="full")
    venv, stdr = make_vec_env(spec, "stdr", n_envs=1, seed=0, checkpoint=fast_ckpt, device="cpu", vec="dummy")
    assert stdr.render_profile == "fast" and venv.get_attr("profile") == ["fast"]  # the checkpoint's profile
    venv.reset()
    venv.close()
    with pytest.raises(ValueError, match=r"checkpoint.*'full'.*dataset.*'fast'"):
        eval_reward.main(["--checkpoint", str(tiny_model[0]), "--dataset", str(data), "--out", str(tmp_path / "e")])


def test_onnx_features_agree_with_torch(tmp_path):
    """ONNX Runtime and torch give the same features on real frames, batch 1 and 3, within ONNX_TOLERANCE."""
    import torch

    from stdr_data.sources.metaworld import MetaWorldTaskEnv
    from stdr_models.encoders import ONNX_TOLERANCE, FrozenEncoder, OnnxEncoder, resolve_runtime

    env = MetaWorldTaskEnv("pick-place-v3")
    env.reset(seed=1)
    base = env.unwrapped
    frames = []
    with CameraRenderer(base.model, ["corner"], 64, 64) as r:
        for _ in range(3):
            env.step(env.action_space.sample())
            frames.append(r.render(base.data)["corner"])
    env.close()
    frames = np.stack(frames)
    ref = FrozenEncoder("efficientnet-lite0")(torch.from_numpy(frames)).numpy()
    onnx = OnnxEncoder("efficientnet-lite0", image_size=64, threads=1, cache_dir=tmp_path)
    for batch in (frames[:1], frames):
        out = onnx(batch)
        assert out.shape == (len(batch), 1280) and out.dtype == np.float32
        assert np.abs(out - ref[: len(batch)]).max() < ONNX_TOLERANCE
    assert len(list(tmp_path.glob("*.onnx"))) == 1
    with pytest.raises(ValueError, match="64"):
        onnx(frames[:, :32, :32])
    assert resolve_runtime("auto", "cuda") == "torch" and resolve_runtime("auto", "cpu", pretrained=False) == "torch"
    with pytest.raises(ValueError, match="CPU only"):
        resolve_runtime("onnx", "cuda")


def test_bench_rl_runs_at_tiny_sizes(tiny_model, tmp_path):
    from recipes import bench_rl

    out = tmp_path / "bench.txt"
    results = bench_rl.main(["--task", "pick-place-v3", "--reward-checkpoints", str(tiny_model[0]),
                             "--runtimes", "onnx", "--placements", "workers", "main", "--n-envs", "2",
                             "--n-steps", "16", "--iterations", "1", "--device", "cpu", "--out", str(out)])
    assert set(results) == {"dense", "stdr: full 64px onnx encode in workers", "stdr: full 64px onnx encode in main"}
    for name, r in results.items():
        assert r["env_steps_per_s"] > 0 and r["total"] > 0
        assert r["render"] == 0 if name == "dense" else r["render"] > 0
    assert results["stdr: full 64px onnx encode in workers"]["encode"] > 0
    assert results["stdr: full 64px onnx encode in main"]["main encode"] > 0
    assert "x dense" in out.read_text()
