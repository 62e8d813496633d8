"""Object categories, colours and the primitive geometry that makes each piece of furniture recognisable.

Every piece is modelled in a local frame: footprint centred on the origin, floor at z = 0, front facing +x.
Builders return `Part`s (MuJoCo primitive geoms); the MJCF writer places and rotates them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

# ObjectNav's six HM3D categories come first; the rest serve open-vocabulary goals.
OBJECTNAV_CATEGORIES = ("chair", "bed", "sofa", "toilet", "tv_monitor", "plant")
EXTRA_CATEGORIES = (
    "table", "refrigerator", "sink", "bookshelf", "lamp", "washing_machine", "microwave", "trash_bin",
)
CATEGORIES = OBJECTNAV_CATEGORIES + EXTRA_CATEGORIES

# How instructions name a category; ovon's synonym split uses the second list.
CATEGORY_NAMES = {
    "chair": "chair", "bed": "bed", "sofa": "sofa", "toilet": "toilet", "tv_monitor": "TV",
    "plant": "potted plant", "table": "table", "refrigerator": "refrigerator", "sink": "sink",
    "bookshelf": "bookshelf", "lamp": "floor lamp", "washing_machine": "washing machine",
    "microwave": "microwave", "trash_bin": "trash bin",
}
CATEGORY_SYNONYMS = {
    "chair": ("seat", "armless chair"), "bed": ("mattress", "place to sleep"), "sofa": ("couch", "settee"),
    "toilet": ("WC", "lavatory"), "tv_monitor": ("television", "screen"), "plant": ("houseplant", "flower pot"),
    "table": ("desk", "dining table"), "refrigerator": ("fridge", "cooler"), "sink": ("washbasin", "basin"),
    "bookshelf": ("bookcase", "shelf of books"), "lamp": ("standing light", "light"),
    "washing_machine": ("washer", "laundry machine"), "microwave": ("microwave oven", "oven"),
    "trash_bin": ("garbage can", "waste bin"),
}

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.78, 0.12, 0.12), "blue": (0.15, 0.30, 0.75), "green": (0.18, 0.55, 0.22),
    "yellow": (0.92, 0.78, 0.15), "white": (0.92, 0.92, 0.90), "black": (0.10, 0.10, 0.11),
    "gray": (0.50, 0.50, 0.52), "brown": (0.45, 0.28, 0.14), "orange": (0.92, 0.48, 0.10),
    "purple": (0.45, 0.20, 0.60), "pink": (0.92, 0.55, 0.68), "beige": (0.82, 0.74, 0.58),
}

# Colours an instance of each category may take (first = most common); fixed parts keep their own colours.
CATEGORY_COLORS = {
    "chair": ("brown", "red", "blue", "black", "white", "green", "yellow"),
    "bed": ("white", "blue", "beige", "gray", "pink", "green"),
    "sofa": ("gray", "blue", "red", "brown", "green", "beige", "black"),
    "toilet": ("white", "white", "beige"),
    "tv_monitor": ("black", "gray", "white"),
    "plant": ("green", "green", "yellow", "red", "purple"),  # the foliage's colour
    "table": ("brown", "white", "black", "beige"),
    "refrigerator": ("white", "gray", "black", "red"),
    "sink": ("white", "gray", "beige"),
    "bookshelf": ("brown", "white", "black"),
    "lamp": ("white", "yellow", "black", "red"),  # the shade's colour
    "washing_machine": ("white", "gray"),
    "microwave": ("black", "white", "gray", "red"),
    "trash_bin": ("gray", "green", "blue", "black", "red"),
}

# Nominal footprint half-extents (x = depth front-to-back, y = width), metres, before per-instance scaling.
FOOTPRINTS = {
    "chair": (0.24, 0.24), "bed": (1.0, 0.75), "sofa": (0.45, 1.0), "toilet": (0.34, 0.22),
    "tv_monitor": (0.24, 0.6), "plant": (0.22, 0.22), "table": (0.45, 0.7), "refrigerator": (0.36, 0.4),
    "sink": (0.28, 0.4), "bookshelf": (0.2, 0.5), "lamp": (0.2, 0.2), "washing_machine": (0.32, 0.32),
    "microwave": (0.3, 0.4), "trash_bin": (0.18, 0.18),
}

# Pieces that stand with their back to a wall (the rest may also stand free).
AGAINST_WALL = {"bed", "sofa", "toilet", "tv_monitor", "refrigerator", "sink", "bookshelf",
                "washing_machine", "microwave"}


@dataclass(frozen=True)
class Part:
    """One MuJoCo primitive in the piece's local frame."""

    kind: str  # box | cylinder | sphere | capsule | ellipsoid
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    rgb: tuple[float, float, float]
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _shade(rgb: tuple[float, float, float], factor: float) -> tuple[float, float, float]:
    return tuple(float(np.clip(c * factor, 0.0, 1.0)) for c in rgb)  # type: ignore[return-value]


