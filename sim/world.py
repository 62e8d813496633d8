"""The rendered world: a MuJoCo model of a layout, a robot head camera, and people moved as mocap bodies."""

from __future__ import annotations

import atexit
import math
from collections.abc import Mapping

import mujoco
import numpy as np

from sim.catalog import COLORS
from sim.layout import Layout
from sim.metrics import MIN_VIEW_FRACTION
from sim.mjcf import CAMERA_PRESETS, PARKED_Z, PERSON_SLOTS, CameraPreset, build_mjcf
from sim.records import Pose, VisibleInstance, wrap
from sim.visibility import (
    CulledView,
    LabelPass,
    OcclusionPass,
    Portals,
    RayGrid,
    StandInPass,
    VisibilityConfig,
    add_stand_ins,
    id_labels,
)

MIN_VISIBLE_FRACTION = MIN_VIEW_FRACTION  # one threshold for "visible" everywhere: about 100 px at 224x224
RAY_CUTOFF = 50.0  # metres, the far clipping plane: rays see what the camera sees


_GL_CONTEXT: list[mujoco.GLContext] = []  # the process's one GL context, made on first use


def _shared_gl(width: int, height: int) -> mujoco.GLContext:
    """One GL context for every World of a process (used from one thread): a fresh context costs a scene about
    0.1 s of driver set-up and code generation on llvmpipe, a render context in a warm one a few ms."""
    if not _GL_CONTEXT:
        _GL_CONTEXT.append(mujoco.GLContext(width, height))
        atexit.register(_GL_CONTEXT[0].free)  # while the GL bindings still exist (OSMesa's finaliser needs them)
    return _GL_CONTEXT[0]


