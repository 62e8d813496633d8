"""A real build subprocess killed with SIGKILL mid-way, then rerun, equals an uninterrupted build."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from test_build import tiny_recipe, write_tiny_recipe

from navdata.build import build
from navdata.manifest import verify

CLI = (
    "import argparse, sys\n"
    "from navdata.cli.build import register\n"
    "parser = argparse.ArgumentParser(prog='navdata')\n"
    "register(parser.add_subparsers(required=True))\n"
    "args = parser.parse_args(sys.argv[1:])\n"
    "sys.exit(args.handler(args))\n"
)


def _navdata(*argv: str) -> subprocess.Popen:
    env = os.environ | {"PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    return subprocess.Popen([sys.executable, "-c", CLI, *argv], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_sigkill_then_rerun_finishes_with_the_same_content_hash(tmp_path: Path) -> None:
    reference = build(tiny_recipe(), tmp_path / "reference", progress=False).manifest
    recipe_file = write_tiny_recipe(tmp_path / "tiny.yaml")
    out = tmp_path / "out"

    victim = _navdata("build", str(recipe_file), "--out", str(out), "--quiet")
    deadline = time.monotonic() + 120
    while len(list((out / ".work/units").glob("*.done.json"))) < 3 and time.monotonic() < deadline:
        assert victim.poll() is None, victim.communicate()
        time.sleep(0.02)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    assert not (out / "manifest.json").exists()

    rerun = _navdata("build", str(recipe_file), "--out", str(out), "--quiet")
    stdout, stderr = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, stderr
    assert "resumed:" in stdout

    manifest = verify(out)
    assert manifest["content_hash"] == reference["content_hash"]
    assert manifest["stages"] == reference["stages"]
    ids = [json.loads(line)["sample_id"] for line in (out / "ledger/drops.jsonl").read_text().splitlines()]
    assert len(ids) == len(set(ids))
    assert not list(out.rglob(".*.tmp-*"))


def test_verify_cli_exit_codes(tmp_path: Path) -> None:
    out = tmp_path / "out"
    build(tiny_recipe(limit_episodes=2), out, progress=False)
    ok = _navdata("verify", str(out))
    assert ok.wait(timeout=120) == 0
    (out / "ledger/drops.jsonl").write_text('{"reason": "invented"}\n')
    bad = _navdata("verify", str(out))
    _, stderr = bad.communicate(timeout=120)
    assert bad.returncode == 1 and stderr.startswith("verify failed: ledger/drops.jsonl sha256")
