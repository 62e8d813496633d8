"""Pick a headless OpenGL backend before MuJoCo is imported (GLFW, MuJoCo's default, needs a display)."""

import os


def configure(threads: int | None = None) -> None:
    """Default to EGL; `threads` pins llvmpipe's thread count (render processes use 1 and scale by process)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ["PYOPENGL_PLATFORM"] = "osmesa"  # mujoco.egl may have set it to egl in a parent process
    if threads is None:
        os.environ.setdefault("LP_NUM_THREADS", "1")
    else:
        os.environ["LP_NUM_THREADS"] = str(threads)


configure()
