"""Pure planar geometry of poses and trajectory labels (numpy only, no MuJoCo).

Robot-log ingestion, the annotators and the filters need these without loading the simulator, and the manoeuvre a
label is given must follow from the label itself, so both live here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sim.records import Pose

FORWARD, TURN_LEFT, TURN_RIGHT, WAIT, STOP = "forward", "turn left", "turn right", "wait", "stop"
# `stop` ends the episode (it is only ever the last step's manoeuvre); `wait` stands still and goes on.
MANOEUVRES = (FORWARD, TURN_LEFT, TURN_RIGHT, WAIT, STOP)

STILL_METRES = 0.05  # a lookahead waypoint this close to the robot means it stands still
TURN_DEG = 15.0  # a heading change beyond this at the lookahead waypoint is a turn
SIDE_METRES = 0.1  # a lookahead waypoint this far to one side decides the turn's side
LOOKAHEAD_WAYPOINTS = 2


def wrap(angle):
    """An angle (or array of angles) in radians, folded into [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def to_robot_frame(pose: Pose, points: np.ndarray) -> np.ndarray:
    """World (x, y, yaw) rows into the frame of `pose`: x forward, y left, theta relative heading."""
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    dx, dy = points[:, 0] - pose.x, points[:, 1] - pose.y
    theta = wrap(points[:, 2] - pose.yaw)
    return np.stack([c * dx + s * dy, -s * dx + c * dy, theta], axis=1).astype(np.float32)


def trajectory_labels(poses: Sequence[Pose], horizon: int) -> list[np.ndarray]:
    """Per step, the next `horizon` poses in that step's robot frame, padded with the final pose.

    Every step at once, with the same arithmetic as `to_robot_frame` (each step's cosine and sine from `math`, as
    there), so the labels are the same floats."""
    arr = np.array([p.as_tuple() for p in poses])
    ahead = arr[np.minimum(np.arange(len(poses))[:, None] + np.arange(1, 1 + horizon), len(poses) - 1)]
    c = np.array([math.cos(p.yaw) for p in poses])[:, None]
    s = np.array([math.sin(p.yaw) for p in poses])[:, None]
    dx, dy = ahead[..., 0] - arr[:, :1], ahead[..., 1] - arr[:, 1:2]
    theta = wrap(ahead[..., 2] - arr[:, 2:])
    return list(np.stack([c * dx + s * dy, -s * dx + c * dy, theta], axis=2).astype(np.float32))


def expert_manoeuvre(trajectory: np.ndarray, stop: bool) -> str:
    """The next manoeuvre in words, read from the step's own trajectory label (robot frame, x ahead, y left).

    `stop` only when the step ends the episode; standing still otherwise is `wait`. A turn's side is the side the
    robot ends up on when the lookahead waypoint lies clearly to one side, else the side its heading turns to, so a
    label never says left while the trajectory goes right.
    """
    if stop:
        return STOP
    if len(trajectory) == 0:
        return WAIT
    end_x, end_y, end_theta = (float(v) for v in trajectory[:LOOKAHEAD_WAYPOINTS][-1])
    heading_deg = math.degrees(end_theta)
    if math.hypot(end_x, end_y) < STILL_METRES and abs(heading_deg) < TURN_DEG:
        return WAIT
    if abs(heading_deg) <= TURN_DEG and abs(end_y) <= SIDE_METRES:
        return FORWARD
    if abs(end_y) > SIDE_METRES:
        return TURN_LEFT if end_y > 0 else TURN_RIGHT
    return TURN_LEFT if heading_deg > 0 else TURN_RIGHT
