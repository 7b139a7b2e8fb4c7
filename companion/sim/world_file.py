"""World files: ``--source sitl:FILE.toml`` (docs/worlds.md gives the format in full).

A TOML file (stdlib ``tomllib``) names the seabed (depth, slope, texture), our line as a
list of pieces (``{ straight_m }``, ``{ turn_deg }`` a sharp corner, ``{ turn_deg,
radius_m }`` an arc; positive turns to starboard) from a start relative to the anchor,
its buried stretches, extra lines and clutter (placed by a path of their own, across
ours, or parallel to it) and murk clouds. Every key is checked: a wrong one raises
:class:`WorldFileError`, one line naming the file and the key. The built-in worlds are
such files, shipped in ``companion/sim/worlds``.
"""

from __future__ import annotations

import importlib.util
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from companion.sim.scenarios import EXTRA
from companion.sim.seabeds import PHOTO_TEXEL_M
from companion.sim.sitl_world import (
    DEFAULT_TRACK,
    SURFACE_DEPTH_M,
    Cloud,
    Clutter,
    Crossing,
    ExtraLine,
    Parallel,
    Straight,
    Track,
    Turn,
    World,
)

TEXTURES = ("sand", "gravel", "fine_sand", *(f"photo:{k}" for k in PHOTO_TEXEL_M))
PATTERNS = {"bands": True, "plain": False}


class WorldFileError(ValueError):
    """A world file that cannot be read or holds a wrong value: one line."""


class _Table:
    """One TOML table being read: typed getters that name ``file: key`` on error, and a
    check that no key was left unread (a misspelt one)."""

    def __init__(self, file: str, key: str, data: Any) -> None:
        if not isinstance(data, dict):
            raise WorldFileError(f"{file}: {key or 'the file'}: expected a table")
        self.file, self.key, self.data, self.read = file, key, data, set()

    def _name(self, k: str) -> str:
        return f"{self.key}.{k}" if self.key else k

    def fail(self, k: str, why: str) -> WorldFileError:
        return WorldFileError(f"{self.file}: {self._name(k)}: {why}")

    def has(self, k: str) -> bool:
        return k in self.data

    def raw(self, k: str, default: Any = None) -> Any:
        self.read.add(k)
        return self.data.get(k, default)

    def number(self, k: str, default: float | None = None, lo: float | None = None,
               hi: float | None = None, above: float | None = None) -> float:
        v = self.raw(k, default)
        if v is None:
            raise self.fail(k, "missing (a number)")
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(k, f"expected a number, got {v!r}")
        v = float(v)
        if v != v or v in (float("inf"), float("-inf")):
            raise self.fail(k, "must be finite")
        if above is not None and v <= above:
            raise self.fail(k, f"must be above {above:g}, got {v:g}")
        if lo is not None and hi is not None and not lo <= v <= hi:
            raise self.fail(k, f"must be within [{lo:g}, {hi:g}], got {v:g}")
        if lo is not None and v < lo:
            raise self.fail(k, f"must be at least {lo:g}, got {v:g}")
        return v

    def text(self, k: str, default: str, choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(k, default)
        if not isinstance(v, str):
            raise self.fail(k, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.fail(k, f"{v!r}: expected one of {', '.join(choices)}")
        return v

    def pair(self, k: str, default: tuple[float, float]) -> tuple[float, float]:
        v = self.raw(k, list(default))
        if not (isinstance(v, list) and len(v) == 2 and all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in v)):
            raise self.fail(k, f"expected two numbers [forward, starboard], got {v!r}")
        return float(v[0]), float(v[1])

    def tables(self, k: str) -> list[_Table]:
        v = self.raw(k, [])
        if not isinstance(v, list):
            raise self.fail(k, "expected a list of tables")
        return [_Table(self.file, f"{self._name(k)}[{i}]", x) for i, x in enumerate(v)]

    def table(self, k: str) -> _Table:
        return _Table(self.file, self._name(k), self.raw(k, {}))

    def done(self) -> None:
        extra = sorted(set(self.data) - self.read)
        if extra:
            raise self.fail(extra[0], "unknown key")


def _piece(t: _Table) -> Straight | Turn:
    if t.has("straight_m") == t.has("turn_deg"):
        raise t.fail("", "a piece is { straight_m = L } or { turn_deg = A [, radius_m = R] }")
    if t.has("straight_m"):
        piece: Straight | Turn = Straight(t.number("straight_m", above=0.0))
    else:
        piece = Turn(t.number("turn_deg", lo=-180.0, hi=180.0),
                     t.number("radius_m", 0.0, lo=0.0))
    t.done()
    return piece


def _track(t: _Table, start: tuple[float, float], default: Track | None = None) -> Track:
    """A path of pieces from a start (``default``'s pieces if the table has no path)."""
    if default is not None and not t.has("path"):
        pieces = default.pieces
    else:
        pieces = tuple(_piece(p) for p in t.tables("path"))
    if not any(isinstance(p, Straight) or p.radius_m > 0 for p in pieces):
        raise t.fail("path", "needs at least one straight or arc")
    return Track(pieces, t.pair("start_m", start), t.number("heading_deg", 0.0))


def _texture(bed: _Table) -> str:
    """A texture of companion.sim.seabeds; a photograph needs scikit-image installed."""
    kind = bed.text("texture", "sand", TEXTURES)
    if kind.startswith("photo:") and importlib.util.find_spec("skimage") is None:
        raise bed.fail("texture", f"{kind!r} needs scikit-image: pip install "
                       f"'rov-vision-companion[{EXTRA}]'")
    return kind


def _interval(t: _Table, key: str, item: Any, i: int) -> tuple[float, float]:
    if not (isinstance(item, list) and len(item) == 2 and all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in item)
            and item[0] < item[1]):
        raise t.fail(f"{key}[{i}]", f"expected [from_m, to_m] with from < to, got {item!r}")
    return float(item[0]), float(item[1])


