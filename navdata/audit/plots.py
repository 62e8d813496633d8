"""The audit report's pictures: matplotlib charts as SVG data URIs, top-down maps of sampled steps as PNG.

With two datasets every chart is drawn once per dataset on shared bins and axes, so side-by-side figures compare
honestly.
"""

from __future__ import annotations

import base64
import io
import math
from collections.abc import Sequence
from functools import lru_cache

import cv2
import matplotlib

matplotlib.use("Agg")  # headless; set before pyplot loads
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from navdata.audit.sketches import Distribution  # noqa: E402
from navdata.recipe import ScenesSpec  # noqa: E402

COLOURS = ("#2563eb", "#ea580c")  # dataset A, dataset B
TRAJECTORY_RGB = (245, 130, 20)
_STYLE = {"font.size": 9, "axes.spines.top": False, "axes.spines.right": False, "axes.edgecolor": "#9ca3af",
          "axes.grid": True, "grid.color": "#e5e7eb", "grid.linewidth": 0.8, "axes.axisbelow": True,
          "svg.fonttype": "path", "svg.hashsalt": "navdata-audit"}


def data_uri(mime: str, payload: bytes) -> str:
    return f"data:{mime};base64,{base64.b64encode(payload).decode('ascii')}"


def _svg(fig: plt.Figure) -> str:
    buffer = io.StringIO()
    fig.savefig(buffer, format="svg", bbox_inches="tight", metadata={"Date": None})
    plt.close(fig)
    return data_uri("image/svg+xml", buffer.getvalue().encode())


def histograms(series: Sequence[Distribution], xlabel: str) -> list[str | None]:
    """One histogram per dataset on the same bins and y range, with the median marked; None for no values. Drawn
    from each distribution's (value, count) pairs, so no per-annotation list is needed."""
    drawn = [[np.array(v, dtype=np.float64) for v in zip(*d.items(), strict=True)] if d.n else None for d in series]
    present = [d for d in series if d.n]
    if not present:
        return [None for _ in series]
    bins = int(np.clip(2 * math.sqrt(sum(d.n for d in present)), 8, 40))
    lo, hi = min(d.lo for d in present), max(d.hi for d in present)
    edges = np.linspace(lo, hi if hi > lo else lo + 1, bins + 1)
    peak = max(np.histogram(pair[0], edges, weights=pair[1])[0].max() for pair in drawn if pair is not None)
    out: list[str | None] = []
    with plt.rc_context(_STYLE):
        for k, (d, pair) in enumerate(zip(series, drawn, strict=True)):
            if pair is None:
                out.append(None)
                continue
            fig, ax = plt.subplots(figsize=(5.2, 2.4))
            ax.hist(pair[0], edges, weights=pair[1], color=COLOURS[k % 2], alpha=0.85, edgecolor="white",
                    linewidth=0.5)
            median = float(d.stats()["median"])
            ax.axvline(median, color="#111827", linewidth=1.2, linestyle="--")
            ax.text(median, peak * 1.08, f" median {median:.0f}", fontsize=8, va="top", color="#111827")
            ax.set_ylim(0, peak * 1.12)
            ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
            ax.set_xlabel(xlabel)
            ax.set_ylabel("annotations")
            out.append(_svg(fig))
    return out


