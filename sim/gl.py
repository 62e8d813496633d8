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


class GLCalls:
    """The few raw OpenGL calls the occlusion pass makes (`sim.visibility.OcclusionPass`), bound with ctypes to
    the library PyOpenGL picked for this backend (libOpenGL for EGL, libOSMesa for OSMesa).

    PyOpenGL's own wrappers convert arguments and check glGetError after every call, 1-3 us each; a pass makes
    about 40 calls a frame. Call them with the context current.
    """

    _SIGNATURES = {  # name: argument types (every call here returns void)
        "glPushAttrib": "u", "glPopAttrib": "", "glPushClientAttrib": "u", "glPopClientAttrib": "",
        "glColorMask": "bbbb", "glDepthMask": "b", "glDepthFunc": "u", "glEnable": "u", "glDisable": "u",
        "glPolygonOffset": "ff", "glCullFace": "u", "glFrontFace": "u", "glStencilFunc": "uiu",
        "glStencilOp": "uuu", "glClearStencil": "i", "glClearColor": "ffff", "glClear": "u", "glColor3ub": "bbb",
        "glBindBuffer": "uu", "glBufferData": "uspu", "glGenBuffers": "ip", "glDeleteBuffers": "ip",
        "glEnableClientState": "u", "glVertexPointer": "iuip", "glDrawElements": "uiup",
        "glMatrixMode": "u", "glPushMatrix": "", "glPopMatrix": "", "glMultMatrixf": "p",
        "glGenQueries": "ip", "glDeleteQueries": "ip", "glBeginQuery": "uu", "glEndQuery": "u",
        "glGetQueryObjectuiv": "uup",
    }

    def __init__(self) -> None:
        import ctypes

        from OpenGL.platform import PLATFORM  # after configure(): PyOpenGL reads PYOPENGL_PLATFORM on import

        library = ctypes.CDLL(PLATFORM.GL._name)  # its own handle: PyOpenGL's function objects stay untouched
        types = {"u": ctypes.c_uint, "i": ctypes.c_int, "f": ctypes.c_float, "b": ctypes.c_ubyte,
                 "p": ctypes.c_void_p, "s": ctypes.c_ssize_t}
        for name, signature in self._SIGNATURES.items():
            function = getattr(library, name)
            function.argtypes, function.restype = [types[t] for t in signature], None
            setattr(self, name[2:], function)
