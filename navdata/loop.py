"""`navdata loop`: from a checkpoint's closed-loop failures to expert-corrected shards, then post-training, round
after round.

Each round r, in `OUT/round-<r>/`:
1. `eval.json`: the current checkpoint on the held-out evaluation apartments (scene seeds >= 900000);
2. `collected/`: episodes collected on training apartments only (scene seeds `collect.scene_base + 1000 r + i`,
   checked to stay below 900000), by `collect.mode` (sim.collect): `hybrid` (the learner drives, the expert takes
   over when it is stuck, oscillates, fails or times out), `naive` (the learner alone; only successes are kept) or
   `expert` (the expert from the same start states). Every step's label is the expert's at the state reached
   (DAgger), and records who drove. The episodes are built like any build (think selection, annotator, filters,
   memory, shards) from the loop's labelling recipe, with the round's provenance in the manifest;
3. `train/`: post-training from the current checkpoint (its weights, optimiser, schedule and tokenizer) on the
   original shards plus every round's collected shards so far, for `train.steps_per_round` more steps: by SFT, or
   with `train.rl_lambda` > 0 by (1 - lambda) SFT + lambda PPO-clip (trainers.rl) on this round's learner steps,
   which the learner drove with trajectories sampled from its Gaussian head (evaluation always drives the mean);
4. `round.json`: the round's figures; its checkpoint starts the next round.
Every stage writes its result last and atomically, so rerunning the same command after a kill resumes: finished
stages are reused, a killed build or training resumes, and a killed evaluation or collection runs again (both are
deterministic given the checkpoint and seeds).
"""

from __future__ import annotations

import copy
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from navdata.fsutil import OutputRefused, claim_output, read_text_capped, write_json_atomic, write_text_atomic
from navdata.recipe import MAX_CONFIG_BYTES, RecipeError, load_yaml, parse_config, parse_recipe, set_dotted
from sim.collect import COLLECT_MODES, RewardRules, TakeoverRules
from sim.records import TASKS

EVAL_SEED_BASE = 900_000


class LoopError(ValueError):
    """A loop spec or state that cannot be used (one line for the user)."""


@dataclass(frozen=True)
class CollectSpec:
    mode: str = "hybrid"
    episodes: dict[str, int] = field(default_factory=lambda: {"objectnav": 8})  # per task, per round
    scene_base: int = 100_000
    takeover: TakeoverRules = field(default_factory=TakeoverRules)
    rewards: RewardRules = field(default_factory=RewardRules)  # the RL term's rewards (train.rl_lambda > 0)

    def __post_init__(self) -> None:
        if self.mode not in COLLECT_MODES:
            raise ValueError(f"mode: must be one of {', '.join(COLLECT_MODES)}")
        for task, n in self.episodes.items():
            if task not in TASKS or n < 0:
                raise ValueError(f"episodes.{task}: a task ({', '.join(TASKS)}) and a count >= 0")
        if not self.scene_base >= 0 or self.scene_base + 1000 * 100 > EVAL_SEED_BASE:
            raise ValueError(f"scene_base: collection apartments must stay below {EVAL_SEED_BASE} for 100 rounds")


@dataclass(frozen=True)
class EvalSpec:
    episodes: dict[str, int] = field(default_factory=lambda: {"objectnav": 10, "track": 10})
    seed: int = 0

    def __post_init__(self) -> None:
        for task, n in self.episodes.items():
            if task not in TASKS or n < 1:
                raise ValueError(f"episodes.{task}: a task ({', '.join(TASKS)}) and a count >= 1")


@dataclass(frozen=True)
class PostTrainSpec:
    steps_per_round: int = 100
    episodes_per_source: int = 0  # a seeded subset of each dataset's train episodes (0: all), as train_episodes
    rl_lambda: float = 0.0  # the RL term's weight (the paper: 0.01); 0: SFT only
    rl_clip: float = 0.2  # PPO's epsilon
    rl_max_std: float = 0.05  # cap on the trajectory Gaussian's std when sampling and in the PPO log-probabilities
    rl_batch_size: int = 0  # RL rows per micro-batch beside the SFT rows (0: the checkpoint's batch size)
    rl_kl: float = 0.0  # REINFORCE++'s per-step KL penalty to the loop's starting checkpoint (about 0.01); 0: none

    def __post_init__(self) -> None:
        if self.steps_per_round < 1:
            raise ValueError("steps_per_round: must be >= 1")
        if not 0.0 <= self.rl_lambda <= 1.0:
            raise ValueError("rl_lambda: must be in [0, 1] (0: SFT only; the paper: 0.01)")
        if not 0.0 < self.rl_clip < 1.0:
            raise ValueError("rl_clip: must be in (0, 1)")
        if not self.rl_max_std > 0.0:
            raise ValueError("rl_max_std: must be > 0")
        if self.rl_batch_size < 0:
            raise ValueError("rl_batch_size: must be >= 0")
        if self.rl_kl < 0.0:
            raise ValueError("rl_kl: must be >= 0 (0: no KL penalty; REINFORCE++: about 0.01)")


