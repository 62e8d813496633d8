"""trainers/ on a real (tiny) navdata build and a mix with video QA: data windows, tokenisation, exact resume,
checkpoints driven in closed loop by `navdata eval`, one-line failures, and pretrained weights loading whole."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from safetensors.torch import load_file
from train_fixtures import build_train_only, local_source, source_tokenizer
from videoqa_fixtures import write_llava_source

from navdata.cli import main
from navdata.fsutil import remove_written
from trainers.config import HistoryConfig, load_config
from trainers.data import NavDataset, Source, collate, decode_jpeg, dynamic_fps, format_memory
from trainers.model import build_model, loss_terms
from trainers.tokenizer import ADACOT_TOKENS, train_bpe
from trainers.train import _reduced, train


def navdata(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "navdata.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_train_only(tmp_path_factory, "train")


@pytest.fixture(scope="module")
def source(built: Path, tmp_path_factory: pytest.TempPathFactory) -> Source:
    return local_source(built, tmp_path_factory)


@pytest.fixture(scope="module")
def tokenizer(source: Source):
    return source_tokenizer(source)


def tiny(**changes: object):
    return load_config(preset="tiny", overrides={"schedule_steps": 4, **changes})


def test_dynamic_fps_is_dense_for_recent_frames_and_sparse_for_old_ones() -> None:
    cfg = HistoryConfig(f_max=2.0, stability=4.0, max_frames=6)
    stamps = [0.5 * i for i in range(60)]
    kept = dynamic_fps(stamps, 59, cfg)
    assert len(kept) == 6 and kept == sorted(kept) and kept[-1] == 58  # the previous frame is always kept
    gaps = np.diff([59, *kept[::-1]]) * -1
    assert (np.diff(gaps) >= 0).all() and gaps[-1] > gaps[0]  # gaps grow with age
    assert dynamic_fps(stamps, 0, cfg) == []


def test_history_stays_in_its_episode_and_imagenav_samples_carry_the_goal_photo(source: Source) -> None:
    meta = source.meta
    imagenav = 0
    for row in range(len(source)):
        spec = source.spec(row, HistoryConfig(max_frames=8, stability=2.0))
        rows = [r.row for r in spec.frames]
        assert rows[-1] == row
        assert set(meta["episode_id"].iloc[rows]) == {meta["episode_id"].iloc[row]}
        steps = list(meta["step"].iloc[rows])
        assert steps == sorted(set(steps)) and steps[-1] == meta["step"].iloc[row]
        assert spec.ages[-1] == 0.0 and all(a > 0 for a in spec.ages[:-1])
        if meta["task"].iloc[row] == "imagenav":
            imagenav += 1
            assert spec.goal is not None
            goal = decode_jpeg(source.jpeg(spec.goal), 64)
            assert goal.shape == (64, 64, 3) and goal.std() > 0
        else:
            assert spec.goal is None
    assert imagenav > 0


def test_think_and_non_think_targets_tokenise_as_specified(source: Source, tokenizer) -> None:
    ds = NavDataset([source], tiny(), tokenizer, full_side=2)
    vocab = tokenizer.get_vocab()
    ids = {t: vocab[t] for t in (*ADACOT_TOKENS, "<action>", "<eos>")}
    text = "<think_on><think>A sofa ahead. Decision: go straight.</think><summary>In the living room.</summary>"
    think = ds.prompts.target(text, "nav", 200)
    assert think[:2] == [ids["<think_on>"], ids["<think>"]] and think[-2:] == [ids["</summary>"], ids["<action>"]]
    assert ids["</think>"] in think and ids["<summary>"] in think
    assert tokenizer.decode(think[2:think.index(ids["</think>"])]) == "A sofa ahead. Decision: go straight."
    assert ds.prompts.target("<think_off>", "nav", 200) == [ids["<think_off>"], ids["<action>"]]
    assert ds.prompts.target("<think_off>yes", "videoqa", 200)[-1] == ids["<eos>"]
    no_cot = NavDataset([source], tiny(use_think=False), tokenizer, full_side=2)
    assert no_cot.prompts.target(text, "nav", 200) == [ids["<think_off>"], ids["<action>"]]
    assert no_cot.prompts.target("<think_on><think>why</think>blue", "videoqa", 200)[:-1] == \
        tokenizer("<think_off>blue", add_special_tokens=False)["input_ids"]
    assert format_memory([(0, "a"), (4, "b")]) == "[step 0] a [step 4] b"


def test_memory_ablation_drops_memory_from_the_prompt(source: Source, tokenizer) -> None:
    with_memory = NavDataset([source], tiny(), tokenizer, full_side=2)
    without = NavDataset([source], tiny(use_memory=False), tokenizer, full_side=2)
    row = int(np.flatnonzero(source.meta["memory"].str.len() > 0)[0])
    assert len(with_memory[row]["prompt_ids"]) > len(without[row]["prompt_ids"]) == \
        len(without.prompts.prompt(source.meta["instruction"].iloc[row], ""))


def test_tiny_trains_two_steps_then_resumes_to_four_like_four_uninterrupted(built: Path, tmp_path: Path) -> None:
    first = train(tiny(max_steps=2), [built], tmp_path / "a", progress=False)
    assert first["step"] == 2
    resumed = train(tiny(max_steps=4), [built], tmp_path / "a", progress=False)
    straight = train(tiny(max_steps=4), [built], tmp_path / "b", progress=False)
    assert resumed["step"] == straight["step"] == 4
    a = load_file(tmp_path / "a/checkpoints/last/model.safetensors")
    b = load_file(tmp_path / "b/checkpoints/last/model.safetensors")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    two = load_file(tmp_path / "a/checkpoints/000002/model.safetensors")
    assert not all(torch.equal(two[k], a[k]) for k in a)  # steps 3-4 did change the weights
    lines = [json.loads(x) for x in (tmp_path / "a/metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3, 4]
    assert {"loss", "mse", "stop", "ce", "lr"} <= lines[-1].keys()
    meta = json.loads((tmp_path / "a/checkpoints/last/config.json").read_text())
    manifest = json.loads((built / "manifest.json").read_text())
    assert meta["data"][0]["content_hash"] == manifest["content_hash"]
    assert meta["data"][0]["recipe_hash"] == manifest["recipe_hash"]
    assert (tmp_path / "a/checkpoints/last/tokenizer/tokenizer.json").is_file()
    assert (tmp_path / "a/checkpoints/last/training_state.pt").is_file()


def test_a_checkpoint_drives_navdata_eval_in_closed_loop(built: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    assert main(["train", "--preset", "tiny", "--data", str(built), "--out", str(run), "--quiet"]) == 0
    assert (run / "checkpoints/last/model.safetensors").is_file()
    capsys.readouterr()
    assert main(["train", "--preset", "tiny", "--data", str(built), "--out", str(run), "--quiet"]) == 0
    assert "step=4" in capsys.readouterr().out  # a rerun resumes: nothing left to do
    out = tmp_path / "r.json"
    assert main(["eval", "--policy", "checkpoint", "--checkpoint", str(run / "checkpoints/last"), "--task", "track",
                 "--episodes", "1", "--resolution", "64", "--quiet", "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["aggregate"]["episodes"] == 1 and record["policy"] == "checkpoint"
    assert record["policy_stats"]["checkpoint_step"] == 4
    assert record["policy_stats"].get("no_think_steps", 0) + record["policy_stats"].get("think_steps", 0) > 0


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_bad_config_data_or_output_is_one_line_and_exit_2(built: Path, tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"preset": "tiny", "model": {"hidden_sise": 8}}))
    assert main(["train", str(bad), "--data", str(built), "--out", str(tmp_path / "r1")]) == 2
    assert "model.hidden_sise" in _one_line_error(capsys)
    assert main(["train", "--preset", "tiny", "--data", str(tmp_path), "--out", str(tmp_path / "r2")]) == 2
    assert "no data/" in _one_line_error(capsys) and not (tmp_path / "r2").exists()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert main(["train", "--preset", "tiny", "--data", str(built), "--out", str(foreign)]) == 2
    assert "not written by navdata" in _one_line_error(capsys)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    assert main(["train", "--preset", "tiny", "--data", str(built), "--out", str(tmp_path / "r3"),
                 "--set", "model.hidden_sise=8"]) == 2
    assert "model.hidden_sise" in _one_line_error(capsys) and not (tmp_path / "r3").exists()
    assert main(["eval", "--policy", "checkpoint", "--task", "track", "--episodes", "1"]) == 2
    assert "--checkpoint" in _one_line_error(capsys)


def test_every_file_a_training_run_writes_is_logged_as_navdata_s(built: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert main(["train", "--preset", "tiny", "--data", str(built), "--out", str(run), "--max-steps", "2",
                 "--set", "use_think=false", "--set", "history.max_frames=3", "--quiet"]) == 0
    resolved = json.loads((run / "checkpoints/last/config.json").read_text())["train_config"]
    assert resolved["use_think"] is False and resolved["history"]["max_frames"] == 3  # --set reached the run
    (run / "notes.txt").write_text("mine")  # a user's file beside the run
    remove_written(run)  # what --overwrite or a failed fresh run would remove
    left = sorted(p.relative_to(run).as_posix() for p in run.rglob("*") if p.is_file())
    assert [p for p in left if not p.startswith(".navdata/")] == ["notes.txt"]


def test_a_mix_with_video_qa_rows_trains(built: Path, tmp_path: Path) -> None:
    llava, media = write_llava_source(tmp_path)
    spec = {"name": "nav-qa", "seed": 1, "nav_history_frames": 4, "video": {"fps": 1.0, "max_frames": 4,
                                                                           "max_side": 64},
            "sources": [{"name": "nav", "kind": "nav", "path": str(built), "ratio": 0.5},
                        {"name": "llava", "kind": "videoqa", "format": "llava_video_178k",
                         "annotations": [str(llava)], "media_root": str(media), "ratio": 0.5}]}
    (tmp_path / "mix.yaml").write_text(yaml.safe_dump(spec))
    proc = navdata("mix", str(tmp_path / "mix.yaml"), "--out", str(tmp_path / "mix"))
    assert proc.returncode == 0, proc.stderr
    mix = Source(0, tmp_path / "mix", cache_dir=tmp_path / "hf")
    assert mix.is_mix and set(mix.meta["kind"]) == {"nav", "videoqa"}
    cfg = tiny()
    tokenizer = train_bpe(list(mix.meta["prompt"]) + list(mix.meta["target_text"]), 400)
    ds = NavDataset([mix], cfg, tokenizer, full_side=2)
    qa = [ds[i] for i in np.flatnonzero(mix.meta["kind"] == "videoqa")[:2]]
    assert not any(item["has_action"] for item in qa)
    torch.manual_seed(0)
    model = build_model(cfg, tokenizer)
    batch = collate(qa)
    terms = loss_terms(model(batch), batch, cfg)
    assert float(terms["mse"].detach()) == 0.0 and float(terms["ce_qa"]) > 0 and "ce_nav" not in terms
    assert torch.isclose(terms["loss"], (1 - cfg.alpha) * terms["ce"])
    figures = train(tiny(max_steps=3, batch_size=4), [tmp_path / "mix"], tmp_path / "run", progress=False)
    assert figures["step"] == 3 and np.isfinite(figures["loss"])


def test_pretrained_lite0_loads_every_key_and_sees_pictures() -> None:
    from trainers.vision import EfficientNetLite0, lite0_weights_path, pretrained_lite0

    state = torch.load(lite0_weights_path(), map_location="cpu", weights_only=False)
    result = EfficientNetLite0().load_state_dict(state, strict=False)
    assert not result.missing_keys and not result.unexpected_keys and len(state) == 296
    model = pretrained_lite0()
    frames = torch.from_numpy(np.random.default_rng(0).integers(0, 255, (2, 128, 128, 3), dtype=np.uint8))
    with torch.no_grad():
        feats = model(frames)
    assert feats.shape == (2, 320, 4, 4) and torch.isfinite(feats).all()


def test_smol_lm_loads_offline_from_the_gguf_with_every_key(source: Source) -> None:
    pytest.importorskip("gguf")
    from transformers import AutoModelForCausalLM

    from trainers.model import SMOLLM2_GGUF, smollm2_dir

    lm, info = AutoModelForCausalLM.from_pretrained(str(smollm2_dir()), gguf_file=SMOLLM2_GGUF,
                                                    output_loading_info=True)
    assert not info["missing_keys"] and not info["unexpected_keys"] and not info.get("mismatched_keys")
    assert 130e6 < sum(p.numel() for p in lm.parameters()) < 140e6


class _ScriptedHead(torch.nn.Module):
    """Wraps the LM head: the logits of its real output, plus a large bonus on the next token of a script, so the
    policy's own decoding loop is driven down the thinking path."""

    def __init__(self, real: torch.nn.Module, script: list[int]):
        super().__init__()
        self.real, self.script, self.calls = real, script, 0

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        logits = self.real(hidden).clone()
        logits[..., self.script[min(self.calls, len(self.script) - 1)]] += 1e4
        self.calls += 1
        return logits


