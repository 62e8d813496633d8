"""An on-disk cache of model answers, so a rerun or a resumed build never pays for the same request twice.

The key is the sha256 of the canonical JSON of everything that determines an answer (model, prompt text, images
as JPEG data URLs, sampling parameters): for the `openai` annotator, exactly the request body it sends.
Only validated answers are stored, one small JSON file each, written atomically (a
temporary file renamed over the target), so a build killed mid-write leaves either the whole entry or none; several
processes may share one cache. An unreadable entry counts as a miss and is rewritten.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Any


def canonical_json(data: Any) -> bytes:
    """The bytes a request is sent as and keyed by: the same request always gives the same bytes."""
    return json.dumps(data, sort_keys=True, separators=(",", ":")).encode()


class AnswerCache:
    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)

    def _path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def get(self, key: str) -> str | None:
        try:
            entry = json.loads(self._path(key).read_text())
        except (OSError, ValueError):
            return None
        text = entry.get("text") if isinstance(entry, dict) else None
        return text if isinstance(text, str) and entry.get("key") == key else None

    def put(self, key: str, text: str) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
        try:
            tmp.write_text(json.dumps({"key": key, "text": text}))
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