@dataclass(frozen=True)
class RolloutSpec:
    width: int = 128
    height: int = 128
    max_steps: int = 300  # goal tasks' step cap in evaluation and collection

    def config(self) -> Any:
        from sim.config import RolloutConfig

        return RolloutConfig(width=self.width, height=self.height, max_steps=self.max_steps)


@dataclass(frozen=True)
class LoopSpec:
    name: str
    start: str  # the checkpoint the first round starts from (RUN/checkpoints/last)
    data: tuple[str, ...]  # the original shards the post-training mixes in
    rounds: int = 2
    seed: int = 0
    collect: CollectSpec = field(default_factory=CollectSpec)
    evaluate: EvalSpec = field(default_factory=EvalSpec)
    train: PostTrainSpec = field(default_factory=PostTrainSpec)
    rollout: RolloutSpec = field(default_factory=RolloutSpec)

    def __post_init__(self) -> None:
        if not 1 <= self.rounds <= 100:
            raise ValueError("rounds: must be in [1, 100]")
        if self.train.rl_lambda and self.collect.mode == "expert":
            raise ValueError("train.rl_lambda: > 0 needs collect.mode hybrid or naive (expert collection has no "
                             "learner steps)")

    @property
    def sampling(self) -> bool:
        """Whether the learner samples its trajectories in collection (the RL term is on)."""
        return self.train.rl_lambda > 0


def load_loop(path: str | Path, settings: Sequence[tuple[str, Any]] = ()) -> tuple[LoopSpec, Any]:
    """The loop spec and its labelling recipe (a recipe without a source section), with `settings` (dotted key,
    value; `navdata loop --set`) put over the file's values; one-line errors."""
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise RecipeError(f"{path}: must be a mapping")
    data = copy.deepcopy(data)
    for key, value in settings:
        set_dotted(data, key, value)
    labeling = data.pop("labeling", None) or {}  # the labelling half of a build recipe, judged as one
    if not isinstance(labeling, dict):
        raise RecipeError("labeling: must be a mapping (annotator, filters, think, memory, shards, camera)")
    spec = parse_config(data, LoopSpec)
    labeling = {"name": f"{spec.name}-collected", "seed": spec.seed, **labeling}
    try:
        recipe = parse_recipe(labeling, simulated=False)
    except RecipeError as error:
        raise RecipeError(f"labeling.{error}") from None
    if recipe.trajectory.horizon != spec.rollout.config().horizon:
        raise RecipeError("labeling.trajectory.horizon: must be the rollouts' horizon")
    return spec, recipe


def _checkpoint(path: str | Path) -> Path:
    path = Path(path)
    if not (path / "model.safetensors").is_file() or not (path / "config.json").is_file():
        raise LoopError(f"{path}: not a training checkpoint (model.safetensors, config.json)")
    return path.resolve()


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(read_text_capped(path, MAX_CONFIG_BYTES * 64))
    except (FileNotFoundError, ValueError):
        return None


def _policy(checkpoint: Path, cfg: Any, seed: int) -> Any:
    from trainers.policy import checkpoint_policy

    return checkpoint_policy(cfg, seed, checkpoint=str(checkpoint))


def _learner(checkpoint: Path, cfg: Any, spec: LoopSpec, round_index: int, task: str) -> Any:
    """The collecting learner: the checkpoint's mean, or with the RL term its samples (seeded by loop seed, round and
    task, so a rerun collects the same)."""
    if not spec.sampling:
        return _policy(checkpoint, cfg, spec.seed)
    import numpy as np

    from trainers.rl import SamplingPolicy

    seed = int(np.random.SeedSequence([spec.seed, round_index, TASKS.index(task)]).generate_state(1)[0])
    return SamplingPolicy(checkpoint, spec.train.rl_max_std, seed)


