"""What the trainer tests share: a small real build of 8 train episodes, its local source and a BPE on its text."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_build import tiny_recipe

from navdata.build import build
from trainers.data import Source
from trainers.tokenizer import train_bpe


def build_train_only(tmp_path_factory: pytest.TempPathFactory, name: str) -> Path:
    out = tmp_path_factory.mktemp(name) / "nav"
    build(tiny_recipe(limit_episodes=8, splits={"train": 1.0, "val": 0.0, "test": 0.0}), out, progress=False)
    return out


def local_source(built: Path, tmp_path_factory: pytest.TempPathFactory) -> Source:
    return Source(0, built, cache_dir=tmp_path_factory.mktemp("hf"))


def source_tokenizer(source: Source):
    return train_bpe(list(source.meta["instruction"]) + list(source.meta["target_text"]), 400)
