"""Simulator episodes -> LeRobot dataset with truth labels: the episode plan, the journaled and
resumable recording, and metadata. MetaWorld and ManiSkill record scripted experts, random and
policy rollouts; Franka Kitchen replays the demos of a Minari dataset."""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from stdr_data import contract as C
from stdr_data.episode_columns import write_episode_columns
from stdr_data.segments import Segment, label_columns, labels_to_segments, segments_to_labels, temporal_proportions
from stdr_data.sources.metaworld import PLATFORM, ROBOT_TYPE, MetaWorldConfig, MetaWorldSource
from stdr_data.writer import AppenderProcess, StagedDatasetWriter, write_json_atomic


def episode_plan(episodes: int, negatives: int, policy_episodes: int = 0, failures: int = 0,
                 failure_kinds: tuple[str, ...] = ()) -> list[tuple[str, str, int]]:
    """(shard name, kind, slot) for every episode, in dataset order: experts, random rollouts,
    rollouts of a given policy, then `failures` scripted near misses of each of `failure_kinds`
    (kind "failure:<failure kind>"). A dataset of policy rollouts alone (no experts) is allowed."""
    if episodes < 0 or (episodes == 0 and policy_episodes == 0):
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    if negatives < 0 or policy_episodes < 0:
        raise ValueError(f"--negatives must be >= 0, got {negatives}")
    if failures < 0:
        raise ValueError(f"--failures must be >= 0, got {failures}")
    return ([(f"expert_{i:04d}", "expert", i) for i in range(episodes)]
            + [(f"random_{i:04d}", "random", i) for i in range(negatives)]
            + [(f"policy_{i:04d}", "policy", i) for i in range(policy_episodes)]
            + [(f"failure_{k}_{i:04d}", f"failure:{k}", i) for k in (failure_kinds if failures else ())
               for i in range(failures)])


def _finish(spec, fps: float, source_meta: dict):
    """Episode columns and dataset metadata, written once LeRobot has finalized the dataset."""

    def finish(root: Path, records: dict[str, dict]) -> None:
        labels = [segments_to_labels([Segment(*s) for s in r["segments"]], r["length"]) for r in records.values()]
        columns: dict[str, dict[int, object]] = label_columns(
            dict(enumerate(labels)), list(spec.names), fps, ("", C.SPARSE_PREFIX, C.TRUTH_PREFIX))
        for i, rec in enumerate(records.values()):
            columns.setdefault(C.EPISODE_KIND, {})[i] = rec["kind"]
            columns.setdefault(C.EPISODE_SEED, {})[i] = int(rec["seed"])
            columns.setdefault(C.EPISODE_RETRIES, {})[i] = int(rec["retries"])
            columns.setdefault(C.EPISODE_SUCCESS, {})[i] = bool(rec["success"])
            columns.setdefault(C.EPISODE_ANNOTATOR, {})[i] = "truth"
            columns.setdefault(C.EPISODE_FAILURE_KIND, {})[i] = rec.get("failure_kind", "")
        write_episode_columns(root, columns)

        experts = [lab for rec, lab in zip(records.values(), labels, strict=True) if rec["kind"] == "expert"]
        proportions = temporal_proportions(experts, list(spec.names))
        write_json_atomic(root / "meta" / C.SARM_PROPORTIONS_FILE, proportions)
        expert_recs = [r for r in records.values() if r["kind"] == "expert"]
        attempts = sum(r["retries"] + 1 for r in expert_recs)
        write_json_atomic(root / "meta" / C.STDR_META_FILE, {
            **source_meta,
            **spec.to_json(),
            "active_labels": {"annotator": "truth"},
            "temporal_proportions": proportions,
            "expert_attempts": attempts,
            "expert_retries": attempts - len(expert_recs),
            "expert_success_rate": len(expert_recs) / attempts if attempts else None,
            "rollout_seconds": sum(r.get("rollout_seconds", 0.0) for r in records.values()),
        })

    return finish


