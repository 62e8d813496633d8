"""Plugin registries are lazy and open: a lookup imports only the plugin's own module, and anyone can add one."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from sim.registry import Registry

REPO = Path(__file__).resolve().parent.parent


def test_looking_up_the_privileged_annotator_loads_no_http_client_or_vision_stack() -> None:
    probe = ("import sys\n"
             "from annotators import annotator_class, annotator_names\n"
             "from filters import filter_class\n"
             "assert 'openai' in annotator_names() and 'transformers' in annotator_names()\n"
             "annotator_class('privileged'); filter_class('grounding')\n"
             "print(sorted(m for m in ('cv2', 'httpx2', 'transformers', 'torch', 'filters.agreement') "
             "if m in sys.modules))\n")
    done = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_registry_lazy_modules_eager_plugins_and_errors() -> None:
    plugins: Registry[type] = Registry("widget", {"lazy": "json"})
    with pytest.raises(RuntimeError, match="did not register widget 'lazy'"):
        plugins.get("lazy")  # the module imported, but it registers nothing

    @plugins.register("mine")
    class Mine:
        pass

    assert plugins.get("mine") is Mine and "mine" in plugins and plugins.names() == ("lazy", "mine")
    plugins.add("mine", Mine)  # the same object again is harmless
    with pytest.raises(ValueError, match="registered twice"):
        plugins.add("mine", object)
    with pytest.raises(KeyError, match="unknown widget 'other' \\(known: lazy, mine\\)"):
        plugins.get("other")
