"""``fleet replay --plot`` and ``--gif``: the paper's Fig. 11-13 kind of figure, and its animation.

The figure is drawn in metres on the grid of the run: obstacle cells dark, each robot's path in
its own colour (:mod:`recordings.style`) with its start (circle) and target (star), hollow black
rings where its shield overrode the controller, its avoidance trajectories dashed, and the cells
it blocked hatched in its colour.  The animation shows the same map tick by tick: robots as discs
of radius r_d at their recorded poses, their trails, and the blocked cells and trajectories in
force.  Both use matplotlib's Agg backend (no display needed); the GIF is written with
matplotlib's Pillow writer, one frame per recorded tick plus the final state.

:func:`plot_run` and :func:`animate_run` return where (in image pixels) they drew each robot's
path, so tests can read the image back and find the robots' colours along their paths.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import PillowWriter  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from fleet.wire.errors import UserError  # noqa: E402
from recordings.model import Recording  # noqa: E402
from recordings.style import FREE, GRID_LINE, OBSTACLE, robot_hex, robot_rgb  # noqa: E402
from robot_agent.grid import Cell, GridMap  # noqa: E402

Pixel = tuple[float, float]


@dataclass
class Drawn:
    """What was drawn where: image size and, per robot, pixel points on its drawn path."""

    size: tuple[int, int]
    colours: dict[int, tuple[int, int, int]] = field(default_factory=dict)
    path_pixels: dict[int, list[Pixel]] = field(default_factory=dict)
    frames: int = 1


def parse_size(text: str, option: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(option, f"expected WIDTHxHEIGHT in pixels, e.g. 800x800, got {text!r}") from None
    if not (64 <= w <= 8000 and 64 <= h <= 8000):
        raise UserError(option, f"sizes must be between 64 and 8000 pixels, got {text!r}")
    return w, h


def _figure(grid: GridMap, size: tuple[int, int], dpi: int, legend_room: bool):
    fig = plt.figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    rect = (0.11, 0.07, 0.67, 0.86) if legend_room else (0.14, 0.11, 0.82, 0.82)
    ax = fig.add_axes(rect)
    g = grid.g
    x0, y0 = grid.centre((0, 0))
    x1, y1 = grid.centre((grid.width - 1, grid.height - 1))
    occ = np.array([[1 if ch == "@" else 0 for ch in row] for row in grid.rows()])
    ax.imshow(occ, cmap=ListedColormap([FREE, OBSTACLE]), vmin=0, vmax=1, interpolation="nearest",
              extent=(x0 - g / 2, x1 + g / 2, y0 - g / 2, y1 + g / 2), origin="upper", zorder=0)
    for i in range(grid.width + 1):
        ax.axvline(x0 - g / 2 + i * g, color=GRID_LINE, lw=0.6, zorder=0.5)
    for j in range(grid.height + 1):
        ax.axhline(y0 - g / 2 + j * g, color=GRID_LINE, lw=0.6, zorder=0.5)
    ax.set_xlim(x0 - g / 2, x1 + g / 2)
    ax.set_ylim(y0 - g / 2, y1 + g / 2)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return fig, ax


def _to_pixels(fig, ax, pts: list[tuple[float, float]]) -> list[Pixel]:
    h = fig.canvas.get_width_height()[1]
    return [(float(px), float(h - py)) for px, py in ax.transData.transform(np.array(pts, dtype=float))]


def _samples(xy: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Path vertices and segment midpoints: the points a test looks for the robot's colour at."""
    out = list(xy[:1])
    for a, b in zip(xy, xy[1:]):
        out.extend([((a[0] + b[0]) / 2, (a[1] + b[1]) / 2), b])
    return out


def _title(rec: Recording) -> str:
    m = rec.meta
    drop = m.get("loss_model", {}).get("default", {}).get("drop") if isinstance(m.get("loss_model"), dict) else None
    ticks = len(rec.ticks)
    return (f"{m.get('scenario', '')}: shield {m.get('shield', '?')}, drop {drop}, seed {m.get('seed')}, "
            f"{ticks} ticks")


