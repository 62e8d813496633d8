"""Post-training's RL term: loss = (1 - lambda) * SFT + lambda * PPO-clip on the Gaussian trajectory head.

- Rollouts: `SamplingPolicy` drives the trajectory it samples from N(mean, std^2), std = min(exp(log_std),
  max_std) per waypoint coordinate, and reports that trajectory's log-probability; evaluation drives the mean.
- Data: the rows of a collected build that carry an RL record (`rl_action, rl_log_prob, rl_return, rl_memory,
  rl_target_text`, read through `datasets` by column name), each rebuilt as the learner saw it: its own memory and
  target text, the same history frames (dynamic FPS over the episode's steps).
- Advantages, REINFORCE++-style: the discounted returns normalised over the whole rollout batch (the RL rows of the
  data given, i.e. one round's collection): A = (G - mean G) / std G; no critic.
- PPO-clip per coordinate, as LLM PPO takes one ratio per token: the head's Gaussian is diagonal, so each of the
  (n, 3) waypoint coordinates is one factor with its own ratio r = exp(logp_new - logp_old) and the step's
  advantage; L = -mean(max(min(r A, clip(r, 1 - eps, 1 + eps) A), c A)) over rows and coordinates, the max with
  c A (dual clip, c = 3) bounding the pessimistic side for A < 0. A joint ratio over the 24 coordinates was tried
  first: at std 0.05 a mean moved 0.1 m by post-training makes it e^50, and in the loop experiment 98 % of ratios
  were clipped with a mean of 4e6, their gradients eating the clipped gradient norm. logp_old is the
  starting weights' (the behaviour policy's) log-probability of the driven trajectory on the published inputs,
  computed once when the run starts and kept in the run folder (`rl_reference.json`), so a resumed run uses the same.
  The behaviour log-probability recorded at collection (`rl_log_prob`) is not used as logp_old because the shards
  hold JPEG frames: the compact model's mean moves about 0.1 m between the raw frame it drove on and its JPEG, a
  log-ratio of about 50 at std 0.05 with no weight changed (every ratio clipped). The gap is logged beside the term.
- KL penalty (`rl.kl` > 0), REINFORCE++'s: each step's reward less kl * (logp_old - logp_ref), the k1 estimate
  against a reference policy (the loop's starting checkpoint, replayed on the same inputs), carried back along the
  episode like the rewards, before the advantages are normalised.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from datasets import load_dataset
from torch.utils.data import DataLoader, Dataset

from sim.collect import SampledAction
from sim.policy import Action
from trainers.config import HistoryConfig, RLConfig, TrainConfig
from trainers.data import NavDataset, ResumableSampler, SampleSpec, Source, collate
from trainers.model import loss_terms
from trainers.policy import CheckpointPolicy

RL_COLUMNS = ("rl_action", "rl_log_prob", "rl_return", "rl_memory", "rl_target_text")
REFERENCE = "rl_reference.json"  # in the run folder: logp_old of every RL row
MAX_LOG_RATIO = 20.0  # |logp_new - logp_old| is capped here so that exp() stays finite
DUAL_CLIP = 3.0  # c of dual-clip PPO: for A < 0 the objective is at least c A, however large the ratio


def trajectory_distribution(mean: torch.Tensor, log_std: torch.Tensor, max_std: float) -> torch.distributions.Normal:
    """The head's diagonal Gaussian over waypoints, its std capped at `max_std` (SFT leaves log-std untrained)."""
    return torch.distributions.Normal(mean, log_std.clamp(max=math.log(max_std)).exp())


def coordinate_log_probs(mean: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor, max_std: float
                         ) -> torch.Tensor:
    """log pi(action) of each of the (n, 3) waypoint coordinates: (B, 3n) for a (B, n, 3) batch."""
    return trajectory_distribution(mean, log_std, max_std).log_prob(action).flatten(1)


def trajectory_log_prob(mean: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor, max_std: float
                        ) -> torch.Tensor:
    """log pi(action) summed over the (n, 3) waypoint coordinates: one value per sample of a (B, n, 3) batch."""
    return coordinate_log_probs(mean, log_std, action, max_std).sum(-1)


