"""Procedural MuJoCo apartments, navigation tasks, experts and closed-loop evaluation.

Importing the package picks a headless OpenGL backend before MuJoCo can load (see sim.gl).
"""

from sim import gl as _gl  # noqa: F401