def evaluate_checkpoint(checkpoint: Path, spec: LoopSpec, progress: bool) -> dict[str, Any]:
    """Closed-loop figures per task on the evaluation apartments (the same episodes every round), and the
    per-episode records under `episodes`."""
    from sim.evaluate import Evaluator, aggregate, result_records

    cfg = spec.rollout.config()
    figures: dict[str, Any] = {}
    episodes: list[dict[str, Any]] = []
    for task, n in sorted(spec.evaluate.episodes.items()):
        policy = _policy(checkpoint, cfg, spec.evaluate.seed)
        with tqdm(total=n, desc=f"eval {task}", unit="ep", disable=not progress) as bar:
            results = Evaluator(cfg).run(policy, task, n, spec.evaluate.seed, progress=lambda r: bar.update(1))
        figures[task] = aggregate(results)
        episodes += result_records(results)
    return {"checkpoint": str(checkpoint), "figures": figures, "episodes": episodes}


def collect_round(checkpoint: Path, spec: LoopSpec, round_index: int, progress: bool) -> tuple[list, dict]:
    """The round's kept episodes (sim Episodes: naive keeps the learner's successes, hybrid and expert what ends in
    success) and what happened per task: episodes run and kept, takeovers by reason, kept steps by who drove."""
    from sim.collect import Supervisor, trace_episode
    from sim.evaluate import Evaluator, ExpertPolicy

    cfg = spec.rollout.config()
    episodes, facts = [], {}
    scene_base = spec.collect.scene_base
    for task, n in sorted(spec.collect.episodes.items()):
        if not n:
            continue
        supervisor = Supervisor(ExpertPolicy(cfg), spec.collect.mode, spec.collect.takeover)
        with tqdm(total=n, desc=f"collect {task} ({spec.collect.mode})", unit="ep", disable=not progress) as bar:
            results = Evaluator(cfg, trace=True).run(
                _learner(checkpoint, cfg, spec, round_index, task), task, n, round_index, scene_base=scene_base,
                supervisor=supervisor, progress=lambda r: bar.update(1))
        seeds = {r.trace.scene_seed for r in results}
        if max(seeds) >= EVAL_SEED_BASE:  # never: CollectSpec bounds scene_base, and rounds are at most 100
            raise LoopError(f"collection reached evaluation apartment {max(seeds)}")
        takeovers: dict[str, int] = {}
        actors = {"policy": 0, "expert": 0}
        kept = [trace_episode(r.trace, camera=cfg.camera, step_dt=cfg.step_dt, rewards=spec.collect.rewards,
                              success=True) for r in results if r.success >= 1.0]
        for result in results:
            reason = result.trace.takeover_reason
            if reason:
                takeovers[reason] = takeovers.get(reason, 0) + 1
        rl_steps = 0
        for episode in kept:
            for step in episode.steps:
                actors[step.actor] += 1
                rl_steps += step.learner is not None
        episodes += kept
        facts[task] = {"episodes": n, "kept": len(kept), "takeovers": dict(sorted(takeovers.items())),
                       "steps_by_actor": actors, "rl_steps": rl_steps, "scene_base": scene_base}
    return episodes, facts


def _prepare_run(run: Path, parent: Path) -> None:
    """Lay out a post-training run that resumes from `parent`: its tokenizer, and its checkpoint as the run's last."""
    if (run / "checkpoints").is_dir():
        return  # already laid out (a resumed round)
    staging = run.with_name(run.name + ".staging")
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "checkpoints").mkdir(parents=True)
    shutil.copytree(parent / "tokenizer", staging / "tokenizer")
    shutil.copytree(parent, staging / "checkpoints" / parent.name, symlinks=False)
    (staging / "checkpoints" / "last").symlink_to(parent.name)
    staging.replace(run)


