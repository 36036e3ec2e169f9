"""Training the STDR reward model on cached frame features (recipes.train_reward drives this).

One optimiser over all parts, one loss per part, summed:
- stage discriminator: cross-entropy on windows of expert frames (labels: the active annotation)
  and of the negatives (label 0: out of the task, the initial stage);
- VAE: reconstruction + beta*KL on expert windows, plus a hinge pushing the negatives'
  reconstruction error above a margin (the paper's random-rollout negatives);
- grasp gate: BCE on the `grasp` labels of expert frames;
- progress (paper §III-C): on clips of consecutive frames inside one stage segment, conditioned on
  the true stage: L_reg (MSE to t/(T_k - 1)), L_rank (margin ranking of a later over an earlier
  frame i < j of the same trajectory and stage, the pairs drawn from anywhere in the segment, as
  the paper takes them; `rank_pairs="clip"` keeps the old pairs inside the 8-frame clips, at most
  7 frames apart, which in long segments cannot meet the margin and fight L_reg), L_iso (penalty
  on steps against the target's direction), L_cons (L1 between a weak and a strong augmentation
  of the same frame, drawn each step from a small cached bank of pairs). A share of the clips is
  rewound ReWiND-style: played forward then partly backward, targets following the frames' true
  progress, so L_iso asks the estimate to fall where the clip plays backward.
After training: delta is the geometric mean of the experts' 99th-percentile VAE error and the
negatives' median error, and at least twice the former (3x without negatives), so held-out demos do
not reset themselves; the retrieval database and per-stage Mahalanobis statistics are built from
the experts. The discriminator also sees the weak/strong augmented views (when cached), which makes
it hold up on episodes from other seeds.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import torch.nn.functional as F

from stdr_models.configuration_stdr import STDRConfig
from stdr_models.features import EpisodeData, windows
from stdr_models.modeling_stdr import STDRRewardModel

log = logging.getLogger(__name__)
CLIP = 8


def stage_progress(stage: np.ndarray) -> np.ndarray:
    """Intra-stage progress t / (T_k - 1) of every frame (1.0 in one-frame segments)."""
    out = np.zeros(len(stage), dtype=np.float32)
    starts = np.flatnonzero(np.r_[True, np.diff(stage) != 0])
    ends = np.r_[starts[1:], len(stage)]
    for s, e in zip(starts, ends, strict=True):
        n = e - s
        out[s:e] = np.arange(n) / (n - 1) if n > 1 else 1.0
    return out


def _targets(ep: EpisodeData, cfg: STDRConfig) -> tuple[np.ndarray, np.ndarray]:
    """(stage labels, progress targets) as the model is trained: per stage, or global when the
    discriminator is ablated (progress-only: one stage spanning the episode)."""
    if cfg.use_stage:
        return ep.stage.astype(np.int64), stage_progress(ep.stage)
    n = len(ep)
    return np.zeros(n, dtype=np.int64), (np.arange(n) / max(n - 1, 1)).astype(np.float32)


def _clip_indices(rng: np.random.Generator, stage: np.ndarray, rewind: bool) -> np.ndarray:
    """Frame indices of a clip inside one stage segment; rewound clips go forward then back."""
    starts = np.flatnonzero(np.r_[True, np.diff(stage) != 0])
    ends = np.r_[starts[1:], len(stage)]
    seg = rng.integers(len(starts))
    s, e = starts[seg], ends[seg]
    n = e - s
    if n <= 1:
        return np.full(CLIP, s)
    if rewind and n >= 3:
        fwd = rng.integers(2, min(CLIP, n) + 1)
        t0 = rng.integers(s, e - fwd + 1)
        forward = np.arange(t0, t0 + fwd)
        back = forward[-2::-1][: CLIP - fwd]
        idx = np.concatenate([forward, back])
        return np.pad(idx, (0, CLIP - len(idx)), mode="edge")
    t0 = rng.integers(s, max(s + 1, e - CLIP + 1))
    return np.clip(np.arange(t0, t0 + CLIP), s, e - 1)


def train_stdr(cfg: STDRConfig, episodes: list[EpisodeData], *, device: str = "cpu", progress: bool = True,
               steps: int | None = None) -> tuple[STDRRewardModel, dict]:
    from tqdm import tqdm

    experts = [e for e in episodes if e.kind == "expert"]
    negatives = [e for e in episodes if e.kind != "expert"]
    if not experts:
        raise ValueError("no expert episodes to train on")
    if cfg.use_stage and any(e.stage is None for e in experts):
        raise ValueError("expert episodes have no stage labels: annotate the dataset first (stdr-data annotate)")
    want_cons = cfg.lambda_cons > 0 and all({"weak", "strong"} <= set(e.feats) for e in experts)
    # the bank of augmentation pairs every expert has (weak/strong, weak1/strong1, ...)
    draws = [d for d in range(16) if all({f"weak{d or ''}", f"strong{d or ''}"} <= set(e.feats) for e in experts)]
    draws = draws[: next((i for i, d in enumerate(draws) if d != i), len(draws))]
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)

    all_feats = np.concatenate([e.feats["plain"] for e in experts])
    mean, std = all_feats.mean(0), all_feats.std(0)
    # Features (nearly) constant on the experts (a ReLU channel that never fires on a fixed camera's
    # demos) would blow up under a plain 1/std: random and policy frames land 1e5 sigmas out and the
    # VAE overflows. Floor each std at a tenth of the typical one.
    std = np.maximum(std, max(0.1 * float(np.median(std)), 1e-5))
    labels = [_targets(e, cfg) for e in experts]
    wins = [windows((e.feats["plain"] - mean) / std, cfg.window) for e in experts]
    neg_wins = [windows((e.feats["plain"] - mean) / std, cfg.window) for e in negatives]
    X = torch.from_numpy(np.concatenate(wins)).float()
    Y = torch.from_numpy(np.concatenate([lab[0] for lab in labels]))
    G = (torch.from_numpy(np.concatenate([e.grasp for e in experts])).float()
         if cfg.gate_grasp and all(e.grasp is not None for e in experts) else None)
    XN = torch.from_numpy(np.concatenate(neg_wins)).float() if neg_wins else None
    XA = ({v: torch.from_numpy(np.concatenate([windows((e.feats[v] - mean) / std, cfg.window) for e in experts]))
           .float() for v in ("weak", "strong")} if want_cons else None)
    cons_views = [f"{v}{d or ''}" for d in draws for v in ("weak", "strong")] if want_cons else []
    norm = {v: [torch.from_numpy((e.feats[v] - mean) / std).float() for e in experts]
            for v in ("plain", *cons_views)}

    model = STDRRewardModel(cfg).to(device)
    model.feat_mean.copy_(torch.from_numpy(mean))
    model.feat_std.copy_(torch.from_numpy(std))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    n = len(X)
    total = steps or max(1, cfg.epochs * (n // cfg.batch_size + 1))
    history: list[dict] = []
    model.train()
    bar = tqdm(range(total), desc="training STDR", unit="step", disable=not progress)
    for step in bar:
        idx = torch.from_numpy(rng.integers(0, n, cfg.batch_size))
        xb = X[idx].to(device)
        loss = torch.zeros((), device=device)
        logs = {}
        # stage discriminator (negatives count as stage 0), on a random view of the windows
        if cfg.use_stage:
            view = "plain" if XA is None else ("plain", "weak", "strong")[step % 3]
            xs = xb if view == "plain" else XA[view][idx].to(device)
            ys = Y[idx].to(device)
            if XN is not None:
                nidx = torch.from_numpy(rng.integers(0, len(XN), max(1, cfg.batch_size // 4)))
                xs = torch.cat([xs, XN[nidx].to(device)])
                ys = torch.cat([ys, torch.zeros(len(nidx), dtype=torch.long, device=device)])
            ce = F.cross_entropy(model.discriminator(xs), ys)
            loss, logs["ce"] = loss + ce, ce.item()
        # VAE
        negatives = None
        if XN is not None:
            negatives = XN[torch.from_numpy(rng.integers(0, len(XN), max(1, cfg.batch_size // 4)))].to(device)
        vae = model.vae_loss(xb, negatives)
        loss, logs["vae"] = loss + vae, vae.item()
        # grasp gate
        if G is not None:
            bce = F.binary_cross_entropy_with_logits(model.grasp(xb[:, -1]).squeeze(-1), G[idx].to(device))
            loss, logs["grasp"] = loss + bce, bce.item()
        # progress on clips (some rewound)
        if cfg.use_progress:
            clips, tgt, stg = [], [], []
            for _ in range(max(1, cfg.batch_size // CLIP)):
                i = rng.integers(len(experts))
                st, pr = labels[i]
                c = _clip_indices(rng, st, rewind=rng.random() < cfg.rewind_prob)
                clips.append((i, c))
                tgt.append(pr[c])
                stg.append(st[c])
            tgt_t = torch.from_numpy(np.stack(tgt)).to(device)  # (C, CLIP)
            stg_t = torch.from_numpy(np.stack(stg)).to(device)
            f = torch.stack([norm["plain"][i][torch.from_numpy(c)] for i, c in clips]).to(device)
            p, _ = model.progress(f, stg_t)
            reg = F.mse_loss(p, tgt_t)
            dt = tgt_t[:, 1:] - tgt_t[:, :-1]
            dp = p[:, 1:] - p[:, :-1]
            iso = F.relu(-dp * torch.sign(dt)).mean()
            if cfg.rank_pairs == "clip":  # every later/earlier pair of distinct targets inside the clip
                later = tgt_t[:, :, None] > tgt_t[:, None, :] + 1e-6
                margins = F.relu(cfg.rank_margin - (p[:, :, None] - p[:, None, :]))
                rank = (margins * later).sum() / later.sum().clamp_min(1)
            else:  # pairs i < j from anywhere in the clip's stage segment of the same trajectory
                rank = _segment_rank_loss(model, rng, [(i, int(stg[n][0])) for n, (i, _) in enumerate(clips)],
                                          labels, norm["plain"], cfg.rank_margin, device)
            prog = cfg.lambda_reg * reg + cfg.lambda_rank * rank + cfg.lambda_iso * iso
            if want_cons:
                d = draws[int(rng.integers(len(draws)))]
                fw = torch.stack([norm[f"weak{d or ''}"][i][torch.from_numpy(c)] for i, c in clips]).to(device)
                fs = torch.stack([norm[f"strong{d or ''}"][i][torch.from_numpy(c)] for i, c in clips]).to(device)
                cons = (model.progress(fw, stg_t)[0] - model.progress(fs, stg_t)[0]).abs().mean()
                prog = prog + cfg.lambda_cons * cons
                logs["cons"] = cons.item()
            loss = loss + prog
            logs |= {"reg": reg.item(), "rank": rank.item(), "iso": iso.item()}
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 50 == 0 or step == total - 1:
            history.append({"step": step, "loss": loss.item(), **logs})
            bar.set_postfix(loss=f"{loss.item():.3f}")
    model.eval()
    stats = _calibrate(model, cfg, X, XN, labels, norm["plain"], device)
    return model, {"steps": total, "history": history, **stats}


def _segment_rank_loss(model: STDRRewardModel, rng: np.random.Generator, picks: list[tuple[int, int]], labels,
                       norm_plain, margin: float, device, pairs: int = CLIP) -> torch.Tensor:
    """Margin ranking on `pairs` frame pairs i < j per (episode, stage) pick, drawn uniformly from
    the whole stage segment (the whole trajectory when the discriminator is ablated)."""
    early, late, stages, eps = [], [], [], []
    for ep, stage in picks:
        frames = np.flatnonzero(labels[ep][0] == stage)  # one contiguous segment: labels are monotone
        if len(frames) < 2:
            continue
        ij = np.sort(np.stack([rng.choice(frames, 2, replace=False) for _ in range(pairs)]), axis=1)
        early.append(ij[:, 0])
        late.append(ij[:, 1])
        stages.append(np.full(pairs, stage))
        eps.append(np.full(pairs, ep))
    if not early:
        return torch.zeros((), device=device)
    a, b, s, e = (np.concatenate(x) for x in (early, late, stages, eps))
    fa = torch.stack([norm_plain[int(k)][int(t)] for k, t in zip(e, a, strict=True)]).to(device)
    fb = torch.stack([norm_plain[int(k)][int(t)] for k, t in zip(e, b, strict=True)]).to(device)
    st = torch.from_numpy(s).long().to(device)
    pa, _ = model.progress(fa, st)
    pb, _ = model.progress(fb, st)
    return F.relu(margin - (pb - pa)).mean()


@torch.no_grad()
def _calibrate(model: STDRRewardModel, cfg: STDRConfig, X, XN, labels, norm_plain, device) -> dict:
    """delta from data; the retrieval database and per-stage Mahalanobis statistics from experts."""
    err_e = torch.cat([model.vae_error(X[i : i + 1024].to(device)) for i in range(0, len(X), 1024)]).cpu()
    q99 = float(torch.quantile(err_e, 0.99))
    delta = 3.0 * q99
    if XN is not None:
        # Errors spread over decades: take the geometric middle between the experts' 99th percentile and
        # the negatives' median (a random rollout's first frames look like a demo's and stay below it).
        err_n = torch.cat([model.vae_error(XN[i : i + 1024].to(device)) for i in range(0, len(XN), 1024)]).cpu()
        delta = max(2.0 * q99, float(np.sqrt(q99 * float(torch.quantile(err_n, 0.5)))))
    model.config.delta = delta

    hs, ps, ss = [], [], []
    for (st, pr), fn in zip(labels, norm_plain, strict=True):
        w = torch.from_numpy(windows(fn.numpy(), cfg.window)).to(device)
        s = torch.from_numpy(st).to(device)
        hs.append(model.progress.fused(w, s[:, None].expand(-1, w.shape[1])).mean(1).cpu())
        ps.append(torch.from_numpy(pr))
        ss.append(torch.from_numpy(st))
    db_h, db_p, db_s = torch.cat(hs), torch.cat(ps), torch.cat(ss)
    dim = db_h.shape[1]
    model.db_h = db_h.to(device)
    model.db_progress = db_p.float().to(device)
    model.db_stage = db_s.long().to(device)
    for k in range(model.k_eff):
        hk = db_h[db_s == k]
        if len(hk) < 2:
            continue
        mu = hk.mean(0)
        cov = torch.cov(hk.T)
        shrink = 0.1 * torch.trace(cov) / dim + 1e-4
        model.stage_mean[k] = mu.to(device)
        model.stage_precision[k] = torch.linalg.inv(cov + shrink * torch.eye(dim)).to(device)
    d = model.distance(db_h.to(device), db_s.to(device)).cpu()
    return {"delta": delta, "vae_error_expert_q99": q99, "expert_distance_q99": float(torch.quantile(d, 0.99)),
            "database_size": int(len(db_h))}
