"""The training loop: AdamW with warmup + cosine, gradient accumulation and clipping, bf16 autocast on a GPU,
`torchrun` DDP (gloo on CPU, nccl on GPU), tqdm progress, JSONL metrics, and LeRobot-like checkpoints
(`checkpoints/<step>/{model.safetensors, config.json, tokenizer/, training_state.pt}` plus a `last` pointer) from
which a rerun resumes exactly: same samples in the same order, same optimizer state, same weights.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_model, save_model
from torch.utils.data import DataLoader
from tqdm import tqdm

from trainers.config import TrainConfig, from_dict
from trainers.data import (
    NavDataset,
    ResumableSampler,
    Source,
    StreamDataset,
    StreamSource,
    build_feature_cache,
    collate,
)
from trainers.model import NavVLA, build_model, feature_side, loss_terms, smollm2_dir
from trainers.tokenizer import load_tokenizer, train_bpe, with_special_tokens

CHECKPOINTS, LAST = "checkpoints", "last"
RUN_RECORD = "run.json"


def _distributed() -> tuple[int, int, torch.device]:
    """(rank, world size, device); under torchrun the process group is set up (nccl on GPU, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    cuda = torch.cuda.is_available()
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    if cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return rank, world, torch.device("cuda", local)
    return rank, world, torch.device("cpu")


def _barrier(world: int) -> None:
    if world > 1:
        torch.distributed.barrier()


def _texts(sources: Sequence[Source]) -> Iterator[str]:
    """The training text a compact BPE learns from: instructions or questions, and targets (which hold the
    reasoning and the summaries that memory is made of)."""
    seen: set[str] = set()
    for s in sources:
        for column in ("prompt" if s.is_mix else "instruction", "target_text"):
            for text in s.meta[column]:
                if text and text not in seen:
                    seen.add(text)
                    yield text


def make_tokenizer(cfg: TrainConfig, sources: Sequence[Source], folder: Path) -> Any:
    """Reuse the run's tokenizer, or make it: a BPE trained on the shards (scratch LMs) or the pretrained LM's
    own with the special tokens added."""
    if (folder / "tokenizer.json").is_file():
        return load_tokenizer(folder)
    if cfg.model.lm == "scratch":
        tokenizer = train_bpe(_texts(sources), cfg.model.vocab_size)
    else:
        from transformers import AutoTokenizer

        if cfg.model.lm == "smollm2":
            from trainers.model import SMOLLM2_GGUF

            base = AutoTokenizer.from_pretrained(str(smollm2_dir()), gguf_file=SMOLLM2_GGUF)
        else:
            base = AutoTokenizer.from_pretrained(cfg.model.lm_path)
        tokenizer = with_special_tokens(base)
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tokenizer.save_pretrained(str(tmp))
    tmp.replace(folder)
    return load_tokenizer(folder)


def lr_lambda(cfg: TrainConfig) -> Any:
    """Linear warmup to the peak, then cosine decay to 10 % of it at max_steps."""

    horizon = cfg.schedule_steps or cfg.max_steps

    def f(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        progress = min(1.0, (step - cfg.warmup_steps) / max(1, horizon - cfg.warmup_steps))
        return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress))

    return f


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    tmp.replace(path)


def save_checkpoint(run: Path, model: NavVLA, tokenizer: Any, state: dict[str, Any], provenance: list[dict]) -> Path:
    """Write checkpoints/<step>/ under a temporary name, rename it into place, then repoint `last`."""
    step = state["step"]
    root = run / CHECKPOINTS
    final, tmp = root / f"{step:06d}", root / f".{step:06d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_model(model, str(tmp / "model.safetensors"))
    _write_json(tmp / "config.json", {"train_config": asdict(model.cfg), "lm_config": model.lm.config.to_dict(),
                                      "step": step, "data": provenance})
    tokenizer.save_pretrained(str(tmp / "tokenizer"))
    torch.save(state, tmp / "training_state.pt")
    shutil.rmtree(final, ignore_errors=True)
    tmp.replace(final)
    link = root / f".{LAST}.tmp"
    link.unlink(missing_ok=True)
    link.symlink_to(final.name)
    link.replace(root / LAST)
    return final


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[NavVLA, Any, dict[str, Any]]:
    """A checkpoint's model (every key matched), tokenizer and config.json."""
    path = Path(path)
    if not (path / "model.safetensors").is_file() or not (path / "config.json").is_file():
        raise ValueError(f"--checkpoint {path}: not a checkpoint (no model.safetensors / config.json)")
    meta = json.loads((path / "config.json").read_text())
    cfg = from_dict(meta["train_config"])
    tokenizer = load_tokenizer(path / "tokenizer")
    model = build_model(cfg, tokenizer, pretrained=False, lm_config=meta["lm_config"])
    missing, unexpected = load_model(model, str(path / "model.safetensors"), strict=True, device=str(device))
    if missing or unexpected:
        raise ValueError(f"--checkpoint {path}: weights do not match the model ({len(missing)} missing, "
                         f"{len(unexpected)} unexpected)")
    return model.to(device), tokenizer, meta


