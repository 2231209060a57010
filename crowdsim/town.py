"""The town: roads, start and end, candidate paths and pedestrian landmarks, from a data file.

The default town (``crowdsim/data/town05.json``) is inspired by CARLA's Town05 as used in the
paper: a grid of two-lane roads, one start and one end point, three paths A, B, C and twelve
landmarks. A user can pass their own JSON file with the same layout to :func:`load_town`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crowdsim.geometry import polyline_length

DEFAULT_TOWN = Path(__file__).parent / "data" / "town05.json"

LANDMARK_KINDS = ("commercial", "mall", "residential", "bazaar", "parking")
MIN_SPAWN_POINTS = 10
ENDPOINT_TOLERANCE_M = 5.0


class TownError(ValueError):
    """A town file that cannot be used; the message names the field and the bad value."""


@dataclass(frozen=True)
class Landmark:
    """A place that draws pedestrians.

    spawn_points: f64[K, 2] metres, K >= 10, on the sidewalks of its road; its pedestrians spawn
    at and walk between these points.
    """

    id: int
    name: str
    kind: str
    position: np.ndarray  # f64[2], metres
    max_pedestrians: int
    spawn_points: np.ndarray  # f64[K, 2], metres


@dataclass(frozen=True)
class TownPath:
    """A candidate path: the right-hand lane centre as a waypoint polyline f64[N, 2] (metres)."""

    name: str
    waypoints: np.ndarray
    description: str = ""

    @property
    def length_m(self) -> float:
        return polyline_length(self.waypoints)


@dataclass(frozen=True)
class Town:
    """A validated town. Paths keep file order; landmarks are sorted by id."""

    name: str
    start: np.ndarray  # f64[2], metres
    end: np.ndarray  # f64[2], metres
    lane_width_m: float
    roads: tuple[tuple[np.ndarray, np.ndarray], ...]  # centre-line segments (from, to), metres
    paths: tuple[TownPath, ...]
    landmarks: tuple[Landmark, ...]
    source: str = ""

    @property
    def path_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.paths)

    def path(self, name: str) -> TownPath:
        for p in self.paths:
            if p.name == name:
                return p
        raise TownError(f"path: unknown path {name!r}; this town has {list(self.path_names)}")


def _fail(field: str, value, why: str):
    raise TownError(f"town field {field!r}: {why} (got {value!r})")


def _point(field: str, value) -> np.ndarray:
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        or not all(math.isfinite(v) for v in value)
    ):
        _fail(field, value, "must be a point [x, y] of two finite numbers (metres)")
    return np.asarray(value, dtype=np.float64)


def _require(doc: dict, key: str, where: str = ""):
    if key not in doc:
        _fail(f"{where}{key}", None, "is missing")
    return doc[key]


def _parse_path(name: str, doc, start: np.ndarray, end: np.ndarray) -> TownPath:
    field = f"paths.{name}"
    if not isinstance(doc, dict):
        _fail(field, doc, "must be an object with 'waypoints'")
    raw = _require(doc, "waypoints", field + ".")
    if not isinstance(raw, list) or len(raw) < 2:
        _fail(f"{field}.waypoints", raw, "needs at least two waypoints")
    pts = np.stack([_point(f"{field}.waypoints[{i}]", p) for i, p in enumerate(raw)])
    if polyline_length(pts) <= 0.0:
        _fail(f"{field}.waypoints", raw, "has zero length")
    for label, idx, target in (("first", 0, start), ("last", -1, end)):
        gap = float(np.linalg.norm(pts[idx] - target))
        if gap > ENDPOINT_TOLERANCE_M:
            _fail(
                f"{field}.waypoints",
                pts[idx].tolist(),
                f"{label} waypoint is {gap:.1f} m from the town's "
                f"{'start' if idx == 0 else 'end'}; at most {ENDPOINT_TOLERANCE_M} m allowed",
            )
    return TownPath(name=name, waypoints=pts, description=str(doc.get("description", "")))


def _parse_landmark(i: int, doc, max_spawn_distance: float) -> Landmark:
    field = f"landmarks[{i}]"
    if not isinstance(doc, dict):
        _fail(field, doc, "must be an object")
    lid = _require(doc, "id", field + ".")
    if not isinstance(lid, int) or isinstance(lid, bool) or lid < 0:
        _fail(f"{field}.id", lid, "must be a non-negative integer")
    kind = doc.get("kind")
    if kind not in LANDMARK_KINDS:
        _fail(f"{field}.kind", kind, f"must be one of {list(LANDMARK_KINDS)}")
    position = _point(f"{field}.position", _require(doc, "position", field + "."))
    maxp = _require(doc, "max_pedestrians", field + ".")
    if not isinstance(maxp, int) or isinstance(maxp, bool) or maxp < 0:
        _fail(f"{field}.max_pedestrians", maxp, "must be a non-negative integer")
    raw = _require(doc, "spawn_points", field + ".")
    if not isinstance(raw, list) or len(raw) < MIN_SPAWN_POINTS:
        n = len(raw) if isinstance(raw, list) else raw
        _fail(f"{field}.spawn_points", n, f"needs at least {MIN_SPAWN_POINTS} points")
    pts = np.stack([_point(f"{field}.spawn_points[{j}]", p) for j, p in enumerate(raw)])
    dist = np.linalg.norm(pts - position, axis=1)
    far = int(np.argmax(dist))
    if dist[far] > max_spawn_distance:
        _fail(
            f"{field}.spawn_points[{far}]",
            pts[far].tolist(),
            f"lies {dist[far]:.1f} m from the landmark's position; at most "
            f"max_spawn_distance_m = {max_spawn_distance} m allowed",
        )
    return Landmark(
        id=lid,
        name=str(doc.get("name", f"landmark {lid}")),
        kind=kind,
        position=position,
        max_pedestrians=maxp,
        spawn_points=pts,
    )


def parse_town(doc, source: str = "<dict>") -> Town:
    """Validate a town document (the parsed JSON) and build a :class:`Town`."""
    if not isinstance(doc, dict):
        _fail("<root>", type(doc).__name__, "must be a JSON object")
    start = _point("start", _require(doc, "start"))
    end = _point("end", _require(doc, "end"))
    lane_width = doc.get("lane_width_m", 3.5)
    if not isinstance(lane_width, (int, float)) or not lane_width > 0:
        _fail("lane_width_m", lane_width, "must be a positive number")
    max_spawn = doc.get("max_spawn_distance_m", 40.0)
    if not isinstance(max_spawn, (int, float)) or not max_spawn > 0:
        _fail("max_spawn_distance_m", max_spawn, "must be a positive number")

    paths_doc = _require(doc, "paths")
    if not isinstance(paths_doc, dict) or not paths_doc:
        _fail("paths", paths_doc, "must be a non-empty object of named paths")
    paths = tuple(_parse_path(str(k), v, start, end) for k, v in paths_doc.items())

    lms_doc = _require(doc, "landmarks")
    if not isinstance(lms_doc, list) or not lms_doc:
        _fail("landmarks", lms_doc, "must be a non-empty list")
    landmarks = [_parse_landmark(i, d, float(max_spawn)) for i, d in enumerate(lms_doc)]
    ids = [lm.id for lm in landmarks]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        _fail("landmarks[].id", dup[0], "is used by more than one landmark")

    roads = []
    for i, r in enumerate(doc.get("roads", [])):
        if not isinstance(r, dict):
            _fail(f"roads[{i}]", r, "must be an object with 'from' and 'to'")
        roads.append(
            (_point(f"roads[{i}].from", r.get("from")), _point(f"roads[{i}].to", r.get("to")))
        )
    return Town(
        name=str(doc.get("name", "town")),
        start=start,
        end=end,
        lane_width_m=float(lane_width),
        roads=tuple(roads),
        paths=paths,
        landmarks=tuple(sorted(landmarks, key=lambda lm: lm.id)),
        source=source,
    )


def load_town(path: str | Path | None = None) -> Town:
    """Load and validate a town JSON file (the shipped default when `path` is None)."""
    file = Path(path) if path is not None else DEFAULT_TOWN
    try:
        text = file.read_text()
    except OSError as e:
        raise TownError(f"town file {str(file)!r}: cannot be read ({e.strerror})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise TownError(f"town file {str(file)!r}: not valid JSON ({e})") from None
    return parse_town(doc, source=str(file))
