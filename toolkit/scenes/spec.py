"""Scene data: what a room is, as plain JSON-serializable dataclasses (no PyBullet objects).

A :class:`SceneSpec` fully determines a room's geometry and appearance: every furniture piece
and object carries its own list of coloured primitives (``parts``) in world coordinates, so
``toolkit/scenes/world.py`` only has to instantiate them. Coordinates follow docs/design.md:
the floor is the (x, z) plane, y is up, the room spans x in [0, width] and z in [0, length].

A part is a dict: ``{"shape": "box", "center": [x, y, z], "half": [hx, hy, hz], "rgba": [...]}``,
``{"shape": "cylinder", "center": [...], "radius": r, "height": h, "rgba": [...]}`` (axis along
y) or ``{"shape": "sphere", "center": [...], "radius": r, "rgba": [...]}``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass(frozen=True)
class SceneConfig:
    """How rooms are generated; ``dataclasses.asdict(config)`` is stored with every spec."""

    size_scale: float = 1.0
    """Multiplies the room dimensions (clamped so the room's furniture still fits); smoke uses 0.6."""
    max_resample: int = 50
    """Deterministic re-sampling attempts (seed-derived sub-seeds) when a guarantee fails."""
    min_targets: int = 4
    """At least this many target categories per scene (the paper's setting)."""
    check_image_size: int = 64
    """Image size of the generator's own visibility check."""
    check_pixel_margin: float = 1.5
    """The check asks for this many times MIN_TARGET_PIXEL_FRACTION (so larger images pass too)."""
    check_distance_margin: float = 0.05
    """The check asks for the nearest visible pixel within SUCCESS_DISTANCE minus this (m)."""


@dataclass
class Furniture:
    """A furniture piece; ``blocking`` ones occupy their axis-aligned ``footprint``."""

    name: str  # unique in the scene, e.g. "counter_0"
    kind: str  # counter, stove, table, desk, sofa, bed, shelves, nightstand, ...
    footprint: list[float]  # [x0, z0, x1, z1] metres
    height: float  # top height (m)
    yaw: int  # the direction its front faces, degrees (0 = +z, 90 = +x)
    blocking: bool = True
    surfaces: list[list[float]] = field(default_factory=list)  # [x0, z0, x1, z1, y] tops/boards
    parts: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class ObjectInstance:
    """One object of a target category; ``id`` is its value in ``Frame.instance``."""

    id: int
    category: str  # a name from constants.CATEGORIES
    position: list[float]  # (x, y, z): centre of its base, y up
    size: list[float]  # (sx, sy, sz) axis-aligned bounding box extents (m)
    yaw: int  # the direction it faces, degrees, a multiple of 90
    parent: str | None  # the furniture (or object) name it stands on / next to, None for walls
    relation: str  # "on", "in", "beside", "wall", "floor_near", "run_end", "facing"
    blocking: bool  # stands on the floor and blocks the agent
    color: list[float]  # its main colour (rgb in [0, 1])
    parts: list[dict[str, Any]] = field(default_factory=list)

    @property
    def footprint(self) -> list[float]:
        x, _, z = self.position
        return [x - self.size[0] / 2, z - self.size[2] / 2, x + self.size[0] / 2, z + self.size[2] / 2]


@dataclass
class SceneSpec:
    """A generated room. Pure data: ``SceneSpec.from_json(spec.to_json())`` equals ``spec``."""

    room_type: str
    seed: int
    config: dict[str, Any]
    generator_version: str
    attempt: int  # which deterministic re-sample produced it (0 = first try)
    width: float  # x extent (m)
    length: float  # z extent (m)
    wall_height: float
    style: dict[str, Any]  # wall/floor/ceiling rgba, light_direction, ...
    door: dict[str, Any]  # {"wall": "south|east|north|west", "center": [x, z], "width": m}
    furniture: list[Furniture]
    objects: list[ObjectInstance]
    parts: list[dict[str, Any]] = field(default_factory=list)  # walls, floor, ceiling, door

    @property
    def scene_id(self) -> str:
        return f"{self.room_type}_{self.seed:04d}"

    @property
    def categories(self) -> list[str]:
        """The target categories present, in constants.CATEGORIES order."""
        from toolkit.constants import CATEGORIES

        present = {o.category for o in self.objects}
        return [c for c in CATEGORIES if c in present]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SceneSpec:
        d = dict(d)
        d["furniture"] = [Furniture(**f) for f in d["furniture"]]
        d["objects"] = [ObjectInstance(**o) for o in d["objects"]]
        return cls(**d)

    @classmethod
    def from_json(cls, s: str) -> SceneSpec:
        return cls.from_dict(json.loads(s))