def normalised_advantages(returns: np.ndarray) -> np.ndarray:
    """REINFORCE++: returns minus their batch mean, over their batch std (no critic)."""
    returns = np.asarray(returns, np.float64)
    return ((returns - returns.mean()) / (returns.std() + 1e-8)).astype(np.float32)


def discounted_to_episode_end(values: np.ndarray, episodes: np.ndarray, steps: np.ndarray, gamma: float
                              ) -> np.ndarray:
    """sum_k gamma^k values[t + k] over each row's later rows of the same episode (in step order), as the returns
    are summed over the learner's driven steps."""
    out = np.zeros(len(values), np.float64)
    running, current = 0.0, None
    for i in reversed(np.lexsort((steps, episodes))):
        running = float(values[i]) + (gamma * running if episodes[i] == current else 0.0)
        current, out[i] = episodes[i], running
    return out


def ppo_clip(log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantage: torch.Tensor, clip: float
             ) -> dict[str, torch.Tensor]:
    """Dual-clip PPO as a loss to minimise, with the parts logged beside it. `log_prob` and `old_log_prob` are
    (B,) or (B, k) (k factors of one action, e.g. coordinates); `advantage` is (B,), shared by a row's factors."""
    ratio = torch.exp((log_prob - old_log_prob).clamp(-MAX_LOG_RATIO, MAX_LOG_RATIO))
    clipped = ratio.clamp(1.0 - clip, 1.0 + clip)
    advantage = advantage.reshape(-1, *([1] * (ratio.dim() - 1)))
    objective = torch.min(ratio * advantage, clipped * advantage)
    objective = torch.where(advantage < 0, torch.max(objective, DUAL_CLIP * advantage), objective)
    loss = -objective.mean()
    return {"rl_loss": loss, "rl_ratio": ratio.mean().detach(),
            "rl_clip_frac": ((ratio - 1.0).abs() > clip).float().mean(), "rl_adv": advantage.mean()}


class SamplingPolicy(CheckpointPolicy):
    """The checkpoint policy for RL rollouts: it drives a trajectory sampled from its head (seeded per episode)."""

    def __init__(self, checkpoint: str | Path, max_std: float, seed: int = 0, **options: Any):
        super().__init__(checkpoint, **options)
        self.max_std, self.seed, self.episodes = max_std, seed, 0

    def reset(self, context: Any) -> None:
        super().reset(context)
        self.generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.episodes)
        self.episodes += 1

    def action(self, mean: torch.Tensor, log_std: torch.Tensor, stop: bool, memory: str, target: str) -> Action:
        mean, log_std = mean.float().cpu(), log_std.float().cpu()
        std = trajectory_distribution(mean, log_std, self.max_std).stddev
        sample = mean + std * torch.randn(mean.shape, generator=self.generator)
        log_prob = float(trajectory_log_prob(mean[None], log_std[None], sample[None], self.max_std)[0])
        return SampledAction(sample.numpy().astype(np.float32), stop=stop, log_prob=log_prob, memory=memory,
                             target_text=target)


class _LearnerView:
    """A source as the learner saw it: only its RL rows, each with the learner's memory and target text and the
    trajectory it drove. Duck-types the parts of `Source` that `NavDataset` uses."""

    def __init__(self, source: Source, rl: Any, rows: np.ndarray):
        self.source, self.index, self.rl, self.rows = source, source.index, rl, rows

    def spec(self, row: int, history: HistoryConfig) -> SampleSpec:
        r = self.rl.iloc[row]
        return dataclasses.replace(self.source.spec(row, history), memory=r["rl_memory"] or "",
                                   target_text=r["rl_target_text"], trajectory=np.stack(r["rl_action"]))

    def jpeg(self, ref: Any) -> bytes:
        return self.source.jpeg(ref)


