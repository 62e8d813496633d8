"""Which instances a frame shows, and how much of it each covers, without a second full-resolution render.

A stored step needs only its RGB frame; the visibility facts (instances in view, their pixel fractions, the
goal's visibility) are bookkeeping. Both methods give a small label image, a geom label per sample on a grid
through the frame's pixel centres, whose label shares stand for the instances' pixel fractions:

- `segmentation`: the segmentation pass drawn at `resolution` pixels (the frame's longer side) right after the RGB
  pass, reusing its scene update and GL context; `resolution: None` draws it at the frame's own size, the
  reference the cheap settings are checked against;
- `rays`: `mj_multiRay` from the camera through a `resolution`-wide grid of pixel centres, no GL at all.

`bench/visibility_agreement.py` measures both against full-resolution segmentation and prices them. Chosen by
that measurement (3,728 frames of every task in 7 apartments at 224 px, 1 % threshold): `segmentation` at 160 px
agrees on 98.7 % of the (frame, instance) pairs above the threshold in either and on 99.9 % of goal-visible flags;
96 px (98.0 %) and 128 px (98.2 %) sit on the 98 % bar and miss it in some apartments. On llvmpipe a pass costs per
triangle, hardly per pixel (160 px costs about 1.2x the 96 px pass), while rays cost about 2 us each: a 32x32
grid already costs more than the 160 px pass and agrees on only 93 %.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim.config import VisibilityConfig as VisibilityConfig  # re-exported: the method's settings


def segmentation_labels(pixels: np.ndarray, scene: mujoco.MjvScene, geom_label: np.ndarray,
                        drawn: np.ndarray | None = None) -> np.ndarray:
    """A segmentation pass's (rows, cols, 3) id colours, bottom row first, as a top-row-first label image.

    Id colour c encodes scene geom c - 1 (0 is the background); `geom_label` maps model geom ids to labels and
    index -1 to the background label. `drawn`, the model geoms handed to the scene in id order, spares reading
    every scene geom back when the scene holds exactly those.
    """
    if drawn is not None and scene.ngeom == len(drawn):
        seg_label = np.concatenate([[-1], geom_label[drawn]]).astype(np.int32)
    else:
        seg_label = np.full(scene.ngeom + 1, -1, dtype=np.int32)
        geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
        for g in scene.geoms[: scene.ngeom]:
            if g.segid >= 0 and g.objtype == geom_type:
                seg_label[g.segid + 1] = geom_label[g.objid]
    if scene.ngeom < 255:  # every id colour fits in the red channel
        return seg_label[pixels[::-1, :, 0]]
    ids = pixels[::-1].astype(np.int32)
    return seg_label[ids[..., 0] | (ids[..., 1] << 8) | (ids[..., 2] << 16)]


class RayGrid:
    """Rays from a camera through the centres of a (rows, cols) grid over its image, cast with `mj_multiRay`."""

    def __init__(self, model: mujoco.MjModel, camera_id: int, cols: int, rows: int, width: int, height: int,
                 geomgroup: np.ndarray) -> None:
        self.model, self.camera_id, self.cols, self.rows = model, camera_id, cols, rows
        half_h = math.tan(math.radians(float(model.cam_fovy[camera_id])) / 2)
        half_w = half_h * width / height
        u = ((np.arange(cols) + 0.5) / cols * 2 - 1) * half_w
        v = (1 - (np.arange(rows) + 0.5) / rows * 2) * half_h  # row 0 at the top of the image
        x, y = np.meshgrid(u, v)
        self._dirs = np.stack([x, y, -np.ones_like(x)], axis=-1).reshape(-1, 3)  # camera frame: -z looks ahead
        self._geomgroup = geomgroup.astype(np.uint8)
        self._geomid = np.empty(cols * rows, dtype=np.int32)
        self._dist = np.empty(cols * rows, dtype=np.float64)

    def labels(self, data: mujoco.MjData, geom_label: np.ndarray, cutoff: float) -> np.ndarray:
        """The label hit by each ray (-1: nothing within `cutoff` metres), as a (rows, cols) image."""
        rot = data.cam_xmat[self.camera_id].reshape(3, 3)
        vec = (self._dirs @ rot.T).ravel()
        mujoco.mj_multiRay(self.model, data, data.cam_xpos[self.camera_id].copy(), vec, self._geomgroup, True, -1,
                           self._geomid, self._dist, None, self.cols * self.rows, cutoff)
        return geom_label[self._geomid].reshape(self.rows, self.cols).astype(np.int32)
