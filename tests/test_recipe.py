"""Recipe validation: shipped recipes load; every kind of mistake is one line naming the key path; exit 2."""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import pytest
import yaml

from navdata.cli.build import register
from navdata.plan import plan_units, scene_splits
from navdata.recipe import RecipeError, load_recipe, parse_recipe, recipe_hash, recipe_to_dict

MANIFESTS = Path(__file__).resolve().parent.parent / "manifests"
BASE = {
    "name": "t", "seed": 1, "scenes": {"count": 3}, "episodes_per_scene": 4,
    "tasks": {"objectnav": {"share": 1.0}}, "filters": ["format"],
}


def _with(path: str, value: object) -> dict:
    data = copy.deepcopy(BASE)
    *parents, last = path.split(".")
    node = data
    for key in parents:
        node = node.setdefault(key, {})
    node[last] = value
    return data


@pytest.mark.parametrize("name", ["mini.yaml", "nav-adacot-2.9m.yaml"])
def test_shipped_recipes_load_and_round_trip(name: str) -> None:
    recipe = load_recipe(MANIFESTS / name)
    assert set(recipe.tasks) == {"objectnav", "ovon", "imagenav", "track"}
    assert parse_recipe(recipe_to_dict(recipe)) == recipe
    assert recipe_hash(parse_recipe(recipe_to_dict(recipe))) == recipe_hash(recipe)


def test_full_scale_recipe_has_the_papers_scale() -> None:
    recipe = load_recipe(MANIFESTS / "nav-adacot-2.9m.yaml")
    assert recipe.scenes.count == 718
    episodes = sum(u.count for u in plan_units(recipe))
    assert 2.9e6 / 40 < episodes < 2.9e6 / 20  # expert episodes run 20-40 steps
    assert recipe.think.target_ratio == pytest.approx(0.16)


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        ("tasks.objectnav.share", 0, "tasks.objectnav.share: must be > 0"),
        ("tasks.objnav", {"share": 1}, "tasks.objnav: unknown task"),
        ("scenes.count", "many", "scenes.count: must be an integer"),
        ("scenes.colour", 1, "scenes.colour: unknown key"),
        ("camera.preset", "fisheye", "camera.preset: must be one of"),
        ("think.target_ratio", 1.5, "think.target_ratio: must be in [0, 1]"),
        ("think.triggers", ["sneeze"], "think.triggers: unknown trigger 'sneeze'"),
        ("filters", [{"name": "think_length", "options": {"min_chars": -1}}], "filters[0].options.min_chars"),
        ("filters", [{"name": "spellcheck"}], "filters[0].name: unknown filter 'spellcheck'"),
        ("annotator", {"name": "privileged", "options": {"verbosity": 3}}, "annotator.options.verbosity: unknown"),
        ("tasks.ovon", {"share": 1, "task_split": "rare"}, "tasks.ovon.task_split: must be one of"),
        ("shards.jpeg_quality", True, "shards.jpeg_quality: must be an integer"),
        ("expert", {"greedy": 1.0}, "expert.greedy: unknown expert"),
        ("expert", {"explore": -0.5, "shortest": 1.0}, "expert.explore: must be >= 0"),
        ("expert", {"explore": 0.0}, "expert: the shares must add up to more than 0"),
        ("camera.visible_fraction", 0.5, "camera.visible_fraction: must be within"),
    ],
)
def test_bad_values_name_the_key_path(path: str, value: object, message: str) -> None:
    with pytest.raises(RecipeError) as caught:
        parse_recipe(_with(path, value))
    assert str(caught.value).startswith(message)
    assert "\n" not in str(caught.value)


def test_expert_shares_become_the_exploring_share() -> None:
    assert parse_recipe(BASE).explore_share == 0.0
    assert parse_recipe(_with("expert", {"shortest": 3, "explore": 1})).explore_share == pytest.approx(0.25)
    assert parse_recipe(_with("expert", {"explore": 2})).explore_share == 1.0


def test_missing_required_key() -> None:
    data = copy.deepcopy(BASE)
    del data["episodes_per_scene"]
    with pytest.raises(RecipeError, match="^episodes_per_scene: required$"):
        parse_recipe(data)


def test_scenes_split_by_share_and_units_are_deterministic() -> None:
    recipe = parse_recipe(_with("splits", {"train": 0.34, "val": 0.33, "test": 0.33}))
    assert scene_splits(recipe) == ["train", "val", "test"]
    assert plan_units(recipe) == plan_units(parse_recipe(_with("splits", {"train": 0.34, "val": 0.33, "test": 0.33})))


def _cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="navdata")
    register(parser.add_subparsers(required=True))
    args = parser.parse_args(argv)
    return args.handler(args)


def test_cli_reports_recipe_errors_in_one_line_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_with("tasks.objectnav.share", -1)))
    assert _cli("build", str(bad), "--out", str(tmp_path / "out"), "--quiet") == 2
    err = capsys.readouterr().err
    assert err == "recipe error: tasks.objectnav.share: must be > 0\n"
    assert not (tmp_path / "out").exists()

    assert _cli("build", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "out")) == 2
    assert "file not found" in capsys.readouterr().err

    broken = tmp_path / "broken.yaml"
    broken.write_text("name: [unclosed\n")
    assert _cli("build", str(broken), "--out", str(tmp_path / "out")) == 2
    assert "invalid YAML at line" in capsys.readouterr().err


def test_cli_refuses_a_foreign_output_directory(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    recipe = tmp_path / "r.yaml"
    recipe.write_text(yaml.safe_dump(BASE))
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    assert _cli("build", str(recipe), "--out", str(tmp_path / "out"), "--quiet") == 2
    assert capsys.readouterr().err.startswith("build refused:")
    assert (tmp_path / "out" / "notes.txt").read_text() == "mine"


def test_the_order_of_tasks_in_the_yaml_does_not_change_the_plan() -> None:
    tasks = {"objectnav": {"share": 1}, "track": {"share": 2}, "ovon": {"share": 1}}
    forward = parse_recipe(_with("tasks", tasks))
    backward = parse_recipe(_with("tasks", dict(reversed(tasks.items()))))
    assert recipe_hash(forward) == recipe_hash(backward)
    assert plan_units(forward) == plan_units(backward)
