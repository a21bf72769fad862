"""The finite workspace of the abstraction: cells, headings and obstacles (paper Sec. IV-A).

Cells are integer pairs ``(x, y)`` with ``0 <= x < width`` and ``0 <= y < height``, ``y`` growing
upwards.  The paper indexes cells by ``ix in [-m; m]``; :meth:`GridMap.centre` maps a cell to the
metric centre ``(g*(x - ox), g*(y - oy))`` so the paper's 11 x 11 workspace (``m = n = 5``) has
``ox = oy = 5`` and cell ``(5, 5)`` at the origin.  Headings are quarter turns ``h in {0, 1, 2, 3}``
meaning ``theta = h * pi/2`` (3 is ``-pi/2``, as in the paper's ``(-pi, pi]`` convention).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

Cell = tuple[int, int]
Heading = int  # 0: +x, 1: +y, 2: -x, 3: -y

HEADINGS: tuple[Heading, ...] = (0, 1, 2, 3)
_STEP: dict[Heading, Cell] = {0: (1, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1)}


def heading_vector(h: Heading) -> Cell:
    """Unit cell step of heading ``h``."""
    return _STEP[h % 4]


def heading_angle(h: Heading) -> float:
    """The heading as an angle in ``(-pi, pi]`` (the paper's theta)."""
    return (0.0, math.pi / 2, math.pi, -math.pi / 2)[h % 4]


def heading_from_degrees(deg: float) -> Heading:
    """Quarter-turn heading of an angle in degrees; raises ValueError if not a multiple of 90."""
    q = deg / 90.0
    if abs(q - round(q)) > 1e-9:
        raise ValueError(f"heading {deg} is not a multiple of 90 degrees")
    return int(round(q)) % 4


@dataclass(frozen=True)
class GridMap:
    """A rectangular grid with obstacle cells and grid size ``g`` in metres."""

    width: int
    height: int
    obstacles: frozenset[Cell]
    g: float = 0.2
    origin: Cell = field(default=(-1, -1))

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError("map width and height must be positive")
        if self.origin == (-1, -1):
            object.__setattr__(self, "origin", ((self.width - 1) // 2, (self.height - 1) // 2))

    def in_bounds(self, c: Cell) -> bool:
        """True when ``c`` lies inside the workspace (Algorithm 1, line 2)."""
        return 0 <= c[0] < self.width and 0 <= c[1] < self.height

    def is_free(self, c: Cell) -> bool:
        """True when ``c`` is inside the workspace and not an obstacle (Algorithm 1, lines 2-7)."""
        return self.in_bounds(c) and c not in self.obstacles

    def free_cells(self) -> list[Cell]:
        """Every free cell, in row-major order from the bottom row (deterministic)."""
        return [(x, y) for y in range(self.height) for x in range(self.width)
                if (x, y) not in self.obstacles]

    def centre(self, c: Cell) -> tuple[float, float]:
        """Metric centre of cell ``c`` (the abstract state's position ``(g*ix, g*iy)``)."""
        return (self.g * (c[0] - self.origin[0]), self.g * (c[1] - self.origin[1]))

    def cell_of(self, x: float, y: float) -> Cell:
        """The cell whose centre is nearest to the metric point ``(x, y)``."""
        return (int(round(x / self.g)) + self.origin[0], int(round(y / self.g)) + self.origin[1])

    def rows(self) -> list[str]:
        """ASCII rows, top row first, ``.`` free and ``@`` obstacle (MAPF benchmark style)."""
        return ["".join("@" if (x, y) in self.obstacles else "." for x in range(self.width))
                for y in range(self.height - 1, -1, -1)]

    @staticmethod
    def from_rows(rows: list[str], g: float = 0.2, origin: Cell | None = None) -> "GridMap":
        """Parse ASCII rows (top row first); ``.``/``G`` free, ``@ O T W`` obstacle."""
        if not rows:
            raise ValueError("map has no rows")
        width = len(rows[0])
        obstacles: set[Cell] = set()
        for r, row in enumerate(rows):
            if len(row) != width:
                raise ValueError(f"map row {r + 1} has {len(row)} columns, expected {width}")
            for x, ch in enumerate(row):
                if ch in "@OTW":
                    obstacles.add((x, len(rows) - 1 - r))
                elif ch not in ".GS":
                    raise ValueError(f"map row {r + 1} column {x + 1}: unknown character {ch!r}")
        return GridMap(width, len(rows), frozenset(obstacles), g, origin or (-1, -1))
