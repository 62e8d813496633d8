"""Pick a headless OpenGL backend before MuJoCo is imported (GLFW, MuJoCo's default, needs a display)."""

import os

# llvmpipe's rasterizer threads per render process. 0: it rasterizes on the rendering thread itself, instead of
# handing every pass to one thread of its own and waiting for it: the same bytes for about 5 % less CPU a frame.
# Render processes take one core each and scale by process.
RASTER_THREADS = 0


def configure(threads: int | None = None) -> None:
    """Default to EGL; `threads` pins llvmpipe's rasterizer threads (render processes use RASTER_THREADS)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ["PYOPENGL_PLATFORM"] = "osmesa"  # mujoco.egl may have set it to egl in a parent process
    if threads is None:
        os.environ.setdefault("LP_NUM_THREADS", str(RASTER_THREADS))
    else:
        os.environ["LP_NUM_THREADS"] = str(threads)


configure()
