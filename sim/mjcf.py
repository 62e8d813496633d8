"""Write a layout out as an MJCF model: floors, two-sided walls, ceiling, furniture, people slots, robot camera."""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

from sim.catalog import Part, person_parts
from sim.layout import WALL_HEIGHT, WALL_THICKNESS, Layout, Rect

PERSON_SLOTS = 4  # people are mocap bodies; unused ones are parked below the floor
PARKED_Z = -20.0


@dataclass(frozen=True)
class CameraPreset:
    name: str
    hfov_deg: float
    height: float  # camera height above the floor, metres
    radius: float  # robot footprint radius used for planning and collisions


CAMERA_PRESETS = {
    "habitat": CameraPreset("habitat", 79.0, 0.88, 0.18),
    "go2": CameraPreset("go2", 90.0, 0.40, 0.25),
}


def vertical_fov(hfov_deg: float, width: int, height: int) -> float:
    """MuJoCo's `fovy` is vertical; convert from the horizontal field of view."""
    return math.degrees(2 * math.atan(math.tan(math.radians(hfov_deg) / 2) * height / width))


def _rgba(rgb) -> str:
    return f"{rgb[0]:.3f} {rgb[1]:.3f} {rgb[2]:.3f} 1"


def _geom(part: Part, name: str | None = None) -> str:
    size = " ".join(f"{v:.4f}" for v in part.size)
    pos = " ".join(f"{v:.4f}" for v in part.pos)
    euler = "" if part.euler == (0.0, 0.0, 0.0) else f' euler="{" ".join(f"{v:.4f}" for v in part.euler)}"'
    label = f" name={quoteattr(name)}" if name else ""
    return (f'<geom{label} type="{part.kind}" size="{size}" pos="{pos}"{euler} rgba="{_rgba(part.rgb)}" '
            f'contype="0" conaffinity="0"/>')


def _box(r: Rect, z0: float, z1: float, material: str) -> str:
    cx, cy = r.center
    return (f'<geom type="box" pos="{cx:.4f} {cy:.4f} {(z0 + z1) / 2:.4f}" '
            f'size="{r.width / 2:.4f} {r.depth / 2:.4f} {(z1 - z0) / 2:.4f}" material="{material}" '
            f'contype="0" conaffinity="0"/>')


def _wall_halves(layout: Layout, wall: Rect) -> list[tuple[Rect, str]]:
    """Split a wall lengthwise so each face takes the colour of the room it faces."""
    cx, cy = wall.center
    out = []
    if wall.width >= wall.depth:  # runs along x
        for side, half in ((-1, Rect(wall.x0, wall.y0, wall.x1, cy)), (1, Rect(wall.x0, cy, wall.x1, wall.y1))):
            room = layout.room_at(cx, cy + side * WALL_THICKNESS)
            out.append((half, f"wall_{room.room_id}" if room else "wall_outside"))
    else:
        for side, half in ((-1, Rect(wall.x0, wall.y0, cx, wall.y1)), (1, Rect(cx, wall.y0, wall.x1, wall.y1))):
            room = layout.room_at(cx + side * WALL_THICKNESS, cy)
            out.append((half, f"wall_{room.room_id}" if room else "wall_outside"))
    return out


def build_mjcf(layout: Layout, camera: CameraPreset, width: int, height: int) -> str:
    """The MJCF text for a layout seen through one camera preset at one resolution."""
    b = layout.bounds
    assets = ['<material name="wall_outside" rgba="0.85 0.85 0.85 1"/>',
              '<material name="ceiling" rgba="0.96 0.96 0.94 1" emission="0.6"/>']
    floors, walls = [], []
    for room in layout.rooms:
        rid = room.room_id
        assets.append(f'<texture name="floor_{rid}" type="2d" builtin="checker" width="64" height="64" '
                      f'rgb1="{_rgba(room.floor_rgb)[:-2]}" rgb2="{_rgba(room.floor_rgb2)[:-2]}"/>')
        assets.append(f'<material name="floor_{rid}" texture="floor_{rid}" texrepeat="{room.rect.width:.2f} '
                      f'{room.rect.depth:.2f}" reflectance="0"/>')
        assets.append(f'<material name="wall_{rid}" rgba="{_rgba(room.wall_rgb)}"/>')
        floors.append(_box(room.rect, -0.05, 0.0, f"floor_{rid}"))
    for wall in layout.walls:
        for half, material in _wall_halves(layout, wall):
            walls.append(_box(half, 0.0, WALL_HEIGHT, material))
    ceiling = _box(Rect(b.x0 - 0.2, b.y0 - 0.2, b.x1 + 0.2, b.y1 + 0.2), WALL_HEIGHT, WALL_HEIGHT + 0.05, "ceiling")
    bodies = []
    for inst in layout.instances:
        geoms = "".join(_geom(p) for p in inst.parts)
        bodies.append(f'<body name="inst/{inst.instance_id}" pos="{inst.x:.4f} {inst.y:.4f} 0" '
                      f'euler="0 0 {inst.yaw:.6f}">{geoms}</body>')
    neutral = (0.5, 0.5, 0.5)
    for k in range(PERSON_SLOTS):
        geoms = "".join(_geom(p, f"person{k}/{j}") for j, p in enumerate(person_parts(neutral, neutral, neutral, 1.7)))
        bodies.append(f'<body name="person/{k}" mocap="true" pos="0 0 {PARKED_Z}">{geoms}</body>')
    # coarse tessellation (numslices/numstacks/numquads below) renders about 3x faster on llvmpipe
    fovy = vertical_fov(camera.hfov_deg, width, height)
    cx, cy = b.center
    return f"""<mujoco model="apartment_{layout.seed}">
  <compiler angle="radian"/>
  <statistic extent="1" center="0 0 0"/>  <!-- znear/zfar below are relative to the extent: metres with 1 -->
  <visual>
    <global offwidth="{width}" offheight="{height}"/>  <!-- the frame alone: llvmpipe clears all of it per pass -->
    <quality offsamples="0" shadowsize="0" numslices="12" numstacks="6" numquads="1"/>
    <headlight ambient="0.42 0.42 0.42" diffuse="0.38 0.38 0.38" specular="0 0 0"/>
    <map znear="0.02" zfar="50"/>
  </visual>
  <asset>{"".join(assets)}</asset>
  <worldbody>
    <light directional="true" pos="{cx:.2f} {cy:.2f} 6" dir="0.3 0.2 -1" diffuse="0.35 0.35 0.33"
           specular="0 0 0" castshadow="false"/>
    {"".join(floors)}
    {"".join(walls)}
    {ceiling}
    {"".join(bodies)}
    <body name="robot" mocap="true" pos="{cx:.2f} {cy:.2f} 0">
      <camera name="head" pos="0 0 {camera.height:.3f}" xyaxes="0 -1 0 0 0 1" fovy="{fovy:.4f}"/>
    </body>
  </worldbody>
</mujoco>
"""