def post_train(parent: Path, data: list[str], run: Path, spec: LoopSpec, progress: bool,
               rl_data: list[str] | None = None) -> Path:
    """Post-training from `parent` (weights, optimiser, schedule, tokenizer) for `spec.train.steps_per_round` more
    steps: SFT, plus the RL term on the learner steps of `rl_data` when given (its KL penalty against the loop's
    starting checkpoint)."""
    from trainers.config import RLConfig, from_dict
    from trainers.train import train

    meta = json.loads((parent / "config.json").read_text())
    cfg = from_dict(meta["train_config"])
    post = spec.train
    kl = post.rl_kl if rl_data else 0.0
    rl = RLConfig(post.rl_lambda if rl_data else 0.0, post.rl_clip, post.rl_max_std, post.rl_batch_size, kl=kl,
                  reference=str(_checkpoint(spec.start)) if kl else "", gamma=spec.collect.rewards.gamma)
    cfg = type(cfg)(**{**cfg.__dict__, "max_steps": int(meta["step"]) + post.steps_per_round,
                       "time_budget_min": 0.0, "train_episodes": post.episodes_per_source, "rl": rl})
    _prepare_run(run, parent)
    try:
        train(cfg, data, run, progress=progress, rl_data=rl_data or ())
    except ValueError as error:  # the trainer's one-line errors (e.g. unusable data)
        raise LoopError(f"post-training: {error}") from None
    return (run / "checkpoints" / "last").resolve()


def rl_figures(run: Path) -> dict[str, float]:
    """The RL term's logged parts averaged over the round's post-training (metrics.jsonl), with its rows and the
    gap between the recorded behaviour log-probabilities and logp_old (rl.json); empty without the term."""
    path = run / "metrics.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []
    keys = sorted({k for line in lines for k in line if k.startswith("rl_") or k == "sft_loss"})
    return {**(_read_json(run / "rl.json") or {}),
            **{k: round(sum(line[k] for line in lines if k in line) / sum(k in line for line in lines), 5)
               for k in keys}}


def run_loop(spec: LoopSpec, recipe: Any, out: Path, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) every round; returns the report (also written as report.json and report.html)."""
    from navdata.build import build
    from navdata.execution.units import GivenEpisodes

    checkpoint = _checkpoint(spec.start)
    for d in spec.data:
        if _read_json(Path(d) / "manifest.json") is None:
            raise LoopError(f"data {d}: not a navdata build or mix (no manifest.json)")
    try:
        owned = claim_output(out, "loop", subfolders=tuple(f"round-{r:02d}" for r in range(spec.rounds)))
    except OutputRefused as error:
        raise LoopError(str(error)) from None
    with owned:
        if owned.record.get("command") != "loop":
            raise LoopError(f"{out}: holds a navdata {owned.record.get('command')} output, not a loop")
        spec_path = out / "loop.json"
        recorded = _read_json(spec_path)
        asked = {"spec": _plain(spec), "start": str(checkpoint)}
        if recorded is not None and _with_defaults(recorded) != asked:
            raise LoopError(f"{out}: holds a loop with another spec or start; choose another --out")
        write_json_atomic(spec_path, asked)
        rounds: list[dict[str, Any]] = []
        buffers: list[str] = []
        for r in range(spec.rounds):
            folder = out / f"round-{r:02d}"
            done = _read_json(folder / "round.json")
            if done is None:
                done = _round(spec, recipe, checkpoint, folder, r, buffers, build, GivenEpisodes, progress)
            rounds.append(done)
            if done["collected"]["kept_episodes"]:
                buffers.append(str(folder / "collected"))
            checkpoint = Path(done["checkpoint"])
        report = {"name": spec.name, "mode": spec.collect.mode, "rounds": rounds,
                  "final_eval": _final_eval(spec, checkpoint, out, progress)}
        write_json_atomic(out / "report.json", report)
        write_text_atomic(out / "report.html", report_html(report))
    return report


def _plain(spec: LoopSpec) -> dict[str, Any]:
    return json.loads(json.dumps(spec, default=lambda o: o.__dict__))


def _with_defaults(recorded: dict[str, Any]) -> dict[str, Any]:
    """A recorded loop.json read with today's defaults for fields it predates (so an older loop still resumes)."""
    try:
        return {**recorded, "spec": _plain(parse_config(recorded.get("spec"), LoopSpec))}
    except RecipeError:
        return recorded


def _final_eval(spec: LoopSpec, checkpoint: Path, out: Path, progress: bool) -> dict[str, Any]:
    path = out / "final-eval.json"
    figures = _read_json(path)
    if figures is None:
        figures = evaluate_checkpoint(checkpoint, spec, progress)
        write_json_atomic(path, figures)
    return figures


