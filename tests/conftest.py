"""Shared fixtures: tiny MetaWorld datasets converted once per test session (real simulator, real
LeRobot datasets on disk)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("SVT_LOG", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from stdr_data.convert import convert_metaworld  # noqa: E402
from stdr_data.sources.metaworld import MetaWorldConfig  # noqa: E402

SIZE = 64


@pytest.fixture(scope="session")
def pick_place_dataset(tmp_path_factory) -> Path:
    """pick-place-v3 (a grasp task): 2 experts + 1 negative, two cameras, written in the background."""
    out = tmp_path_factory.mktemp("mw") / "pick-place"
    cfg = MetaWorldConfig("pick-place-v3", cameras=("corner", "corner2"), size=SIZE, negative_length=30)
    return convert_metaworld(cfg, out, episodes=2, negatives=1, seed=0, progress=False)


@pytest.fixture(scope="session")
def button_dataset(tmp_path_factory) -> Path:
    """button-press-v3 (no grasp): 2 experts + 1 negative, written inline."""
    out = tmp_path_factory.mktemp("mw") / "button"
    cfg = MetaWorldConfig("button-press-v3", size=SIZE, negative_length=20)
    return convert_metaworld(cfg, out, episodes=2, negatives=1, seed=0, progress=False, background_writer=False)


@pytest.fixture()
def button_copy(button_dataset, tmp_path) -> Path:
    """A private copy of the button-press dataset that a test may annotate in place."""
    import shutil

    dst = tmp_path / "button"
    shutil.copytree(button_dataset, dst)
    return dst


@pytest.fixture()
def pick_copy(pick_place_dataset, tmp_path) -> Path:
    """A private copy of the pick-place dataset that a test may annotate in place."""
    import shutil

    dst = tmp_path / "pp"
    shutil.copytree(pick_place_dataset, dst)
    return dst


@pytest.fixture(scope="session")
def tiny_model(pick_place_dataset, tmp_path_factory) -> tuple:
    """A tiny STDR checkpoint trained for a few steps on pick_place_dataset: (path, episodes, report, cache)."""
    from stdr_models.configuration_stdr import STDRConfig
    from stdr_models.features import dataset_fingerprint, load_episodes
    from stdr_models.training import train_stdr

    cache = tmp_path_factory.mktemp("features")
    cfg = STDRConfig(stage_names=["reach", "grasp", "move", "place"], grasp_stage=1, camera="corner",
                     image_size=64, window=4, device="cpu", dataset_fingerprint=dataset_fingerprint(pick_place_dataset))
    eps = load_episodes(pick_place_dataset, encoder=cfg.encoder, pretrained=True, image_size=64, camera="corner",
                        labels="truth", views=("plain", "weak", "strong"), cache_dir=cache, progress=False)
    model, report = train_stdr(cfg, eps, steps=60, progress=False)
    path = tmp_path_factory.mktemp("ckpt") / "stdr"
    model.save_pretrained(path)
    return path, eps, report, cache
