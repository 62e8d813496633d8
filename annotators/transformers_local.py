"""The `transformers` annotator: a Qwen2-VL-family model on local disk (Qwen2-VL, Qwen2.5-VL), batched generation.

The model directory is what `save_pretrained` writes: config, weights, tokenizer (with its chat template) and image
processor config. Inputs are built from the tokenizer and the image processor rather than the model's processor
class, because that class needs torchvision, which does not import beside our pinned torch: the chat template gets
one image placeholder per image, and each placeholder is expanded to the image's share of vision tokens
(grid t*h*w / merge_size**2), as the processor would. The output is untrusted text like any model's; an answer
cut by `max_new_tokens` is a failure (`truncated`), never content. Loaded models are shared by the work units
of a process.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from annotators.base import AnnotatorUnavailable, register_annotator
from annotators.prompt import DEFAULT_TEMPLATE, MAX_HISTORY_FRAMES, PromptTemplate
from annotators.records import AnnotationRequest, AnnotationResponse, AnnotatorIdentity

DEVICES = ("auto", "cpu", "cuda")
DTYPES = ("auto", "float32", "bfloat16", "float16")


@dataclass(frozen=True)
class TransformersOptions:
    model_path: str  # a local directory written by save_pretrained (nothing is downloaded)
    device: str = "auto"  # auto (cuda when available), cpu, cuda or cuda:N
    dtype: str = "auto"  # auto: bfloat16 on cuda, float32 on cpu
    batch_size: int = 4  # requests per generate() call
    max_new_tokens: int = 512
    temperature: float = 0.0  # 0: greedy decoding
    seed: int = 0
    frames: int = 10
    grounding_hints: bool = False
    template: str = DEFAULT_TEMPLATE

    def __post_init__(self) -> None:
        checks = [
            (bool(self.model_path), "model_path: must not be empty"),
            (self.device in DEVICES or self.device.startswith("cuda:"), f"device: must be one of {', '.join(DEVICES)}"
             " or cuda:N"),
            (self.dtype in DTYPES, f"dtype: must be one of {', '.join(DTYPES)}"),
            (self.batch_size >= 1, "batch_size: must be >= 1"),
            (self.max_new_tokens >= 1, "max_new_tokens: must be >= 1"),
            (self.temperature >= 0, "temperature: must be >= 0"),
            (1 <= self.frames <= MAX_HISTORY_FRAMES, f"frames: must be in [1, {MAX_HISTORY_FRAMES}]"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        PromptTemplate.load(self.template)


@dataclass(frozen=True)
class _Loaded:
    tokenizer: Any
    image_processor: Any
    model: Any
    device: str
    image_token: str


@cache
def _load(model_path: str, device: str, dtype: str) -> _Loaded:
    import torch
    from transformers import AutoImageProcessor, AutoModelForImageTextToText, AutoTokenizer

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if dtype == "auto":
        dtype = "bfloat16" if device.startswith("cuda") else "float32"
    tokenizer = AutoTokenizer.from_pretrained(model_path, local_files_only=True)
    tokenizer.padding_side = "left"  # generation continues every row at its end
    image_processor = AutoImageProcessor.from_pretrained(model_path, local_files_only=True)
    model = AutoModelForImageTextToText.from_pretrained(model_path, local_files_only=True,
                                                        dtype=getattr(torch, dtype)).to(device).eval()
    image_token = tokenizer.convert_ids_to_tokens(model.config.image_token_id)
    return _Loaded(tokenizer, image_processor, model, device, image_token)


@register_annotator("transformers")
class TransformersAnnotator:
    Options = TransformersOptions
    VERSION = "1.0.0"
    error_budget = None  # a local model fails loudly (an exception), not per request

    @staticmethod
    def model_resources(options: TransformersOptions) -> dict[str, float]:
        """What one replica of the model needs (a Ray-style request), for executors that serve it from a pool."""
        if options.device == "auto":
            import torch

            return {"num_gpus": 1} if torch.cuda.is_available() else {"num_cpus": 1}
        return {"num_gpus": 1} if options.device.startswith("cuda") else {"num_cpus": 1}

    def __init__(self, options: TransformersOptions, workspace: Path | None = None) -> None:
        self.options = options
        self.template = PromptTemplate.load(options.template)

    @property
    def identity(self) -> AnnotatorIdentity:
        return AnnotatorIdentity("transformers", self.VERSION, Path(self.options.model_path).name, self.template.hash)

    def probe(self) -> None:
        path = Path(self.options.model_path)
        if not (path / "config.json").is_file():
            raise AnnotatorUnavailable(f"{path}: no model here (expected a save_pretrained directory with config.json)")
        if self.options.device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise AnnotatorUnavailable(f"device {self.options.device}: CUDA is not available on this machine")

    def annotate(self, requests: Sequence[AnnotationRequest]) -> list[AnnotationResponse]:
        loaded = _load(self.options.model_path, self.options.device, self.options.dtype)
        size = self.options.batch_size
        return [answer for start in range(0, len(requests), size)
                for answer in self._generate(loaded, requests[start : start + size])]

    def _inputs(self, loaded: _Loaded, requests: Sequence[AnnotationRequest]) -> Any:
        prompts = [self.template.compose(r, self.options.frames, self.options.grounding_hints) for r in requests]
        images = [image for p in prompts for image in p.images]
        vision = loaded.image_processor(images=images, return_tensors="pt")
        merge = loaded.image_processor.merge_size ** 2
        tokens_per_image = iter((vision["image_grid_thw"].prod(-1) // merge).tolist())
        texts = []
        for prompt in prompts:
            content = [{"type": "text", "text": prompt.before_images}, *({"type": "image"} for _ in prompt.images),
                       {"type": "text", "text": prompt.after_images}]
            text = loaded.tokenizer.apply_chat_template([{"role": "user", "content": content}],
                                                        add_generation_prompt=True, tokenize=False)
            pieces = text.split(loaded.image_token)
            if len(pieces) != len(prompt.images) + 1:
                raise ValueError(f"the chat template of {self.options.model_path} placed {len(pieces) - 1} image "
                                 f"placeholders for {len(prompt.images)} images")
            texts.append(pieces[0] + "".join(loaded.image_token * next(tokens_per_image) + piece
                                             for piece in pieces[1:]))
        inputs = loaded.tokenizer(texts, return_tensors="pt", padding=True)
        return inputs | {"pixel_values": vision["pixel_values"], "image_grid_thw": vision["image_grid_thw"]}

    def _generate(self, loaded: _Loaded, requests: Sequence[AnnotationRequest]) -> list[AnnotationResponse]:
        import torch

        inputs = {k: v.to(loaded.device) for k, v in self._inputs(loaded, requests).items()}
        sampling = ({"do_sample": True, "temperature": self.options.temperature}
                    if self.options.temperature > 0 else {"do_sample": False})
        torch.manual_seed(self.options.seed)
        with torch.inference_mode():
            output = loaded.model.generate(**inputs, max_new_tokens=self.options.max_new_tokens,
                                           pad_token_id=loaded.tokenizer.pad_token_id, **sampling)
        new_tokens = output[:, inputs["input_ids"].shape[1]:]
        stops = loaded.model.generation_config.eos_token_id
        eos = {loaded.tokenizer.eos_token_id, *(stops if isinstance(stops, list) else [stops])} - {None}
        answers = []
        for request, row in zip(requests, new_tokens.tolist(), strict=True):
            text = loaded.tokenizer.decode(row, skip_special_tokens=True)
            finished = any(token in eos for token in row)
            error = None if finished else "truncated"
            if finished and not text.strip():
                error = "empty"
            answers.append(AnnotationResponse(request.request_id, text, error))
        return answers
