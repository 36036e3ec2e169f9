"""Rerun view of one episode: camera frames beside its stage timelines (simulator truth, and the
active labels when an annotator wrote them), with the stage names as a text panel."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stdr_data import contract as C


def _load_episode(root: Path, episode: int):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta = LeRobotDataset(f"local/{root.name}", root=root).meta
    if not 0 <= episode < meta.total_episodes:
        raise ValueError(f"{root}: no episode {episode} (the dataset has {meta.total_episodes})")
    return LeRobotDataset(f"local/{root.name}", root=root, episodes=[episode])


def log_stages(root: Path, episode: int = 0, save: Path | None = None, spawn: bool = False) -> Path | None:
    """Log one episode to Rerun: spawn a viewer, or write an .rrd file when `save` is given."""
    import rerun as rr
    import rerun.blueprint as rrb

    root = Path(root)
    meta_path = root / "meta" / C.STDR_META_FILE
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    ds = _load_episode(root, episode)
    names = meta.get("stage_names") or []
    cams = [C.camera_of(k) for k in ds.meta.video_keys + ds.meta.image_keys]
    series = [k for k in (C.TRUTH_STAGE, C.STAGE) if k in ds.meta.features]
    if not cams:
        raise ValueError(f"{root}: the dataset has no camera to show")

    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(*[rrb.Spatial2DView(origin=f"camera/{c}", name=c) for c in cams]),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="stage", name="stage index"),
                rrb.TextDocumentView(origin="info", name="stages"),
                row_shares=[3, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )
    rr.init("stdr-stages", spawn=spawn, default_blueprint=blueprint)
    if save is not None:
        rr.save(save, default_blueprint=blueprint)
    doc = [f"# {meta.get('task', root.name)} - episode {episode}", ""]
    doc += [f"{i}. {n}" for i, n in enumerate(names)] or ["(no stage names in meta/stdr.json)"]
    rr.log("info", rr.TextDocument("\n".join(doc), media_type=rr.MediaType.MARKDOWN), static=True)
    for key in series:
        rr.log(f"stage/{key}", rr.SeriesLines(names=key), static=True)
    for t in range(len(ds)):
        item = ds[t]
        rr.set_time("frame", sequence=t)
        for c in cams:
            img = (item[C.image_key(c)].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            rr.log(f"camera/{c}", rr.Image(img))
        for key in series:
            rr.log(f"stage/{key}", rr.Scalars(float(item[key])))
    rr.disconnect()  # flushes and closes the file sink / viewer connection
    return save
