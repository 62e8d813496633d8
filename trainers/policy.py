"""A trained checkpoint as a closed-loop policy (sim.policy's Policy protocol). Each step it encodes only the
newest frame (the history's features are kept), picks history frames by the same dynamic-FPS rule as training,
decides to think by its first generated token (`<think_on>` or `<think_off>`), on thinking generates the
reasoning and a summary that joins its linguistic memory, and returns the trajectory head's mean and stop."""

from __future__ import annotations

import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from transformers import DynamicCache

from sim.policy import Action, EpisodeContext, Observation
from trainers.data import PromptBuilder, dynamic_fps, format_memory
from trainers.tokenizer import ACTION, THINK_OFF, THINK_ON
from trainers.train import load_checkpoint

_SUMMARY = re.compile(r"<summary>(.*?)</summary>", re.S)


class CheckpointPolicy:
    name = "checkpoint"

    def __init__(self, checkpoint: str | Path, stop_threshold: float = 0.5, device: str = "cpu"):
        self.model, self.tokenizer, self.meta = load_checkpoint(checkpoint, device)
        self.model.eval()
        self.cfg = self.model.cfg
        if self.cfg.torch_threads:  # as in training: on an oversubscribed CPU one thread is ~10x faster than two
            torch.set_num_threads(self.cfg.torch_threads)
        self.prompts = PromptBuilder(self.tokenizer, self.cfg)
        self.ids = self.prompts.ids
        self.stop_threshold = stop_threshold
        self.device = torch.device(device)
        self.timings: dict[str, list[float]] = {"think": [], "no_think": []}

    def reset(self, context: EpisodeContext) -> None:
        self.context = context
        self.features: list[torch.Tensor] = []  # one feature grid per observation seen
        self.memory: list[tuple[int, str]] = []
        self.goal = None if context.goal_image is None else self._encode(context.goal_image)

    def _encode(self, rgb: np.ndarray) -> torch.Tensor:
        size = self.cfg.model.image_size
        if rgb.shape[:2] != (size, size):
            rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
        frame = torch.from_numpy(np.ascontiguousarray(rgb))[None].to(self.device)
        return self.model.features(frame)[0]

    def _step(self, embeds: torch.Tensor, cache: DynamicCache) -> torch.Tensor:
        """Feed embeddings (1, T, H) through the LM body with the cache; the last hidden state (1, H)."""
        out = self.model.decoder()(inputs_embeds=embeds, cache=cache, use_cache=True)
        return out.last_hidden_state[:, -1]

    def _token(self, token: int) -> torch.Tensor:
        return self.model.embed_tokens(torch.tensor([[token]], device=self.device))

    @torch.no_grad()
    def act(self, observations: Sequence[Observation], instruction: str) -> Action:
        started = time.perf_counter()
        for obs in observations[len(self.features):]:
            self.features.append(self._encode(obs.rgb))
        stamps = [o.timestamp for o in observations]
        keep = [*dynamic_fps(stamps, len(stamps) - 1, self.cfg.history), len(stamps) - 1]
        ages = [stamps[-1] - stamps[k] for k in keep]
        visual = torch.stack(([self.goal] if self.goal is not None else []) + [self.features[k] for k in keep])
        memory = format_memory(self.memory)
        batch = {"prompt_ids": [self.prompts.prompt(instruction, memory)], "visual": visual,
                 "counts": [len(visual)], "ages": [ages], "has_goal": [self.goal is not None], "target_ids": [[]]}
        seq = self.model.sequences(batch, with_targets=False)
        cache = DynamicCache()
        head = self.model.lm.get_output_embeddings()
        hidden = self._step(seq.embeds, cache)
        logits = head(hidden)[0]
        think = bool(self.cfg.use_think) and logits[self.ids[THINK_ON]] > logits[self.ids[THINK_OFF]]
        target = THINK_OFF
        if think:
            generated = [self.ids[THINK_ON]]
            hidden = self._step(self._token(generated[-1]), cache)
            end = self.ids["</summary>"]
            while generated[-1] != end and len(generated) < self.cfg.model.max_think_tokens:
                generated.append(int(head(hidden)[0].argmax()))
                hidden = self._step(self._token(generated[-1]), cache)
            text = target = self.tokenizer.decode(generated, skip_special_tokens=False)
            summary = _SUMMARY.search(text)
            if summary and summary.group(1).strip():
                step = observations[-1].step
                self.memory = [*self.memory, (step, summary.group(1).strip())][-self.cfg.memory_entries:]
        else:
            hidden = self._step(self._token(self.ids[THINK_OFF]), cache)
        hidden = self._step(self._token(self.ids[ACTION]), cache)
        mean, log_std, stop_logit = self.model.head(hidden.float())
        self.timings["think" if think else "no_think"].append(time.perf_counter() - started)
        stop = bool(torch.sigmoid(stop_logit[0]) > self.stop_threshold)
        return self.action(mean[0], log_std[0], stop, memory, target)

    def action(self, mean: torch.Tensor, log_std: torch.Tensor, stop: bool, memory: str, target: str) -> Action:
        """The trajectory head's mean (deterministic, as evaluation drives); a sampling learner overrides this."""
        return Action(mean.cpu().numpy().astype(np.float32), stop=stop)

    def summary(self) -> dict[str, Any]:
        """Per-step inference time with and without thinking, and the think rate, over every step so far."""
        out: dict[str, Any] = {"checkpoint_step": self.meta["step"]}
        steps = sum(len(v) for v in self.timings.values())
        out["think_rate"] = round(len(self.timings["think"]) / steps, 4) if steps else 0.0
        for kind, values in self.timings.items():
            if values:
                out[f"{kind}_ms_mean"] = round(1000 * float(np.mean(values)), 2)
                out[f"{kind}_steps"] = len(values)
        return out


def checkpoint_policy(cfg: Any, seed: int, checkpoint: str | Path | None = None, **options: Any) -> CheckpointPolicy:
    """Registry factory: `navdata eval --policy checkpoint --checkpoint RUN/checkpoints/last`."""
    if not checkpoint:
        raise ValueError("--policy checkpoint needs --checkpoint RUN/checkpoints/last")
    torch.manual_seed(seed)
    return CheckpointPolicy(checkpoint, **options)
