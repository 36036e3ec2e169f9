"""An existing local LeRobot dataset -> a copy stdr can annotate without touching the original.

v3.0 datasets are copied; v2.1 ones are converted with LeRobot's own converter
(`lerobot.scripts.convert_dataset_v21_to_v30.convert_dataset`) on the copy. Episodes without a kind
are marked `expert` (existing demonstration datasets), or as `--kind` says.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from stdr_data import contract as C
from stdr_data.episode_columns import read_episode_table, write_episode_columns
from stdr_data.writer import StagedDatasetWriter, write_json_atomic


def dataset_version(root: Path) -> str:
    info = Path(root) / "meta" / "info.json"
    if not info.exists():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    return json.loads(info.read_text()).get("codebase_version", "unknown")


def copy_lerobot(src: Path, out: Path, *, kind: str = "expert", overwrite: bool = False) -> Path:
    src = Path(src).resolve()
    version = dataset_version(src)
    if version not in ("v2.1", "v3.0"):
        raise ValueError(f"{src}: LeRobot dataset version {version}; only v2.1 (converted) and v3.0 are supported")
    if kind not in C.EPISODE_KINDS:
        raise ValueError(f"--kind must be one of {', '.join(C.EPISODE_KINDS)}, got {kind!r}")
    if Path(out).resolve() != src and Path(out).resolve().is_relative_to(src):
        raise ValueError(f"--out {out} is inside the dataset {src} it copies: choose a folder outside it")
    writer = StagedDatasetWriter(out, {"platform": "lerobot", "source": str(src), "kind": kind},
                                 overwrite=overwrite, resumable=False, inputs=(src,))
    try:
        return _copy(src, writer, version, kind)
    except BaseException:
        writer.abort()
        raise


def _copy(src: Path, writer: StagedDatasetWriter, version: str, kind: str) -> Path:
    shutil.copytree(src, writer.dataset_dir)
    if version == "v2.1":
        from lerobot.scripts.convert_dataset_v21_to_v30 import convert_dataset

        convert_dataset(repo_id=f"local/{src.name}", root=writer.dataset_dir, push_to_hub=False)
        shutil.rmtree(writer.dataset_dir.parent / f"{writer.dataset_dir.name}_old", ignore_errors=True)

    def finish(root: Path, records: dict) -> None:
        table = read_episode_table(root)
        cols: dict[str, dict] = {}
        if C.EPISODE_KIND not in table.columns:
            cols[C.EPISODE_KIND] = {int(e): kind for e in table.index}
            cols[C.EPISODE_SUCCESS] = {int(e): kind == "expert" for e in table.index}
        if cols:
            write_episode_columns(root, cols)
        meta_path = root / "meta" / C.STDR_META_FILE
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        meta |= {"source_dataset": str(src), "source_version": version}
        meta.setdefault("platform", "lerobot")
        meta.setdefault("task", src.name)
        write_json_atomic(meta_path, meta)

    return writer.publish({}, finish)
