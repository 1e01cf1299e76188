"""Scene files: the simulated room, its objects and regions, the robot's start and the tasks.

A scene is YAML or JSON (``docs/sim.md`` lists every field with its default
and unit). :func:`load_scene` takes a path, or the name of a shipped scene
(``basic`` → ``services/sim/scenes/basic.yaml``), and either returns a
:class:`Scene` or raises :class:`SceneError` with one line,
``"{file}: {field}: {problem}"``, where ``field`` is a path into the
document such as ``objects[2].size``. Refused at load: an unknown field
anywhere, a missing required field, a wrong type, a non-finite number, a
size that is not positive, a room that is not a simple counter-clockwise
polygon, an object whose footprint leaves the room or reaches above the
ceiling, two objects that overlap at the same heights, a start pose whose
footprint circle overlaps a wall or an object, a target outside the room or
inside an object, and a label that is not an LVIS v1 name.

No file can make loading slow or deep: a scene is at most
:data:`MAX_SCENE_BYTES`, with at most :data:`MAX_OBJECTS` objects (and
:data:`MAX_ITEMS` regions or tasks, :data:`MAX_CORNERS` corners a polygon),
nested at most :data:`MAX_DEPTH` levels (checked before JSON is parsed and
while YAML is composed, so a deep document never recurses); YAML anchors
and aliases are refused (a "billion laughs" of aliases is a few hundred
bytes), and so is a mapping key that is not a plain value (``? [1, 2]``).
A message quotes a value of the file at most :data:`QUOTE_CHARS` long.

Labels are LVIS names the way LVIS writes them (``microwave_oven``,
``monitor_(computer_equipment)``); each object also keeps the detector
vocabulary's exact spelling (``vocab_name``, from
:func:`services.detic.vocabulary.lvis_v1`), because a detector stand-in has to
emit what the real detector would.

An object with ``elevation`` > 0 stands on a *support* of its own footprint
from the floor up to its bottom (a counter under a microwave oven), drawn in
a neutral colour, unless ``support: false`` says it rests on another object
(a TV on a table). Supports, like objects, block the laser and the robot.

Pure: numpy and PyYAML, no bus.
"""

from __future__ import annotations

import difflib
import functools
import json
import math
import re
import reprlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import yaml

from services.sim import geometry as geo

SCENES_DIR = Path(__file__).resolve().parent / "scenes"
SCENE_SUFFIXES = (".yaml", ".yml", ".json")

#: Defaults (docs/sim.md explains each).
DEFAULT_WALL_HEIGHT_M = 2.4
DEFAULT_ROBOT_RADIUS_M = 0.3  # the Fetch base is a disc of about 0.56 m; 0.3 leaves a little margin
#: The Insta360 Air on top of a Fetch with its torso down (the robot is 1.10 m tall then); the paper gives no figure.
DEFAULT_CAMERA_HEIGHT_M = 1.2
DEFAULT_SUCCESS_RADIUS_M = 0.5
DEFAULT_OBJECT_COLOR = (160, 160, 160)
SUPPORT_COLOR = (178, 172, 162)  # a neutral counter/plinth colour, deliberately unlike any object's
DEFAULT_WALL_COLOR = (212, 206, 196)
DEFAULT_FLOOR_COLOR = (128, 116, 100)
DEFAULT_CEILING_COLOR = (238, 238, 236)
#: Region floor colours when a region gives none, in order of appearance.
REGION_PALETTE = ((206, 196, 160), (150, 170, 150), (170, 150, 170), (150, 160, 185), (190, 160, 140))

#: The largest scene file (bytes): the shipped ones are 3 kB; PyYAML reads about 100 kB/s.
MAX_SCENE_BYTES = 64 * 1024
#: Most objects in a scene: the overlap check is quadratic (100 objects load in under a second).
MAX_OBJECTS = 100
#: Most regions, and most tasks, in a scene.
MAX_ITEMS = 100
#: Most corners of the room's or a region's polygon.
MAX_CORNERS = 100
#: Deepest nesting of lists and mappings (a scene needs 5: regions[i].polygon[j][k]).
MAX_DEPTH = 16
#: Longest quotation of a file's value in a message.
QUOTE_CHARS = 40