class RLDataset(Dataset):
    """The RL rows of the sources `rl_sources` (indices into the training dataset's sources): items as the SFT
    dataset builds them, from the learner's view, plus logp_old per coordinate (after `set_reference`) and the
    normalised advantage (over all these rows: the rollout batch)."""

    def __init__(self, nav: Any, rl_sources: Sequence[int]):
        if not isinstance(nav, NavDataset):
            raise ValueError("rl.lam > 0 needs local shards (streaming: false)")
        views: list[Any] = [_LearnerView(s, None, np.arange(0)) for s in nav.sources]
        for i in rl_sources:
            source = nav.sources[i]
            table = load_dataset(str(source.path), split="train", cache_dir=source.cache_dir)  # the rows of .meta
            missing = [c for c in RL_COLUMNS if c not in table.column_names]
            if missing:
                raise ValueError(f"rl_data {source.path}: shards lack columns {', '.join(missing)} (not collected "
                                 "by a sampling learner)")
            rl = table.select_columns([*RL_COLUMNS, "episode_id", "step"]).to_pandas()
            has = rl["rl_log_prob"].notna().to_numpy()
            views[i] = _LearnerView(source, rl, np.intersect1d(source.rows, np.flatnonzero(has)))
        self.nav = NavDataset(views, nav.cfg, nav.prompts.tokenizer, nav.full_side, nav.features)
        if not len(self.nav):
            raise ValueError("rl.lam > 0 but rl_data holds no rows with an RL record (rl_log_prob)")

        def column(name: str, dtype: Any) -> np.ndarray:
            return np.array([views[s].rl[name].iloc[r] for s, r in self.nav.items], dtype)

        self.returns = column("rl_return", np.float64)
        self.episodes, self.steps = column("episode_id", object), column("step", np.int64)
        self.behaviour_log_prob = column("rl_log_prob", np.float32)
        self.advantage = normalised_advantages(self.returns)

    def log_probs(self, model: torch.nn.Module, max_std: float, batch_size: int, autocast: Any) -> np.ndarray:
        """`model`'s log-probability of each coordinate of every row's driven trajectory, on the published inputs:
        (rows, 3n)."""
        values: list[list[float]] = []
        with torch.no_grad(), autocast:
            for start in range(0, len(self), batch_size):
                batch = collate([self.nav[i] for i in range(start, min(len(self), start + batch_size))])
                out = model(batch)
                values += coordinate_log_probs(out["mean"].float(), out["log_std"].float(),
                                               batch["trajectory"].to(out["mean"].device), max_std).tolist()
        return np.asarray(values, np.float32)

    def set_reference(self, path: Path, model: torch.nn.Module, cfg: RLConfig, batch_size: int, autocast: Any,
                      write: bool, reference_model: Callable[[], torch.nn.Module] | None = None
                      ) -> dict[str, float]:
        """logp_old: the starting weights' log-probabilities of the driven trajectories, read from `path` or
        computed now (before any step of the run) and, where `write`, saved there; with the KL penalty also the
        reference policy's (`reference_model()`), which reshape the advantages. Returns the gap to the recorded
        behaviour log-probabilities (and the mean k1 estimate)."""
        if path.is_file():
            saved = json.loads(path.read_text())
            if np.ndim(saved["old_log_prob"]) != 2:
                raise ValueError(f"{path}: holds joint log-probabilities (an earlier version); post-train this "
                                 "round again in a new folder")
        else:
            saved = {"old_log_prob": self.log_probs(model, cfg.max_std, batch_size, autocast).tolist()}
            if cfg.kl:
                if reference_model is None:
                    raise ValueError("rl.kl > 0 needs the reference policy")
                saved["ref_log_prob"] = self.log_probs(reference_model(), cfg.max_std, batch_size, autocast).tolist()
            if write:
                tmp = path.with_name(path.name + ".tmp")
                tmp.write_text(json.dumps(saved))
                tmp.replace(path)
        self.old_log_prob = np.asarray(saved["old_log_prob"], np.float32)
        old = self.old_log_prob.astype(np.float64).sum(1)  # the trajectory's: its coordinates' summed
        gap = np.abs(old - self.behaviour_log_prob)
        figures = {"rl_rows": len(self), "rl_behaviour_gap": round(float(gap.mean()), 4)}
        if cfg.kl:
            k1 = old - np.asarray(saved["ref_log_prob"], np.float64).sum(1)
            penalty = discounted_to_episode_end(k1, self.episodes, self.steps, cfg.gamma)
            self.advantage = normalised_advantages(self.returns - cfg.kl * penalty)
            figures["rl_kl"] = round(float(k1.mean()), 4)
        return figures

    def __len__(self) -> int:
        return len(self.nav)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {**self.nav[i], "old_log_prob": self.old_log_prob[i], "advantage": float(self.advantage[i])}