WOOD = (0.55, 0.38, 0.22)
DARK = (0.08, 0.08, 0.09)
METAL = (0.70, 0.70, 0.72)
PORCELAIN = (0.95, 0.95, 0.96)
TERRACOTTA = (0.62, 0.32, 0.18)


def _legs(hx: float, hy: float, height: float, radius: float, rgb) -> list[Part]:
    inset = radius * 1.5
    return [Part("cylinder", (radius, height / 2), (sx * (hx - inset), sy * (hy - inset), height / 2), rgb)
            for sx in (-1, 1) for sy in (-1, 1)]


def _chair(hx, hy, c):
    seat = 0.45
    return _legs(hx, hy, seat, 0.02, _shade(c, 0.7)) + [
        Part("box", (hx, hy, 0.03), (0, 0, seat), c),
        Part("box", (0.03, hy, 0.22), (-hx + 0.03, 0, seat + 0.25), c),
    ]


def _bed(hx, hy, c):
    return [
        Part("box", (hx, hy, 0.16), (0, 0, 0.16), WOOD),
        Part("box", (hx - 0.02, hy - 0.03, 0.1), (0, 0, 0.42), PORCELAIN),
        Part("box", (hx * 0.72, hy - 0.01, 0.03), (hx * 0.26, 0, 0.54), c),  # blanket
        Part("box", (0.12, hy * 0.38, 0.06), (-hx + 0.2, hy * 0.45, 0.56), PORCELAIN),
        Part("box", (0.12, hy * 0.38, 0.06), (-hx + 0.2, -hy * 0.45, 0.56), PORCELAIN),
        Part("box", (0.05, hy, 0.45), (-hx + 0.05, 0, 0.45), WOOD),  # headboard
    ]


def _sofa(hx, hy, c):
    """Short legs, a frame, seat and back cushions with seams, a backrest and rounded arms: not a box or a bed."""
    arm = 0.11  # arm half-width
    inner = hy - 2 * arm  # half-width between the arms
    n = 3 if inner > 0.75 else 2
    w = inner / n
    parts = [Part("cylinder", (0.025, 0.04), (sx * (hx - 0.06), sy * (hy - 0.06), 0.04), DARK)
             for sx in (-1, 1) for sy in (-1, 1)]
    parts += [
        Part("box", (hx, hy, 0.1), (0, 0, 0.18), _shade(c, 0.75)),  # frame
        Part("box", (0.1, hy, 0.27), (-hx + 0.1, 0, 0.55), _shade(c, 0.85)),  # backrest
    ]
    for k in range(n):
        y = -inner + w * (2 * k + 1)
        parts.append(Part("box", (hx - 0.11, w - 0.015, 0.08), (0.1, y, 0.37), c))  # seat cushion
        parts.append(Part("box", (0.06, w - 0.02, 0.17), (-hx + 0.26, y, 0.62), _shade(c, 1.1), (0, -0.2, 0)))
    for side in (-1, 1):
        y = side * (hy - arm)
        parts.append(Part("box", (hx, arm, 0.17), (0, y, 0.45), _shade(c, 0.9)))  # arm
        parts.append(Part("cylinder", (arm, hx), (0, y, 0.62), _shade(c, 0.9), (0, 1.5708, 0)))  # its round top
    return parts


