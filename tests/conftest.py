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