Color = tuple[int, int, int]


class SceneError(ValueError):
    """A scene that cannot be used; the message is one line: ``file: field: problem``."""


@dataclass(frozen=True, eq=False)
class SceneObject:
    """A box standing in the room; every object is also an obstacle."""

    #: The scene's label, an LVIS name with underscores (``microwave_oven``).
    label: str
    #: The detector vocabulary's exact name for it (``microwave oven``).
    vocab_name: str
    #: Footprint centre (m, world frame).
    center: tuple[float, float]
    #: Full lengths (m): dx, dy along the object's own axes, dz its height.
    size: tuple[float, float, float]
    #: Rotation of the footprint (rad, counter-clockwise).
    yaw: float
    #: Height of its bottom above the floor (m).
    elevation: float
    #: Its colour, RGB 0–255.
    color: Color
    #: Whether a support of its footprint fills the space below it (only meaningful when elevated).
    support: bool

    @cached_property
    def footprint(self) -> np.ndarray:
        """The footprint's corners ``(4, 2)``, counter-clockwise."""
        return geo.box_corners(self.center, self.size[:2], self.yaw)

    @property
    def top_m(self) -> float:
        return self.elevation + self.size[2]

    @property
    def has_support(self) -> bool:
        return self.support and self.elevation > 0.0


@dataclass(frozen=True, eq=False)
class Region:
    """A named floor area (``kitchen``) that the camera sees in the region's colour."""

    name: str
    #: Corners ``(N, 2)`` (m), read-only; either orientation.
    polygon: np.ndarray
    color: Color

    def contains(self, x: float, y: float) -> bool:
        return bool(geo.points_in_polygon(np.array([[x, y]]), self.polygon)[0])


@dataclass(frozen=True)
class RobotStart:
    """Where the robot starts, and its body."""

    x: float
    y: float
    #: Heading (rad, counter-clockwise from the world x axis).
    yaw: float = 0.0
    #: Footprint circle (m).
    radius: float = DEFAULT_ROBOT_RADIUS_M
    #: Height of the panorama camera's optical centre above the floor (m).
    camera_height_m: float = DEFAULT_CAMERA_HEIGHT_M


@dataclass(frozen=True)
class Task:
    """One instruction and where it should bring the robot."""

    instruction: str
    target: tuple[float, float]
    #: Success when the robot's centre ends within this distance of ``target`` (m).
    success_radius: float = DEFAULT_SUCCESS_RADIUS_M


@dataclass(frozen=True, eq=False)
class Solid:
    """A box the renderer, the laser and the collision check see: an object, or the support under one."""

    #: ``"object"`` or ``"support"``.
    kind: str
    #: Index of the object in :attr:`Scene.objects` (the one it carries, for a support).
    object_index: int
    center: tuple[float, float]
    #: Half lengths along the box's own axes (m).
    half_size: tuple[float, float]
    yaw: float
    #: Vertical extent (m above the floor).
    z0: float
    z1: float
    color: Color
    corners: np.ndarray


@dataclass(frozen=True)
class Obstacle:
    """What the robot touched (or is nearest to): a wall, an object, or the support under one."""

    #: ``"wall"``, ``"object"`` or ``"support"``.
    kind: str
    #: For a wall, the room edge from corner ``index`` to ``index + 1``; otherwise the object's index.
    index: int
    #: The object's scene label; for a wall, its corners (``room[2]-room[3]``).
    label: str = ""

    def describe(self) -> str:
        if self.kind == "wall":
            return f"the wall {self.label}"
        if self.kind == "support":
            return f"the support under objects[{self.index}] ({self.label})"
        return f"objects[{self.index}] ({self.label})"