def _toilet(hx, hy, c):
    bowl_x = hx * 0.3
    return [
        Part("cylinder", (0.11, 0.17), (bowl_x - 0.03, 0, 0.17), c),  # pedestal
        Part("ellipsoid", (0.25, 0.19, 0.1), (bowl_x, 0, 0.36), c),  # bowl
        Part("ellipsoid", (0.19, 0.14, 0.012), (bowl_x + 0.01, 0, 0.45), (0.55, 0.7, 0.8)),  # water
        Part("box", (0.015, 0.17, 0.2), (-hx + 0.23, 0, 0.66), _shade(c, 0.92)),  # raised lid
        Part("box", (0.1, hy, 0.22), (-hx + 0.1, 0, 0.62), c),  # tank
        Part("box", (0.11, hy + 0.01, 0.015), (-hx + 0.1, 0, 0.85), _shade(c, 0.88)),  # tank lid
        Part("cylinder", (0.02, 0.01), (-hx + 0.1, hy * 0.5, 0.87), METAL),  # flush button
    ]


def _tv_monitor(hx, hy, c):
    """A low console with a thin panel on a pedestal above it: a screen, not a cabinet."""
    top = 0.42 + 0.1 + hy * 0.55  # the panel's centre height
    return [
        Part("box", (hx, hy, 0.2), (0, 0, 0.2), WOOD),  # console
        Part("box", (0.004, hy * 0.9, 0.06), (hx + 0.002, 0, 0.2), DARK),  # its open shelf
        Part("box", (0.09, 0.16, 0.01), (0, 0, 0.41), c),  # foot
        Part("box", (0.02, 0.035, 0.06), (0, 0, 0.48), c),  # neck
        Part("box", (0.015, hy * 0.95, hy * 0.55), (0, 0, top), c),  # thin panel (bezel)
        Part("box", (0.002, hy * 0.9, hy * 0.5), (0.016, 0, top), (0.10, 0.16, 0.26)),  # screen
    ]


def _plant(hx, hy, c):
    """`c` is the foliage's colour (what "a green plant" names); the pot is terracotta."""
    r = min(hx, hy)
    return [
        Part("cylinder", (r * 0.7, 0.18), (0, 0, 0.18), TERRACOTTA),
        Part("cylinder", (r * 0.6, 0.01), (0, 0, 0.36), (0.25, 0.16, 0.08)),
        Part("cylinder", (0.015, 0.2), (0, 0, 0.55), (0.3, 0.22, 0.1)),
        Part("ellipsoid", (r * 0.95, r * 0.95, 0.3), (0, 0, 0.85), c),
        Part("ellipsoid", (r * 0.7, r * 0.6, 0.22), (r * 0.3, r * 0.25, 1.05), _shade(c, 1.25)),
        Part("ellipsoid", (r * 0.6, r * 0.7, 0.2), (-r * 0.3, -r * 0.2, 1.0), _shade(c, 0.8)),
    ]


def _table(hx, hy, c):
    top = 0.74
    return _legs(hx, hy, top, 0.03, _shade(c, 0.75)) + [Part("box", (hx, hy, 0.025), (0, 0, top), c)]


def _refrigerator(hx, hy, c):
    """Two doors (freezer above, fridge below) with a gap between them and long handles."""
    return [
        Part("box", (hx - 0.02, hy, 0.9), (-0.02, 0, 0.9), _shade(c, 0.85)),  # cabinet
        Part("box", (0.01, hy * 0.9, 0.04), (hx - 0.03, 0, 0.04), DARK),  # toe kick
        Part("box", (0.02, hy - 0.005, 0.53), (hx - 0.02, 0, 0.62), c),  # fridge door
        Part("box", (0.02, hy - 0.005, 0.3), (hx - 0.02, 0, 1.48), c),  # freezer door
        Part("box", (0.015, hy, 0.012), (hx - 0.025, 0, 1.165), DARK),  # gap between the doors
        Part("box", (0.012, 0.014, 0.3), (hx + 0.012, hy * 0.75, 0.85), METAL),  # handles
        Part("box", (0.012, 0.014, 0.12), (hx + 0.012, hy * 0.75, 1.32), METAL),
    ]


def _sink(hx, hy, c):
    return [
        Part("box", (hx, hy, 0.4), (0, 0, 0.4), WOOD),  # vanity
        Part("box", (hx, hy, 0.03), (0, 0, 0.83), c),
        Part("ellipsoid", (hx * 0.6, hy * 0.55, 0.02), (0.02, 0, 0.86), _shade(c, 0.7)),  # basin
        Part("cylinder", (0.015, 0.09), (-hx + 0.08, 0, 0.95), METAL),  # tap
        Part("capsule", (0.012, 0.06), (-hx + 0.14, 0, 1.03), METAL, (0, 1.5708, 0)),
        Part("box", (0.01, hy * 0.7, 0.3), (-hx + 0.01, 0, 1.4), (0.75, 0.85, 0.9)),  # mirror
    ]