def _feature_folder(run: Path, cfg: TrainConfig, sources: Sequence[Source]) -> Path:
    key = json.dumps([cfg.model.vision, cfg.model.image_size, [s.provenance["content_hash"] for s in sources],
                      [s.provenance["path"] for s in sources], cfg.train_episodes, cfg.seed])
    return run / "features" / hashlib.sha256(key.encode()).hexdigest()[:16]


def _check_run(run: Path, cfg: TrainConfig, provenance: list[dict]) -> None:
    """A rerun on the same folder resumes; a different config or data there is refused."""
    record = {"config_digest": cfg.digest(), "data": [p["content_hash"] for p in provenance]}
    path = run / RUN_RECORD
    if path.is_file():
        old = json.loads(path.read_text())
        if old != record:
            raise ValueError(f"--out {run}: it holds a run with another config or other data "
                             f"({old['config_digest']} vs {record['config_digest']}); use a new --out")
        return
    _write_json(path, record)


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@dataclass
class Prepared:
    """What a run trains on: the model, its tokenizer, the dataset and the data's provenance."""

    model: NavVLA
    tokenizer: Any
    dataset: NavDataset | StreamDataset
    provenance: list[dict]


def prepare(cfg: TrainConfig, data: Sequence[str | Path], run: Path, rank: int = 0, world: int = 1,
            progress: bool = True) -> Prepared:
    """Sources, tokenizer (made once per run), the seeded model and, for frozen encoders, the feature cache."""
    main = rank == 0
    _barrier(world)  # rank 0 has claimed the output folder before any rank writes in it
    run.mkdir(parents=True, exist_ok=True)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    if cfg.streaming:
        sources = [StreamSource(i, d, episodes=cfg.train_episodes, seed=cfg.seed) for i, d in enumerate(data)]
    else:
        sources = [Source(i, d, cache_dir=run / "hf_cache", episodes=cfg.train_episodes, seed=cfg.seed)
                   for i, d in enumerate(data)]
    provenance = [s.provenance for s in sources]
    if main:  # rank 0 makes the tokenizer; the others read it
        _check_run(run, cfg, provenance)
        make_tokenizer(cfg, sources, run / "tokenizer")
    _barrier(world)
    tokenizer = load_tokenizer(run / "tokenizer")
    _seed_all(cfg.seed)
    model = build_model(cfg, tokenizer)
    features = None
    if cfg.model.cache_features:
        folder = _feature_folder(run, cfg, sources)
        if main:
            build_feature_cache(folder, sources, model.vision, cfg.model.image_size, cfg.num_workers, progress)
        _barrier(world)
        features = build_feature_cache(folder, sources, model.vision, cfg.model.image_size, 0, False)
    dataset = (StreamDataset(sources, cfg, tokenizer, feature_side(cfg.model)) if cfg.streaming
               else NavDataset(sources, cfg, tokenizer, feature_side(cfg.model), features))
    return Prepared(model, tokenizer, dataset, provenance)


def make_loader(cfg: TrainConfig, dataset: NavDataset | StreamDataset, rank: int = 0, world: int = 1,
                start: int = 0) -> DataLoader:
    """Batches in the resumable sampler's order, decoded in `num_workers` processes."""
    if isinstance(dataset, StreamDataset):  # its own order: seeded shuffle buffer, resumed by skipping `start`
        return dataset.loader(rank, world, start)
    sampler = ResumableSampler(len(dataset), cfg.seed, rank, world, start=start)
    return DataLoader(dataset, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.num_workers,
                      collate_fn=collate, persistent_workers=cfg.num_workers > 0,
                      prefetch_factor=4 if cfg.num_workers else None)


def _reduced(sums: dict[str, float], world: int) -> dict[str, float]:
    """Logged figures averaged over the ranks (each key over the ranks that saw it); a collective call."""
    if world == 1:
        return sums
    gathered: list[dict[str, float]] = [{} for _ in range(world)]
    torch.distributed.all_gather_object(gathered, sums)
    return {k: float(np.mean([g[k] for g in gathered if k in g])) for k in sorted({k for g in gathered for k in g})}


