"""The VLM stage annotator (paper §III-B): sampled frames -> JSON segments -> validated labels.

Per expert episode, N frames are sampled uniformly with their original indices and sent with the
task description. Ill-formed answers are re-queried (bounded tries; the model is told what was
wrong; every try is logged with its reason). K is fixed per task by robust aggregation over
reference demos (mode of the segment counts, trimmed mean as tie-break); episodes whose count
differs are re-queried with K fixed, and if the model still disagrees after the last try, its last
well-formed answer is reconciled to K (shortest adjacent segments merged / longest split at its
middle) and the episode is reported as reconciled. Answers that validated are cached on disk,
keyed by the episode's frames, the frame indices, the prompt, the model and the server, so a re-run
costs nothing and a crashed run resumes where it stopped; rejected answers are never cached (they
stay in the log and the report), so a fixed server is asked again. `--refresh-cache` asks again
anyway (and stores the new answers), `--no-cache` neither reads nor writes the cache.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from stdr_data.annotate.answers import AnswerError, parse_segments, reconcile_k
from stdr_data.annotate.backends import VLMBackend
from stdr_data.annotate.kselect import robust_k
from stdr_data.annotate.prompt import PROMPT_VERSION, build_messages, sample_indices
from stdr_data.segments import Segment, segments_to_labels

log = logging.getLogger(__name__)


class AnnotationFailed(RuntimeError):
    pass


@dataclass
class VLMSettings:
    frames: int = 16  # frames sampled per episode
    k: int | None = None  # fixed K; None: robust aggregation over reference demos
    reference: int = 10  # reference demos used to choose K
    max_tries: int = 4  # queries per episode (first + re-queries)
    concurrency: int = 4  # requests in flight
    trim: float = 0.2  # trimmed-mean fraction for the K tie-break


@dataclass
class EpisodeRequest:
    episode: int
    num_frames: int
    task: str
    fetch: Callable[[list[int]], list[np.ndarray]]  # frame indices -> HxWx3 uint8 images


@dataclass
class EpisodeResult:
    episode: int
    segments: list[Segment]
    tries: int
    reasons: list[str] = field(default_factory=list)
    reconciled: bool = False


class ResponseCache:
    """One JSON file per answer, named by the hash of everything that determines it."""

    def __init__(self, directory: Path | None, *, read: bool = True, write: bool = True) -> None:
        """`read=False`: every answer is asked again (--refresh-cache); `write=False` too: nothing
        is stored (--no-cache)."""
        self.dir = Path(directory) if directory is not None else None
        self.read, self.write = read and self.dir is not None, write and self.dir is not None
        if self.write:
            self.dir.mkdir(parents=True, exist_ok=True)
        self.hits = self.misses = 0

    @staticmethod
    def key(*parts: str) -> str:
        h = hashlib.sha256()
        for p in parts:
            h.update(p.encode())
            h.update(b"\0")
        return h.hexdigest()

    def get(self, key: str) -> str | None:
        path = self.dir / f"{key}.json" if self.read else None
        if path is not None and path.exists():
            self.hits += 1
            return json.loads(path.read_text())["answer"]
        self.misses += 1
        return None

    def put(self, key: str, answer: str, meta: dict) -> None:
        """Store an answer that validated (rejected ones are never stored)."""
        if not self.write:
            return
        path = self.dir / f"{key}.json"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"answer": answer, **meta}))
        os.replace(tmp, path)


def default_cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "stdr" / "vlm"


class VLMAnnotator:
    name = "vlm"

    def __init__(self, backend: VLMBackend, settings: VLMSettings, cache: ResponseCache) -> None:
        self.backend = backend
        self.settings = settings
        self.cache = cache
        self._frames: dict[int, tuple[list[int], list[np.ndarray], str]] = {}
        # the server is part of an answer's identity: the same model name elsewhere is another model
        self._server = str(getattr(backend, "url", None) or type(backend).__name__)

    def info(self) -> dict:
        return {"annotator": self.name, "model": self.backend.model, "prompt_version": PROMPT_VERSION,
                **asdict(self.settings)}

    # -- one episode ------------------------------------------------------------------------
    def _prepare(self, req: EpisodeRequest) -> None:
        if req.episode in self._frames:
            return
        try:
            indices = sample_indices(req.num_frames, self.settings.frames)
        except ValueError as e:
            raise AnnotationFailed(f"episode {req.episode}: {e}") from e
        frames = req.fetch(indices)
        h = hashlib.sha256()
        for f in frames:
            h.update(np.ascontiguousarray(f).tobytes())
        self._frames[req.episode] = (indices, frames, h.hexdigest())

    def segment(self, req: EpisodeRequest, k: int | None) -> EpisodeResult:
        """Query until a well-formed answer (with K stages when k is given) or the tries run out."""
        indices, frames, content = self._frames[req.episode]
        messages = build_messages(req.task, frames, indices, req.num_frames, k)
        reasons: list[str] = []
        well_formed: list[Segment] | None = None
        for attempt in range(1, self.settings.max_tries + 1):
            text_parts = [json.dumps(m["content"] if isinstance(m["content"], str) else
                                     [p for p in m["content"] if p["type"] == "text"]) for m in messages]
            key = self.cache.key(PROMPT_VERSION, self.backend.model, self._server, content, json.dumps(indices),
                                 *text_parts)
            answer = self.cache.get(key)
            cached = answer is not None
            if answer is None:
                answer = self.backend.complete(messages)
            try:
                segs = parse_segments(answer, req.num_frames, indices)
                well_formed = segs
                if k is not None and len(segs) != k:
                    raise AnswerError(f"wrong number of stages: expected {k}, got {len(segs)}")
                if not cached:
                    self.cache.put(key, answer, {"episode": req.episode, "model": self.backend.model,
                                                 "server": self._server, "k": k})
                return EpisodeResult(req.episode, segs, attempt, reasons)
            except AnswerError as e:
                reasons.append(str(e))
                log.warning("episode %d, try %d/%d: ill-formed answer (%s), not cached: %r%s", req.episode, attempt,
                            self.settings.max_tries, e, answer[:200],
                            "; re-querying" if attempt < self.settings.max_tries else "")
                messages = [*messages, {"role": "assistant", "content": answer},
                            {"role": "user", "content": f"That answer is invalid: {e}. Answer again with the "
                                                        "corrected JSON only."}]
        if k is not None and well_formed is not None:
            log.warning("episode %d: still %d stages after %d tries; reconciled to K=%d", req.episode,
                        len(well_formed), self.settings.max_tries, k)
            return EpisodeResult(req.episode, reconcile_k(well_formed, k), self.settings.max_tries, reasons,
                                 reconciled=True)
        raise AnnotationFailed(f"episode {req.episode}: no valid segmentation after {self.settings.max_tries} "
                               f"tries ({'; '.join(reasons)})")

    # -- a dataset ----------------------------------------------------------------------------
    def annotate(self, requests: list[EpisodeRequest]) -> tuple[dict[int, np.ndarray], dict]:
        """Labels for every requested (expert) episode, and a report (K, counts, tries, reconciled)."""
        if not requests:
            raise AnnotationFailed("no expert episodes to annotate")
        for r in requests:  # decode frames here, in one thread; only the queries run concurrently
            self._prepare(r)
        s = self.settings
        results: dict[int, EpisodeResult] = {}
        with ThreadPoolExecutor(max_workers=max(1, s.concurrency)) as pool:
            if s.k is None:
                refs = requests[: max(1, s.reference)]
                for res in pool.map(lambda r: self.segment(r, None), refs):
                    results[res.episode] = res
                counts = [len(results[r.episode].segments) for r in refs]
                k = robust_k(counts, s.trim)
            else:
                counts, k = [], s.k
            todo = [r for r in requests if r.episode not in results or len(results[r.episode].segments) != k]
            for res in pool.map(lambda r: self.segment(r, k), todo):
                prev = results.get(res.episode)
                if prev is not None:
                    res.tries += prev.tries
                    res.reasons = prev.reasons + [f"had {len(prev.segments)} stages, re-queried with K={k}"]
                results[res.episode] = res
        labels = {r.episode: segments_to_labels(results[r.episode].segments, r.num_frames) for r in requests}
        report = {
            "k": k, "reference_counts": counts,
            "episodes": {e: {"tries": res.tries, "reasons": res.reasons, "reconciled": res.reconciled}
                         for e, res in sorted(results.items())},
            "reconciled": sorted(e for e, res in results.items() if res.reconciled),
            "cache_hits": self.cache.hits, "cache_misses": self.cache.misses,
        }
        return labels, report