def _bookshelf(hx, hy, c):
    height = 1.8
    parts = [
        Part("box", (0.02, hy, height / 2), (-hx + 0.02, 0, height / 2), c),
        Part("box", (hx, 0.02, height / 2), (0, hy - 0.02, height / 2), c),
        Part("box", (hx, 0.02, height / 2), (0, -hy + 0.02, height / 2), c),
    ]
    book_colors = [COLORS["red"], COLORS["blue"], COLORS["green"], COLORS["yellow"], COLORS["purple"]]
    for level in range(5):
        z = 0.02 + level * 0.44
        parts.append(Part("box", (hx, hy, 0.02), (0, 0, z), c))
        if level < 4:
            for k, y in enumerate(np.linspace(-hy + 0.1, hy - 0.1, 5)):
                parts.append(Part("box", (hx * 0.7, 0.05, 0.14), (0, float(y), z + 0.16),
                                  book_colors[(k + level) % 5]))
    return parts


def _lamp(hx, hy, c):
    r = min(hx, hy)
    return [
        Part("cylinder", (r * 0.8, 0.02), (0, 0, 0.02), DARK),
        Part("cylinder", (0.015, 0.7), (0, 0, 0.72), METAL),
        Part("cylinder", (r, 0.16), (0, 0, 1.5), c),  # shade
    ]


def _washing_machine(hx, hy, c):
    """A cube with a large round glass door in a metal ring, a control panel, a drawer and a knob."""
    ry = (0, 1.5708, 0)  # cylinders facing forwards
    return [
        Part("box", (hx, hy, 0.43), (0, 0, 0.43), c),
        Part("box", (hx, hy, 0.01), (0, 0, 0.87), _shade(c, 0.92)),  # top
        Part("cylinder", (hy * 0.66, 0.01), (hx + 0.005, 0, 0.4), METAL, ry),  # door ring
        Part("cylinder", (hy * 0.5, 0.012), (hx + 0.01, 0, 0.4), (0.16, 0.22, 0.3), ry),  # glass
        Part("cylinder", (hy * 0.26, 0.013), (hx + 0.012, 0, 0.37), (0.3, 0.38, 0.46), ry),  # drum behind it
        Part("box", (0.006, hy * 0.95, 0.06), (hx + 0.003, 0, 0.78), _shade(c, 0.8)),  # control panel
        Part("box", (0.008, hy * 0.3, 0.035), (hx + 0.007, -hy * 0.55, 0.78), _shade(c, 1.05)),  # drawer
        Part("cylinder", (0.035, 0.01), (hx + 0.01, hy * 0.55, 0.78), METAL, ry),  # knob
    ]


def _microwave(hx, hy, c):
    """A box on a counter with a framed glass door window, a handle and a keypad with a display."""
    fx = hx * 0.7  # the oven's front
    return [
        Part("box", (hx, hy, 0.45), (0, 0, 0.45), WOOD),  # counter cabinet
        Part("box", (0.003, 0.006, 0.4), (hx + 0.001, 0, 0.45), DARK),  # its door seam
        Part("box", (hx, hy, 0.02), (0, 0, 0.92), (0.3, 0.3, 0.3)),  # worktop
        Part("box", (fx, hy * 0.65, 0.16), (0, 0, 1.1), c),
        Part("box", (0.006, hy * 0.46, 0.13), (fx + 0.006, -hy * 0.15, 1.1), _shade(c, 0.75)),  # door
        Part("box", (0.004, hy * 0.34, 0.085), (fx + 0.014, -hy * 0.17, 1.1), (0.2, 0.17, 0.1)),  # window
        Part("box", (0.01, 0.012, 0.1), (fx + 0.018, hy * 0.22, 1.1), METAL),  # handle
        Part("box", (0.004, hy * 0.12, 0.13), (fx + 0.004, hy * 0.47, 1.1), DARK),  # keypad
        Part("box", (0.003, hy * 0.08, 0.02), (fx + 0.008, hy * 0.47, 1.19), (0.3, 0.8, 0.5)),  # display
    ]


