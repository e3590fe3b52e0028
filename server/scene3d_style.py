"""How the 3D view looks: the console's dark theme on viser's page, the legend, and where the camera starts.

The view is embedded in the dark console (web/css/theme.css), so it takes the console's colours: its background
(--bg), its panel (--panel), its text and its accent. Every colour drawn in the scene is named once here, and the
legend is built from the same table, so what the legend says and what the scene draws cannot drift apart.

viser's page carries developer controls (server address, Save Canvas, Orbit Origin Tool, Dev Settings, the scene
tree) behind its control panel's settings toggle; they mean nothing to a surgeon, and the address invites
connecting elsewhere. viser has no switch for them. Its control panel shows them only while it has no GUI of its
own; the legend is GUI, so they stay folded, and the page's style sheet (sent inside the legend's HTML: a style
element set as HTML applies to the whole page) removes the toggle that would unfold them.

Camera: seen obliquely from the clamp's side and from +y, so that on screen +x runs right and +y runs down, as on
the console's mosaic; framed on the tip and the scan (see frame_camera).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

Rgb = tuple[int, int, int]

BACKGROUND: Rgb = (10, 14, 19)
"""theme.css --bg: the console's page colour, also the scene's background."""
PANEL = "#141c26"
PANEL_RAISED = "#1a2430"
LINE = "#263445"
TEXT = "#e8eef5"
TEXT_DIM = "#a3b1c2"
ACCENT: Rgb = (76, 194, 255)
"""theme.css --accent, viser's brand colour (its buttons)."""
FONT = 'system-ui, -apple-system, "Segoe UI", Roboto, "Noto Sans", "DejaVu Sans", sans-serif'
TOUCH_PX = 48
"""theme.css --touch: the height of the console's buttons, above the 44 px a touch target needs."""

STEEL: Rgb = (200, 208, 220)
TIP: Rgb = (255, 140, 0)
PLAN: Rgb = ACCENT
TRAIL: Rgb = (255, 225, 70)
LINEAR_WORKSPACE: Rgb = (47, 210, 122)
REACHABLE_WORKSPACE: Rgb = (124, 138, 156)
TARGET: Rgb = (255, 59, 107)
"""theme.css --laser, the target's colour on the console's mosaic too."""
MARK: Rgb = (255, 154, 178)
"""The ablation marks' fill on the console's mosaic."""


@dataclass(frozen=True)
class LegendEntry:
    """One line of the legend: what is drawn, in which colour, and how (a line, a filled disc or a ring)."""

    label: str
    colour: Rgb
    shape: str


LEGEND: tuple[LegendEntry, ...] = (
    LegendEntry("Tube (see-through, outlined at the tip)", STEEL, "band"),
    LegendEntry("Tip (probe's field of view)", TIP, "disc"),
    LegendEntry("Planned path", PLAN, "line"),
    LegendEntry("Measured path", TRAIL, "line"),
    LegendEntry("Linear workspace", LINEAR_WORKSPACE, "line"),
    LegendEntry("Reachable workspace", REACHABLE_WORKSPACE, "line"),
    LegendEntry("Laser target", TARGET, "ring"),
    LegendEntry("Ablation mark", MARK, "disc"),
)

FRAME_BUTTON_LABEL = "Frame tip and scan"

_SWATCH_CSS = {
    "line": "width:26px;height:4px;border-radius:2px;background:{c}",
    "band": "width:26px;height:12px;border-radius:3px;background:{c};opacity:.6",
    "disc": "width:14px;height:14px;margin:0 6px;border-radius:50%;background:{c}",
    "ring": "width:14px;height:14px;margin:0 6px;border-radius:50%;border:3px solid {c};box-sizing:border-box",
}


def _hex(colour: Rgb) -> str:
    return "#{:02x}{:02x}{:02x}".format(*colour)


