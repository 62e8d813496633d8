"""Throughput of the `openai` annotator client against tests/vlm_server.py with a fixed latency L and a cap C.

A perfect client keeps C requests in flight all the time, i.e. C / L requests/s; the target is >= 90 % of that.
Each request carries what the pipeline sends (10 JPEG frames as data URLs, the composed prompt); the cache is off so
every request reaches the server. Prints a table, then JSON on the last line.

    python bench/annotator_client.py [--latency 0.25] [--cap 16] [--rounds 20] [--size 128]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from synthetic_episodes import make_episode  # noqa: E402
from vlm_server import VLMServer  # noqa: E402

from annotators import build_annotator  # noqa: E402
from annotators.openai_compat import OpenAIOptions  # noqa: E402
from annotators.privileged import PrivilegedOptions  # noqa: E402
from navdata.recipe import ThinkSpec  # noqa: E402
from navdata.stages import Labeling, StepExpansion, ThinkSelection  # noqa: E402


def pipeline_requests(n: int, size: int) -> list:
    """n requests as the pipeline builds them, from synthetic episodes with size x size frames."""
    episodes = [make_episode(f"bench-{i}", steps=20, size=size) for i in range(n // 20 + 1)]
    labeling = Labeling(build_annotator("privileged", PrivilegedOptions()), [], 4, 1, 0, lambda a, v: None)
    items = list(ThinkSelection(ThinkSpec(), 0).run(StepExpansion().run(episodes)))
    return [labeling._request(item, i, ()) for item in items for i in range(len(item.samples))][:n]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--latency", type=float, default=0.25, help="server latency L, seconds")
    parser.add_argument("--cap", type=int, default=16, help="max_in_flight C")
    parser.add_argument("--rounds", type=int, default=20, help="requests = rounds x C")
    parser.add_argument("--size", type=int, default=128, help="frame side in pixels")
    args = parser.parse_args()
    requests = pipeline_requests(args.rounds * args.cap, args.size)
    with VLMServer("--mode", "good", "--latency", str(args.latency)) as server:
        annotator = build_annotator("openai", OpenAIOptions(base_url=server.url, model="test-vlm",
                                                            max_in_flight=args.cap, timeout_s=30))
        annotator.probe()
        started = time.perf_counter()
        responses = annotator.annotate(requests)
        seconds = time.perf_counter() - started
        stats = server.stats()
    failed = sum(r.error is not None for r in responses)
    ideal = args.cap / args.latency
    rate = len(requests) / seconds
    result = {
        "requests": len(requests), "latency_s": args.latency, "cap": args.cap, "seconds": round(seconds, 3),
        "requests_per_s": round(rate, 2), "ideal_per_s": round(ideal, 2), "efficiency": round(rate / ideal, 4),
        "target_efficiency": 0.9, "ok": rate >= 0.9 * ideal and failed == 0,
        "server_max_in_flight": stats["max_in_flight"], "server_requests": stats["requests"], "failed": failed,
    }
    rows = [("requests", f"{len(requests)} ({args.size}x{args.size}, 10 frames each)"),
            ("latency L / cap C", f"{args.latency} s / {args.cap}"),
            ("throughput", f"{rate:.1f} req/s (ideal C/L {ideal:.1f}, {rate / ideal:.1%})"),
            ("server max in flight", str(stats["max_in_flight"])), ("failed", str(failed))]
    for key, value in rows:
        print(f"| {key.ljust(20)} | {value} |")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