@dataclass(frozen=True, eq=False)
class Scene:
    """A validated scene (see the module docstring); compare scenes by identity."""

    name: str
    #: The walls' polygon ``(N, 2)`` (m), counter-clockwise, read-only.
    room: np.ndarray
    wall_height_m: float
    objects: tuple[SceneObject, ...]
    regions: tuple[Region, ...]
    robot: RobotStart
    tasks: tuple[Task, ...]
    #: The tasks are one run, in order (the paper's advanced experiment), not one run each from the start.
    sequence: bool = False
    wall_color: Color = DEFAULT_WALL_COLOR
    floor_color: Color = DEFAULT_FLOOR_COLOR
    ceiling_color: Color = DEFAULT_CEILING_COLOR
    #: Where it was loaded from (for messages).
    source: str = field(default="", compare=False)

    @cached_property
    def wall_segments(self) -> np.ndarray:
        """The room's edges ``(N, 2, 2)``; edge i joins corner i to corner i + 1."""
        return _readonly(geo.polygon_edges(self.room))

    @cached_property
    def solids(self) -> tuple[Solid, ...]:
        """Every object, then every support, as boxes."""
        out = []
        for i, o in enumerate(self.objects):
            half = (0.5 * o.size[0], 0.5 * o.size[1])
            out.append(Solid("object", i, o.center, half, o.yaw, o.elevation, o.top_m, o.color, o.footprint))
        for i, o in enumerate(self.objects):
            if o.has_support:
                half = (0.5 * o.size[0], 0.5 * o.size[1])
                out.append(Solid("support", i, o.center, half, o.yaw, 0.0, o.elevation, SUPPORT_COLOR, o.footprint))
        return tuple(out)

    @cached_property
    def _solid_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.solids
        centers = np.array([x.center for x in s], dtype=np.float64).reshape(-1, 2)
        halves = np.array([x.half_size for x in s], dtype=np.float64).reshape(-1, 2)
        yaws = np.array([x.yaw for x in s], dtype=np.float64).reshape(-1)
        return centers, halves, yaws

    @cached_property
    def obstacle_segments(self) -> np.ndarray:
        """Walls and every solid's footprint edges ``(S, 2, 2)``: what the laser sees in its plane."""
        parts = [self.wall_segments] + [geo.polygon_edges(s.corners) for s in self.solids]
        return _readonly(np.concatenate(parts, axis=0))

    def clearance(self, x: float, y: float) -> tuple[float, Obstacle]:
        """Distance (m) from the point to the nearest wall or solid, and which it is.

        Negative when the point is outside the room or inside a footprint. A
        robot of radius r at (x, y) touches something when this is below r.
        """
        p = np.array([[x, y]], dtype=np.float64)
        walls = geo.point_segment_distances(p, self.wall_segments)[0]
        w = int(np.argmin(walls))
        best = float(walls[w]) if geo.points_in_polygon(p, self.room, self.wall_segments)[0] else -float(walls[w])
        what = Obstacle("wall", w, f"room[{w}]-room[{(w + 1) % len(self.room)}]")
        if self.solids:
            centers, halves, yaws = self._solid_arrays
            d = geo.box_signed_distances(p, centers, halves, yaws)[0]
            k = int(np.argmin(d))
            if d[k] < best:
                s = self.solids[k]
                best, what = float(d[k]), Obstacle(s.kind, s.object_index, self.objects[s.object_index].label)
        return best, what

    def region_at(self, x: float, y: float) -> str:
        """The name of the first region containing the point, or ``""``."""
        for r in self.regions:
            if r.contains(x, y):
                return r.name
        return ""

    def inside_room(self, x: float, y: float) -> bool:
        return bool(geo.points_in_or_on_polygon(np.array([[x, y]]), self.room)[0])


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


# ---------------------------------------------------------------------------
# Loading


def shipped_scenes() -> list[str]:
    """Names of the scenes that ship in ``services/sim/scenes``."""
    return sorted(p.stem for p in SCENES_DIR.iterdir() if p.suffix in SCENE_SUFFIXES)


def resolve_scene_path(path_or_name: str | Path) -> Path:
    """A path to a file, or a shipped scene's name → its file; raises SceneError for neither."""
    text = str(path_or_name)
    path = Path(text).expanduser()
    looks_like_path = isinstance(path_or_name, Path) or "/" in text or "\\" in text or path.suffix in SCENE_SUFFIXES
    if looks_like_path or path.is_file():
        return path
    for suffix in SCENE_SUFFIXES:
        candidate = SCENES_DIR / f"{text}{suffix}"
        if candidate.is_file():
            return candidate
    raise SceneError(f"{text}: scene: no such file and no shipped scene of that name (shipped: {', '.join(shipped_scenes())})")