def page_css() -> str:
    """The style sheet for viser's page: the console's colours and type, the settings toggle removed, buttons at
    touch size. viser's page is a Mantine app: its colours are CSS variables, its parts have stable class names."""
    return f"""
:root, :root[data-mantine-color-scheme="dark"] {{
  --mantine-color-body: {PANEL};
  --mantine-color-text: {TEXT};
  --mantine-color-dimmed: {TEXT_DIM};
  --mantine-color-dark-7: {PANEL};
  --mantine-color-dark-6: {PANEL_RAISED};
  --mantine-color-dark-5: {LINE};
  --mantine-color-dark-4: {LINE};
  --mantine-font-family: {FONT};
  --mantine-font-size-sm: 15px;
  --mantine-font-size-xs: 14px;
}}
body {{ background: {_hex(BACKGROUND)}; font-family: {FONT}; }}
.mantine-ActionIcon-root:has(.tabler-icon-adjustments),
.mantine-ActionIcon-root:has(.tabler-icon-arrow-back) {{ display: none !important; }}
.endoscan-legend {{ font-size: 15px; line-height: 1.3; color: {TEXT}; padding: 4px 2px 8px; }}
.endoscan-legend ul {{ list-style: none; margin: 0; padding: 0; }}
.endoscan-legend li {{ display: flex; align-items: center; gap: 10px; min-height: 26px; }}
.endoscan-legend .swatch {{ flex: none; display: inline-block; }}
.endoscan-legend p {{ margin: 6px 0 0; color: {TEXT_DIM}; font-size: 14px; }}
.mantine-Button-root {{ min-height: {TOUCH_PX}px; font-size: 16px; }}
.mantine-ActionIcon-root, [role="button"][aria-label$=" panel"] {{
  min-width: {TOUCH_PX}px !important; min-height: {TOUCH_PX}px !important;
  display: inline-flex; align-items: center; justify-content: center;
}}
"""


def legend_html() -> str:
    """The legend as HTML, preceded by the page's style sheet (see the module docstring for why it travels here)."""
    items = "".join(
        f'<li data-legend="{entry.label}" data-colour="{_hex(entry.colour)}">'
        f'<span class="swatch" style="{_SWATCH_CSS[entry.shape].format(c=_hex(entry.colour))}"></span>'
        f"<span>{entry.label}</span></li>"
        for entry in LEGEND
    )
    return (
        f"<style>{page_css()}</style>"
        f'<section class="endoscan-legend" aria-label="Legend"><ul>{items}</ul>'
        "<p>Display only: drag to turn, pinch to zoom.</p></section>"
    )


def solid_background(colour: Rgb = BACKGROUND, size: int = 4) -> np.ndarray:
    """A small uniform image: viser stretches its background image over the canvas, so this paints it one colour
    (its dark mode has its own, darker grey)."""
    return np.full((size, size, 3), colour, dtype=np.uint8)


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is and what it looks at, scene frame (mm)."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]


VIEW_DIRECTION = np.array([0.25, 0.75, -0.62])
"""From what the camera looks at towards the camera: mostly from +y and from the clamp's side (-z), a little from +x
so that the tube's bend reads in depth; the scene's up is -z, so +x runs right and +y down on screen."""
MIN_FRAME_HALF_MM = 0.45
"""The smallest half-size framed: a still tip (0.12 mm field of view) still shows some of its surroundings."""
FRAME_MARGIN = 1.3


def bounding_frame(points_mm: ArrayLike) -> tuple[np.ndarray, float]:
    """The centre of the points' bounding box and its half-size (its largest side / 2), mm."""
    points = np.asarray(points_mm, dtype=float).reshape(-1, 3)
    if len(points) == 0 or not np.all(np.isfinite(points)):
        raise ValueError(f"framing needs finite points (N, 3) in mm, got shape {points.shape}")
    low, high = points.min(axis=0), points.max(axis=0)
    return (low + high) / 2.0, float(np.max(high - low)) / 2.0


def narrowest_fov(vertical_fov_rad: float, aspect: float) -> float:
    """The smaller of the vertical and the horizontal field of view of a canvas of this aspect (width / height)."""
    horizontal = 2.0 * math.atan(math.tan(vertical_fov_rad / 2.0) * aspect)
    return min(vertical_fov_rad, horizontal)


def frame_camera(centre_mm: ArrayLike, half_mm: float, fov_rad: float) -> CameraPose:
    """The camera pose looking at centre_mm from VIEW_DIRECTION, far enough for a box of half-size half_mm (at
    least MIN_FRAME_HALF_MM) to fit the vertical field of view with a margin."""
    centre = np.asarray(centre_mm, dtype=float).reshape(3)
    distance = FRAME_MARGIN * max(half_mm, MIN_FRAME_HALF_MM) / math.tan(fov_rad / 2.0)
    position = centre + distance * VIEW_DIRECTION / np.linalg.norm(VIEW_DIRECTION)
    return CameraPose(
        position=(float(position[0]), float(position[1]), float(position[2])),
        look_at=(float(centre[0]), float(centre[1]), float(centre[2])),
    )
