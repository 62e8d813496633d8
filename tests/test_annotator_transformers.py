"""The `transformers` annotator with a tiny randomly initialised Qwen2.5-VL built from a config and saved to disk.

No hub download (HF_HUB_OFFLINE=1): the tokenizer is a small BPE trained here, the image processor is the PIL one.
The model's output is garbage by construction, so the proof is that the real generation path runs (images expanded
to vision tokens, batched, left-padded) and that the filters reject every answer while accounting for every request.
A real Qwen2.5-VL checkpoint goes through the same code; that could not run here (no weights, no GPU).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from synthetic_episodes import make_episode
from test_annotator_openai import FILTERS, _chain
from test_build import TINY

os.environ["HF_HUB_OFFLINE"] = "1"
torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from annotators import AnnotatorUnavailable, build_annotator  # noqa: E402
from annotators.privileged import PrivilegedOptions  # noqa: E402
from annotators.transformers_local import TransformersOptions  # noqa: E402
from navdata.build import build  # noqa: E402
from navdata.manifest import verify  # noqa: E402
from navdata.recipe import ThinkSpec, parse_recipe  # noqa: E402
from navdata.stages import Labeling, StepExpansion, ThinkSelection  # noqa: E402

SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>",
           "<|video_pad|>"]
CHAT_TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% for c in m['content'] %}"
    "{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% else %}{{ c['text'] }}{% endif %}"
    "{% endfor %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    path = tmp_path_factory.mktemp("tiny-qwen2.5-vl")
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    corpus = ["<think>I see a chair ahead. Goal: visible. Decision: forward.</think><summary>A room.</summary>",
              "You are the reasoning module of a robot. Memory of the episode so far: (nothing yet)"] * 20
    bpe.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=500, special_tokens=SPECIAL,
                                                        initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=bpe, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    tokenizer.chat_template = CHAT_TEMPLATE
    tokenizer.save_pretrained(path)
    Qwen2VLImageProcessorPil(min_pixels=56 * 56, max_pixels=56 * 56).save_pretrained(path)
    token = tokenizer.convert_tokens_to_ids
    config = Qwen2_5_VLConfig(
        text_config={"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
                     "num_key_value_heads": 2, "vocab_size": len(tokenizer), "max_position_embeddings": 4096,
                     "rope_parameters": {"rope_type": "default", "mrope_section": [2, 3, 3], "rope_theta": 1e4},
                     "eos_token_id": token("<|im_end|>"), "pad_token_id": token("<|endoftext|>")},
        vision_config={"depth": 2, "hidden_size": 32, "intermediate_size": 64, "num_heads": 2, "out_hidden_size": 64,
                       "patch_size": 14, "spatial_merge_size": 2, "temporal_patch_size": 2,
                       "fullatt_block_indexes": [1], "window_size": 56},
        image_token_id=token("<|image_pad|>"), video_token_id=token("<|video_pad|>"),
        vision_start_token_id=token("<|vision_start|>"), vision_end_token_id=token("<|vision_end|>"),
    )
    torch.manual_seed(0)
    Qwen2_5_VLForConditionalGeneration(config).save_pretrained(path)
    return path


def _annotator(path: Path, **changes: object):
    options = {"model_path": str(path), "device": "cpu", "batch_size": 3, "max_new_tokens": 12} | changes
    return build_annotator("transformers", TransformersOptions(**options))


def test_garbage_from_a_random_model_is_rejected_and_every_request_accounted_for(tiny_vlm: Path) -> None:
    drops = []
    labeling = Labeling(_annotator(tiny_vlm), _chain(), memory_entries=4, window=3, seed=5,
                        on_drop=lambda a, v: drops.append((a, v)))
    episodes = [make_episode(f"ep-{i}", steps=12) for i in range(3)]
    items = list(labeling.run(ThinkSelection(ThinkSpec(), 5).run(StepExpansion().run(episodes))))
    requested = labeling.annotation.counters.total
    assert requested >= 6
    assert requested == labeling.memory.counters.forwarded + len(drops)
    assert labeling.memory.counters.forwarded == 0 and len(drops) == requested
    reasons = {v.reason for _, v in drops}
    assert reasons <= {"truncated", "empty", "missing_think", "missing_summary", "unbalanced_tags"}, reasons
    assert all(a.response.error in (None, "truncated", "empty") for a, _ in drops)
    samples = [s for item in items for s in item.samples]
    assert sum(bool(s.cot_dropped_reason) for s in samples) == requested and not any(s.cot for s in samples)


def test_batches_keep_request_order_and_greedy_output_is_deterministic(tiny_vlm: Path) -> None:
    labeling = Labeling(build_annotator("privileged", PrivilegedOptions()), _chain(), 4, 1, 5, lambda a, v: None)
    items = list(labeling.run(ThinkSelection(ThinkSpec(), 5).run(StepExpansion().run([make_episode()]))))
    requests = [labeling._request(items[0], i, ()) for i in (0, 4, 12)]  # 1, 5 and 10 frames in one batch
    first = _annotator(tiny_vlm).annotate(requests)
    assert [r.request_id for r in first] == [r.request_id for r in requests]
    assert [r.text for r in _annotator(tiny_vlm).annotate(requests)] == [r.text for r in first]
    assert all(r.text for r in first)


def test_probe_reports_a_missing_model_or_device(tiny_vlm: Path, tmp_path: Path) -> None:
    with pytest.raises(AnnotatorUnavailable, match="no model here"):
        _annotator(tmp_path / "nothing").probe()
    if not torch.cuda.is_available():
        with pytest.raises(AnnotatorUnavailable, match="CUDA is not available"):
            _annotator(tiny_vlm, device="cuda").probe()
    with pytest.raises(ValueError, match="annotator.options.device: must be one of auto, cpu, cuda"):
        parse_recipe(TINY | {"annotator": {"name": "transformers", "options": {"model_path": "m", "device": "tpu"}}})
    with pytest.raises(ValueError, match="annotator.options.model_path: required"):
        parse_recipe(TINY | {"annotator": {"name": "transformers"}})


def test_a_build_with_the_local_model_accounts_for_every_request(tiny_vlm: Path, tmp_path: Path) -> None:
    options = {"model_path": str(tiny_vlm), "device": "cpu", "max_new_tokens": 8, "frames": 4}
    recipe = parse_recipe(TINY | {"annotator": {"name": "transformers", "options": options}, "filters": FILTERS,
                                  "limit_episodes": 2})
    manifest = build(recipe, tmp_path / "out", progress=False).manifest
    verify(tmp_path / "out")
    stages = manifest["stages"]
    assert stages["annotation"]["total"] == stages["think_selection"]["selected"] > 0
    assert manifest["dataset"]["think_steps"] == 0
    assert sum(manifest["dataset"]["drops"].values()) == stages["annotation"]["total"]
    assert manifest["annotator"]["name"] == "transformers"