def _trash_bin(hx, hy, c):
    r = min(hx, hy)
    return [
        Part("cylinder", (r, 0.28), (0, 0, 0.28), c),
        Part("cylinder", (r * 1.05, 0.02), (0, 0, 0.57), _shade(c, 0.7)),
    ]


BUILDERS: dict[str, Callable[[float, float, tuple[float, float, float]], list[Part]]] = {
    "chair": _chair, "bed": _bed, "sofa": _sofa, "toilet": _toilet, "tv_monitor": _tv_monitor,
    "plant": _plant, "table": _table, "refrigerator": _refrigerator, "sink": _sink,
    "bookshelf": _bookshelf, "lamp": _lamp, "washing_machine": _washing_machine,
    "microwave": _microwave, "trash_bin": _trash_bin,
}

ROOM_TYPES = ("living_room", "kitchen", "bedroom", "bathroom", "office", "corridor")

# Furniture per room type: (category, probability of appearing, max count).
ROOM_FURNITURE: dict[str, tuple[tuple[str, float, int], ...]] = {
    "living_room": (("sofa", 1.0, 1), ("tv_monitor", 0.9, 1), ("table", 0.8, 1), ("chair", 0.8, 2),
                    ("plant", 0.8, 2), ("lamp", 0.6, 1), ("bookshelf", 0.5, 1)),
    "kitchen": (("refrigerator", 1.0, 1), ("microwave", 0.9, 1), ("sink", 0.8, 1), ("table", 0.7, 1),
                ("chair", 0.7, 2), ("trash_bin", 0.8, 1), ("washing_machine", 0.3, 1), ("plant", 0.3, 1)),
    "bedroom": (("bed", 1.0, 1), ("chair", 0.5, 1), ("lamp", 0.6, 1), ("plant", 0.5, 1),
                ("tv_monitor", 0.4, 1), ("bookshelf", 0.4, 1)),
    # most homes have a washing machine, in the bathroom or else the kitchen
    "bathroom": (("toilet", 1.0, 1), ("washing_machine", 0.9, 1), ("sink", 0.9, 1), ("trash_bin", 0.6, 1)),
    "office": (("table", 1.0, 1), ("chair", 1.0, 2), ("tv_monitor", 0.7, 1), ("bookshelf", 0.8, 1),
               ("plant", 0.6, 1), ("lamp", 0.5, 1), ("trash_bin", 0.5, 1)),
    "corridor": (("plant", 0.7, 1), ("trash_bin", 0.3, 1), ("lamp", 0.3, 1)),
}

ROOM_NAMES = {"living_room": "living room", "kitchen": "kitchen", "bedroom": "bedroom",
              "bathroom": "bathroom", "office": "office", "corridor": "corridor"}

# People for tracking: clothing colours and the words instructions use for them.
CLOTHING = ("red", "blue", "green", "yellow", "white", "black", "gray", "orange", "purple", "pink", "brown")
GARMENTS = ("shirt", "jacket", "sweater", "hoodie", "t-shirt")
SKIN_TONES = ((0.95, 0.80, 0.68), (0.82, 0.62, 0.46), (0.55, 0.38, 0.26), (0.36, 0.24, 0.16))


def person_parts(shirt: tuple[float, float, float], pants: tuple[float, float, float],
                 skin: tuple[float, float, float], height: float) -> list[Part]:
    """A standing figure about `height` metres tall, facing +x."""
    s = height / 1.7
    return [
        Part("capsule", (0.065 * s, 0.4 * s), (0, 0.09 * s, 0.45 * s), pants),  # legs
        Part("capsule", (0.065 * s, 0.4 * s), (0, -0.09 * s, 0.45 * s), pants),
        Part("box", (0.12 * s, 0.2 * s, 0.3 * s), (0, 0, 1.15 * s), shirt),  # torso
        Part("capsule", (0.045 * s, 0.26 * s), (0, 0.25 * s, 1.12 * s), shirt),  # arms
        Part("capsule", (0.045 * s, 0.26 * s), (0, -0.25 * s, 1.12 * s), shirt),
        Part("sphere", (0.11 * s,), (0.01, 0, 1.58 * s), skin),  # head
        Part("ellipsoid", (0.115 * s, 0.115 * s, 0.06 * s), (-0.015, 0, 1.65 * s), DARK),  # hair
    ]
