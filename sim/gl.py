"""Pick a headless OpenGL backend before MuJoCo is imported (GLFW, MuJoCo's default, needs a display)."""

import os

# llvmpipe's rasterizer threads per render process. 0: it rasterizes on the rendering thread itself, instead of
# handing every pass to one thread of its own and waiting for it: the same bytes for about 5 % less CPU a frame.
# Render processes take one core each and scale by process.
RASTER_THREADS = 0
# BLAS threads per render process. numpy's and scipy's OpenBLAS each start a thread per further core when they load
# and keep them spinning after a call; in a process that renders on one core they only burn CPU (0.1-0.3 of 8-9
# CPU-seconds, 1-3 %, over 64 expert rollouts). Read when the libraries load: set before numpy is imported.
BLAS_THREADS = 1


def render_env() -> dict[str, str]:
    """The settings a render process runs with (a Ray worker gets them as its environment): EGL and one BLAS
    thread unless the environment says otherwise, llvmpipe rasterizing on the rendering thread."""
    return {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", str(BLAS_THREADS)),
            "LP_NUM_THREADS": str(RASTER_THREADS)}


def configure(threads: int | None = None) -> None:
    """Default to `render_env()`'s settings, keeping what the environment already holds; `threads` pins llvmpipe's
    rasterizer threads (render processes use RASTER_THREADS)."""
    for name, value in render_env().items():
        os.environ.setdefault(name, value)
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ["PYOPENGL_PLATFORM"] = "osmesa"  # mujoco.egl may have set it to egl in a parent process
    if threads is not None:
        os.environ["LP_NUM_THREADS"] = str(threads)

configure()
