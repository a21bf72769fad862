"""Scenarios: a map, the grid parameters and the robots' starts and targets (TOML or MAPF files).

TOML format (see ``fleet/mission/scenarios/*.toml``)::

    name = "paper-n3"
    grid = 0.2              # g [m]
    robot_radius = 0.0704   # r_d [m]
    position_error = 0.02   # e [m]
    map = '''               # ASCII rows, top first ('.' free, '@' obstacle) ...
    ...
    '''
    # map_file = "maps/x.map"   # ... or a standard MAPF .map file, relative to the TOML file
    [[robots]]
    start = [0.6, -0.6]     # metres (start_cell = [x, y] for cells, origin bottom-left)
    target = [-0.8, -0.6]   # or target_cell
    heading = 180           # degrees: 0 east, 90 north, 180 west, 270 south
    target_heading = 90     # optional: the target is then a state, not just a cell

Validation (:func:`validate`) raises :class:`~fleet.wire.errors.UserError` naming the field.

Every loader assumes hostile input: a file larger than its map-size limit allows is refused
before it is read, binary or non-UTF-8 text, non-finite numbers (``inf``, ``nan``), nesting too
deep and a map of more than ``max_cells`` cells (:data:`MAX_MAP_CELLS` unless ``--max-map-cells``
raises it) are each one :class:`UserError`, never a traceback or gigabytes of memory.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

from fleet.wire.errors import UserError
from robot_agent.controller import DijkstraController
from robot_agent.grid import Cell, GridMap, heading_from_degrees

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

BUILTIN_DIR = Path(__file__).parent / "scenarios"
MAPS_DIR = Path(__file__).parent / "mapf"  # the MAPF benchmark maps shipped as package data
KHEPERA_RADIUS = 0.0704
KHEPERA_ERROR = 0.02
MAX_MAP_CELLS = 1 << 20  # 1024 x 1024: every MAPF benchmark map; --max-map-cells raises it


def max_file_bytes(max_cells: int) -> int:
    """The largest map, scenario or .scen file read for a limit of ``max_cells`` cells: a cell is
    a byte, a row of one cell three (CR LF); plus 1 MiB for headers, robots and .scen agents."""
    return 4 * max_cells + (1 << 20)


def read_text(path: Path, what: str, max_cells: int = MAX_MAP_CELLS) -> str:
    """The UTF-8 text of ``path``; UserError naming the file if unreadable, too large or binary."""
    limit = max_file_bytes(max_cells)
    try:
        size = path.stat().st_size
        if size > limit:
            raise UserError(str(path), f"{what} of {size} bytes is larger than the limit of {limit} "
                                       f"bytes (--max-map-cells raises it)")
        data = path.read_bytes()
    except OSError as exc:
        raise UserError(str(path), f"cannot read {what}: {exc.strerror}") from None
    if b"\0" in data:
        raise UserError(str(path), f"{what} is a binary file, not text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(str(path), f"{what} is not UTF-8 text (byte {exc.start})") from None


def _check_cells(width: int, height: int, max_cells: int, where: str) -> None:
    if width * height > max_cells:
        raise UserError(where, f"map of {width} x {height} = {width * height} cells is larger than "
                               f"the limit of {max_cells} cells (--max-map-cells raises it)")


@dataclass(frozen=True)
class RobotSpec:
    """One robot of a scenario: ids start at 1 as in the paper (MR_1, MR_2, ...)."""

    robot_id: int
    start: Cell
    heading: int
    target: Cell
    target_heading: int | None = None


@dataclass(frozen=True)
class Scenario:
    name: str
    grid: GridMap
    robots: tuple[RobotSpec, ...]
    r_d: float = KHEPERA_RADIUS
    e: float = KHEPERA_ERROR
    description: str = ""
    source: str = ""  # the TOML text or the map/scen paths, kept for recordings

    @property
    def g(self) -> float:
        return self.grid.g

    @property
    def roster(self) -> tuple[int, ...]:
        return tuple(r.robot_id for r in self.robots)


def load_map_file(path: Path, g: float = 0.2, max_cells: int = MAX_MAP_CELLS) -> GridMap:
    """Read a MAPF benchmark ``.map`` file (header, then rows top first)."""
    lines = read_text(path, "map file", max_cells).splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i].strip() != "map":
        parts = lines[i].split()
        if len(parts) == 2:
            header[parts[0]] = parts[1]
        i += 1
    if i == len(lines):
        raise UserError(str(path), "not a MAPF .map file (no 'map' line)")
    try:
        h, w = int(header["height"]), int(header["width"])
    except (KeyError, ValueError):
        raise UserError(str(path), "header needs integer 'height' and 'width'") from None
    if h < 1 or w < 1:
        raise UserError(str(path), f"height and width must be positive, got {h} x {w}")
    _check_cells(w, h, max_cells, str(path))
    rows = [ln.rstrip("\r") for ln in lines[i + 1:i + 1 + h]]
    if len(rows) != h or any(len(r) != w for r in rows):
        raise UserError(str(path), f"expected {h} rows of {w} columns")
    try:
        return GridMap.from_rows(rows, g)
    except ValueError as exc:
        raise UserError(str(path), str(exc)) from None


def load_scen_file(path: Path, grid: GridMap, robots: int, map_name: str | None = None,
                   max_cells: int = MAX_MAP_CELLS) -> tuple[RobotSpec, ...]:
    """The first ``robots`` agents of a MAPF ``.scen`` file (x = column, y = row from the top)."""
    lines = read_text(path, "scenario file", max_cells).splitlines()
    if not lines or not lines[0].startswith("version"):
        raise UserError(str(path), "not a MAPF .scen file (no 'version' line)")
    specs: list[RobotSpec] = []
    for n, ln in enumerate(lines[1:], start=2):
        if len(specs) == robots:
            break
        f = ln.split("\t") if "\t" in ln else ln.split()
        if not ln.strip():
            continue
        try:
            sx, sy, gx, gy = (int(v) for v in f[4:8])
            w, h = int(f[2]), int(f[3])
        except (ValueError, IndexError):
            raise UserError(f"{path}:{n}", "expected 'bucket map width height sx sy gx gy length'") from None
        if (w, h) != (grid.width, grid.height):
            raise UserError(f"{path}:{n}", f"map size {w}x{h} does not match the map {grid.width}x{grid.height}")
        top = grid.height - 1
        specs.append(RobotSpec(len(specs) + 1, (sx, top - sy), 0, (gx, top - gy)))
    if len(specs) < robots:
        raise UserError("--robots", f"{path} has only {len(specs)} agents, {robots} requested")
    return tuple(specs)


def _num_pair(v: object, where: str) -> tuple[float, float]:
    if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise UserError(where, "expected a pair of numbers [x, y]")
    if not all(math.isfinite(x) and abs(x) < 1e15 for x in v):
        raise UserError(where, f"expected a pair of finite numbers [x, y], got {v!r}")
    return (float(v[0]), float(v[1]))


def _cell_field(r: dict, key: str, grid: GridMap, where: str) -> Cell:
    if f"{key}_cell" in r:
        x, y = _num_pair(r[f"{key}_cell"], f"{where}.{key}_cell")
        if x != int(x) or y != int(y):
            raise UserError(f"{where}.{key}_cell", "cell indices must be integers")
        return (int(x), int(y))
    if key not in r:
        raise UserError(f"{where}.{key}", f"missing (give metres as {key} or cells as {key}_cell)")
    x, y = _num_pair(r[key], f"{where}.{key}")
    c = grid.cell_of(x, y)
    cx, cy = grid.centre(c)
    if max(abs(cx - x), abs(cy - y)) > 1e-6:
        raise UserError(f"{where}.{key}", f"({x}, {y}) m is not a cell centre (grid {grid.g} m)")
    return c


def _heading(r: dict, key: str, where: str) -> int | None:
    if key not in r:
        return None
    v = r[key]
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or abs(v) > 1e15:
        raise UserError(f"{where}.{key}", "expected degrees (0, 90, 180 or 270)")
    try:
        return heading_from_degrees(float(v))
    except ValueError as exc:
        raise UserError(f"{where}.{key}", str(exc)) from None


def parse_scenario(text: str, origin: str = "<scenario>", base: Path | None = None,
                   max_cells: int = MAX_MAP_CELLS) -> Scenario:
    """Parse and validate a TOML scenario; ``origin`` names the file in errors."""
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(origin, f"malformed TOML: {exc}") from None
    except RecursionError:
        raise UserError(origin, "malformed TOML: nested too deeply") from None
    g = _positive(d, "grid", 0.2, origin)
    r_d = _positive(d, "robot_radius", KHEPERA_RADIUS, origin)
    e = _positive(d, "position_error", KHEPERA_ERROR, origin, allow_zero=True)
    if "map" in d and "map_file" in d:
        raise UserError(f"{origin}: map", "give either map or map_file, not both")
    if "map_file" in d:
        grid = load_map_file((base or Path.cwd()) / str(d["map_file"]), g, max_cells)
    elif "map" in d and isinstance(d["map"], str):
        rows = [ln.strip() for ln in d["map"].strip().splitlines() if ln.strip()]
        _check_cells(len(rows[0]) if rows else 0, len(rows), max_cells, f"{origin}: map")
        try:
            grid = GridMap.from_rows(rows, g)
        except ValueError as exc:
            raise UserError(f"{origin}: map", str(exc)) from None
    else:
        raise UserError(f"{origin}: map", "missing: give ASCII rows as map or a .map path as map_file")
    robots_raw = d.get("robots")
    if not isinstance(robots_raw, list) or not robots_raw:
        raise UserError(f"{origin}: robots", "expected at least one [[robots]] table")
    specs = []
    for i, r in enumerate(robots_raw):
        where = f"{origin}: robots[{i}]"
        if not isinstance(r, dict):
            raise UserError(where, "expected a table")
        specs.append(RobotSpec(i + 1, _cell_field(r, "start", grid, where), _heading(r, "heading", where) or 0,
                               _cell_field(r, "target", grid, where), _heading(r, "target_heading", where)))
    sc = Scenario(str(d.get("name", Path(origin).stem)), grid, tuple(specs), r_d, e,
                  str(d.get("description", "")), text)
    validate(sc, origin)
    return sc


def _positive(d: dict, key: str, default: float, origin: str, allow_zero: bool = False) -> float:
    v = d.get(key, default)
    if (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0
            or (v == 0 and not allow_zero)):
        raise UserError(f"{origin}: {key}", f"expected a positive number of metres, got {v!r}")
    return float(v)


def validate(sc: Scenario, origin: str = "scenario") -> None:
    """Eq. 31 and the robots' starts and targets: free, distinct and reachable."""
    if not sc.r_d > 0:
        raise UserError(f"{origin}: robot_radius", f"must be positive, got {sc.r_d} (a point robot has no "
                        "negative barrier on an occupied cell, Eq. 32)")
    if not 0 <= sc.e < math.inf:  # every path in (TOML, run spec) passes here, not only the TOML reader
        raise UserError(f"{origin}: position_error", f"must be finite and >= 0, got {sc.e}")
    if not sc.g > 2 * (sc.r_d + sc.e):
        raise UserError(f"{origin}: grid", f"g = {sc.g} must exceed 2(r_d + e) = {2 * (sc.r_d + sc.e):.4f} (Eq. 31)")
    starts: dict[Cell, int] = {}
    targets: dict[Cell, int] = {}
    for i, r in enumerate(sc.robots):
        where = f"{origin}: robots[{i}]"
        for key, c, seen in (("start", r.start, starts), ("target", r.target, targets)):
            if not sc.grid.in_bounds(c):
                raise UserError(f"{where}.{key}", f"cell {c} is outside the {sc.grid.width}x{sc.grid.height} map")
            if not sc.grid.is_free(c):
                raise UserError(f"{where}.{key}", f"cell {c} is an obstacle")
            if c in seen:
                raise UserError(f"{where}.{key}", f"cell {c} is also the {key} of robots[{seen[c]}]")
            seen[c] = i
        if DijkstraController(sc.grid, r.target, r.target_heading).distance((r.start, r.heading)) < 0:
            raise UserError(f"{where}.target", f"cell {r.target} is unreachable from the start {r.start}")


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def load_scenario(name_or_path: str, max_cells: int = MAX_MAP_CELLS) -> Scenario:
    """A built-in scenario by name, or a TOML file by path."""
    p = Path(name_or_path)
    if not p.suffix and (BUILTIN_DIR / f"{name_or_path}.toml").exists():
        p = BUILTIN_DIR / f"{name_or_path}.toml"
    if not p.exists():
        raise UserError("--scenario", f"no scenario file or built-in named {name_or_path!r} "
                        f"(built-ins: {', '.join(builtin_names())})")
    text = read_text(p, "scenario file", max_cells)
    return parse_scenario(text, str(p) if p.parent != BUILTIN_DIR else p.stem, p.parent, max_cells)