def test_the_policy_thinks_by_its_first_token_and_remembers_its_summary(built: Path, tmp_path: Path) -> None:
    from sim.policy import EpisodeContext, Observation
    from trainers.policy import CheckpointPolicy

    train(tiny(max_steps=2), [built], tmp_path / "run", progress=False)
    policy = CheckpointPolicy(tmp_path / "run/checkpoints/last")
    tok = policy.tokenizer
    body = tok("<think>the sofa is ahead</think><summary>a sofa ahead</summary>", add_special_tokens=False)
    script = [tok.convert_tokens_to_ids("<think_on>"), *body["input_ids"]]
    policy.model.lm.set_output_embeddings(_ScriptedHead(policy.model.lm.get_output_embeddings(), script))
    policy.reset(EpisodeContext("objectnav", "Find the sofa.", 0.5))
    rng = np.random.default_rng(0)
    frames = [Observation(k, 0.5 * k, rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)) for k in range(3)]
    action = policy.act(frames[:1], "Find the sofa.")
    assert action.trajectory.shape == (8, 3) and np.isfinite(action.trajectory).all()
    assert policy.memory == [(0, "a sofa ahead")]
    assert policy.summary()["think_steps"] == 1 and policy.summary()["think_rate"] == 1.0
    policy.model.lm.set_output_embeddings(policy.model.lm.get_output_embeddings().real)  # its own choice now
    policy.act(frames, "Find the sofa.")
    assert len(policy.features) == 3  # each frame encoded once
    stats = policy.summary()
    assert stats.get("think_steps", 0) + stats.get("no_think_steps", 0) == 2