def load_scene(path_or_name: str | Path) -> Scene:
    """Read and validate a scene file (YAML or JSON), or a shipped scene by name."""
    path = resolve_scene_path(path_or_name)
    file = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_SCENE_BYTES + 1)  # bounded: a huge file (or /dev/zero) is never read whole
        if len(raw) > MAX_SCENE_BYTES:
            raise SceneError(_too_large(file))
        text = raw.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{file}: scene: cannot read it ({_cut(_one_line(str(exc)), 120)})") from None
    return parse_scene(text, file, default_name=path.stem, json_format=path.suffix == ".json")


def _too_large(file: str) -> str:
    return f"{file}: scene: larger than {MAX_SCENE_BYTES // 1024} KiB, the most a scene may be"


def parse_scene(text: str, file: str, *, default_name: str = "scene", json_format: bool = False) -> Scene:
    """Validate a scene document given as text; ``file`` is what messages name."""
    if len(text) > MAX_SCENE_BYTES or len(text.encode("utf-8", "surrogatepass")) > MAX_SCENE_BYTES:
        raise SceneError(_too_large(file))
    data = _parse_json(text, file) if json_format else _parse_yaml(text, file)
    return _build(_Reader(file), data, default_name, file)


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _cut(text: str, most: int = QUOTE_CHARS) -> str:
    return text if len(text) <= most else text[: most - 1] + "…"


_QUOTE = reprlib.Repr()
_QUOTE.maxlevel, _QUOTE.maxstring, _QUOTE.maxother = 1, QUOTE_CHARS, QUOTE_CHARS
_QUOTE.maxlist = _QUOTE.maxtuple = _QUOTE.maxdict = _QUOTE.maxset = 3


def _quote(value: Any) -> str:
    """``repr(value)`` cut short: a message never grows with the file (nor expands what it holds)."""
    return _cut(_QUOTE.repr(value))


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader for scenes: refuses repeated keys (PyYAML keeps the last silently), keys that are not plain
    values, anchors and aliases, and nesting deeper than MAX_DEPTH; reads ``1e-3`` as a number.

    The depth is counted as the document is composed, one node at a time, so a
    document nested 100 000 deep is refused at its 17th level: it never recurses.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):  # type: ignore[no-untyped-def, override]
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise yaml.composer.ComposerError(
                None, None, "anchors and aliases (&name, *name) are not allowed in a scene", event.start_mark
            )
        if self._depth >= MAX_DEPTH:
            raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_DEPTH} levels", event.start_mark)
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):  # type: ignore[override]
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            line = key_node.start_mark.line + 1
            try:
                hash(key)
            except TypeError:  # `? [1, 2]`: a list (or a mapping) as a key
                raise yaml.constructor.ConstructorError(
                    None, None, f"a key must be a plain value, not a {type(key).__name__}", key_node.start_mark
                ) from None
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"repeated key {_quote(key)} (line {line})", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


# YAML 1.1 wants a dot in a float ("1.0e-3"); people write 1e-3, so read it as the number it is.
_UniqueKeyLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9]+(?:\.[0-9]*)?[eE][-+]?[0-9]+$"), list("-+0123456789")
)


def _parse_yaml(text: str, file: str) -> Any:
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise SceneError(f"{file}: scene: not valid YAML{where} ({_cut(_one_line(str(problem)), 160)})") from None
    except ValueError as exc:  # an integer of more than 4300 digits
        raise SceneError(f"{file}: scene: not valid YAML ({_cut(_one_line(str(exc)), 160)})") from None


def _json_depth_problem(text: str) -> str | None:
    """Whether ``text`` nests deeper than MAX_DEPTH, read before parsing (json.loads recurses once per level).

    One pass, brackets inside strings skipped; a document that is not JSON
    is left to json.loads to report.
    """
    depth, in_string, escaped = 0, False, False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                return f"nested deeper than {MAX_DEPTH} levels"
        elif ch in "]}":
            depth -= 1
    return None