def _round(spec: LoopSpec, recipe: Any, checkpoint: Path, folder: Path, r: int, buffers: list[str], build: Any,
           given: Any, progress: bool) -> dict[str, Any]:
    evaluation = _read_json(folder / "eval.json")
    if evaluation is None:
        evaluation = evaluate_checkpoint(checkpoint, spec, progress)
        write_json_atomic(folder / "eval.json", evaluation)
    collected_dir = folder / "collected"
    collected = _read_json(folder / "collected.json")
    if collected is None:
        episodes, facts = collect_round(checkpoint, spec, r, progress)
        steps = 0
        if episodes:
            parent = json.loads((checkpoint / "config.json").read_text())
            provenance = {"round": r, "mode": spec.collect.mode, "parent_checkpoint": str(checkpoint),
                          "parent_step": parent.get("step"), "parent_data": parent.get("data"), "by_task": facts,
                          "scene_seeds": sorted({e.scene_seed for e in episodes}),
                          "learner": ({"sampled": True, "max_std": spec.train.rl_max_std,
                                       "rewards": spec.collect.rewards.__dict__} if spec.sampling
                                      else {"sampled": False})}
            source = given(episodes, sections={"loop": provenance}, description={"from": "closed-loop collection"})
            steps = build(recipe, collected_dir, progress=progress, source=source).manifest["dataset"]["steps"]
        collected = {"kept_episodes": len(episodes), "steps": steps, "by_task": facts}
        write_json_atomic(folder / "collected.json", collected)
    kept = collected["kept_episodes"]
    data = [*spec.data, *buffers, *([str(collected_dir)] if kept else [])]
    rl_steps = sum(f.get("rl_steps", 0) for f in collected["by_task"].values())
    rl_data = [str(collected_dir)] if spec.sampling and rl_steps else None  # this round's on-policy steps only
    new_checkpoint = post_train(checkpoint, data, folder / "train", spec, progress, rl_data)
    summary = {"round": r, "checkpoint": str(new_checkpoint), "parent_checkpoint": str(checkpoint),
               "eval": evaluation["figures"],
               "collected": collected,
               "buffer_datasets": len(data) - len(spec.data),
               "rl": {"steps": rl_steps, **rl_figures(folder / "train")} if spec.sampling else None}
    write_json_atomic(folder / "round.json", summary)
    return summary


def report_html(report: dict[str, Any]) -> str:
    """One self-contained page: per-round closed-loop figures as a chart (inline SVG) and a table."""
    import html

    from navdata.audit.plots import lines

    rows = report["rounds"] + [{"round": len(report["rounds"]), "eval": report["final_eval"]["figures"],
                                "collected": {"kept_episodes": "", "steps": "", "by_task": {}}, "rl": None}]
    series: dict[str, list[float]] = {}
    for row in rows:
        for task, figures in row["eval"].items():
            for key in ("SR", "SoftSPL", "TR"):
                if key in figures:
                    series.setdefault(f"{task} {key}", []).append(figures[key])
    chart = f"<img alt='closed-loop figures per round' src='{lines(series, 'round', 'score')}'>"
    table = "".join(
        f"<tr><td>{row['round']}</td><td>{html.escape(json.dumps(row['eval'], sort_keys=True))}</td>"
        f"<td>{row['collected']['kept_episodes']}</td><td>{row['collected']['steps']}</td>"
        f"<td>{html.escape(json.dumps(row['collected']['by_task'], sort_keys=True))}</td>"
        f"<td>{html.escape(json.dumps(row.get('rl'), sort_keys=True)) if row.get('rl') else ''}</td></tr>"
        for row in rows)
    return ("<!doctype html><html><head><meta charset='utf-8'><meta http-equiv='Content-Security-Policy' "
            "content=\"default-src 'none'; style-src 'unsafe-inline'; img-src data:\">"
            f"<title>navdata loop {html.escape(report['name'])}</title><style>body{{font-family:sans-serif;"
            "margin:2em}}td{{border:1px solid #ccc;padding:4px;font-size:12px}}</style></head><body>"
            f"<h1>navdata loop: {html.escape(report['name'])} ({html.escape(report['mode'])})</h1>{chart}"
            "<table><tr><th>round</th><th>closed-loop figures at the round's start</th><th>kept episodes</th>"
            f"<th>steps</th><th>collection</th><th>RL term (means)</th></tr>{table}</table></body></html>")