def _where(t: _Table, length_m: float) -> Track | Crossing | Parallel:
    """A placement; one against our line (``length_m`` long) must lie along it."""
    kinds = [k for k in ("crossing", "parallel", "path") if t.has(k)]
    if len(kinds) != 1:
        raise t.fail("", "give one of crossing = {...}, parallel = {...} or path = [...]")
    if kinds[0] == "path":
        return _track(t, (0.0, 0.0))
    c = t.table(kinds[0])
    if kinds[0] == "crossing":
        where: Crossing | Parallel = Crossing(
            c.number("at_m", lo=0.0, hi=length_m), c.number("angle_deg", lo=-180.0, hi=180.0),
            c.number("length_m", above=0.0))
    else:
        where = Parallel(c.number("offset_m"), c.number("from_m", lo=0.0, hi=length_m),
                         c.number("to_m", lo=0.0, hi=length_m))
        if where.to_m <= where.from_m:
            raise c.fail("to_m", "must be above from_m")
    c.done()
    return where


def _extra_line(t: _Table, length_m: float) -> ExtraLine:
    line = ExtraLine(_where(t, length_m), PATTERNS[t.text("pattern", "bands", tuple(PATTERNS))],
                     t.number("width_m", 0.04, lo=0.005, hi=0.3))
    t.done()
    return line


def _clutter(t: _Table, length_m: float) -> Clutter:
    c = Clutter(_where(t, length_m), t.number("width_m", 0.03, lo=0.005, hi=0.3),
                t.number("shade", 0.35, lo=0.0, hi=1.0), t.number("soft_m", 0.0, lo=0.0, hi=0.1))
    t.done()
    return c


def _cloud(t: _Table) -> Cloud:
    c = Cloud(t.number("start_m"), t.number("end_m"), t.number("lasts_s", 0.0, lo=0.0))
    if c.end_m <= c.start_m:
        raise t.fail("end_m", "must be above start_m")
    t.done()
    return c


def parse_world(data: dict, file: str, name: str) -> World:
    """A :class:`World` from a world file's parsed TOML (``name``: the file's stem,
    unless the file names itself)."""
    top = _Table(file, "", data)
    bed = top.table("seabed")
    line = top.table("line")
    buried = line.raw("buried", [])
    if not isinstance(buried, list):
        raise line.fail("buried", "expected a list of [from_m, to_m]")
    track = _track(line, DEFAULT_TRACK.start_m, DEFAULT_TRACK)
    length = track.marks()[-1][2]
    world = World(
        top.text("name", name), top.text("description", ""),
        seabed_depth_m=bed.number("depth_m", SURFACE_DEPTH_M, above=0.0),
        slope_deg=bed.number("slope_deg", 0.0, lo=-45.0, hi=45.0),
        texture=_texture(bed),
        clouds=tuple(_cloud(c) for c in top.tables("clouds")),
        track=track,
        buried=tuple(_interval(line, "buried", b, i) for i, b in enumerate(buried)),
        rope_width_m=line.number("rope_width_m", 0.04, lo=0.005, hi=0.3),
        lines=tuple(_extra_line(x, length) for x in top.tables("lines")),
        clutter=tuple(_clutter(x, length) for x in top.tables("clutter")),
    )
    for t in (bed, line, top):
        t.done()
    return world


def load_world(path: str | Path) -> World:
    """The world in the TOML file ``path``; :class:`WorldFileError` (one line) if it
    cannot be read or holds a wrong value."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise WorldFileError(f"{path}: cannot be read ({e.strerror or e})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise WorldFileError(f"{path}: not TOML: {e}") from None
    return parse_world(data, str(path), path.stem)


def builtin_worlds() -> dict[str, World]:
    """The worlds shipped as package data, by name."""
    out = {}
    for f in sorted(resources.files("companion.sim").joinpath("worlds").iterdir(),
                    key=lambda f: f.name):
        if f.name.endswith(".toml"):
            w = parse_world(tomllib.loads(f.read_text()), f"worlds/{f.name}",
                            f.name.removesuffix(".toml"))
            out[w.name] = w
    return out


WORLDS: dict[str, World] = builtin_worlds()


def world_of(spec: str) -> World:
    """A built-in world by name, or a world file (``*.toml``)."""
    if spec.endswith(".toml"):
        return load_world(spec)
    if spec not in WORLDS:
        raise WorldFileError(f"sitl:{spec}: unknown world; known: {', '.join(WORLDS)}, "
                             "or a world file NAME.toml")
    return WORLDS[spec]
