"""Process settings for rendering without a display; applied before MuJoCo is first imported."""

import os


def configure_headless_rendering() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ["LP_NUM_THREADS"] = "1"  # one llvmpipe thread per render process; scale with processes