def _offset(rec: Recording, rid: int, g: float) -> float:
    """A small per-robot shift so overlapping paths stay visible side by side."""
    n = len(rec.roster)
    idx = rec.roster.index(rid) if rid in rec.roster else 0
    return (idx - (n - 1) / 2) * min(0.012, g * 0.3 / max(1, n))


def plot_run(rec: Recording, out: str | Path, size: tuple[int, int] = (800, 800), dpi: int = 100) -> Drawn:
    """Draw the whole run into one PNG; see the module docstring."""
    grid = rec.grid
    g = grid.g
    fig, ax = _figure(grid, size, dpi, legend_room=True)
    drawn = Drawn(size)
    paths = rec.paths()
    starts, targets = rec.starts, rec.targets
    overrides: dict[int, set[Cell]] = {i: set() for i in rec.roster}
    blocked: dict[int, set[Cell]] = {i: set() for i in rec.roster}
    trajectories: dict[int, list[list[Cell]]] = {i: [] for i in rec.roster}
    for per in rec.decisions.values():
        for i, d in per.items():
            if d.overridden:
                overrides.setdefault(i, set()).add(tuple(d.cell))
            blocked.setdefault(i, set()).update(tuple(c) for c in d.blocked)
            if d.event in ("avoidance", "yield") and d.trajectory:
                trajectories.setdefault(i, []).append([(c[0], c[1]) for c in d.trajectory])
    for i in rec.roster:
        col = robot_hex(i)
        for c in sorted(blocked.get(i, ())):
            x, y = grid.centre(c)
            ax.add_patch(Rectangle((x - g / 2, y - g / 2), g, g, facecolor=col, alpha=0.15, hatch="//",
                                   edgecolor=col, lw=0, zorder=1.5))
    for i in rec.roster:
        col, off = robot_hex(i), _offset(rec, i, g)
        xy = [(grid.centre(c)[0] + off, grid.centre(c)[1] + off) for c in paths.get(i, [])]
        if xy:
            ax.plot([p[0] for p in xy], [p[1] for p in xy], color=col, lw=3, solid_capstyle="round",
                    solid_joinstyle="round", zorder=3, label=f"MR{i}")
        for traj in trajectories.get(i, []):
            txy = [grid.centre(c) for c in traj]
            ax.plot([p[0] for p in txy], [p[1] for p in txy], color=col, lw=1.6, ls="--", zorder=3.5)
            ax.plot([txy[-1][0]], [txy[-1][1]], marker="D", ms=6, color=col, mec="k", mew=0.8, zorder=4)
        oc = sorted(overrides.get(i, ()))
        if oc:
            ax.plot([grid.centre(c)[0] + off for c in oc], [grid.centre(c)[1] + off for c in oc], ls="none",
                    marker="o", ms=7, mfc="none", mec="k", mew=0.9, zorder=4)
        if i in starts:
            sx, sy = grid.centre(starts[i][0])
            ax.plot([sx], [sy], marker="o", ms=11, color=col, mec="k", mew=1.0, zorder=5)
        if i in targets:
            tx, ty = grid.centre(targets[i][0])
            ax.plot([tx], [ty], marker="*", ms=17, color=col, mec="k", mew=1.0, zorder=5)
        drawn.colours[i] = robot_rgb(i)
        drawn.path_pixels[i] = xy  # converted below, after the layout is final
    # legend entries for the marker kinds
    ax.plot([], [], marker="o", ms=9, color="w", mec="k", ls="none", label="start")
    ax.plot([], [], marker="*", ms=13, color="w", mec="k", ls="none", label="target")
    ax.plot([], [], marker="o", ms=9, mfc="none", mec="k", ls="none", label="shield override")
    ax.plot([], [], color="k", lw=1.6, ls="--", label="avoidance traj.")
    ax.add_patch(Rectangle((0, 0), 0, 0, facecolor="k", alpha=0.15, hatch="//", lw=0, label="blocked cells"))
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    ax.set_title(_title(rec), fontsize=9)
    fig.canvas.draw()
    for i, xy in list(drawn.path_pixels.items()):
        drawn.path_pixels[i] = _to_pixels(fig, ax, _samples(xy)) if xy else []
    try:
        fig.savefig(out, dpi=dpi)
    except (OSError, ValueError) as exc:
        raise UserError(str(out), f"cannot write the plot: {exc}") from None
    finally:
        plt.close(fig)
    return drawn