def _parse_json(text: str, file: str) -> Any:
    def unique(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                raise ValueError(f"repeated key {_quote(k)}")
            out[k] = v
        return out

    deep = _json_depth_problem(text)
    if deep:
        raise SceneError(f"{file}: scene: not valid JSON ({deep})")
    try:
        return json.loads(text, object_pairs_hook=unique)
    except (ValueError, RecursionError) as exc:
        raise SceneError(f"{file}: scene: not valid JSON ({_cut(_one_line(str(exc)), 160)})") from None


class _Reader:
    """Type checks that name the file and the field path in their one-line error."""

    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, field_path: str, problem: str) -> NoReturn:
        raise SceneError(f"{self.file}: {_cut(field_path, 120)}: {_cut(problem, 300)}")

    @staticmethod
    def _show(value: Any) -> str:
        """The kind of a wrong value, and the value itself when it is short (never a container's whole repr)."""
        kind = "boolean" if isinstance(value, bool) else "null" if value is None else type(value).__name__
        if isinstance(value, (dict, list, tuple, set)):
            return kind
        text = _QUOTE.repr(value)
        return kind if len(text) > QUOTE_CHARS else f"{kind} {text}"

    def mapping(self, value: Any, path: str, required: tuple[str, ...], optional: tuple[str, ...]) -> dict:
        if not isinstance(value, dict):
            self.fail(path or "scene", f"expected a mapping, got {self._show(value)}")
        allowed = required + optional
        for key in value:
            if key not in allowed:
                self.fail(_join(path, _cut(str(key))), f"unknown field (expected one of: {', '.join(allowed)})")
        for key in required:
            if key not in value:
                self.fail(_join(path, key), "missing (required)")
        return value

    def number(self, value: Any, path: str, *, positive: bool = False, min_value: float | None = None) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(path, f"expected a number, got {self._show(value)}")
        try:
            x = float(value)
        except OverflowError:  # an integer beyond any float
            self.fail(path, "must be finite, got an integer beyond 1e308")
        if not math.isfinite(x):
            self.fail(path, f"must be finite, got {x}")
        if positive and x <= 0.0:
            self.fail(path, f"must be positive, got {x:g}")
        if min_value is not None and x < min_value:
            self.fail(path, f"must be at least {min_value:g}, got {x:g}")
        return x

    def numbers(self, value: Any, path: str, n: int, *, positive: bool = False) -> tuple[float, ...]:
        if not isinstance(value, (list, tuple)):
            self.fail(path, f"expected a list of {n} numbers, got {self._show(value)}")
        if len(value) != n:
            self.fail(path, f"expected {n} numbers, got {len(value)}")
        return tuple(self.number(v, f"{path}[{i}]", positive=positive) for i, v in enumerate(value))

    def polygon(self, value: Any, path: str) -> np.ndarray:
        if not isinstance(value, (list, tuple)):
            self.fail(path, f"expected a list of [x, y] corners, got {self._show(value)}")
        if len(value) < 3:
            self.fail(path, f"needs at least 3 corners, got {len(value)}")
        if len(value) > MAX_CORNERS:
            self.fail(path, f"{len(value)} corners; a polygon has at most {MAX_CORNERS}")
        pts = np.array([self.numbers(p, f"{path}[{i}]", 2) for i, p in enumerate(value)], dtype=np.float64)
        problem = geo.polygon_problem(pts)
        if problem:
            self.fail(path, f"not a simple polygon: {problem}")
        return pts

    def string(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            self.fail(path, f"expected a string, got {self._show(value)}")
        if not value.strip():
            self.fail(path, "must not be empty")
        return value.strip()

    def boolean(self, value: Any, path: str) -> bool:
        if not isinstance(value, bool):
            self.fail(path, f"expected true or false, got {self._show(value)}")
        return value

    def color(self, value: Any, path: str) -> Color:
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            self.fail(path, f"expected [r, g, b], got {self._show(value)}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 255:
                self.fail(f"{path}[{i}]", f"expected an integer in [0, 255], got {self._show(v)}")
            out.append(int(v))
        return (out[0], out[1], out[2])

    def items(self, value: Any, path: str, most: int = MAX_ITEMS) -> list:
        if value is None:
            return []
        if not isinstance(value, (list, tuple)):
            self.fail(path, f"expected a list, got {self._show(value)}")
        if len(value) > most:
            self.fail(path, f"{len(value)} entries; a scene has at most {most}")
        return list(value)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


SCENE_FIELDS_REQUIRED = ("room", "robot")
SCENE_FIELDS_OPTIONAL = (
    "name", "wall_height_m", "objects", "regions", "tasks", "sequence", "wall_color", "floor_color", "ceiling_color",
)  # fmt: skip
OBJECT_REQUIRED = ("label", "center", "size")
OBJECT_OPTIONAL = ("yaw", "elevation", "color", "support")
REGION_REQUIRED = ("name", "polygon")
REGION_OPTIONAL = ("color",)
ROBOT_REQUIRED = ("x", "y")
ROBOT_OPTIONAL = ("yaw", "radius", "camera_height_m")
TASK_REQUIRED = ("instruction", "target")
TASK_OPTIONAL = ("success_radius",)


@functools.lru_cache(maxsize=1)
def _lvis_lookup() -> tuple[dict[str, str], tuple[str, ...]]:
    """Scene label (spaces for underscores) → the vocabulary's exact name, and every accepted spelling."""
    from services.detic.vocabulary import lvis_v1  # the detector's list, so the two can never disagree

    exact: dict[str, str] = {}
    prefix: dict[str, str] = {}
    for name in lvis_v1().names:
        exact[name] = name
        close = name.find(")")
        if 0 <= close < len(name) - 1:  # "monitor (computer equipment) computer monitor": the sense alone too
            prefix.setdefault(name[: close + 1], name)
    lookup = {**prefix, **exact}  # an exact name wins over a shortened one
    return lookup, tuple(k.replace(" ", "_") for k in lookup)


def vocab_name(label: str) -> str | None:
    """The LVIS vocabulary name a scene label stands for, or None when it stands for none."""
    lookup, _ = _lvis_lookup()
    return lookup.get(label.replace("_", " "))


def _label(reader: _Reader, value: Any, path: str) -> tuple[str, str]:
    label = reader.string(value, path)
    name = vocab_name(label)
    if name is None:
        _, spellings = _lvis_lookup()
        close = difflib.get_close_matches(label.replace(" ", "_"), spellings, n=3, cutoff=0.6) if len(label) <= 64 else []
        hint = f" (close: {', '.join(close)})" if close else ""
        reader.fail(path, f"{_quote(label)} is not an LVIS v1 name{hint}")
    return label, name


def _build(r: _Reader, data: Any, default_name: str, file: str) -> Scene:
    doc = r.mapping(data, "", SCENE_FIELDS_REQUIRED, SCENE_FIELDS_OPTIONAL)
    name = r.string(doc["name"], "name") if "name" in doc else default_name
    wall_height = r.number(doc.get("wall_height_m", DEFAULT_WALL_HEIGHT_M), "wall_height_m", positive=True)
    room = r.polygon(doc["room"], "room")
    area = geo.signed_area(room)
    if area < 0:
        r.fail("room", f"corners run clockwise (signed area {area:.3f} m²); list them counter-clockwise")
    colors = {k: r.color(doc[k], k) for k in ("wall_color", "floor_color", "ceiling_color") if k in doc}

    objects = [_object(r, o, f"objects[{i}]") for i, o in enumerate(r.items(doc.get("objects"), "objects", MAX_OBJECTS))]
    for i, o in enumerate(objects):
        path = f"objects[{i}]"
        ok, why = geo.polygon_inside(o.footprint, room)
        if not ok:
            r.fail(path, f"footprint leaves the room: {why}")
        if o.top_m > wall_height + 1e-9:
            r.fail(f"{path}.size", f"its top at {o.top_m:g} m is above the ceiling (wall_height_m {wall_height:g})")
    for i, a in enumerate(objects):
        for j in range(i):
            b = objects[j]
            a_lo, b_lo = (0.0 if a.has_support else a.elevation), (0.0 if b.has_support else b.elevation)
            heights_meet = min(a.top_m, b.top_m) - max(a_lo, b_lo) > 1e-9
            if heights_meet and geo.convex_polygons_overlap(a.footprint, b.footprint):
                r.fail(f"objects[{i}]", f"overlaps objects[{j}] ({b.label}) at the same heights")

    regions = []
    for i, item in enumerate(r.items(doc.get("regions"), "regions")):
        path = f"regions[{i}]"
        m = r.mapping(item, path, REGION_REQUIRED, REGION_OPTIONAL)
        rname = r.string(m["name"], f"{path}.name")
        for k, prev in enumerate(regions):
            if prev.name == rname:
                r.fail(f"{path}.name", f"{_quote(rname)} repeats regions[{k}]")
        poly = r.polygon(m["polygon"], f"{path}.polygon")
        color = r.color(m["color"], f"{path}.color") if "color" in m else REGION_PALETTE[i % len(REGION_PALETTE)]
        regions.append(Region(rname, _readonly(poly), color))

    rm = r.mapping(doc["robot"], "robot", ROBOT_REQUIRED, ROBOT_OPTIONAL)
    robot = RobotStart(
        x=r.number(rm["x"], "robot.x"),
        y=r.number(rm["y"], "robot.y"),
        yaw=r.number(rm.get("yaw", 0.0), "robot.yaw"),
        radius=r.number(rm.get("radius", DEFAULT_ROBOT_RADIUS_M), "robot.radius", positive=True),
        camera_height_m=r.number(rm.get("camera_height_m", DEFAULT_CAMERA_HEIGHT_M), "robot.camera_height_m", positive=True),
    )
    if robot.camera_height_m >= wall_height:
        r.fail("robot.camera_height_m", f"{robot.camera_height_m:g} m is not below the ceiling ({wall_height:g} m)")

    tasks = []
    for i, item in enumerate(r.items(doc.get("tasks"), "tasks")):
        path = f"tasks[{i}]"
        m = r.mapping(item, path, TASK_REQUIRED, TASK_OPTIONAL)
        target = r.numbers(m["target"], f"{path}.target", 2)
        radius = r.number(m.get("success_radius", DEFAULT_SUCCESS_RADIUS_M), f"{path}.success_radius", positive=True)
        tasks.append(Task(r.string(m["instruction"], f"{path}.instruction"), (target[0], target[1]), radius))

    scene = Scene(
        name=name,
        room=_readonly(room),
        wall_height_m=wall_height,
        objects=tuple(objects),
        regions=tuple(regions),
        robot=robot,
        tasks=tuple(tasks),
        sequence=r.boolean(doc["sequence"], "sequence") if "sequence" in doc else False,
        source=file,
        **colors,
    )

    if not scene.inside_room(robot.x, robot.y):
        r.fail("robot", f"start ({robot.x:g}, {robot.y:g}) is outside the room")
    gap, what = scene.clearance(robot.x, robot.y)
    if gap < robot.radius:
        r.fail("robot", f"start circle (radius {robot.radius:g} m) overlaps {what.describe()} (centre {gap:.3f} m from it)")
    for i, t in enumerate(tasks):
        x, y = t.target
        if not scene.inside_room(x, y):
            r.fail(f"tasks[{i}].target", f"({x:g}, {y:g}) is outside the room")
        gap, what = scene.clearance(x, y)
        if gap < 0 and what.kind != "wall":
            r.fail(f"tasks[{i}].target", f"({x:g}, {y:g}) is inside {what.describe()}")
    return scene


def _object(r: _Reader, item: Any, path: str) -> SceneObject:
    m = r.mapping(item, path, OBJECT_REQUIRED, OBJECT_OPTIONAL)
    label, name = _label(r, m["label"], f"{path}.label")
    center = r.numbers(m["center"], f"{path}.center", 2)
    size = r.numbers(m["size"], f"{path}.size", 3, positive=True)
    return SceneObject(
        label=label,
        vocab_name=name,
        center=(center[0], center[1]),
        size=(size[0], size[1], size[2]),
        yaw=r.number(m.get("yaw", 0.0), f"{path}.yaw"),
        elevation=r.number(m.get("elevation", 0.0), f"{path}.elevation", min_value=0.0),
        color=r.color(m["color"], f"{path}.color") if "color" in m else DEFAULT_OBJECT_COLOR,
        support=r.boolean(m.get("support", True), f"{path}.support"),
    )
