"""The rendered world: a MuJoCo model of a layout, a robot head camera, and people moved as mocap bodies."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim.catalog import COLORS
from sim.layout import Layout
from sim.metrics import MIN_VIEW_FRACTION
from sim.mjcf import CAMERA_PRESETS, PARKED_Z, PERSON_SLOTS, CameraPreset, build_mjcf
from sim.records import Pose, VisibleInstance, wrap

MIN_VISIBLE_FRACTION = MIN_VIEW_FRACTION  # one threshold for "visible" everywhere: about 100 px at 224x224


class World:
    """One scene, one camera. Rendering is deterministic: same state, same bytes."""

    def __init__(self, layout: Layout, camera: str = "habitat", width: int = 224, height: int = 224):
        if camera not in CAMERA_PRESETS:
            raise ValueError(f"unknown camera preset {camera!r} (choose from {', '.join(CAMERA_PRESETS)})")
        if width < 16 or height < 16 or width > 2048 or height > 2048:
            raise ValueError(f"resolution must be within 16..2048 pixels, got {width}x{height}")
        self.layout = layout
        self.camera: CameraPreset = CAMERA_PRESETS[camera]
        self.width, self.height = width, height
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(layout, self.camera, width, height))
        self.data = mujoco.MjData(self.model)
        self._renderer: mujoco.Renderer | None = None
        self._robot_mocap = self.model.body_mocapid[self.model.body("robot").id]
        self._person_mocap = [self.model.body_mocapid[self.model.body(f"person/{k}").id]
                              for k in range(PERSON_SLOTS)]
        # geom id -> index into `labels` (instances first, then people); -1 for walls and floors
        self.labels: list[tuple[str, str, str, str]] = [
            (i.instance_id, i.category, i.color, i.room_id) for i in layout.instances
        ] + [(f"person_{k}", "person", "", "") for k in range(PERSON_SLOTS)]
        body_label = np.full(self.model.nbody, -1, dtype=np.int64)
        for k, inst in enumerate(layout.instances):
            body_label[self.model.body(f"inst/{inst.instance_id}").id] = k
        for k in range(PERSON_SLOTS):
            body_label[self.model.body(f"person/{k}").id] = len(layout.instances) + k
        self._geom_label = np.append(body_label[self.model.geom_bodyid], -1)  # index -1 (background) -> -1
        self._centers = np.array([[i.x, i.y] for i in layout.instances] + [[0.0, 0.0]] * PERSON_SLOTS)
        self.park_everyone()

    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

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
        self._centers[len(self.layout.instances) + slot] = (x, y)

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
        """RGB (H, W, 3) uint8, optional depth (H, W) float32 metres, optional label image (H, W) int32."""
        self.set_robot(pose)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        r = self.renderer
        r.update_scene(self.data, camera="head")
        rgb = r.render().copy()
        depth_img = None
        if depth:
            r.enable_depth_rendering()
            depth_img = r.render().astype(np.float32)
            r.disable_depth_rendering()
        labels = None
        if segmentation:
            r.enable_segmentation_rendering()
            seg = r.render()
            r.disable_segmentation_rendering()
            geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
            labels = self._geom_label[geom].astype(np.int32)
        return rgb, depth_img, labels

    def pixel_fractions(self, labels: np.ndarray) -> dict[int, float]:
        counts = np.bincount(labels.ravel() + 1, minlength=len(self.labels) + 1)[1:]
        total = labels.size
        return {k: float(c) / total for k, c in enumerate(counts) if c > 0}

    def visible(self, pose: Pose, labels: np.ndarray,
                min_fraction: float = MIN_VISIBLE_FRACTION) -> tuple[VisibleInstance, ...]:
        """Instances and people covering at least `min_fraction` of the frame, nearest first."""
        out = []
        for k, frac in self.pixel_fractions(labels).items():
            if frac < min_fraction:
                continue
            iid, category, color, room_id = self.labels[k]
            dx, dy = self._centers[k] - (pose.x, pose.y)
            bearing = math.degrees(wrap(math.atan2(dy, dx) - pose.yaw))
            out.append(VisibleInstance(iid, category, color, room_id, round(bearing, 1),
                                       round(float(math.hypot(dx, dy)), 3), round(frac, 5)))
        return tuple(sorted(out, key=lambda v: (v.distance, v.instance_id)))


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