def test_large_trains_a_tiny_random_qwen2_vl_with_its_own_vision_tower(built: Path, source: Source,
                                                                        tmp_path: Path) -> None:
    from transformers import AutoModelForImageTextToText, Qwen2VLConfig, Qwen2VLForConditionalGeneration

    from sim.policy import EpisodeContext, Observation
    from trainers.policy import CheckpointPolicy

    text = {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
            "num_key_value_heads": 2, "vocab_size": 300, "rope_scaling": {"type": "mrope", "mrope_section": [2, 3, 3]}}
    vision = {"depth": 1, "embed_dim": 32, "hidden_size": 64, "num_heads": 2, "mlp_ratio": 2}
    torch.manual_seed(0)
    local = tmp_path / "qwen2vl"
    Qwen2VLForConditionalGeneration(Qwen2VLConfig(text_config=text, vision_config=vision)).save_pretrained(local)
    train_bpe(list(source.meta["instruction"]), 300).save_pretrained(str(local))
    _, info = AutoModelForImageTextToText.from_pretrained(local, output_loading_info=True)
    assert not info["missing_keys"] and not info["unexpected_keys"]
    cfg = load_config(preset="large", overrides={
        "model": {"lm_path": str(local), "image_size": 56, "max_length": 256}, "batch_size": 2, "max_steps": 2,
        "save_every": 2, "log_every": 1, "warmup_steps": 1, "num_workers": 0})
    figures = train(cfg, [built], tmp_path / "run", progress=False)
    assert figures["step"] == 2 and np.isfinite(figures["loss"])
    policy = CheckpointPolicy(tmp_path / "run/checkpoints/last")  # every key matched, or it raises
    policy.reset(EpisodeContext("objectnav", "Find the sofa.", 0.5))
    frame = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    assert policy.act([Observation(0, 0.0, frame)], "Find the sofa.").trajectory.shape == (8, 3)


def test_torchrun_ddp_with_two_gloo_ranks_trains_and_checkpoints_once(built: Path, tmp_path: Path) -> None:
    run = tmp_path / "ddp"
    torchrun = Path(sys.executable).with_name("torchrun")
    proc = subprocess.run([str(torchrun), "--nproc_per_node", "2", "-m", "navdata.cli", "train", "--preset", "tiny",
                           "--data", str(built), "--out", str(run), "--quiet"], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000002", "000004", "last"]
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3, 4]  # rank 0 alone writes the log


def _reduce_on_rank(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    sums = {"loss": float(rank + 1), **({"ce_qa": 4.0} if rank else {})}  # only rank 1's batches held QA rows
    Path(out, f"{rank}.json").write_text(json.dumps(_reduced(sums, world)))
    torch.distributed.destroy_process_group()


def test_logged_figures_are_averaged_over_the_ranks(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.multiprocessing.spawn(_reduce_on_rank, args=(2, port, str(tmp_path)), nprocs=2)
    for rank in (0, 1):  # every rank gets the average; a key counts over the ranks that saw it
        assert json.loads((tmp_path / f"{rank}.json").read_text()) == {"ce_qa": 4.0, "loss": 1.5}
