"""Per-frame STDR progress of a dataset, for LeRobot's reward-aligned behaviour cloning (RA-BC).

    python -m recipes.label_progress --checkpoint checkpoints/pick-place --dataset data/pick-place
    # then, in a LeRobot training config:  use_rabc: true
    #   rabc_progress_path: data/pick-place/stdr_progress.parquet   rabc_head_mode: sparse

Writes the parquet layout LeRobot's SARM `compute_rabc_weights` writes (one row per frame, sorted by
`index`: `index, episode_index, frame_index, progress_sparse`, plus STDR's `stage_index`; schema
metadata `reward_model_path`), so `lerobot.rewards.sarm.rabc.RABCWeights` reads it unchanged.
Progress is STDR's task progress (k + p) / K from the frames alone: the 1.0-on-success override is
left out, since RA-BC weights come from progress deltas. STDR's stages are SARM's sparse level, so
the column is `progress_sparse`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

FILENAME = "stdr_progress.parquet"


@dataclass
class Args:
    checkpoint: Path = Path("checkpoints/stdr")
    dataset: Path = Path("data/pick-place")
    out: Path | None = None  # default: <dataset>/stdr_progress.parquet
    overwrite: bool = False
    device: str = "auto"
    cache_dir: Path | None = None


def progress_table(model, root: Path, device: str, cache_dir: Path | None = None, progress: bool = True):
    """A pyarrow table in SARM's progress layout for every frame of the dataset at `root`."""
    import pyarrow as pa

    from recipes.eval_reward import score_episodes
    from stdr_data.annotate.apply import frame_table
    from stdr_models.features import load_episodes

    cfg = model.config
    episodes = load_episodes(root, encoder=cfg.encoder, pretrained=cfg.encoder_pretrained, image_size=cfg.image_size,
                             camera=cfg.camera, labels="none", device=device, cache_dir=cache_dir, progress=progress)
    scores = score_episodes(model, episodes, device)
    frames = frame_table(root, [])
    prog = np.full(len(frames), np.nan, np.float32)
    stage = np.full(len(frames), -1, np.int64)
    for ep, rows in frames.groupby("episode_index").indices.items():
        s = scores[int(ep)]
        order = frames["frame_index"].to_numpy()[rows]
        if len(order) != len(s["reward"]):
            raise ValueError(f"{root}: episode {ep} has {len(order)} frames in data/ but {len(s['reward'])} "
                             "encoded frames (stale feature cache?)")
        prog[rows] = s["reward"][order]
        stage[rows] = s["stage"][order]
    table = pa.table({"index": frames["index"].to_numpy(np.int64),
                      "episode_index": frames["episode_index"].to_numpy(np.int64),
                      "frame_index": frames["frame_index"].to_numpy(np.int64),
                      "progress_sparse": prog, "stage_index": stage})
    return table


def main(argv=None) -> Path:
    import pyarrow.parquet as pq

    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_models.online import STDRReward, resolve_device

    args = parse_dataclass(Args, argv, __doc__)
    out = args.out or args.dataset / FILENAME
    if out.exists() and not args.overwrite:
        raise SystemExit(f"{out} exists: pass --overwrite to replace it")
    device = resolve_device(args.device)
    model = STDRReward.from_pretrained(args.checkpoint, device=device).model
    table = progress_table(model, args.dataset, device, args.cache_dir)
    table = table.replace_schema_metadata({b"reward_model_path": str(args.checkpoint).encode()})
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    pq.write_table(table, tmp)
    tmp.replace(out)
    p = table.column("progress_sparse").to_numpy()
    print(f"wrote {out}: {len(p)} frames, progress mean {np.nanmean(p):.3f} (min {np.nanmin(p):.3f}, "
          f"max {np.nanmax(p):.3f})\nLeRobot training config:  use_rabc: true  rabc_progress_path: {out}  "
          "rabc_head_mode: sparse")
    return out


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