def train(cfg: TrainConfig, data: Sequence[str | Path], run: str | Path, progress: bool = True,
          rl_data: Sequence[str | Path] = ()) -> dict[str, Any]:
    """Train (or resume) the run in `run` on the train split of `data`; returns the final step's figures. With
    `cfg.rl.lam` > 0, each micro-batch also holds RL rows of `rl_data` (a subset of `data`; trainers.rl), and the
    loss is (1 - lam) * SFT + lam * PPO-clip."""
    run = Path(run)
    rank, world, device = _distributed()
    main = rank == 0
    if bool(cfg.rl.lam) != bool(rl_data):
        raise ValueError("rl.lam > 0 needs rl_data (collected shards with an RL record), and rl_data needs rl.lam > 0")
    prepared = prepare(cfg, data, run, rank, world, progress)
    model, tokenizer, provenance = prepared.model, prepared.tokenizer, prepared.provenance
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg))
    state: dict[str, Any] = {"step": 0, "train_seconds": 0.0}
    last = run / CHECKPOINTS / LAST
    if last.exists():
        load_model(model, str(last / "model.safetensors"), strict=True)
        saved = torch.load(last / "training_state.pt", map_location="cpu", weights_only=False)
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        torch.set_rng_state(saved["rng"]["torch"])
        state = {"step": saved["step"], "train_seconds": saved["train_seconds"]}
    model.to(device)
    wrapped = model if world == 1 else torch.nn.parallel.DistributedDataParallel(model)
    per_step = cfg.batch_size * cfg.grad_accum
    loader = make_loader(cfg, prepared.dataset, rank, world, start=state["step"] * per_step)
    metrics_path = run / "metrics.jsonl"
    if main:  # a resumed run continues the log from its checkpoint
        kept = [line for line in (metrics_path.read_text().splitlines() if metrics_path.is_file() else [])
                if json.loads(line)["step"] <= state["step"]]
        metrics_path.write_text("".join(line + "\n" for line in kept))
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda")
    batches = iter(loader)
    rl_batches = None
    if rl_data:
        from trainers import rl

        rl_set = rl.RLDataset(prepared.dataset, rl.source_indices(data, rl_data))

        def reference_policy() -> torch.nn.Module:  # the KL penalty's, in the same mode as the model replayed
            return load_checkpoint(cfg.rl.reference, device)[0].train(model.training)

        reference = rl_set.set_reference(run / rl.REFERENCE, model, cfg.rl, cfg.rl.batch_size or cfg.batch_size,
                                         autocast, write=main, reference_model=reference_policy)
        if main:
            _write_json(run / "rl.json", reference)
        rl_batches = iter(rl.make_rl_loader(cfg, rl_set, rank, world, step=state["step"]))
    figures: dict[str, Any] = {"step": state["step"]}
    sums: dict[str, float] = {}
    window = (time.perf_counter(), 0)
    budget = cfg.time_budget_min * 60.0
    wrapped.train()
    bar = tqdm(total=cfg.max_steps, initial=state["step"], desc=f"train {cfg.preset}", unit="step",
               disable=not (progress and main))
    while state["step"] < cfg.max_steps and not (budget and state["train_seconds"] >= budget):
        started = time.perf_counter()
        for _ in range(cfg.grad_accum):
            batch = next(batches)
            with autocast:
                if rl_batches is None:
                    terms = loss_terms(wrapped(batch), batch, cfg)
                else:
                    terms = rl.post_training_terms(wrapped, batch, next(rl_batches), cfg)
            (terms["loss"] / cfg.grad_accum).backward()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach()) / cfg.grad_accum
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        state["step"] += 1
        state["train_seconds"] += time.perf_counter() - started
        bar.update(1)
        if state["step"] % cfg.log_every == 0:
            sums = _reduced(sums, world)  # every rank takes part; rank 0 logs the average
        if state["step"] % cfg.log_every == 0 and main:
            now = time.perf_counter()
            rate = (state["step"] - window[1]) * per_step * world / (now - window[0]) if window[1] else None
            figures = {"step": state["step"], **{k: round(v / cfg.log_every, 5) for k, v in sums.items()},
                       "grad_norm": round(float(grad_norm), 4), "lr": scheduler.get_last_lr()[0],
                       "train_seconds": round(state["train_seconds"], 1)}
            if rate:
                figures["samples_per_s"] = round(rate, 2)
            window = (now, state["step"])
            with metrics_path.open("a") as f:
                f.write(json.dumps(figures) + "\n")
            bar.set_postfix(loss=figures.get("loss"), mse=figures.get("mse"), ce=figures.get("ce"))
        if state["step"] % cfg.log_every == 0:
            sums = {}
        if main and state["step"] % cfg.save_every == 0:
            _save(run, model, tokenizer, optimizer, scheduler, state, provenance)
    bar.close()
    if main and not (run / CHECKPOINTS / f"{state['step']:06d}").is_dir():
        _save(run, model, tokenizer, optimizer, scheduler, state, provenance)
    _barrier(world)
    return figures | {"step": state["step"], "train_seconds": round(state["train_seconds"], 1)}


def _save(run: Path, model: NavVLA, tokenizer: Any, optimizer: torch.optim.Optimizer, scheduler: Any,
          state: dict[str, Any], provenance: list[dict]) -> None:
    save_checkpoint(run, model, tokenizer, {**state, "optimizer": optimizer.state_dict(),
                                            "scheduler": scheduler.state_dict(),
                                            "rng": {"torch": torch.get_rng_state()}}, provenance)