def convert_metaworld(config: MetaWorldConfig, out: Path, *, episodes: int = 30, negatives: int = 5,
                      seed: int = 0, resume: bool = False, overwrite: bool = False,
                      vcodec: str | None = None, progress: bool = True, background_writer: bool = True,
                      policy=None, policy_episodes: int = 0, policy_name: str | None = None,
                      failures: int = 0, failure_kinds: tuple[str, ...] | None = None) -> Path:
    """Record `episodes` successful expert demos and `negatives` random rollouts into a dataset at `out`
    (and `policy_episodes` rollouts of `policy`, state -> action, named `policy_name` in the plan;
    and `failures` scripted near misses of each of `failure_kinds`, default: every kind that makes
    sense for the task, stored as kind "failure" with their truth stages and their own seeds).

    With `background_writer`, LeRobot writes each episode in a background process while the next one
    is simulated and rendered, so its per-episode encoding and statistics overlap with rendering.
    """
    from stdr_data.sources.metaworld import failure_kinds as task_failure_kinds
    from stdr_data.sources.simulator import check_failure_kinds

    allowed = task_failure_kinds(config.task)
    kinds = check_failure_kinds(failure_kinds or allowed, allowed, config.task) if failures else ()
    settings = {"platform": PLATFORM, **asdict(config), "cameras": list(config.cameras)}
    if failures:
        settings |= {"failures": failures, "failure_kinds": list(kinds)}
    return _convert(lambda: MetaWorldSource(config, policy=policy), settings, PLATFORM, ROBOT_TYPE, config, out,
                    episodes=episodes, negatives=negatives, seed=seed, resume=resume, overwrite=overwrite,
                    vcodec=vcodec, progress=progress, background_writer=background_writer,
                    policy_episodes=policy_episodes, policy_name=policy_name, failures=failures,
                    failure_kinds=kinds)


def convert_maniskill(config, out: Path, *, episodes: int = 30, negatives: int = 5, seed: int = 0,
                      resume: bool = False, overwrite: bool = False, vcodec: str | None = None,
                      progress: bool = True, background_writer: bool = True,
                      policy=None, policy_episodes: int = 0, policy_name: str | None = None) -> Path:
    """The same for a ManiSkill 3 task (`stdr_data.sources.maniskill.ManiSkillConfig`)."""
    from stdr_data.sources import maniskill

    settings = {"platform": maniskill.PLATFORM, **asdict(config), "cameras": list(config.cameras),
                "control_mode": maniskill.CONTROL_MODE}
    return _convert(lambda: maniskill.ManiSkillSource(config, policy=policy), settings, maniskill.PLATFORM,
                    maniskill.ROBOT_TYPE, config, out, episodes=episodes, negatives=negatives, seed=seed,
                    resume=resume, overwrite=overwrite, vcodec=vcodec, progress=progress,
                    background_writer=background_writer, policy_episodes=policy_episodes, policy_name=policy_name)


def convert_kitchen(config, out: Path, *, episodes: int = 30, negatives: int = 5, seed: int = 0,
                    resume: bool = False, overwrite: bool = False, vcodec: str | None = None, progress: bool = True,
                    background_writer: bool = True, policy=None, policy_episodes: int = 0,
                    policy_name: str | None = None) -> Path:
    """Franka Kitchen into a LeRobot dataset, truth stages from the completed sub-tasks. With a
    `KitchenMinariConfig`, every episode of the Minari dataset is replayed and rendered (the counts
    and seed do not apply); with a `KitchenScriptedConfig`, scripted experts and random rollouts are
    recorded like MetaWorld's."""
    from stdr_data.sources import kitchen

    if isinstance(config, kitchen.KitchenMinariConfig):
        source = kitchen.KitchenMinariSource(config)
        settings = {"platform": kitchen.PLATFORM, "dataset": str(config.dataset), "tasks": list(source.tasks),
                    "size": config.size, "max_episodes": config.max_episodes, "cameras": list(config.cameras),
                    "dataset_episodes": source.num_episodes}
        return _convert(lambda: source, settings, kitchen.PLATFORM, kitchen.ROBOT_TYPE, config, out,
                        episodes=source.num_episodes, negatives=0, seed=0, resume=resume, overwrite=overwrite,
                        vcodec=vcodec, progress=progress, background_writer=background_writer, policy_episodes=0,
                        policy_name=None, inputs=(Path(config.dataset),) if Path(config.dataset).exists() else ())
    settings = {"platform": kitchen.PLATFORM, **asdict(config), "cameras": list(config.cameras), "scripted": True}
    return _convert(lambda: kitchen.KitchenScriptedSource(config, policy=policy), settings, kitchen.PLATFORM,
                    kitchen.ROBOT_TYPE, config, out, episodes=episodes, negatives=negatives, seed=seed,
                    resume=resume, overwrite=overwrite, vcodec=vcodec, progress=progress,
                    background_writer=background_writer, policy_episodes=policy_episodes, policy_name=policy_name)