def bars(series: Sequence[dict[str, float]], xlabel: str, percent: bool = False,
         reference: float | None = None, reference_label: str = "") -> list[str | None]:
    """Horizontal bars per dataset, one row per key (keys pooled, same order and x range), values printed."""
    keys = sorted({k for values in series for k in values}, key=lambda k: -max(v.get(k, 0.0) for v in series))
    if not keys:
        return [None for _ in series]
    top = max(max(v.values(), default=0.0) for v in series)
    top = max(top, reference or 0.0) or 1.0
    out: list[str | None] = []
    with plt.rc_context(_STYLE):
        for k, values in enumerate(series):
            fig, ax = plt.subplots(figsize=(5.2, 0.5 + 0.28 * len(keys)))
            heights = [values.get(key, 0.0) for key in keys]
            ax.barh(range(len(keys)), heights, color=COLOURS[k % 2], alpha=0.85, height=0.7)
            for row, value in enumerate(heights):
                text = f"{value:.1%}" if percent else f"{value:,.0f}"
                ax.text(value + top * 0.01, row, text, va="center", fontsize=8, color="#374151")
            if reference is not None:
                ax.axvline(reference, color="#111827", linewidth=1.2, linestyle="--")
                ax.text(reference, -0.9, f" {reference_label}", fontsize=8, color="#111827", va="bottom")
            ax.set_yticks(range(len(keys)), [key.replace("_", " ") for key in keys])
            ax.invert_yaxis()
            ax.set_xlim(0, top * 1.18)
            ax.set_ylim(len(keys) - 0.5, -1.2 if reference is not None else -0.5)
            ax.grid(axis="y", visible=False)
            if percent:
                ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(6, steps=[1, 2, 5, 10]))
                ax.xaxis.set_major_formatter(matplotlib.ticker.PercentFormatter(1.0, decimals=0))
            else:
                ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(6, integer=True))
            ax.set_xlabel(xlabel)
            out.append(_svg(fig))
    return out


# --- top-down maps ----------------------------------------------------------------------------------------------
@lru_cache(maxsize=16)
def layout_of(scene_seed: int, scenes: ScenesSpec):  # noqa: ANN201 (sim.layout.Layout, imported lazily)
    """The apartment of a scene seed, rebuilt as the build generated it (cached: maps and stop checks reuse it)."""
    from sim.layout import generate_layout

    return generate_layout(scene_seed, scenes.to_scene_config())


def trajectory_in_world(pose: dict[str, float], trajectory: Sequence[Sequence[float]]) -> np.ndarray:
    """(n + 1, 2) world points: the robot's position, then the robot-frame waypoints (x ahead, y left)."""
    c, s = math.cos(pose["yaw"]), math.sin(pose["yaw"])
    points = [(pose["x"], pose["y"])]
    points += [(pose["x"] + c * x - s * y, pose["y"] + s * x + c * y) for x, y, _ in trajectory]
    return np.array(points, dtype=np.float64)


def step_map(scene_seed: int, scenes: ScenesSpec, path: Sequence[dict[str, float]], here: dict[str, float],
             trajectory: Sequence[Sequence[float]], goal_category: str, hfov_deg: float,
             width_px: int = 440) -> str:
    """PNG data URI: the apartment rebuilt from its seed, the episode's expert path, the robot at this step
    (badge 1 with its view) and this step's trajectory label in orange; goal-category objects outlined."""
    from sim.topdown import draw_map, world_to_pixel

    layout = layout_of(scene_seed, scenes)
    scale = float(np.clip(width_px / max(layout.bounds.width, 1.0), 25.0, 60.0))
    xy = np.array([(p["x"], p["y"], p["yaw"]) for p in path], dtype=np.float64)
    goals = [i.instance_id for i in layout.instances if i.category == goal_category]
    img = draw_map(layout, scale, paths=[xy], poses=[(here["x"], here["y"], here["yaw"])], highlight=goals,
                   hfov_deg=hfov_deg)
    px = np.array([world_to_pixel(layout, x, y, scale) for x, y in trajectory_in_world(here, trajectory)],
                  dtype=np.int32)
    cv2.polylines(img, [px.reshape(-1, 1, 2)], False, (255, 255, 255), 6, cv2.LINE_AA)
    cv2.polylines(img, [px.reshape(-1, 1, 2)], False, TRAJECTORY_RGB, 3, cv2.LINE_AA)
    for point in px[1:]:
        cv2.circle(img, (int(point[0]), int(point[1])), 3, TRAJECTORY_RGB, -1, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data_uri("image/png", png.tobytes())


def lines(series: dict[str, Sequence[float]], xlabel: str, ylabel: str) -> str:
    """A line per named series over 0, 1, 2 ... (e.g. loop rounds), as an SVG data URI."""
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    for name, values in series.items():
        ax.plot(range(len(values)), values, marker="o", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize=8, loc="best")
    return _svg(fig)
