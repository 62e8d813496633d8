"""Which instances a frame shows, and how much of it each covers, without a second full-resolution render.

A stored step needs only its RGB frame; the visibility facts (instances in view, their pixel fractions, the
goal's visibility) are bookkeeping. Each method gives every label's pixel count and, for checks, a label image:

- `occlusion` (the default): right after the RGB pass, each instance's or person's stand-in in view
  (`add_stand_ins`) is drawn again over the finished frame, depth-tested against the RGB pass's own depth buffer
  and writing nothing, in an occlusion query that counts the pixels where it is the nearest surface: the
  full-resolution segmentation's pixels (99.9995 % of them on 757 expert frames at 224 px), for the cost of the
  instances' own triangles and pixels. Walls, floors and furniture need no second drawing: the depth buffer
  holds them. `OcclusionPass`;
- `merged`: a segmentation pass at `resolution` pixels (the frame's longer side) of the stand-ins and every wall
  as one mesh, no floor or ceiling; at 144 px it agrees with full-resolution segmentation on 98.5 % of the
  (frame, instance) pairs above the threshold and on 99.7 % of goal-visible flags (10,449 frames of every task in
  15 apartments), and costs about 1.6x the `occlusion` pass in place;
- `segmentation`: the segmentation pass of the rendered model itself, right after the RGB pass, reusing its scene
  update; `resolution: None` draws it at the frame's own size, the reference the others are checked against;
- `rays`: `mj_multiRay` from the camera through a `resolution`-wide grid of pixel centres, no GL at all (about
  2 us a ray: a 32x32 grid costs more than a GL pass and agrees on only 93 %).

`bench/visibility_agreement.py` measures them against full-resolution segmentation and prices them;
`bench/visibility_pass_cost.py` prices them in place, as a rollout runs them.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from types import SimpleNamespace

import cv2
import mujoco
import numpy as np
from OpenGL import GL

from sim.config import VisibilityConfig as VisibilityConfig  # re-exported: the method's settings
from sim.layout import WALL_HEIGHT, Layout

HIDDEN_GROUP = 5  # a geom group MjvOption does not draw by default
LABEL_DTYPE = np.int16  # label images: -1 (nothing labelled) or an index into World.labels


PORTAL_MARGIN = 0.02  # metres each door's opening is widened by: float rounding never culls a visible geom
# metres: a camera nearer a wall or a doorway than this culls nothing by walls. Its near plane (0.02 m) reaches
# 0.02 / cos(hfov / 2) across the floor plan, under 0.1 m for any horizontal field of view below about 157 degrees
WALL_CLEARANCE = 0.1
_ALWAYS = [(0.0, 0.0, -math.inf)] * 3  # half-planes every point lies in: the camera's room has four, not seven


class Portals:
    """Which geoms the walls hide from a camera, in plan view: the rooms are convex and the walls run from the
    floor to the ceiling with full-height doorways, so from inside a room only that room and what shows through
    its doorways (and through theirs, each narrowing the wedge of sight) can be seen.

    The test is conservative, a superset of what is seen: a geom counts as seen when its bounding circle reaches
    into the camera's room, or into another room and the wedge of sight into it. About a third of the geoms in the
    view frustum lie behind walls, and on llvmpipe each costs its triangles whether its pixels survive or not.
    """

    def __init__(self, layout: Layout) -> None:
        self.layout = layout
        self._room_index = {room.room_id: k for k, room in enumerate(layout.rooms)}
        self._rect_planes = [[(1.0, 0.0, r.rect.x0), (-1.0, 0.0, -r.rect.x1), (0.0, 1.0, r.rect.y0),
                              (0.0, -1.0, -r.rect.y1)] for r in layout.rooms]
        # near a wall the near plane may reach past it; in a doorway the opening is seen from its own line: the
        # walls and doorways a camera in each room may come that near
        blockers = [*layout.walls, *(d.rect for d in layout.doors)]
        self._blockers = [[(b.x0, b.y0, b.x1, b.y1) for b in blockers if b.overlaps(room.rect, WALL_CLEARANCE)]
                          for room in layout.rooms]
        self._doors: dict[int, list[tuple[int, tuple[tuple[float, float], tuple[float, float]]]]] = {
            k: [] for k in range(len(layout.rooms))}
        for door in layout.doors:  # the opening along the wall's centre line, widened by the margin
            (cx, cy), half = door.center, door.width / 2 + PORTAL_MARGIN
            ends = ((cx - half, cy), (cx + half, cy)) if door.axis == "x" else ((cx, cy - half), (cx, cy + half))
            a, b = (self._room_index[r] for r in door.rooms)
            self._doors[a].append((b, ends))
            self._doors[b].append((a, ends))

    def seen(self, camera_xy: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray | None:
        """Per bounding circle ((N, 2) centres, (N,) radii): may the camera at `camera_xy` see any of it? None when
        the camera is in no room or near a wall or doorway, where the plan-view argument does not hold."""
        x, y = float(camera_xy[0]), float(camera_xy[1])
        room = self.layout.room_at(x, y)
        if room is None:
            return None
        here = self._room_index[room.room_id]
        if any(math.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1)) < WALL_CLEARANCE
               for x0, y0, x1, y1 in self._blockers[here]):
            return None
        # every region a geom may be seen in, as seven half-planes (normal x, normal y, offset: n . p >= offset):
        # the camera's room (its rectangle, and three that always hold), then each room seen through doorways (its
        # rectangle, the wedge's start and end edges, and the line across the wedge's apex along its bisector,
        # which keeps a narrow wedge's grown half-planes from meeting behind the camera)
        planes = [*self._rect_planes[here], *_ALWAYS]
        for there, normals in self._wedges(here, x, y):
            planes += self._rect_planes[there]
            planes += [(nx, ny, nx * x + ny * y) for nx, ny in normals]
        planes = np.array(planes)
        reach = centers @ planes[:, :2].T - planes[:, 2] >= -radii[:, None]  # each circle grown by its radius
        return reach.reshape(len(centers), len(planes) // 7, 7).all(axis=2).any(axis=1)

    def _wedges(self, here: int, x: float, y: float) -> list[tuple[int, list[tuple[float, float]]]]:
        """(room, unit normals of its wedge's three half-planes) for every chain of doorways from room `here`."""
        out = []
        chains: list[tuple[tuple[int, ...], tuple[float, float, float, float] | None]] = [((here,), None)]
        while chains:  # a line of sight enters a room at most once
            rooms, wedge = chains.pop()
            for there, ((x1, y1), (x2, y2)) in self._doors[rooms[-1]]:
                if there in rooms:
                    continue
                narrowed = _narrow(wedge, (x1 - x, y1 - y, x2 - x, y2 - y))
                if narrowed is None:
                    continue
                out.append((there, _half_planes(*narrowed)))
                chains.append(((*rooms, there), narrowed))
        return out


def _narrow(wedge: tuple[float, float, float, float] | None, ends: tuple[float, float, float, float]
            ) -> tuple[float, float, float, float] | None:
    """The wedge of sight through a doorway (its ends relative to the camera, ax, ay, bx, by) within `wedge`
    (None: all round), as start and end directions counter-clockwise; None when nothing passes. The camera keeps
    clear of every doorway, so a doorway spans less than a half turn."""
    ax, ay, bx, by = ends
    door = ends if ax * by - ay * bx > 0 else (bx, by, ax, ay)
    if wedge is None:
        return door
    start = door[:2] if _ccw_of(wedge[:2], door[:2]) else wedge[:2]
    end = door[2:] if _ccw_of(door[2:], wedge[2:]) else wedge[2:]
    inside = all(_ccw_of(w[:2], v) and _ccw_of(v, w[2:]) for w in (wedge, door) for v in (start, end))
    return (*start, *end) if inside and start[0] * end[1] - start[1] * end[0] > 0 else None


def _ccw_of(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Is direction b at most a half turn counter-clockwise of a?"""
    return a[0] * b[1] - a[1] * b[0] >= 0


def _half_planes(sx: float, sy: float, ex: float, ey: float) -> list[tuple[float, float]]:
    """Unit normals, pointing in, of the wedge's start edge, end edge and the line across its apex."""
    ns, ne = math.hypot(sx, sy), math.hypot(ex, ey)
    bx, by = sx / ns + ex / ne, sy / ns + ey / ne
    nb = math.hypot(bx, by)
    return [(-sy / ns, sx / ns), (ey / ne, -ex / ne), (bx / nb, by / nb)]


class CulledView:
    """A fixed camera whose scene updates hand MuJoCo only the geoms whose bounding sphere meets its view frustum
    and, given `portals`, that the walls may not hide.

    llvmpipe's cost is per geom drawn, and a geom outside the frustum or behind a wall adds no pixel, so the frames
    are the same bytes for a fraction of the cost (about a third of an apartment's geoms are in the frustum at a
    time, and about two thirds of those are not behind walls).
    """

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int,
                 portals: Portals | None = None) -> None:
        self.portals = portals  # None: the frustum test alone
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED.value
        self.camera.fixedcamid = model.camera(camera).id
        self.option = mujoco.MjvOption()
        half_y = math.radians(float(model.cam_fovy[self.camera.fixedcamid])) / 2
        half_x = math.atan(math.tan(half_y) * width / height)
        self._half_fov = ((math.cos(half_x), math.sin(half_x)), (math.cos(half_y), math.sin(half_y)))

    def in_view(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Per geom: may its bounding sphere reach into the camera's view frustum, and past the walls
        (conservative)."""
        cam = self.camera.fixedcamid
        local = (data.geom_xpos - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)
        ahead, radius = -local[:, 2], model.geom_rbound  # the camera looks along its -z axis
        (cos_x, sin_x), (cos_y, sin_y) = self._half_fov
        in_view = ((radius == 0) | (ahead + radius > 0)
                   & (np.abs(local[:, 0]) * cos_x - ahead * sin_x <= radius)
                   & (np.abs(local[:, 1]) * cos_y - ahead * sin_y <= radius))
        if self.portals is not None:
            bounded = np.flatnonzero(in_view & (radius > 0))  # an unbounded geom (a plane) is never behind a wall
            seen = self.portals.seen(data.cam_xpos[cam, :2], data.geom_xpos[bounded, :2], radius[bounded])
            if seen is not None:
                in_view[bounded[~seen]] = False
        return in_view

    def update(self, model: mujoco.MjModel, data: mujoco.MjData, scene: mujoco.MjvScene,
               option: mujoco.MjvOption | None = None, in_view: np.ndarray | None = None) -> np.ndarray:
        """Fill `scene` with the geoms in view of the posed `data` (kinematics and camlight done) that `option`
        (default: the RGB pass's) draws; returns the in-view mask, which another pass of the same state reuses."""
        groups = model.geom_group.copy()
        if in_view is None:
            in_view = self.in_view(model, data)
        model.geom_group[~in_view] = HIDDEN_GROUP
        try:
            mujoco.mjv_updateScene(model, data, option or self.option, None, self.camera,
                                   mujoco.mjtCatBit.mjCAT_ALL.value, scene)
        finally:
            model.geom_group[:] = groups
        return in_view


def id_labels(scene: mujoco.MjvScene, geom_label: np.ndarray, drawn: np.ndarray | None = None) -> np.ndarray:
    """The label of each id colour of a segmentation pass over `scene` (index 0: the background).

    Id colour c encodes scene geom c - 1; `geom_label` maps model geom ids to labels and index -1 to the
    background label. `drawn`, the model geoms handed to the scene in id order, spares reading every scene geom
    back when the scene holds exactly those.
    """
    if drawn is not None and scene.ngeom == len(drawn):
        return np.concatenate([[-1], geom_label[drawn]]).astype(LABEL_DTYPE)
    id_label = np.full(scene.ngeom + 1, -1, dtype=LABEL_DTYPE)
    geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
    for g in scene.geoms[: scene.ngeom]:
        if g.segid >= 0 and g.objtype == geom_type:
            id_label[g.segid + 1] = geom_label[g.objid]
    return id_label


@dataclass(frozen=True)
class LabelPass:
    """What one visibility pass measured: a segmentation pass's id colours ((rows, cols, 3), bottom row first)
    with the label of each id, or (rays) the label image itself.

    A rollout needs only each label's pixel count, which the id colours' histogram gives without building the
    label image (after a render the caches are cold, and a gather of the whole grid costs more than the count).
    """

    pixels: np.ndarray | None = None
    id_label: np.ndarray | None = None
    image: np.ndarray | None = None

    def labels(self) -> np.ndarray:
        """The top-row-first label image: -1 where nothing labelled is seen."""
        if self.image is not None:
            return self.image
        if len(self.id_label) <= 256:  # every id colour fits in the red channel
            return self.id_label.take(np.ascontiguousarray(self.pixels[::-1, :, 0]))
        ids = self.pixels[::-1].astype(np.int32)
        return self.id_label.take(ids[..., 0] | (ids[..., 1] << 8) | (ids[..., 2] << 16))

    def counts(self, n_labels: int) -> np.ndarray:
        """Pixels of each label 0..n_labels - 1 (floats holding whole numbers)."""
        if self.image is None and len(self.id_label) <= 256:
            hist = cv2.calcHist([self.pixels], [0], None, [256], [0, 256]).ravel()[:len(self.id_label)]
            return np.bincount(self.id_label + 1, weights=hist, minlength=n_labels + 1)[1:n_labels + 1]
        return np.bincount((self.labels() + 1).ravel(), minlength=n_labels + 1)[1:n_labels + 1].astype(float)

    @property
    def size(self) -> int:
        grid = self.image if self.image is not None else self.pixels
        return grid.shape[0] * grid.shape[1]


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
        return geom_label[self._geomid].reshape(self.rows, self.cols).astype(LABEL_DTYPE)


SLICES, STACKS = 12, 6  # the tessellation of the rendered model (mjcf.py's numslices / numstacks)


def _lathe(profile: list[tuple[float, float]], slices: int = SLICES) -> tuple[np.ndarray, np.ndarray]:
    """A solid of revolution about z: `profile` is (z, radius) bottom to top, radius 0 at a pole."""
    angles = np.arange(slices) * (2 * math.pi / slices)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    verts, rings = [], []
    for z, r in profile:
        start = len(verts)
        if r == 0:
            verts.append((0.0, 0.0, z))
            rings.append([start] * slices)
        else:
            verts += [(r * c, r * s, z) for c, s in ring]
            rings.append(list(range(start, start + slices)))
    faces = []
    for lo, hi in zip(rings[:-1], rings[1:], strict=False):
        for k in range(slices):
            a, b, c, d = lo[k], lo[(k + 1) % slices], hi[(k + 1) % slices], hi[k]
            if a != b:
                faces.append((a, b, c))
            if c != d:
                faces.append((a, c, d))
    return np.array(verts), np.array(faces)


def _sphere_profile(lo: float, hi: float, stacks: int) -> list[tuple[float, float]]:
    """(z, radius) rings of the unit sphere from latitude `lo` to `hi` (radians), poles closed."""
    lats = np.linspace(lo, hi, stacks + 1)
    return [(math.sin(a), 0.0 if abs(abs(a) - math.pi / 2) < 1e-9 else math.cos(a)) for a in lats]


@functools.cache
def _unit_mesh(geom_type: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, side) of a primitive at unit size; `side` (-1, 0, 1) says which half of a capsule a
    vertex belongs to, the half its cylinder's half-length shifts it by."""
    t = mujoco.mjtGeom
    if geom_type == t.mjGEOM_BOX:
        corners = np.array([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
        faces = np.array([(0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3), (0, 4, 5), (0, 5, 1),
                          (2, 3, 7), (2, 7, 6), (0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5)])
        return corners, faces, np.zeros(8)
    if geom_type == t.mjGEOM_CYLINDER:
        verts, faces = _lathe([(-1.0, 0.0), (-1.0, 1.0), (1.0, 1.0), (1.0, 0.0)])
        return verts, faces, np.zeros(len(verts))
    if geom_type == t.mjGEOM_CAPSULE:
        lower, upper = _sphere_profile(-math.pi / 2, 0.0, STACKS // 2), _sphere_profile(0.0, math.pi / 2, STACKS // 2)
        verts, faces = _lathe(lower + upper)
        side = np.repeat([-1.0, 1.0], [1 + SLICES * (len(lower) - 1), 1 + SLICES * (len(upper) - 1)])
        return verts, faces, side
    if geom_type in (t.mjGEOM_SPHERE, t.mjGEOM_ELLIPSOID):
        verts, faces = _lathe(_sphere_profile(-math.pi / 2, math.pi / 2, STACKS))
        return verts, faces, np.zeros(len(verts))
    raise ValueError(f"no mesh for geom type {geom_type}")


def primitive_mesh(geom_type: int, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and outward triangles of a MuJoCo primitive in its own frame, tessellated as it is drawn."""
    verts, faces, side = _unit_mesh(geom_type)
    t = mujoco.mjtGeom
    if geom_type in (t.mjGEOM_BOX, t.mjGEOM_ELLIPSOID):
        return verts * size[:3], faces
    if geom_type == t.mjGEOM_SPHERE:
        return verts * size[0], faces
    if geom_type == t.mjGEOM_CYLINDER:
        return verts * (size[0], size[0], size[1]), faces
    shifted = verts * size[0]  # a capsule: hemispheres of its radius, half-length apart
    shifted[:, 2] += side * size[1]
    return shifted, faces


STAND_IN_GROUP = 4  # the stand-ins' geom group: drawn only by the label pass (MjvOption skips 3-5 by default)


def add_stand_ins(spec: mujoco.MjSpec, model: mujoco.MjModel, geom_label: np.ndarray) -> None:
    """Add to `spec` (compiled as `model`) a stand-in for visibility: one mesh per labelled body, in that body, and
    one mesh for every wall, all in `STAND_IN_GROUP`, drawn by no RGB pass and touching nothing.

    Instances are a handful of primitives each, and on llvmpipe a pass costs per geom drawn, so drawing each
    instance as one geom makes the segmentation pass several times cheaper for the same pixels. Floors and
    ceilings lie outside the band [0, wall top] that holds every instance and the camera: they can hide nothing.
    The stand-ins live in the rendered model itself, so the label pass shares its kinematics, frustum test and
    render context (a second model needed its own of each, and a world took about 12 ms longer to build).
    """
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    rot = np.empty(9)
    parts: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}  # body id (0: the walls, in the world) -> meshes
    for g in range(model.ngeom):
        verts, faces = primitive_mesh(int(model.geom_type[g]), model.geom_size[g])
        if geom_label[g] >= 0:  # in its body's frame
            mujoco.mju_quat2Mat(rot, model.geom_quat[g])
            parts.setdefault(int(model.geom_bodyid[g]), []).append((verts @ rot.reshape(3, 3).T + model.geom_pos[g],
                                                                    faces))
        else:  # in the world's
            world = verts @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
            if world[:, 2].max() > 1e-6 and world[:, 2].min() < WALL_HEIGHT - 1e-6:
                parts.setdefault(0, []).append((world, faces))
    spec.stat.extent, spec.stat.center = model.stat.extent, model.stat.center  # the RGB pass's clip planes kept
    for body_id, meshes in sorted(parts.items()):
        offsets = np.cumsum([0] + [len(v) for v, _ in meshes[:-1]])
        mesh = spec.add_mesh()
        mesh.name = f"stand_in/{body_id}"
        mesh.uservert = np.concatenate([v for v, _ in meshes]).ravel().tolist()
        mesh.userface = np.concatenate([f + o for (_, f), o in zip(meshes, offsets, strict=True)]).ravel().tolist()
        body = spec.worldbody if body_id == 0 else spec.body(model.body(body_id).name)
        geom = body.add_geom()
        geom.name, geom.type, geom.meshname = f"stand_in/{body_id}", mujoco.mjtGeom.mjGEOM_MESH, mesh.name
        geom.group, geom.contype, geom.conaffinity = STAND_IN_GROUP, 0, 0  # drawn only: no convex hull is made


class StandInPass:
    """The segmentation pass of the stand-ins alone, on a (rows, cols) grid of the world's own framebuffer, framed
    by the world's camera (`view`); `geom_label` maps the model's geoms to labels."""

    def __init__(self, model: mujoco.MjModel, view: CulledView, geom_label: np.ndarray, cols: int, rows: int) -> None:
        self.model, self.view, self.geom_label = model, view, geom_label
        self.option = mujoco.MjvOption()
        for groups in (self.option.geomgroup, self.option.sitegroup, self.option.jointgroup, self.option.tendongroup,
                       self.option.actuatorgroup, self.option.flexgroup, self.option.skingroup):
            groups[:] = 0
        self.option.geomgroup[STAND_IN_GROUP] = 1
        self.stand_ins = model.geom_group == STAND_IN_GROUP
        self.scene = mujoco.MjvScene(model, maxgeom=int(self.stand_ins.sum()) + 8)
        flags = self.scene.flags  # this scene is only ever drawn in segmentation colours
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        self._rect = mujoco.MjrRect(0, 0, cols, rows)
        self._shape = (rows, cols, 3)

    def label_pass(self, data: mujoco.MjData, in_view: np.ndarray, con: mujoco.MjrContext) -> LabelPass:
        """The label pass of the state the RGB pass drew (`in_view`: its frustum test), in `con` made current."""
        drawn = np.flatnonzero(in_view & self.stand_ins)
        if not (self.geom_label[drawn] >= 0).any():  # only walls in view: nothing to label, nothing to draw
            return LabelPass(image=np.full(self._shape[:2], -1, dtype=LABEL_DTYPE))
        self.view.update(self.model, data, self.scene, self.option, in_view)
        mujoco.mjr_render(self._rect, self.scene, con)
        pixels = np.empty(self._shape, dtype=np.uint8)  # its own buffer: a pass outlives the next one
        mujoco.mjr_readPixels(pixels, None, self._rect, con)
        return LabelPass(pixels, id_labels(self.scene, self.geom_label, drawn))


# the OpenGL enums the occlusion pass uses, as plain ints (PyOpenGL's constants cost a conversion per call;
# the calls themselves: sim.gl.GLCalls)
_GL = SimpleNamespace(**{name: int(getattr(GL, f"GL_{name}")) for name in (
    "ARRAY_BUFFER", "BACK", "BLEND", "CCW", "CLIENT_VERTEX_ARRAY_BIT", "COLOR_BUFFER_BIT", "CULL_FACE",
    "CURRENT_BIT", "DEPTH_BUFFER_BIT", "DITHER", "ELEMENT_ARRAY_BUFFER", "ENABLE_BIT", "FLOAT", "FOG", "GEQUAL",
    "KEEP", "LIGHTING", "MODELVIEW", "NOTEQUAL", "POLYGON_BIT", "POLYGON_OFFSET_FILL", "QUERY_RESULT", "REPLACE",
    "SAMPLES_PASSED", "STATIC_DRAW", "STENCIL_BUFFER_BIT", "STENCIL_TEST", "TEXTURE_2D", "TRANSFORM_BIT",
    "TRIANGLES", "UNSIGNED_INT", "VERTEX_ARRAY",
)})
# how much nearer than the frame's own surfaces a stand-in is drawn (glPolygonOffset: a share of the polygon's
# depth slope and units of depth resolution; MuJoCo's depth is reversed, nearer is larger): its triangles are the
# rendered primitives' own, but transformed once on the CPU instead of by GL. Chosen by measurement on 757 expert
# frames at 224 px: (0.1, 32) labels 99.9996 % of pixels as full-resolution segmentation does, as do (0.1, 16),
# (0.1, 64) and (0.05, 32); (1, 4) 99.975 %, (0, 4) 99.1 %. More slope lets hidden surfaces show at grazing angles
OCCLUSION_DEPTH_OFFSET = (0.1, 32.0)


def _moving_bodies(model: mujoco.MjModel) -> np.ndarray:
    """Per body: can it move (a joint or a mocap body at or above it)?"""
    moving = np.zeros(model.nbody, dtype=bool)
    for body in range(1, model.nbody):  # a parent's id is below its children's
        moving[body] = (moving[model.body_parentid[body]] or model.body_jntnum[body] > 0
                        or model.body_mocapid[body] >= 0)
    return moving


class OcclusionPass:
    """Visibility at the frame's own pixels from the RGB pass's own depth buffer, without drawing the scene again.

    Right after the RGB pass, each instance's or person's stand-in in view (`add_stand_ins`) is drawn once more
    over the finished frame, depth-tested against it and writing no colour or depth, and an occlusion query counts
    its samples that pass: the pixels where it is the nearest surface, which are the pixels full-resolution
    segmentation gives it. The walls, floors and everything else are already in the depth buffer, so only the
    instances in view are drawn, and only their own pixels shaded. A stencil mark per pixel lets the first stand-in
    to pass take it, so overlapping parts of one instance count once. `labels` draws the same fragments in label
    colours instead, for checks and the label images `World.render` returns.

    It draws with what MuJoCo's RGB pass leaves behind: its framebuffer bound, its camera's projection and view
    loaded, its reversed depth; `tests/test_visibility.py` checks the labels against full-resolution segmentation
    and the frames against `mujoco.Renderer`'s with the pass drawn between them.
    """

    def __init__(self, model: mujoco.MjModel, geom_label: np.ndarray) -> None:
        self.geom_label = geom_label
        stand_ins = np.flatnonzero((model.geom_group == STAND_IN_GROUP) & (geom_label[:model.ngeom] >= 0))
        self._drawing_order = stand_ins[::-1].copy()  # last geom first (`_in_drawing_order`)
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        moving = _moving_bodies(model)
        # stand-in geom -> (its first index in the index buffer, its indices, stored in the world's frame?); each
        # mesh's own vertices once, its triangles as indices: llvmpipe shades a shared vertex once per draw
        self.ranges: dict[int, tuple[int, int, bool]] = {}
        vertices, indices, first_vertex, first_index = [], [], 0, 0
        for g in stand_ins.tolist():
            mesh = model.geom_dataid[g]
            verts = model.mesh_vert[model.mesh_vertadr[mesh]:model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
            faces = model.mesh_face[model.mesh_faceadr[mesh]:model.mesh_faceadr[mesh] + model.mesh_facenum[mesh]]
            verts = verts.astype(np.float64)
            fixed = not moving[model.geom_bodyid[g]]
            if fixed:
                verts = verts @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
            vertices.append(verts)
            indices.append(faces.ravel() + first_vertex)
            self.ranges[g] = (first_index, faces.size, fixed)
            first_vertex, first_index = first_vertex + len(verts), first_index + faces.size
        self._vertices = np.ascontiguousarray(np.concatenate(vertices), dtype=np.float32)
        self._indices = np.ascontiguousarray(np.concatenate(indices), dtype=np.uint32)
        self._results = np.zeros(len(stand_ins), dtype=np.uint32)
        self._results_at = self._results.ctypes.data  # addresses read once: ndarray.ctypes costs microseconds
        self._pose = np.eye(4, dtype=np.float32)  # a moving stand-in's pose, column-major, filled in place
        self._pose_at = self._pose.ctypes.data
        self._gl = None  # the calls, buffers and queries, made in the render context on first use
        self._buffers = np.zeros(2, dtype=np.uint32)  # vertices, indices
        self._buffer_ids: list[int] = []  # the same, as Python ints for the calls
        self._queries = np.zeros(len(stand_ins), dtype=np.uint32)
        self._query_ids: list[int] = []  # the same, as Python ints for the calls
        # the stencil value a pass marks the pixels it takes with: 1..255 in turn, the buffer cleared before 1, since
        # MuJoCo's passes leave the stencil alone (it marks it only for reflective materials: mjcf.py has none)
        self._mark = 0

    def counts(self, data: mujoco.MjData, in_view: np.ndarray, n_labels: int) -> np.ndarray:
        """Pixels of each label 0..n_labels - 1 (floats holding whole numbers) in the frame just rendered."""
        drawn = self._in_drawing_order(in_view)
        counts = np.zeros(n_labels)
        if len(drawn):
            self._draw(data, drawn, colours=False)
            result, at = self._gl.GetQueryObjectuiv, self._results_at
            for k, query in enumerate(self._query_ids[:len(drawn)]):  # the first waits for the draws
                result(query, _GL.QUERY_RESULT, at + 4 * k)
            counts[self.geom_label[drawn]] = self._results[:len(drawn)]
        return counts

    def labels(self, data: mujoco.MjData, in_view: np.ndarray, rect: mujoco.MjrRect,
               con: mujoco.MjrContext) -> np.ndarray:
        """The top-row-first label image (-1: nothing labelled) of the frame just rendered, the same fragments
        `counts` counts, in label colours over a cleared colour buffer."""
        drawn = self._in_drawing_order(in_view)
        self._draw(data, drawn, colours=True)
        pixels = np.empty((rect.height, rect.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(pixels, None, rect, con)
        index = pixels[::-1, :, 0].astype(np.int32) | (pixels[::-1, :, 1].astype(np.int32) << 8)
        return np.concatenate([[-1], self.geom_label[drawn]]).astype(LABEL_DTYPE).take(index)

    def _in_drawing_order(self, in_view: np.ndarray) -> np.ndarray:
        """The stand-ins in view, last geom first: the first to pass at a pixel takes it, so where two coincide
        (two people on one spot) the later geom wins, as it does in MuJoCo's segmentation pass."""
        return self._drawing_order[in_view[self._drawing_order]]

    def _draw(self, data: mujoco.MjData, drawn: np.ndarray, colours: bool) -> None:
        """Draw the stand-ins `drawn` over the frame's depth buffer, each in an occlusion query or in the colour of
        its place in `drawn` (1-based), and leave the GL state as MuJoCo left it."""
        if self._gl is None:
            self._upload()
        gl = self._gl
        gl.PushAttrib(_GL.ENABLE_BIT | _GL.COLOR_BUFFER_BIT | _GL.DEPTH_BUFFER_BIT | _GL.STENCIL_BUFFER_BIT
                      | _GL.POLYGON_BIT | _GL.CURRENT_BIT | _GL.TRANSFORM_BIT)
        gl.PushClientAttrib(_GL.CLIENT_VERTEX_ARRAY_BIT)
        try:
            gl.ClearStencil(0)
            for cap in (_GL.LIGHTING, _GL.TEXTURE_2D, _GL.BLEND, _GL.DITHER, _GL.FOG):
                gl.Disable(cap)
            gl.DepthMask(0)
            gl.DepthFunc(_GL.GEQUAL)
            gl.Enable(_GL.POLYGON_OFFSET_FILL)
            gl.PolygonOffset(*OCCLUSION_DEPTH_OFFSET)
            gl.Enable(_GL.CULL_FACE)
            gl.CullFace(_GL.BACK)
            gl.FrontFace(_GL.CCW)
            self._mark = self._mark % 255 + 1
            clear = _GL.STENCIL_BUFFER_BIT if self._mark == 1 else 0  # marks of earlier passes differ from this one
            if colours:
                gl.ColorMask(1, 1, 1, 1)
                gl.ClearColor(0.0, 0.0, 0.0, 0.0)
                clear |= _GL.COLOR_BUFFER_BIT
            else:
                gl.ColorMask(0, 0, 0, 0)
            gl.Clear(clear)
            gl.Enable(_GL.STENCIL_TEST)
            gl.StencilFunc(_GL.NOTEQUAL, self._mark, 0xFF)  # a pixel no stand-in has passed at yet ...
            gl.StencilOp(_GL.KEEP, _GL.KEEP, _GL.REPLACE)  # ... is taken by the first that does
            gl.MatrixMode(_GL.MODELVIEW)  # MuJoCo's view of the frame's camera, left loaded
            vertices, indices = self._buffer_ids
            gl.BindBuffer(_GL.ARRAY_BUFFER, vertices)
            gl.BindBuffer(_GL.ELEMENT_ARRAY_BUFFER, indices)
            gl.EnableClientState(_GL.VERTEX_ARRAY)
            gl.VertexPointer(3, _GL.FLOAT, 0, None)
            pose, pose_at = self._pose, self._pose_at
            for k, g in enumerate(drawn.tolist()):
                if colours:
                    gl.Color3ub((k + 1) & 0xFF, (k + 1) >> 8, 0)
                else:
                    gl.BeginQuery(_GL.SAMPLES_PASSED, self._query_ids[k])
                first, count, fixed = self.ranges[g]
                if fixed:
                    gl.DrawElements(_GL.TRIANGLES, count, _GL.UNSIGNED_INT, 4 * first)
                else:
                    pose[:3, :3] = data.geom_xmat[g].reshape(3, 3).T  # the transposed rotation, then the position
                    pose[3, :3] = data.geom_xpos[g]
                    gl.PushMatrix()
                    gl.MultMatrixf(pose_at)
                    gl.DrawElements(_GL.TRIANGLES, count, _GL.UNSIGNED_INT, 4 * first)
                    gl.PopMatrix()
                if not colours:
                    gl.EndQuery(_GL.SAMPLES_PASSED)
            gl.BindBuffer(_GL.ELEMENT_ARRAY_BUFFER, 0)
            gl.BindBuffer(_GL.ARRAY_BUFFER, 0)
        finally:
            gl.PopClientAttrib()
            gl.PopAttrib()

    def _upload(self) -> None:
        """The vertex and index buffers and the queries, in the current GL context."""
        from sim.gl import GLCalls

        gl = GLCalls()
        gl.GenBuffers(2, self._buffers.ctypes.data)
        for target, buffer, array in ((_GL.ARRAY_BUFFER, self._buffers[0], self._vertices),
                                      (_GL.ELEMENT_ARRAY_BUFFER, self._buffers[1], self._indices)):
            gl.BindBuffer(target, int(buffer))
            gl.BufferData(target, array.nbytes, array.ctypes.data, _GL.STATIC_DRAW)
            gl.BindBuffer(target, 0)
        gl.GenQueries(len(self._queries), self._queries.ctypes.data)
        self._buffer_ids, self._query_ids = self._buffers.tolist(), self._queries.tolist()
        self._mark = 0  # a new render context's stencil holds anything: its first pass clears it
        self._gl = gl

    def free(self) -> None:
        """Delete the buffers and the queries (the render context current)."""
        if self._gl is not None:
            self._gl.DeleteBuffers(2, self._buffers.ctypes.data)
            self._gl.DeleteQueries(len(self._queries), self._queries.ctypes.data)
            self._gl = None
