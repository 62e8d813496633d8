"""Trainer throughput: the data loader alone against what training consumes, per preset, on a navdata build.

For each preset: the run is prepared as `navdata train` prepares it (tokenizer, model, and for `compact` the
frozen EfficientNet-Lite0 features of the frames used, cached once), then
- loader samples/s: batches drawn from the training DataLoader (`--workers` processes decoding JPEG or reading
  cached features, tokenising, building history windows) with nothing consuming them;
- train samples/s: the real training loop (`trainers.train.train`) for `--steps` optimizer steps, the rate over
  its last two thirds (after warm-up), which includes any wait on the loader;
- loader / train: should be >= 3 with 2 workers, so the loader never limits training.
With `--streaming` the shards are read as `datasets` streams (trainers.data.StreamDataset: shuffle buffer, JPEG
decoding in the workers) and the frozen encoder runs in every step, as a streamed run has no feature cache.
`--lm-layers k` keeps the first k decoder layers of a pretrained LM (smol).
Rates are wall-clock: on a shared machine they fall with other load (the 1-minute load average at the end of
each preset is recorded beside its rates).

Prints a table, then on its last line JSON: per-preset rates, ratio, load average and peak RSS so far (this
process and its loader workers: run one preset per call for a per-preset peak), the training call's wall and CPU
seconds (setup included; their ratio is the CPU share the run got), CPU count.

    python bench/train_throughput.py [--data out/mini] [--presets tiny,compact,smol] [--steps 30] [--batches 40]
                                     [--streaming] [--lm-layers K]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from trainers.config import load_config  # noqa: E402
from trainers.train import make_loader, prepare, train  # noqa: E402

TARGET_LOADER_VS_TRAIN = 3.0
TARGET_COMPACT = 10.0


def loader_rate(loader, batches: int) -> float:
    it = iter(loader)
    next(it)  # workers started, first batch ready
    started, samples = time.perf_counter(), 0
    for _ in range(batches):
        samples += len(next(it)["counts"])
    return samples / (time.perf_counter() - started)


def cpu_seconds() -> float:
    """User + system CPU time of this process and its reaped children (the loader workers, once shut down)."""
    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def peak_rss_mib() -> float:
    rss = max(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return round(rss / 1024, 1)


def measure(preset: str, data: list[str], steps: int, batches: int, workers: int, episodes: int,
            threads: int, streaming: bool = False, lm_layers: int = 0) -> dict:
    overrides = {"num_workers": workers, "max_steps": steps, "log_every": max(1, steps // 3),
                 "save_every": 10 * steps, "train_episodes": episodes, "torch_threads": threads}
    model = {"lm_layers": lm_layers} if lm_layers else {}
    if streaming:
        overrides["streaming"] = True
        model["cache_features"] = False
    if model:
        overrides["model"] = model
    cfg = load_config(preset=preset, overrides=overrides)
    with tempfile.TemporaryDirectory(prefix=f"train-bench-{preset}-") as tmp:
        run = Path(tmp) / "run"
        prepared = prepare(cfg, data, run, progress=False)
        loader = loader_rate(make_loader(cfg, prepared.dataset), batches)
        wall, cpu = time.perf_counter(), cpu_seconds()
        train(cfg, data, run, progress=False)
        wall, cpu = time.perf_counter() - wall, cpu_seconds() - cpu
        lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    rates = [x["samples_per_s"] for x in lines if "samples_per_s" in x]
    trained = sum(rates) / len(rates) if rates else float("nan")
    return {"loader_samples_per_s": round(loader, 2), "train_samples_per_s": round(trained, 2),
            "loader_vs_train": round(loader / trained, 2), "batch_size": cfg.batch_size, "workers": workers,
            "steps": steps, "streaming": streaming, "lm_layers": cfg.model.lm_layers,
            "load_average_1min": round(os.getloadavg()[0], 2), "peak_rss_mib_so_far": peak_rss_mib(),
            "train_call_wall_s": round(wall, 1), "train_call_cpu_s": round(cpu, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", action="append", default=None, help="navdata build output (default out/mini)")
    parser.add_argument("--presets", default="tiny,compact", help="comma-separated presets (default tiny,compact)")
    parser.add_argument("--steps", type=int, default=30, help="optimizer steps timed per preset")
    parser.add_argument("--batches", type=int, default=40, help="loader batches timed per preset")
    parser.add_argument("--workers", type=int, default=2, help="loader worker processes")
    parser.add_argument("--episodes", type=int, default=40, help="train episodes used (bounds the feature cache)")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: default)")
    parser.add_argument("--streaming", action="store_true", help="read the shards as streams (no feature cache)")
    parser.add_argument("--lm-layers", type=int, default=0, help="first k decoder layers of a pretrained LM (0: all)")
    args = parser.parse_args()
    data = args.data or [str(REPO / "out/mini")]
    for d in data:
        if not (Path(d) / "manifest.json").is_file():
            print(f"no build at {d}: run `navdata build manifests/mini.yaml --out out/mini` first", file=sys.stderr)
            return 2
    results = {}
    for preset in args.presets.split(","):
        results[preset] = measure(preset, data, args.steps, args.batches, args.workers, args.episodes,
                                  args.threads, args.streaming, args.lm_layers)
    rss = peak_rss_mib()
    load = os.getloadavg()
    print(f"{'preset':<10}{'loader/s':>10}{'train/s':>10}{'ratio':>8}{'load':>7}{'RSS MiB':>9}")
    for preset, r in results.items():
        print(f"{preset:<10}{r['loader_samples_per_s']:>10}{r['train_samples_per_s']:>10}{r['loader_vs_train']:>8}"
              f"{r['load_average_1min']:>7}{r['peak_rss_mib_so_far']:>9.0f}")
    print(f"peak RSS {rss:.0f} MiB, {os.cpu_count()} CPUs, load average {load[0]:.1f}")
    summary = {"presets": results, "peak_rss_mib": rss, "cpus": os.cpu_count(),
               "load_average_1min": round(load[0], 2), "targets": {"loader_vs_train": TARGET_LOADER_VS_TRAIN,
                                                                  "compact_samples_per_s": TARGET_COMPACT}}
    if "compact" in results:
        summary["compact_meets_target"] = results["compact"]["train_samples_per_s"] >= TARGET_COMPACT
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
