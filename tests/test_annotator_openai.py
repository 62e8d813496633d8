"""The `openai` annotator against a real local HTTP server process (tests/vlm_server.py) with scripted behaviour.

What it proves: every failure is dropped with its reason and accounted for (requested = kept + dropped); retries are
bounded and never spent on other 4xx; the server never sees more requests in flight than the cap, and does see the
cap; answers are cached so a rerun sends nothing; a real `navdata build` killed with SIGKILL mid-annotation and
resumed pays only for the answers it did not have; an unreachable server stops the build with one line and exit 2;
the API key reaches the server but never the output directory or the logs.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from synthetic_episodes import make_episode
from test_build import TINY
from vlm_server import VLMServer

from annotators import AnnotatorUnavailable, ErrorBudget, build_annotator
from annotators.openai_compat import OpenAIOptions
from annotators.privileged import PrivilegedOptions
from filters import build_filter, filter_class
from filters.rules import LengthOptions
from navdata.manifest import verify
from navdata.recipe import ThinkSpec, parse_recipe
from navdata.stages import Labeling, StepExpansion, ThinkSelection

REPO = Path(__file__).resolve().parent.parent
FAST = {"timeout_s": 2.0, "max_retries": 2, "backoff_base_s": 0.01, "backoff_cap_s": 0.05, "max_in_flight": 4,
        "grounding_hints": True}
FILTERS = ["format", {"name": "think_length", "options": {"min_chars": 60}},
           {"name": "summary_length", "options": {"min_chars": 20}}, "grounding", "goal_consistency",
           "expert_agreement"]


def _annotator(url: str, workspace: Path | None = None, **changes: object):
    return build_annotator("openai", OpenAIOptions(base_url=url, model="test-vlm", **(FAST | changes)), workspace)


def _chain():
    options = {"think_length": LengthOptions(60, 1500), "summary_length": LengthOptions(20, 400)}
    names = ("format", "think_length", "summary_length", "grounding", "goal_consistency", "expert_agreement")
    return [build_filter(n, options.get(n) or filter_class(n).Options()) for n in names]


def _label(annotator, episodes: int = 4):
    drops = []
    labeling = Labeling(annotator, _chain(), memory_entries=4, window=4, seed=5,
                        on_drop=lambda a, v: drops.append((a, v)))
    stream = ThinkSelection(ThinkSpec(), 5).run(StepExpansion().run(make_episode(f"ep-{i}") for i in range(episodes)))
    return list(labeling.run(stream)), labeling, drops


def _requests(n: int):
    """n requests from synthetic episodes, as the pipeline builds them."""
    items, labeling, _ = _label(build_annotator("privileged", PrivilegedOptions()), episodes=1)
    return [labeling._request(items[0], i, ()) for i in range(n)]


def test_good_answers_are_kept_and_a_rerun_sends_nothing(tmp_path: Path) -> None:
    with VLMServer("--mode", "good") as server:
        items, labeling, drops = _label(_annotator(server.url, tmp_path))
        selected = labeling.annotation.counters.total
        assert selected > 8 and not drops
        assert labeling.memory.counters.forwarded == selected
        first = server.stats()
        assert first["requests"] == first["distinct"] == selected
        again, _, _ = _label(_annotator(server.url, tmp_path))
        assert server.stats()["requests"] == selected  # every answer came from the cache
    assert [s.cot for i in again for s in i.samples] == [s.cot for i in items for s in i.samples]
    assert len(list((tmp_path / "cache").rglob("*.json"))) == selected


# behaviour -> (drop reason, attempts per request with max_retries=2)
FAILURES = {
    "http_429": ("http_429", 3),
    "http_500": ("http_500", 3),
    "hang": ("timeout", 3),
    "http_400": ("http_400", 1),
    "malformed": ("malformed", 1),
    "truncated": ("truncated", 1),
    "empty": ("empty", 1),
}


@pytest.mark.parametrize("behaviour", sorted(FAILURES))
def test_each_failure_is_reported_with_its_reason_retried_boundedly_and_never_cached(
        behaviour: str, tmp_path: Path) -> None:
    reason, attempts = FAILURES[behaviour]
    requests = _requests(3)
    with VLMServer("--mode", behaviour, "--hang-s", "3") as server:
        annotator = _annotator(server.url, tmp_path, timeout_s=0.3, error_budget=100)
        responses = annotator.annotate(requests)
        stats = server.stats()
    assert [r.error for r in responses] == [reason] * 3
    assert stats["requests"] == 3 * attempts and stats["most_attempts"] == attempts
    assert not list(tmp_path.rglob("*.json"))  # an error is never stored as an answer


def test_off_format_text_is_content_the_format_filter_drops(tmp_path: Path) -> None:
    with VLMServer("--mode", "offformat") as server:
        _, labeling, drops = _label(_annotator(server.url, tmp_path), episodes=2)
    assert labeling.annotation.counters.total == len(drops) > 0
    assert {v.reason for _, v in drops} == {"missing_think"}
    assert all(a.response.error is None for a, _ in drops)


def test_transient_failures_recover_within_the_retries(tmp_path: Path) -> None:
    with VLMServer("--mode", "mix", "--mix", "http_500:1,http_429:1,hang:1", "--transient", "2",
                   "--hang-s", "1") as server:
        responses = _annotator(server.url, tmp_path, timeout_s=0.3).annotate(_requests(4))
        stats = server.stats()
    assert all(r.error is None for r in responses)
    assert stats["requests"] == 4 * 3 and stats["by_behaviour"]["good"] == 4


def test_mixed_misbehaviour_is_fully_accounted_for(tmp_path: Path) -> None:
    mix = "good:4,http_429:1,http_500:1,http_400:1,hang:1,malformed:1,truncated:1,offformat:1,empty:1"
    with VLMServer("--mode", "mix", "--mix", mix, "--hang-s", "2") as server:
        # 12 episodes (about 38 requests): a timeout changes later prompts' memory, so on a loaded machine the mix
        # each body draws shifts; with 6 (19 requests) a CI run once drew only 3 distinct failure kinds
        items, labeling, drops = _label(_annotator(server.url, tmp_path, timeout_s=0.3, error_budget=1000),
                                        episodes=12)
        stats = server.stats()
    requested = labeling.annotation.counters.total
    kept = labeling.memory.counters.forwarded
    assert requested == kept + len(drops) and kept > 0
    assert sum(b.counters.dropped for b in labeling.filters) == len(drops)
    reasons = {v.reason for _, v in drops}
    assert reasons <= {"http_429", "http_500", "http_400", "timeout", "malformed", "truncated", "missing_think",
                       "empty"} and len(reasons) >= 4
    for annotation, verdict in drops:  # a failed call's reason is its drop reason, and it is never content
        if annotation.response.error is not None:
            assert verdict.reason == annotation.response.error
    samples = [s for item in items for s in item.samples]
    assert sum(bool(s.cot_dropped_reason) for s in samples) == len(drops)
    assert sum(bool(s.cot) for s in samples) == kept
    assert stats["distinct"] == requested
    assert stats["requests"] <= requested * 3  # at most 1 + max_retries attempts each


def test_the_server_never_sees_more_in_flight_than_the_cap_and_does_see_it(tmp_path: Path) -> None:
    with VLMServer("--mode", "good", "--latency", "0.15") as server:
        started = time.monotonic()
        responses = _annotator(server.url, max_in_flight=3).annotate(_requests(12))
        elapsed = time.monotonic() - started
        stats = server.stats()
    assert all(r.error is None for r in responses)
    assert stats["max_in_flight"] == 3 and stats["requests"] == 12
    assert elapsed >= 4 * 0.15  # 12 requests, 3 at a time


def test_probe_names_what_is_wrong_in_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with VLMServer("--mode", "good") as server:
        with pytest.raises(AnnotatorUnavailable, match="does not serve model 'other' \\(it serves: test-vlm\\)"):
            build_annotator("openai", OpenAIOptions(base_url=server.url, model="other")).probe()
        monkeypatch.delenv("NAV_TEST_KEY", raising=False)
        with pytest.raises(AnnotatorUnavailable, match="environment variable NAV_TEST_KEY .* is not set"):
            _annotator(server.url, api_key_env="NAV_TEST_KEY").probe()
        port = server.port
    with pytest.raises(AnnotatorUnavailable, match=f"cannot reach the annotation server at http://127.0.0.1:{port}"):
        _annotator(f"http://127.0.0.1:{port}/v1").probe()


def test_error_budget_is_a_fraction_or_a_count() -> None:
    assert not ErrorBudget(3).exceeded(3, 3) and ErrorBudget(3).exceeded(4, 100)
    assert not ErrorBudget(0.1).exceeded(5, 19)  # too few answers to judge a fraction
    assert not ErrorBudget(0.1).exceeded(2, 20) and ErrorBudget(0.1).exceeded(3, 20)
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="error_budget"):
            ErrorBudget(bad)


def test_recipe_options_are_validated_with_key_paths() -> None:
    base = TINY | {"annotator": {"name": "openai", "options": {"max_in_flight": 0}}}
    with pytest.raises(ValueError, match="annotator.options.max_in_flight: must be >= 1"):
        parse_recipe(base)
    for options, message in [({"error_budget": 2.5}, "error_budget: must be a fraction"),
                             ({"template": "nope"}, "unknown prompt template 'nope' \\(known: nav_adacot_v1"),
                             ({"base_url": "localhost:8000"}, "base_url: must start with http")]:
        with pytest.raises(ValueError, match=message):
            parse_recipe(TINY | {"annotator": {"name": "openai", "options": options}})


# --- real `navdata build` subprocesses ------------------------------------------------------------------------------


def _recipe(path: Path, url: str, **options: object) -> Path:
    annotator = {"name": "openai", "options": {"base_url": url, "model": "test-vlm", **(FAST | options)}}
    recipe = TINY | {"scenes": {"count": 2, "seed": 5, "min_rooms": 3, "max_rooms": 4}, "episodes_per_scene": 2,
                     "tasks": {"objectnav": {"share": 1}}, "splits": {"train": 1.0, "val": 0.0, "test": 0.0},
                     "filters": FILTERS, "annotator": annotator}
    path.write_text(yaml.safe_dump(recipe))
    return path


def _navdata(*argv: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "navdata.cli", *argv], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=(env or os.environ) | {"PYTHONPATH": str(REPO)})


def test_unreachable_server_is_one_line_exit_2_and_nothing_passed_off_as_complete(tmp_path: Path) -> None:
    with VLMServer("--mode", "good") as server:
        url = server.url  # the port is free again once the server is gone
    out = tmp_path / "out"
    run = _navdata("build", str(_recipe(tmp_path / "r.yaml", url)), "--out", str(out), "--quiet")
    stdout, stderr = run.communicate(timeout=120)
    assert run.returncode == 2, stderr
    assert stderr.startswith(f"annotator unavailable: cannot reach the annotation server at {url}")
    assert stderr.count("\n") == 1 and "Traceback" not in stderr
    assert not (out / "manifest.json").exists() and not list(out.rglob("*.parquet"))


def test_sigkill_mid_annotation_then_resume_pays_only_for_missing_answers(tmp_path: Path) -> None:
    secret = "sk-test-" + os.urandom(8).hex()
    env = os.environ | {"NAV_TEST_KEY": secret}
    with VLMServer("--mode", "good", "--latency", "0.05", "--api-key-env", "NAV_TEST_KEY", env=env) as server:
        recipe = _recipe(tmp_path / "r.yaml", server.url, api_key_env="NAV_TEST_KEY", max_in_flight=2)
        reference = tmp_path / "reference"
        done = _navdata("build", str(recipe), "--out", str(reference), "--quiet", env=env)
        logs = done.communicate(timeout=300)
        assert done.returncode == 0, logs[1]
        selected = json.loads((reference / "manifest.json").read_text())["stages"]["annotation"]["total"]
        assert server.stats()["requests"] == selected
        server.reset()

        out = tmp_path / "out"
        victim = _navdata("build", str(recipe), "--out", str(out), "--quiet", env=env)
        deadline = time.monotonic() + 120
        while server.stats()["requests"] < selected // 2 and time.monotonic() < deadline:
            assert victim.poll() is None, victim.communicate()
            time.sleep(0.02)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        assert not (out / "manifest.json").exists()
        cached = len(list((out / ".work/annotator/cache").rglob("*.json")))
        sent_before = server.stats()["requests"]
        assert 0 < cached < selected and sent_before < selected

        rerun = _navdata("build", str(recipe), "--out", str(out), "--quiet", env=env)
        stdout, stderr = rerun.communicate(timeout=300)
        assert rerun.returncode == 0, stderr
        stats = server.stats()
        assert stats["requests"] - sent_before == selected - cached  # only the answers it did not have
        assert stats["distinct"] == selected and stats["unauthorised"] == 0

        again = _navdata("build", str(recipe), "--out", str(out), "--quiet", env=env)
        assert again.wait(timeout=120) == 0 and server.stats()["requests"] == stats["requests"]
    manifest = verify(out)
    assert manifest["content_hash"] == verify(reference)["content_hash"]
    assert manifest["annotator"]["model"] == "test-vlm" and len(manifest["annotator"]["prompt_template_hash"]) == 16
    for root in (out, reference):
        for path in root.rglob("*"):
            assert not path.is_file() or secret.encode() not in path.read_bytes(), path
    assert secret not in stdout + stderr + logs[0] + logs[1]


def test_budget_exceeded_build_stops_and_resumes_after_the_fix(tmp_path: Path) -> None:
    out = tmp_path / "out"
    with VLMServer("--mode", "http_500") as server:
        recipe = _recipe(tmp_path / "r.yaml", server.url, max_retries=0, error_budget=2)
        run = _navdata("build", str(recipe), "--out", str(out), "--quiet")
        _, stderr = run.communicate(timeout=300)
        port = server.port
    assert run.returncode == 3, stderr
    assert stderr.startswith("build stopped:") and stderr.count("\n") == 1 and "http_500" in stderr
    assert not (out / "manifest.json").exists()
    with VLMServer("--mode", "good", port=port) as fixed:  # the server is fixed; the same command resumes
        rerun = _navdata("build", str(recipe), "--out", str(out), "--quiet")
        _, stderr = rerun.communicate(timeout=300)
        sent = fixed.stats()["requests"]
    assert rerun.returncode == 0, stderr
    annotation = verify(out)["stages"]["annotation"]
    assert annotation["annotator_errors"] == 0
    assert sent == annotation["total"]  # the unit that finished with failures was redone: nothing was cached from it


def test_a_key_echoed_near_the_excerpt_limit_is_scrubbed_before_the_cut(monkeypatch: pytest.MonkeyPatch) -> None:
    from annotators.openai_compat import _EXCERPT_CHARS, validate_answer

    secret = "sk-test-SECRET-0123456789abcdef"
    monkeypatch.setenv("NAV_TEST_KEY", secret)
    annotator = _annotator("http://127.0.0.1:9/v1", api_key_env="NAV_TEST_KEY")
    for offset in range(_EXCERPT_CHARS - len(secret), _EXCERPT_CHARS + 1):
        body = (b"x" * (offset - 7)) + f"Bearer {secret} and more".encode()  # not JSON: a malformed answer
        attempt = validate_answer(body, annotator._scrub)
        assert attempt.error == "malformed" and len(attempt.text) <= _EXCERPT_CHARS
        assert secret[:4] not in attempt.text.replace("x", ""), offset  # not even the key's first characters


def test_a_key_with_a_trailing_newline_is_the_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    secret = "sk-test-newline"
    env = os.environ | {"NAV_TEST_KEY": secret}
    with VLMServer("--mode", "good", "--api-key-env", "NAV_TEST_KEY", env=env) as server:
        monkeypatch.setenv("NAV_TEST_KEY", secret + "\n")
        _annotator(server.url, api_key_env="NAV_TEST_KEY").probe()  # accepted, not "cannot reach"
        monkeypatch.setenv("NAV_TEST_KEY", "sk test")
        with pytest.raises(AnnotatorUnavailable, match="white space or control characters"):
            _annotator(server.url, api_key_env="NAV_TEST_KEY").probe()