class World:
    """One scene, one camera. Rendering is deterministic: same state, same bytes."""

    def __init__(self, layout: Layout, camera: str = "habitat", width: int = 224, height: int = 224,
                 visibility: VisibilityConfig | None = None):
        if camera not in CAMERA_PRESETS:
            raise ValueError(f"unknown camera preset {camera!r} (choose from {', '.join(CAMERA_PRESETS)})")
        if width < 16 or height < 16 or width > 2048 or height > 2048:
            raise ValueError(f"resolution must be within 16..2048 pixels, got {width}x{height}")
        self.layout = layout
        self.camera: CameraPreset = CAMERA_PRESETS[camera]
        self.width, self.height = width, height
        spec = mujoco.MjSpec.from_string(build_mjcf(layout, self.camera, width, height))
        rendered = spec.compile()
        body_label = self._body_labels(rendered)
        add_stand_ins(spec, rendered, body_label[rendered.geom_bodyid])
        self.model = spec.compile()  # the same bodies, and the same RGB frames, with the stand-ins added
        self.data = mujoco.MjData(self.model)
        self.visibility = visibility or VisibilityConfig()
        self._gl: mujoco.GLContext | None = None
        self._mjr: mujoco.MjrContext | None = None
        self._scene = mujoco.MjvScene(self.model, maxgeom=10000)
        self._view = CulledView(self.model, "head", width, height, Portals(layout))
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._robot_mocap = self.model.body_mocapid[self.model.body("robot").id]
        self._person_mocap = [self.model.body_mocapid[self.model.body(f"person/{k}").id]
                              for k in range(PERSON_SLOTS)]
        self.labels: list[tuple[str, str, str, str]] = [
            (i.instance_id, i.category, i.color, i.room_id) for i in layout.instances
        ] + [(f"person_{k}", "person", "", "") for k in range(PERSON_SLOTS)]
        # geom id -> index into `labels`, stand-ins as their bodies; -1 for walls, floors and index -1 (background)
        self._geom_label = np.append(body_label[self.model.geom_bodyid], -1)
        self._ray_grids: dict[VisibilityConfig, RayGrid] = {}
        self._stand_in_passes: dict[tuple[int, int], StandInPass] = {}
        self._occlusion: OcclusionPass | None = None
        self._frame_in_buffer = False  # does the framebuffer still hold the depth of the frame last rendered?
        self._rgb_geoms = self._view.option.geomgroup[self.model.geom_group] != 0  # what an RGB pass may draw
        self._in_view = np.ones(self.model.ngeom, dtype=bool)  # the frustum test of the last render
        # per label, the (x, y) its bearing and distance are measured to, as floats: `visible_in` runs every step
        self._centers = [(float(i.x), float(i.y)) for i in layout.instances] + [(0.0, 0.0)] * PERSON_SLOTS
        self._as_built = (self.model.geom_rgba.copy(), list(self.labels))
        self.park_everyone()

    def _body_labels(self, model: mujoco.MjModel) -> np.ndarray:
        """Body id -> index into `labels` (instances first, then people); -1 for the rest."""
        body_label = np.full(model.nbody, -1, dtype=np.int64)
        for k, inst in enumerate(self.layout.instances):
            body_label[model.body(f"inst/{inst.instance_id}").id] = k
        for k in range(PERSON_SLOTS):
            body_label[model.body(f"person/{k}").id] = len(self.layout.instances) + k
        return body_label

    def reset(self) -> None:
        """Back to the state as built (people parked, undressed): a reused world renders as a fresh one would."""
        mujoco.mj_resetData(self.model, self.data)  # every mocap pose, parked people's orientations included
        rgba, labels = self._as_built
        self.model.geom_rgba[:] = rgba
        self.labels[:] = labels
        self.park_everyone()

    def _context(self) -> mujoco.MjrContext:
        """This world's MuJoCo render context, in the process's GL context made current, its framebuffer bound."""
        if self._mjr is None:
            self._gl = _shared_gl(self.width, self.height)
            self._gl.make_current()
            self._mjr = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            self._mjr.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        else:
            self._gl.make_current()
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._mjr)  # worlds share the GL context
        return self._mjr

    def close(self) -> None:
        if self._mjr is not None:
            self._gl.make_current()
            if self._occlusion is not None:
                self._occlusion.free()
            self._mjr.free()
            self._mjr = self._gl = None

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- state -------------------------------------------------------------------------------------------
    def set_robot(self, pose: Pose) -> None:
        self.data.mocap_pos[self._robot_mocap] = (pose.x, pose.y, 0.0)
        self.data.mocap_quat[self._robot_mocap] = _yaw_quat(pose.yaw)

    def set_person(self, slot: int, x: float, y: float, yaw: float) -> None:
        self.data.mocap_pos[self._person_mocap[slot]] = (x, y, 0.0)
        self.data.mocap_quat[self._person_mocap[slot]] = _yaw_quat(yaw)
        self._centers[len(self.layout.instances) + slot] = (float(x), float(y))

    def park_person(self, slot: int) -> None:
        self.data.mocap_pos[self._person_mocap[slot]] = (0.0, 0.0, PARKED_Z)
        self._centers[len(self.layout.instances) + slot] = (1e6, 1e6)

    def park_everyone(self) -> None:
        for slot in range(PERSON_SLOTS):
            self.park_person(slot)

    def dress_person(self, slot: int, shirt: str, pants: str, skin: tuple[float, float, float]) -> None:
        """Clothing is geom colour: change it per episode without rebuilding the model."""
        parts = {0: pants, 1: pants, 2: shirt, 3: shirt, 4: shirt}
        for j, colour in parts.items():
            self.model.geom_rgba[self.model.geom(f"person{slot}/{j}").id, :3] = COLORS[colour]
        self.model.geom_rgba[self.model.geom(f"person{slot}/5").id, :3] = skin
        self.labels[len(self.layout.instances) + slot] = (f"person_{slot}", "person", shirt, "")

    # --- sensing -----------------------------------------------------------------------------------------
    def render(self, pose: Pose, depth: bool = False, segmentation: bool = True
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """RGB (H, W, 3) uint8, optional depth (H, W) float32 metres, optional label image on the visibility grid.

        One scene update serves every pass; the label image is `self.visibility`'s (rows, cols) grid, and the
        default `occlusion` method draws only the instances in view over the RGB pass's own depth buffer, so
        visibility costs a small pass instead of a second frame.
        """
        rgb, con = self._frame(pose)
        labels = self._label_pass(self.visibility, con).labels() if segmentation else None
        return rgb, self._depth(con) if depth else None, labels

    def sense(self, pose: Pose, depth: bool = False) -> tuple[np.ndarray, np.ndarray | None, dict[int, float]]:
        """`render`, its visibility pass reduced straight to `pixel_fractions` (what a rollout records)."""
        rgb, con = self._frame(pose)
        fractions = self._fractions(*self._pixel_counts(self.visibility, con))
        return rgb, self._depth(con) if depth else None, fractions

    def fractions(self, visibility: VisibilityConfig | None = None) -> dict[int, float]:
        """`pixel_fractions` of the state last rendered, measured as `visibility` says (default: this world's
        own) the way a rollout measures them: without a label image where the method can."""
        return self._fractions(*self._pixel_counts(visibility or self.visibility, None))

    def _pixel_counts(self, visibility: VisibilityConfig, con: mujoco.MjrContext | None) -> tuple[np.ndarray, int]:
        """(pixels of each label, pixels in all) of the state last rendered; `con` as for `_label_pass`."""
        if visibility.method == "occlusion":
            occlusion, _ = self._occlusion_pass(con)
            return occlusion.counts(self.data, self._in_view, len(self.labels)), self.width * self.height
        labelled = self._label_pass(visibility, con)
        return labelled.counts(len(self.labels)), labelled.size

    def _frame(self, pose: Pose) -> tuple[np.ndarray, mujoco.MjrContext]:
        """The RGB frame at `pose`, the render context left current for the label pass, the frame's depth in its
        framebuffer."""
        self.set_robot(pose)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        con = self._context()
        self._in_view = self._view.update(self.model, self.data, self._scene)
        rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_render(self._rect, self._scene, con)
        mujoco.mjr_readPixels(rgb, None, self._rect, con)
        self._frame_in_buffer = True
        return rgb[::-1].copy(), con  # GL rows run bottom-up

    def label_image(self, visibility: VisibilityConfig | None = None) -> np.ndarray:
        """The label image (-1: walls, floors, nothing) of the state last rendered, measured as `visibility`
        (default: this world's own) says; other settings serve to check one against another."""
        return self._label_pass(visibility or self.visibility, None).labels()

    def _label_pass(self, visibility: VisibilityConfig, con: mujoco.MjrContext | None) -> LabelPass:
        """`con`: the render context already current (a render in progress), or None to make it so."""
        cols, rows = visibility.grid(self.width, self.height)
        if visibility.method == "occlusion":
            occlusion, con = self._occlusion_pass(con)
            return LabelPass(image=occlusion.labels(self.data, self._in_view, self._rect, con))
        if visibility.method == "rays":
            if visibility not in self._ray_grids:
                self._ray_grids[visibility] = RayGrid(self.model, self._view.camera.fixedcamid, cols, rows, self.width,
                                                      self.height, self._view.option.geomgroup)
            return LabelPass(image=self._ray_grids[visibility].labels(self.data, self._geom_label, RAY_CUTOFF))
        if visibility.method == "merged":
            if (cols, rows) not in self._stand_in_passes:
                self._stand_in_passes[cols, rows] = StandInPass(self.model, self._view, self._geom_label, cols, rows)
            self._frame_in_buffer = False
            return self._stand_in_passes[cols, rows].label_pass(self.data, self._in_view, con or self._context())
        pixels = np.empty((rows, cols, 3), dtype=np.uint8)
        self._id_pass(mujoco.MjrRect(0, 0, cols, rows), con or self._context(), pixels, None)
        drawn = np.flatnonzero(self._in_view & self._rgb_geoms)
        return LabelPass(pixels, id_labels(self._scene, self._geom_label, drawn))

    def restore_frame(self) -> mujoco.MjrContext:
        """Make the render context current, the frame last rendered in its framebuffer: drawn again (its scene as
        it was) when another pass has drawn since. A pass over the frame's own depth buffer then runs as it does
        right after the RGB pass; checks that interleave passes call it before timing one."""
        con = self._context()
        if not self._frame_in_buffer:
            mujoco.mjr_render(self._rect, self._scene, con)
            mujoco.mjr_finish()  # drawn now, as the RGB pass's readback draws it, not in the next pass's wait
            self._frame_in_buffer = True
        return con

    def _occlusion_pass(self, con: mujoco.MjrContext | None) -> tuple[OcclusionPass, mujoco.MjrContext]:
        """The occlusion pass and the render context current, the frame last rendered in the framebuffer."""
        if self._occlusion is None:
            self._occlusion = OcclusionPass(self.model, self._geom_label)
        return self._occlusion, con or self.restore_frame()

    def _id_pass(self, rect: mujoco.MjrRect, con: mujoco.MjrContext, rgb: np.ndarray | None,
                 depth: np.ndarray | None) -> None:
        """Draw the scene in segmentation colours (exact ids, exact depth far away) and read it back."""
        self._frame_in_buffer = False
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mujoco.mjr_render(rect, self._scene, con)
            mujoco.mjr_readPixels(rgb, depth, rect, con)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0

    def _depth(self, con: mujoco.MjrContext) -> np.ndarray:
        """Metric depth from the depth buffer (reversed Z, as mujoco.Renderer reads it)."""
        buffer = np.empty((self.height, self.width), dtype=np.float32)
        self._id_pass(self._rect, con, None, buffer)
        extent = self.model.stat.extent
        near = np.float32(self.model.vis.map.znear * extent)
        far = np.float32(self.model.vis.map.zfar * extent)
        c_coef = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        d_coef = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
        return (d_coef / (buffer[::-1].astype(np.float64) + c_coef)).astype(np.float32)

    def pixel_fractions(self, labels: np.ndarray) -> dict[int, float]:
        """Share of the label image each label covers, for the labels it shows."""
        return self._fractions(np.bincount((labels + 1).ravel(), minlength=len(self.labels) + 1)[1:], labels.size)

    @staticmethod
    def _fractions(counts: np.ndarray, size: int) -> dict[int, float]:
        seen = np.flatnonzero(counts)
        return dict(zip(seen.tolist(), (counts[seen] / size).tolist(), strict=True))

    def visible(self, pose: Pose, labels: np.ndarray,
                min_fraction: float = MIN_VISIBLE_FRACTION) -> tuple[VisibleInstance, ...]:
        """Instances and people covering at least `min_fraction` of the frame, nearest first."""
        return self.visible_in(pose, self.pixel_fractions(labels), min_fraction)

    def visible_in(self, pose: Pose, fractions: dict[int, float], min_fraction: float = MIN_VISIBLE_FRACTION,
                   outfits: Mapping[str, str] | None = None) -> tuple[VisibleInstance, ...]:
        """`visible` from the label shares `pixel_fractions` gave, for a caller that needs them too; `outfits`
        (instance id -> words) says how the people in view are dressed."""
        outfits = outfits or {}
        out = []
        for k, frac in fractions.items():
            if frac < min_fraction:
                continue
            iid, category, color, room_id = self.labels[k]
            cx, cy = self._centers[k]
            dx, dy = cx - pose.x, cy - pose.y
            bearing = math.degrees(wrap(math.atan2(dy, dx) - pose.yaw))
            out.append(VisibleInstance(iid, category, color, room_id, round(bearing, 1),
                                       round(math.hypot(dx, dy), 3), round(frac, 5), outfits.get(iid, "")))
        return tuple(sorted(out, key=lambda v: (v.distance, v.instance_id)))


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


