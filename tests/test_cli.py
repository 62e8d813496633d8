"""The `navdata` command as a user runs it: real subprocesses, exit codes, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def navdata(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "navdata.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.mark.parametrize("args, needle", [
    (["eval", "--task", "nope"], "invalid choice"),
    (["eval", "--task", "objectnav", "--episodes", "0"], "must be >= 1"),
    (["eval", "--task", "objectnav", "--rooms", "9-3"], "max_rooms"),
    (["eval", "--task", "objectnav", "--rooms", "0"], "min_rooms"),
    (["eval", "--task", "objectnav", "--room-min-size", "-2"], "room_min_size"),
    (["eval", "--task", "objectnav", "--split", "dt"], "not a split of objectnav"),
    (["eval", "--task", "track", "--resolution", "4"], "16..2048"),
    (["render-scene", "--seed", "-1", "--out", "x.png"], "must be >= 0"),
    (["eval", "--task", "objectnav", "--episodes", "1", "--out", "nodir/r.json"], "output directory does not exist"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, needle):
    proc = navdata(*args, cwd=tmp_path)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert needle in last
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_eval_writes_records_and_prints_a_table(tmp_path):
    out = tmp_path / "results.json"
    proc = navdata("eval", "--policy", "expert", "--task", "objectnav", "--episodes", "2", "--seed", "1",
                   "--resolution", "64", "--quiet", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "SPL" in proc.stdout and "SR" in proc.stdout
    record = json.loads(out.read_text())
    assert record["aggregate"]["episodes"] == 2
    assert len(record["episodes"]) == 2
    for ep in record["episodes"]:
        assert {"success", "spl", "d0", "path_length", "steps", "episode_id"} <= ep.keys()
    assert record["aggregate"]["SR"] == sum(ep["success"] for ep in record["episodes"]) / 2


def test_eval_max_steps_caps_goal_episodes_and_is_recorded(tmp_path):
    out = tmp_path / "capped.json"
    proc = navdata("eval", "--policy", "expert", "--task", "objectnav", "--episodes", "2", "--seed", "1",
                   "--resolution", "64", "--max-steps", "2", "--quiet", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    record = json.loads(out.read_text())
    assert record["max_steps"] == 2
    assert all(ep["steps"] <= 2 and not ep["success"] for ep in record["episodes"])  # starts are >= 1 m away


def test_help_explains_every_command():
    proc = navdata("--help")
    assert proc.returncode == 0
    for command in ("build", "verify", "eval", "render-scene"):
        assert command in proc.stdout