def source_indices(data: Sequence[str | Path], rl_data: Sequence[str | Path]) -> list[int]:
    """Where each RL dataset sits among the training data (it must be one of them: it shares their frames)."""
    resolved = [Path(d).resolve() for d in data]
    for d in rl_data:
        if Path(d).resolve() not in resolved:
            raise ValueError(f"rl_data {d}: must also be one of the training data")
    return sorted({resolved.index(Path(d).resolve()) for d in rl_data})


def make_rl_loader(cfg: TrainConfig, dataset: RLDataset, rank: int, world: int, step: int) -> DataLoader:
    """RL micro-batches in the resumable sampler's order, resumed at optimiser step `step`."""
    size = cfg.rl.batch_size or cfg.batch_size
    sampler = ResumableSampler(len(dataset), cfg.seed, rank, world, start=step * size * cfg.grad_accum)
    return DataLoader(dataset, batch_size=size, sampler=sampler, num_workers=0, collate_fn=rl_collate)


def rl_collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    return {**collate(items), "old_log_prob": torch.from_numpy(np.stack([it["old_log_prob"] for it in items])),
            "advantage": torch.tensor([it["advantage"] for it in items])}


def concat_batches(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Two collated batches as one (one forward pass, so DDP sees one graph): lists joined, tensors concatenated."""
    return {k: a[k] + b[k] if isinstance(a[k], list) else torch.cat([a[k], b[k]]) for k in a}


def split_outputs(out: dict[str, torch.Tensor], n: int) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The model's outputs for a concatenated batch, split into the first `n` samples' and the rest's. Target
    tokens come in sample order, so the first samples' tokens are a prefix."""
    k = int((out["owner"] < n).sum())
    first = {"logits": out["logits"][:k], "labels": out["labels"][:k], "owner": out["owner"][:k]}
    rest = {"logits": out["logits"][k:], "labels": out["labels"][k:], "owner": out["owner"][k:] - n}
    for key in ("mean", "log_std", "stop_logit"):
        first[key], rest[key] = out[key][:n], out[key][n:]
    return first, rest


def rl_terms(out: dict[str, torch.Tensor], batch: dict[str, Any], cfg: RLConfig) -> dict[str, torch.Tensor]:
    """PPO-clip on the log-probabilities, under the current head, of each coordinate of the trajectories the
    learner drove."""
    device = out["mean"].device
    log_prob = coordinate_log_probs(out["mean"].float(), out["log_std"].float(), batch["trajectory"].to(device),
                                    cfg.max_std)
    return ppo_clip(log_prob, batch["old_log_prob"].to(device), batch["advantage"].to(device), cfg.clip)


def post_training_terms(model: torch.nn.Module, batch: dict[str, Any], rl_batch: dict[str, Any], cfg: TrainConfig
                        ) -> dict[str, torch.Tensor]:
    """(1 - lam) * SFT + lam * PPO-clip, from one forward pass over the SFT and RL rows together (so DDP sees one
    graph per backward); every part is returned for logging."""
    sft_out, rl_out = split_outputs(model(concat_batches(batch, rl_batch)), len(batch["counts"]))
    terms = loss_terms(sft_out, batch, cfg)
    terms |= rl_terms(rl_out, rl_batch, cfg.rl)
    terms["sft_loss"] = terms["loss"].detach()
    terms["loss"] = (1.0 - cfg.rl.lam) * terms["loss"] + cfg.rl.lam * terms["rl_loss"]
    return terms
