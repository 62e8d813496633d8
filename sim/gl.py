"""Pick a headless OpenGL backend before MuJoCo is imported (GLFW, MuJoCo's default, needs a display)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "osmesa":
    os.environ["PYOPENGL_PLATFORM"] = "osmesa"  # mujoco.egl may have set it to egl in a parent process
os.environ.setdefault("LP_NUM_THREADS", "1")  # one llvmpipe thread per render process; scale with processes
