"""Generated maps: a warehouse with rows of shelves (for scenarios and ``fleet bench fleet``)."""
from __future__ import annotations

from robot_agent.grid import GridMap


def warehouse(shelf_rows: int = 3, shelf_cols: int = 4, shelf_len: int = 4, g: float = 0.2) -> GridMap:
    """Blocks of ``2 x shelf_len`` shelves separated by one-cell aisles, with a wall ring.

    The layout of an order-picking warehouse: horizontal shelf pairs, cross aisles between every
    block and a free perimeter aisle inside the wall.
    """
    width = 2 + 1 + shelf_cols * (shelf_len + 1)
    height = 2 + 1 + shelf_rows * 3
    obstacles = set()
    for x in range(width):
        obstacles |= {(x, 0), (x, height - 1)}
    for y in range(height):
        obstacles |= {(0, y), (width - 1, y)}
    for r in range(shelf_rows):
        y0 = 2 + 3 * r
        for c in range(shelf_cols):
            x0 = 2 + c * (shelf_len + 1)
            for dx in range(shelf_len):
                obstacles |= {(x0 + dx, y0), (x0 + dx, y0 + 1)}
    return GridMap(width, height, frozenset(obstacles), g)
