"""One colour per robot, shared by the plot, the animation and the Foxglove scene.

The same robot has the same colour everywhere a recording is shown, so a figure, a GIF and the
Foxglove 3D panel can be read side by side.  Colours are the high-contrast Tableau ones, without
its grey (the obstacles are grey).
"""
from __future__ import annotations

PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#bcbd22", "#17becf")
OBSTACLE = "#4d4d4d"
FREE = "#ffffff"
GRID_LINE = "#c8c8c8"


def robot_hex(robot: int) -> str:
    """The colour of robot ``robot`` (ids start at 1) as ``#rrggbb``."""
    return PALETTE[(robot - 1) % len(PALETTE)]


def robot_rgb(robot: int) -> tuple[int, int, int]:
    """The colour of robot ``robot`` as 0-255 integers (what a test reads back from an image)."""
    h = robot_hex(robot).lstrip("#")
    return (int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16))


def robot_rgba01(robot: int, alpha: float = 1.0) -> dict[str, float]:
    """The colour of robot ``robot`` as a Foxglove ``Color`` (components in [0, 1])."""
    r, g, b = robot_rgb(robot)
    return {"r": round(r / 255, 4), "g": round(g / 255, 4), "b": round(b / 255, 4), "a": alpha}