def _positions(rec: Recording, tick: int) -> dict[int, tuple[float, float]]:
    p = rec.poses.get(tick)
    if p is not None:
        return {int(r[0]): (float(r[1]), float(r[2])) for r in p.poses}
    return {i: rec.grid.centre(c) for i, c in rec.decision_cells(tick).items()}


def animate_run(rec: Recording, out: str | Path, size: tuple[int, int] = (480, 480), fps: int = 5,
                dpi: int = 100) -> Drawn:
    """One GIF frame per recorded tick (the state at its start) plus the final state."""
    grid = rec.grid
    g = grid.g
    fig, ax = _figure(grid, size, dpi, legend_room=False)
    ticks = rec.ticks
    final = {i: grid.centre(c) for i, (c, _) in rec.final_cells().items()}
    frames: list[tuple[str, dict[int, tuple[float, float]], int | None]] = [
        (f"tick {k}", _positions(rec, k), k) for k in ticks]
    frames.append((f"end (after tick {ticks[-1]})" if ticks else "end", final, None))
    for i in rec.roster:
        if i in rec.targets:
            tx, ty = grid.centre(rec.targets[i][0])
            ax.plot([tx], [ty], marker="*", ms=12, color=robot_hex(i), mec="k", mew=0.8, zorder=2)
    trails = {i: ax.plot([], [], color=robot_hex(i), lw=2.5, zorder=3)[0] for i in rec.roster}
    trajs = {i: ax.plot([], [], color=robot_hex(i), lw=1.2, ls="--", zorder=3.5)[0] for i in rec.roster}
    discs = {i: ax.add_patch(Circle((0, 0), rec.r_d, facecolor=robot_hex(i), edgecolor="k", lw=0.8, zorder=5,
                                    visible=False)) for i in rec.roster}
    title = ax.set_title("", fontsize=9)
    history: dict[int, list[tuple[float, float]]] = {i: [] for i in rec.roster}
    tiles: list[Rectangle] = []
    drawn = Drawn(size, colours={i: robot_rgb(i) for i in rec.roster})
    writer = PillowWriter(fps=fps)
    try:
        with writer.saving(fig, str(out), dpi):
            for label, pos, k in frames:
                for t in tiles:
                    t.remove()
                tiles = []
                decisions = rec.decisions.get(k, {}) if k is not None else {}
                for i in rec.roster:
                    if i in pos:
                        history[i].append(pos[i])
                        discs[i].center = pos[i]
                        discs[i].set_visible(True)
                    h = history[i]
                    trails[i].set_data([p[0] for p in h], [p[1] for p in h])
                    d = decisions.get(i)
                    for c in (d.blocked if d else ()):
                        x, y = grid.centre(tuple(c))
                        tiles.append(ax.add_patch(Rectangle((x - g / 2, y - g / 2), g, g, facecolor=robot_hex(i),
                                                            alpha=0.2, lw=0, zorder=1.5)))
                    tc = [grid.centre((c[0], c[1])) for c in (d.trajectory if d else ())]
                    trajs[i].set_data([p[0] for p in tc], [p[1] for p in tc])
                title.set_text(f"{rec.meta.get('scenario', '')} {label}")
                writer.grab_frame()
            fig.canvas.draw()
            drawn.path_pixels = {i: _to_pixels(fig, ax, h) for i, h in history.items() if h}
    except (OSError, ValueError) as exc:
        raise UserError(str(out), f"cannot write the animation: {exc}") from None
    finally:
        plt.close(fig)
    drawn.frames = len(frames)
    return drawn