def _convert(make_source, settings: dict, platform: str, robot_type: str, config, out: Path, *, episodes: int,
             negatives: int, seed: int, resume: bool, overwrite: bool, vcodec: str | None, progress: bool,
             background_writer: bool, policy_episodes: int, policy_name: str | None, failures: int = 0,
             failure_kinds: tuple[str, ...] = (), inputs: tuple[Path, ...] = ()) -> Path:
    """Plan, record (journaled, resumable) and publish a simulator's episodes as a LeRobot dataset
    (`inputs`: folders it reads, which `out` must not be)."""
    plan = episode_plan(episodes, negatives, policy_episodes, failures, failure_kinds)
    settings = {**settings, "episodes": episodes, "negatives": negatives, "seed": seed, "vcodec": vcodec}
    if policy_episodes:
        settings |= {"policy_episodes": policy_episodes, "policy": policy_name}
    with make_source() as source, StagedDatasetWriter(out, settings, resume=resume, overwrite=overwrite,
                                                      inputs=inputs) as writer:  # cameras are validated first
        if writer.already_complete:
            print(f"{writer.out} is already complete with these settings; nothing to do.")
            return writer.out
        source_meta = {"platform": platform, "robot_type": robot_type, "cameras": list(config.cameras),
                       "image_size": [config.size, config.size], "fps": source.fps,
                       "render_profile": getattr(config, "render_profile", "full")}
        appender = {
            "root": writer.dataset_dir, "repo_id": f"stdr/{platform}-{config.task}", "fps": source.fps,
            "features": C.frame_features(list(config.cameras), config.size, config.size,
                                         source.state_dim, source.action_dim),
            "robot_type": robot_type, "vcodec": vcodec,
        }
        with AppenderProcess(appender, background=background_writer) as dataset:
            _record_episodes(source, writer, dataset, plan, seed, progress)
            dataset.finalize()
        records = writer.completed()
        missing = [name for name, _, _ in plan if name not in records]
        if missing:
            raise RuntimeError(f"cannot publish {writer.out}: episodes not recorded: {missing[:10]}")
        return writer.publish({name: records[name] for name, _, _ in plan},
                              finish=_finish(source.spec, source.fps, source_meta))


def _record_episodes(source, writer: StagedDatasetWriter, dataset: AppenderProcess,
                     plan: list[tuple[str, str, int]], seed: int, progress: bool) -> None:
    """Append every planned episode in order: journaled ones are replayed, the others simulated."""
    done = writer.completed()
    retries = sum(r["retries"] for r in done.values())
    task = source.spec.instruction
    bar = tqdm(plan, desc=source.config.task, unit="ep", disable=not progress)
    for name, kind, slot in bar:
        if name in done:
            rec = done[name]
            dataset.append(writer.journal_dir / f"{name}.npz", rec["kind"], rec["seed"], task)
            continue
        t0 = time.perf_counter()
        failure = kind.removeprefix("failure:") if kind.startswith("failure:") else None
        if failure is not None:
            ep = source.failure_episode(seed, slot, failure)
        else:
            episode = {"expert": source.expert_episode, "random": source.random_episode,
                       "policy": source.policy_episode}
            ep = episode[kind](seed, slot)
        kind = ep.kind  # a replayed demo that fails is stored as a failure
        retries += ep.retries if failure is None else 0
        record = {
            "kind": kind, "slot": slot, "seed": ep.seed, "retries": ep.retries, "success": ep.succeeded,
            **({"failure_kind": failure} if failure is not None else {}),
            "length": len(ep),
            "segments": [[s.stage, s.start, s.end] for s in labels_to_segments(np.array(ep.truth_stage))],
            "grasp_frames": int(np.sum(ep.truth_grasp)),
            "rollout_seconds": time.perf_counter() - t0,
        }
        dataset.append(writer.journal(name, ep, record), kind, ep.seed, task)
        bar.set_postfix(retries=retries, frames=len(ep))
    bar.close()
