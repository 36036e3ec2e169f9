"""What every simulator source shares: per-episode seeds, the expert retry loop, the context manager.

A source implements `rollout(kind, seed) -> Episode` (kinds: expert, random, policy) and `close()`,
and has a `config` with `task` and `max_retries`; the converter (stdr_data.convert) calls
`expert_episode` / `random_episode` / `policy_episode` with (base seed, slot).
"""

from __future__ import annotations

import numpy as np

from stdr_data.sources.episode import Episode

_KIND_CODES = {"expert": 0, "random": 1, "policy": 2, "failure": 3}
# Scripted near misses (the episodes a learning agent produces; see MetaWorldSource.rollout)
FAILURE_KINDS: tuple[str, ...] = ("stop-early", "miss-grasp", "drop", "wrong-goal", "overshoot")


def episode_seed(base_seed: int, kind: str, slot: int, retry: int = 0, variant: int | None = None) -> int:
    """A seed for one episode attempt, independent of every other attempt's (a failure kind's
    episodes have their own stream, `variant`: the kind's index in FAILURE_KINDS)."""
    entropy = [base_seed, _KIND_CODES[kind], slot, retry] + ([] if variant is None else [variant])
    seq = np.random.SeedSequence(entropy)
    return int(seq.generate_state(1, dtype=np.uint32)[0])


def check_failure_kinds(kinds, allowed: tuple[str, ...], task: str) -> tuple[str, ...]:
    """`--failure-kinds` as a tuple, refused when a kind is unknown or makes no sense for `task`."""
    kinds = tuple(kinds)
    unknown = [k for k in kinds if k not in FAILURE_KINDS]
    if unknown:
        raise ValueError(f"--failure-kinds: unknown kind(s) {unknown}; known: {', '.join(FAILURE_KINDS)}")
    unfit = [k for k in kinds if k not in allowed]
    if unfit:
        raise ValueError(f"--failure-kinds: {', '.join(unfit)} make(s) no sense for {task}; its kinds: "
                         f"{', '.join(allowed)}")
    if not kinds or len(set(kinds)) != len(kinds):
        raise ValueError(f"--failure-kinds must be distinct kinds, got {list(kinds)}")
    return kinds


class ExpertFailed(RuntimeError):
    pass


class EpisodeLength:
    """When a rollout of one kind stops, the same on every platform: experts `tail` frames after the
    first success or at the horizon; random rollouts after `negative_length` frames (at most the
    horizon); policy rollouts at success (as in RL) or the horizon."""

    def __init__(self, kind: str, *, horizon: int, tail: int, negative_length: int, has_policy: bool,
                 source: str, failure_length: int | None = None) -> None:
        if kind == "expert":
            self.max_frames, self.tail = horizon, tail
        elif kind == "failure":  # near misses run their full length (they must never succeed)
            self.max_frames, self.tail = min(failure_length or horizon, horizon), None
        elif kind == "random":
            self.max_frames, self.tail = min(negative_length, horizon), None
        elif kind == "policy":
            if not has_policy:
                raise ValueError(f"policy episodes need {source}(config, policy=...)")
            self.max_frames, self.tail = horizon, 0
        else:
            raise ValueError(f"unknown episode kind {kind!r}")
        self.first_success: int | None = None

    def done(self, t: int, success: bool) -> bool:
        """After frame t (whose action led to `success`): stop here?"""
        if self.first_success is None and success:
            self.first_success = t
        return self.tail is not None and self.first_success is not None and t >= self.first_success + self.tail


class SimulatorSource:
    def rollout(self, kind: str, seed: int) -> Episode:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def expert_episode(self, base_seed: int, slot: int) -> Episode:
        """A successful expert episode for `slot`; failed attempts are retried with the next seed."""
        for retry in range(self.config.max_retries + 1):
            ep = self.rollout("expert", episode_seed(base_seed, "expert", slot, retry))
            if ep.succeeded:
                ep.retries = retry
                return ep
        raise ExpertFailed(f"{self.config.task}: the scripted expert failed {self.config.max_retries + 1} "
                           f"times in a row for episode slot {slot}")

    def random_episode(self, base_seed: int, slot: int) -> Episode:
        return self.rollout("random", episode_seed(base_seed, "random", slot))

    def failure_episode(self, base_seed: int, slot: int, failure: str) -> Episode:
        """A scripted near miss of kind `failure` that does not succeed; attempts that succeed anyway
        (the perturbation did not matter for that configuration) are retried with the next seed."""
        variant = FAILURE_KINDS.index(failure)
        for retry in range(self.config.max_retries + 1):
            ep = self.rollout("failure", episode_seed(base_seed, "failure", slot, retry, variant), failure=failure)
            if not ep.succeeded:
                ep.retries = retry
                return ep
        raise ExpertFailed(f"{self.config.task}: {self.config.max_retries + 1} scripted '{failure}' failures in a "
                           f"row succeeded anyway (slot {slot}); that kind does not make a near miss on this task")

    def policy_episode(self, base_seed: int, slot: int) -> Episode:
        return self.rollout("policy", episode_seed(base_seed, "policy", slot))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SeedStream:
    """The RL task envs' reset seeds: `reset(seed=s)` restarts a reproducible stream, and the unseeded
    resets that follow (SB3's auto-resets) draw their episode seeds from it."""

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)

    def next(self, seed: int | None = None) -> int:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        return int(self._rng.integers(2**31))