def shipped_mapf_files(suffix: str) -> list[str]:
    """The names of the shipped MAPF files ending in ``suffix`` (``.map`` or ``.scen``)."""
    return sorted(p.name for p in MAPS_DIR.glob(f"*{suffix}") if p.is_file())


def resolve_mapf_file(value: str, option: str, suffix: str) -> Path:
    """``value`` as a path when it exists, else the shipped file it names (``suffix`` optional).

    ``fleet sim --map random-32-32-20`` and ``--map random-32-32-20.map`` both load
    ``fleet/mission/mapf/random-32-32-20.map``; a path that exists always wins over a shipped name.
    Neither: :class:`UserError` naming ``option`` and the missing file.
    """
    p = Path(value)
    if p.exists():
        return p
    if p.name == value and value not in ("", ".", ".."):  # a bare name, no directory part
        shipped = MAPS_DIR / (value if value.endswith(suffix) else value + suffix)
        if shipped.is_file():
            return shipped
    names = ", ".join(n[:-len(suffix)] for n in shipped_mapf_files(suffix))
    raise UserError(option, f"{value}: no such file, nor a {suffix} file shipped with the package "
                            f"(shipped: {names})")


def from_mapf(map_path: str, scen_path: str | None, robots: int, seed: int = 0, g: float = 0.2,
              max_cells: int = MAX_MAP_CELLS) -> Scenario:
    """A scenario from MAPF benchmark files; without a .scen, seeded random distinct starts/targets.

    ``map_path`` and ``scen_path`` are paths or names of the shipped maps (:func:`resolve_mapf_file`).
    """
    map_file = resolve_mapf_file(map_path, "--map", ".map")
    scen_file = resolve_mapf_file(scen_path, "--scen", ".scen") if scen_path else None
    grid = load_map_file(map_file, g, max_cells)
    if robots < 1:
        raise UserError("--robots", "must be at least 1")
    if scen_file is not None:
        specs = load_scen_file(scen_file, grid, robots, max_cells=max_cells)
    else:
        specs = random_robots(grid, robots, seed)
    sc = Scenario(map_file.stem, grid, specs, source=f"map={map_file} scen={scen_file}")
    validate(sc, str(scen_file or map_file))
    return sc


def random_robots(grid: GridMap, robots: int, seed: int) -> tuple[RobotSpec, ...]:
    """Distinct random starts and targets in the largest connected region (seeded)."""
    import random
    comp = largest_component(grid)
    if len(comp) < robots:
        raise UserError("--robots", f"the map has only {len(comp)} connected free cells, {robots} requested")
    rng = random.Random(f"starts:{seed}")
    cells = sorted(comp)
    starts = rng.sample(cells, robots)
    targets = rng.sample(cells, robots)
    return tuple(RobotSpec(i + 1, s, rng.randrange(4), t) for i, (s, t) in enumerate(zip(starts, targets)))


def largest_component(grid: GridMap) -> set[Cell]:
    """The largest 4-connected set of free cells (the first found on a tie)."""
    seen: set[Cell] = set()
    best: set[Cell] = set()
    for c in grid.free_cells():
        if c in seen:
            continue
        comp = {c}
        stack = [c]
        while stack:
            x, y = stack.pop()
            for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                if grid.is_free(n) and n not in comp:
                    comp.add(n)
                    stack.append(n)
        seen |= comp
        if len(comp) > len(best):
            best = comp
    return best
