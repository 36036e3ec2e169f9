"""Rerun view of one episode: camera frames beside its stage timelines (simulator truth, and the
active labels when an annotator wrote them), with the stage names as a text panel."""

from __future__ import annotations

import contextlib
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


def log_episode(root: Path, episode: int, panels: dict[str, dict[str, np.ndarray]], *, app_id: str,
                save: Path | None = None, spawn: bool = False) -> Path | None:
    """Log one episode's camera frames and time series to Rerun (spawn a viewer, or write `save`).

    `panels` maps a plot name to its series (name -> one value per frame); each plot gets its own
    time-series view beside the cameras, with the stage names as a text panel.
    """
    import rerun as rr
    import rerun.blueprint as rrb

    root = Path(root)
    meta_path = root / "meta" / C.STDR_META_FILE
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    ds = _load_episode(root, episode)
    names = meta.get("stage_names") or []
    cams = [C.camera_of(k) for k in ds.meta.video_keys + ds.meta.image_keys]
    if not cams:
        raise ValueError(f"{root}: the dataset has no camera to show")
    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(*[rrb.Spatial2DView(origin=f"camera/{c}", name=c) for c in cams]),
            rrb.Vertical(
                *[rrb.TimeSeriesView(origin=panel, name=panel) for panel in panels],
                rrb.TextDocumentView(origin="info", name="stages"),
                row_shares=[3] * len(panels) + [1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )
    rr.init(app_id, spawn=spawn, default_blueprint=blueprint)
    if save is not None:
        rr.save(save, default_blueprint=blueprint)
    doc = [f"# {meta.get('task', root.name)} - episode {episode}", ""]
    doc += [f"{i}. {n}" for i, n in enumerate(names)] or ["(no stage names in meta/stdr.json)"]
    rr.log("info", rr.TextDocument("\n".join(doc), media_type=rr.MediaType.MARKDOWN), static=True)
    for panel, series in panels.items():
        for key in series:
            rr.log(f"{panel}/{key}", rr.SeriesLines(names=key), static=True)
    for t in range(len(ds)):
        item = ds[t]
        rr.set_time("frame", sequence=t)
        for c in cams:
            img = (item[C.image_key(c)].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            rr.log(f"camera/{c}", rr.Image(img))
        for panel, series in panels.items():
            for key, values in series.items():
                rr.log(f"{panel}/{key}", rr.Scalars(float(values[t])))
    rr.disconnect()  # flushes and closes the file sink / viewer connection
    return save


def log_stages(root: Path, episode: int = 0, save: Path | None = None, spawn: bool = False) -> Path | None:
    """Stage timelines of one episode: simulator truth and the active annotation where present."""
    from stdr_data.annotate.apply import named_labels

    _load_episode(Path(root), episode)  # a clear error for an episode that does not exist
    series = {}
    for name, key in (("truth", C.TRUTH_STAGE), (None, C.STAGE)):
        with contextlib.suppress(ValueError):
            series[key] = named_labels(Path(root), name)[episode]
    return log_episode(root, episode, {"stage": series}, app_id="stdr-stages", save=save, spawn=spawn)


def contact_sheet(root: Path, episode: int, out: Path, frames: int = 8, camera: str | None = None) -> Path:
    """A static PNG: evenly spaced frames of one episode above one colour bar per label source
    (simulator truth, active annotation), for when no viewer is at hand."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stdr_data.annotate.apply import named_labels
    from stdr_data.annotate.frames import DatasetFrames

    root = Path(root)
    src = DatasetFrames(root, camera)
    if episode not in src.episodes:
        raise ValueError(f"{root}: no episode {episode} (the dataset has {len(src.episodes)})")
    n = src.length(episode)
    idx = np.unique(np.linspace(0, n - 1, min(frames, n)).round().astype(int)).tolist()
    images = src.fetch(episode, idx)
    bars = {}
    for name, label in (("truth", "truth"), (None, "annotation")):
        with contextlib.suppress(ValueError):
            bars[label] = named_labels(root, name)[episode]
    meta_path = root / "meta" / C.STDR_META_FILE
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    k = max([int(b.max()) + 1 for b in bars.values()] + [len(meta.get("stage_names", [])), 1])
    cmap = plt.get_cmap("tab10", max(k, 2))

    fig = plt.figure(figsize=(1.6 * len(images), 2.2 + 0.35 * len(bars)))
    grid = fig.add_gridspec(1 + len(bars), len(images), height_ratios=[4] + [0.5] * len(bars), hspace=0.25)
    for j, (t, img) in enumerate(zip(idx, images, strict=True)):
        ax = fig.add_subplot(grid[0, j])
        ax.imshow(img)
        ax.set_title(f"frame {t}", fontsize=8)
        ax.axis("off")
    for i, (label, values) in enumerate(bars.items(), start=1):
        ax = fig.add_subplot(grid[i, :])
        ax.imshow(values[None, :], aspect="auto", cmap=cmap, vmin=-0.5, vmax=cmap.N - 0.5, interpolation="nearest")
        ax.set_yticks([0], [label], fontsize=8)
        ax.set_xticks([])
    names = meta.get("stage_names") or [f"stage {s}" for s in range(k)]
    handles = [plt.Rectangle((0, 0), 1, 1, color=cmap(s)) for s in range(len(names))]
    fig.legend(handles, names, loc="lower center", ncol=len(names), fontsize=8, frameon=False)
    fig.suptitle(f"{meta.get('task', root.name)} - episode {episode}", fontsize=10)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return out
