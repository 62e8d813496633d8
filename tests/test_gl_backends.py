"""The README's claim: EGL (the default) and OSMesa render the same bytes (frames and the cheap visibility pass's
labels), each in a fresh process."""

from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = """
import hashlib
from sim.records import Pose
from sim.rollout import RolloutConfig, Scene
scene = Scene.build(4, rollout=RolloutConfig(width=64, height=64))
room = scene.layout.rooms[0].rect
rgb, _, labels = scene.world.render(Pose(room.center[0], room.center[1], 0.3))  # the cheap visibility pass too
print(hashlib.sha256(rgb.tobytes() + labels.tobytes()).hexdigest(), int(rgb.std() > 5 and (labels >= 0).any()))
scene.close()
"""


def _render_hash(backend: str) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env | {"MUJOCO_GL": backend}, capture_output=True,
                          text=True, timeout=120, check=True)
    digest, textured = proc.stdout.split()
    assert textured == "1"  # a real picture with an object in it, not a blank buffer
    return digest


def test_egl_and_osmesa_render_identical_frames():
    assert _render_hash("egl") == _render_hash("osmesa")
