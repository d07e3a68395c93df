"""``generate_scene(room_type, seed, config) -> SceneSpec``: seeded procedural rooms.

Per room type a small layout function places the furniture against walls (away from the
door); the objects then follow the data table in ``toolkit/scenes/rules.py``. The generator
checks its own guarantees and re-samples (sub-seeds derived from the seed) until they hold:

1. the free floor on the 0.25 m grid (agent radius 0.2 m) is one 4-connected region;
2. every object is visible from some free grid pose (8 rotations, horizon 0 or 30) with at
   least ``check_pixel_margin`` x MIN_TARGET_PIXEL_FRACTION of the pixels and its nearest
   visible pixel within SUCCESS_DISTANCE - ``check_distance_margin`` (objects that fail are
   dropped);
3. at least ``min_targets`` categories are present.

Randomness comes only from ``numpy.random.Generator`` seeded by a SHA-256 of
(room type, seed, attempt): the same inputs give the same spec on every machine.
"""

from __future__ import annotations

import hashlib
import math
from collections import deque
from dataclasses import asdict

import numpy as np

from toolkit.constants import (
    AGENT_RADIUS,
    GRID_SIZE,
    MIN_TARGET_PIXEL_FRACTION,
    ROOM_TYPES,
    ROTATIONS,
    SUCCESS_DISTANCE,
)
from toolkit.errors import CrgnavError
from toolkit.scenes.appearance import (
    CATEGORY_BUILDERS,
    COUNTER_TOPS,
    FURNITURE_COLORS,
    Parts,
    build_furniture,
    jitter,
    mix,
    r4,
    shade,
    shelf_boards,
)
from toolkit.scenes.rules import RULES
from toolkit.scenes.spec import Furniture, ObjectInstance, SceneConfig, SceneSpec

GENERATOR_VERSION = "1.1"  # 1.1: tiled boxes, no NaN depth from TinyRenderer
WALL_HEIGHT = 2.6
WALLS = ("south", "east", "north", "west")  # z=0, x=W, z=L, x=0
WALL_YAW = {"south": 0, "east": 270, "north": 180, "west": 90}  # facing into the room
# Room extents before size_scale: (min, max) per axis, and the floor they never go below.
ROOM_SIZES = {
    "kitchen": ((3.25, 4.75), 2.6),
    "living_room": ((4.5, 7.0), 3.6),
    "bedroom": ((3.5, 5.5), 3.2),
    "bathroom": ((2.25, 3.25), 2.1),
}


class _Retry(Exception):
    """This attempt violates a guarantee: re-sample."""


def _rng(room_type: str, seed: int, attempt: int) -> np.random.Generator:
    digest = hashlib.sha256(f"crgnav-scene|{room_type}|{seed}|{attempt}".encode()).digest()
    return np.random.Generator(np.random.PCG64(int.from_bytes(digest[:16], "little")))


def _overlap(a, b, gap: float = 0.0) -> bool:
    return a[0] < b[2] + gap and b[0] < a[2] + gap and a[1] < b[3] + gap and b[1] < a[3] + gap


# ---------------------------------------------------------------- free space


def _blocking_rects(spec: SceneSpec) -> np.ndarray:
    rects = [f.footprint for f in spec.furniture if f.blocking]
    rects += [o.footprint for o in spec.objects if o.blocking]
    return np.asarray(rects, dtype=np.float64).reshape(-1, 4)


def grid_axes(spec: SceneSpec) -> tuple[np.ndarray, np.ndarray]:
    """The grid coordinates (multiples of GRID_SIZE) at least AGENT_RADIUS from the walls."""
    def axis(extent: float) -> np.ndarray:
        k = np.arange(1, int(extent / GRID_SIZE) + 1)
        v = k * GRID_SIZE
        return v[(v >= AGENT_RADIUS - 1e-9) & (v <= extent - AGENT_RADIUS + 1e-9)]
    return axis(spec.width), axis(spec.length)


def free_mask(spec: SceneSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xs, zs, mask[ix, iz]): grid cells where an agent of AGENT_RADIUS fits."""
    xs, zs = grid_axes(spec)
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    mask = np.ones(gx.shape, dtype=bool)
    for x0, z0, x1, z1 in _blocking_rects(spec):
        dx = np.maximum(np.maximum(x0 - gx, gx - x1), 0.0)
        dz = np.maximum(np.maximum(z0 - gz, gz - z1), 0.0)
        mask &= dx * dx + dz * dz >= AGENT_RADIUS * AGENT_RADIUS - 1e-12
    return xs, zs, mask


def free_positions(spec: SceneSpec) -> np.ndarray:
    """(P, 2) float (x, z) of the free grid cells, sorted by (x, z)."""
    xs, zs, mask = free_mask(spec)
    ix, iz = np.nonzero(mask)  # row-major: sorted by x then z
    return np.stack([xs[ix], zs[iz]], axis=1).round(4)


def num_components(mask: np.ndarray) -> int:
    """4-connected components of a boolean grid."""
    seen = np.zeros_like(mask)
    count = 0
    for start in zip(*np.nonzero(mask)):
        if seen[start]:
            continue
        count += 1
        seen[start] = True
        queue = deque([start])
        while queue:
            i, j = queue.popleft()
            for a, b in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
                if 0 <= a < mask.shape[0] and 0 <= b < mask.shape[1] and mask[a, b] and not seen[a, b]:
                    seen[a, b] = True
                    queue.append((a, b))
    return count


# ---------------------------------------------------------------- layout


class _Room:
    """Mutable state while one attempt lays out a room."""

    def __init__(self, room_type: str, width: float, length: float, rng: np.random.Generator):
        self.room_type, self.W, self.L, self.rng = room_type, width, length, rng
        self.furniture: list[Furniture] = []
        self.objects: list[ObjectInstance] = []
        self.keepout: list[list[float]] = []
        self.occupied: dict[tuple, list[list[float]]] = {}  # surface key -> used rects
        self.counts: dict[str, int] = {}

    def wall_len(self, wall: str) -> float:
        return self.W if wall in ("south", "north") else self.L

    def wall_rect(self, wall: str, start: float, along: float, depth: float) -> list[float]:
        W, L = self.W, self.L
        if wall == "south":
            return [start, 0.0, start + along, depth]
        if wall == "north":
            return [start, L - depth, start + along, L]
        if wall == "west":
            return [0.0, start, depth, start + along]
        return [W - depth, start, W, start + along]

    def blocking(self) -> list[list[float]]:
        return [f.footprint for f in self.furniture if f.blocking or f.kind == "fridge_slot"] + [
            o.footprint for o in self.objects if o.blocking]

    def fits(self, rect, gap: float = 0.0, keepout: bool = True) -> bool:
        if rect[0] < -1e-9 or rect[1] < -1e-9 or rect[2] > self.W + 1e-9 or rect[3] > self.L + 1e-9:
            return False
        others = self.blocking() + (self.keepout if keepout else [])
        return not any(_overlap(rect, o, gap) for o in others)

    def add(self, kind: str, rect, height: float, yaw: int, blocking: bool = True,
            color=None, top=None) -> Furniture:
        rect = [r4(v) for v in rect]
        n = sum(f.kind == kind for f in self.furniture)
        c = color if color is not None else jitter(FURNITURE_COLORS[kind], self.rng, 0.07)
        cx, cz = (rect[0] + rect[2]) / 2, (rect[1] + rect[3]) / 2
        ex, ez = rect[2] - rect[0], rect[3] - rect[1]
        w, d = (ex, ez) if yaw in (0, 180) else (ez, ex)
        P = Parts(cx, 0.0, cz, yaw)
        build_furniture(kind, P, w, height, d, c, self.rng, top=top)
        surfaces = []
        if kind == "shelves":
            surfaces = [[*_inset(rect, 0.04), y] for y in shelf_boards(height)]
        elif kind == "sofa":
            surfaces = [[*_inset_front(rect, yaw, 0.18, 0.3, 0.15), 0.45]]
        elif kind == "bed":
            surfaces = [[*_inset_front(rect, yaw, 0.1, 0.5, 0.1), 0.55]]
        elif kind not in ("toilet", "bathtub", "fridge_slot"):
            surfaces = [[*_inset(rect, 0.04), r4(height)]]
        f = Furniture(name=f"{kind}_{n}", kind=kind, footprint=rect, height=r4(height), yaw=yaw,
                      blocking=blocking, surfaces=[[r4(v) for v in s] for s in surfaces],
                      parts=P.parts)
        self.furniture.append(f)
        return f

    def place_on_wall(self, kind, wall, along, depth, height, start=None, tries=20, gap=0.0,
                      **kw) -> Furniture | None:
        span = self.wall_len(wall) - along
        if span < 0:
            return None
        for i in range(tries):
            s = start if (start is not None and i == 0) else self.rng.uniform(0, span)
            rect = self.wall_rect(wall, s, along, depth)
            if self.fits(rect, gap):
                return self.add(kind, rect, height, WALL_YAW[wall], **kw)
            if start is not None and tries == 1:
                break
        return None


def _inset(rect, m):
    return [rect[0] + m, rect[1] + m, rect[2] - m, rect[3] - m]


def _inset_front(rect, yaw, back, sides, front):
    """Inset a rectangle by different margins at its back, sides and front (facing ``yaw``)."""
    x0, z0, x1, z1 = rect
    if yaw == 0:
        return [x0 + sides, z0 + back, x1 - sides, z1 - front]
    if yaw == 180:
        return [x0 + sides, z0 + front, x1 - sides, z1 - back]
    if yaw == 90:
        return [x0 + back, z0 + sides, x1 - front, z1 - sides]
    return [x0 + front, z0 + sides, x1 - back, z1 - sides]


def _front_vec(yaw: int) -> tuple[int, int]:
    return {0: (0, 1), 90: (1, 0), 180: (0, -1), 270: (-1, 0)}[yaw]


def _opposite(wall: str) -> str:
    return WALLS[(WALLS.index(wall) + 2) % 4]


def _adjacent(wall: str) -> tuple[str, str]:
    i = WALLS.index(wall)
    return WALLS[(i + 1) % 4], WALLS[(i + 3) % 4]


def _center_piece(room: _Room, kind: str, w: float, d: float, h: float, clearance: float,
                  yaw: int = 0, tries: int = 30) -> Furniture | None:
    ex, ez = (w, d) if yaw in (0, 180) else (d, w)
    if 2 * clearance + ex >= room.W or 2 * clearance + ez >= room.L:
        return None
    for _ in range(tries):
        cx = room.rng.uniform(clearance + ex / 2, room.W - clearance - ex / 2)
        cz = room.rng.uniform(clearance + ez / 2, room.L - clearance - ez / 2)
        rect = [cx - ex / 2, cz - ez / 2, cx + ex / 2, cz + ez / 2]
        if room.fits(rect, gap=clearance):
            return room.add(kind, rect, h, yaw)
    return None


def _layout_kitchen(room: _Room, door_wall: str) -> None:
    rng = room.rng
    walls = [w for w in WALLS if w != door_wall]
    cw = walls[int(rng.integers(len(walls)))]
    n = room.wall_len(cw)
    depth, h = 0.62, 0.92
    top = jitter(COUNTER_TOPS[int(rng.integers(len(COUNTER_TOPS)))], rng, 0.05)
    cab = jitter(FURNITURE_COLORS["counter"], rng, 0.12)
    fridge_w = 0.82
    from_low = bool(rng.integers(2))
    run = n - fridge_w - (0.0 if rng.random() < 0.6 else rng.uniform(0.25, 0.8))
    run = min(run, 3.6)
    if run < 1.6:
        raise _Retry
    # Lay pieces along the wall starting at the fridge corner: fridge, counter, stove, counter.
    stove_w = 0.76
    first = rng.uniform(0.6, max(0.6, run - stove_w - 0.5))
    pieces = [("fridge_slot", fridge_w), ("counter", first), ("stove", stove_w),
              ("counter", run - first - stove_w)]
    pos = 0.0 if from_low else n
    for kind, along in pieces:
        if along < 0.3:
            continue
        s = pos if from_low else pos - along
        rect = room.wall_rect(cw, s, along, depth if kind != "fridge_slot" else 0.74)
        if room.fits(rect):
            if kind == "fridge_slot":
                room.add(kind, rect, 1.8, WALL_YAW[cw], blocking=False)
            else:
                room.add(kind, rect, h, WALL_YAW[cw], color=cab if kind == "counter" else None,
                         top=top if kind == "counter" else None)
        pos = pos + along if from_low else pos - along
    if not any(f.kind == "stove" for f in room.furniture):
        raise _Retry
    # An L-shaped extension on the adjacent wall at the run's far end.
    if rng.random() < 0.55:
        for aw in _adjacent(cw):
            if aw == door_wall:
                continue
            along = rng.uniform(1.0, 2.0)
            start = depth if (cw in ("south", "west")) else room.wall_len(aw) - depth - along
            if room.place_on_wall("counter", aw, along, depth, h, start=start, tries=1,
                                  color=cab, top=top):
                break
    if rng.random() < 0.65:
        _center_piece(room, "table", rng.uniform(0.8, 1.2), rng.uniform(0.7, 0.9), 0.75,
                      clearance=0.75, yaw=int(rng.choice([0, 90])))


def _layout_living(room: _Room, door_wall: str) -> None:
    rng = room.rng
    walls = [w for w in WALLS if w != door_wall]
    sw = walls[int(rng.integers(len(walls)))]
    sofa = room.place_on_wall("sofa", sw, rng.uniform(1.8, 2.4), 0.9, 0.85)
    if sofa is None:
        raise _Retry
    fx, fz = _front_vec(sofa.yaw)
    along_axis = 0 if sw in ("south", "north") else 1
    sofa_c = (sofa.footprint[along_axis] + sofa.footprint[along_axis + 2]) / 2
    tw = _opposite(sw)
    stand_w = rng.uniform(1.2, 1.8)
    for shift in (0.0, 0.4, -0.4, 0.8, -0.8):
        s = sofa_c - stand_w / 2 + shift
        if room.place_on_wall("tv_stand", tw, stand_w, 0.45, 0.5, start=s, tries=1):
            break
    ct_w, ct_d = rng.uniform(0.9, 1.2), rng.uniform(0.5, 0.65)
    gap = 0.45
    x0, z0, x1, z1 = sofa.footprint
    cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
    half_depth = 0.45
    ccx, ccz = cx + fx * (half_depth + gap + ct_d / 2), cz + fz * (half_depth + gap + ct_d / 2)
    ex, ez = (ct_w, ct_d) if sofa.yaw in (0, 180) else (ct_d, ct_w)
    rect = [ccx - ex / 2, ccz - ez / 2, ccx + ex / 2, ccz + ez / 2]
    if room.fits(rect, gap=0.4):
        room.add("coffee_table", rect, 0.42, sofa.yaw)
    if rng.random() < 0.6:
        start = sofa.footprint[along_axis] - 0.5 if rng.random() < 0.5 else sofa.footprint[along_axis + 2] + 0.05
        room.place_on_wall("side_table", sw, 0.45, 0.45, 0.55, start=start, tries=1)
    sides = list(_adjacent(sw))
    rng.shuffle(sides)
    if rng.random() < 0.85:
        room.place_on_wall("shelves", sides[0], rng.uniform(0.8, 1.2), 0.36, 1.8, gap=0.1)
    if rng.random() < 0.4:
        room.place_on_wall("desk", sides[1], rng.uniform(1.0, 1.3), 0.6, 0.75, gap=0.3)
    if rng.random() < 0.3:
        _center_piece(room, "table", rng.uniform(0.8, 1.1), rng.uniform(0.7, 0.9), 0.75, clearance=0.8)


def _layout_bedroom(room: _Room, door_wall: str) -> None:
    rng = room.rng
    walls = [w for w in WALLS if w != door_wall]
    bw = walls[int(rng.integers(len(walls)))]
    bed_w = rng.uniform(1.2, 1.8)
    bed_l = 2.0 if min(room.W, room.L) > 3.4 else 1.9
    n = room.wall_len(bw)
    start = rng.uniform(0.5, max(0.5, n - bed_w - 0.5))
    bed = room.place_on_wall("bed", bw, bed_w, bed_l, 0.55, start=start, tries=10)
    if bed is None:
        raise _Retry
    ax = 0 if bw in ("south", "north") else 1
    placed = 0
    for side in (0, 1):
        if rng.random() < 0.8 or (side == 1 and placed == 0):
            s = bed.footprint[ax] - 0.47 if side == 0 else bed.footprint[ax + 2] + 0.02
            placed += room.place_on_wall("nightstand", bw, 0.45, 0.42, 0.55, start=s, tries=1) is not None
    others = [w for w in WALLS if w != bw]
    rng.shuffle(others)
    if rng.random() < 0.75:
        room.place_on_wall("desk", others[0], rng.uniform(1.0, 1.3), rng.uniform(0.55, 0.65), 0.75,
                           gap=0.3)
    if rng.random() < 0.55:
        room.place_on_wall("dresser", others[1], rng.uniform(0.9, 1.2), 0.5, 0.8, gap=0.3)
    if rng.random() < 0.5:
        room.place_on_wall("shelves", others[2], rng.uniform(0.8, 1.1), 0.34, 1.8, gap=0.3)


def _layout_bathroom(room: _Room, door_wall: str) -> None:
    rng = room.rng
    walls = [w for w in WALLS if w != door_wall]
    rng.shuffle(walls)
    vanity_w = rng.uniform(0.8, 1.3)
    for w in walls:
        if room.place_on_wall("vanity", w, vanity_w, 0.52, 0.86, tries=10, gap=0.1):
            break
    else:
        raise _Retry
    if rng.random() < 0.7:
        for w in walls[::-1]:
            if room.wall_len(w) >= 1.6:
                corner = 0.0 if rng.random() < 0.5 else room.wall_len(w) - 1.6
                if room.place_on_wall("bathtub", w, 1.6, 0.75, 0.55, start=corner, tries=1):
                    break
    for w in walls[1:] + walls[:1]:
        if room.place_on_wall("toilet", w, 0.45, 0.7, 0.8, tries=10, gap=0.15):
            break
    if rng.random() < 0.45:
        room.place_on_wall("shelves", walls[-1], 0.6, 0.3, 1.3, tries=10, gap=0.15)


LAYOUTS = {"kitchen": _layout_kitchen, "living_room": _layout_living, "bedroom": _layout_bedroom,
           "bathroom": _layout_bathroom}


# ---------------------------------------------------------------- objects


def _add_object(room: _Room, category: str, base: tuple[float, float, float], size, yaw: int,
                parent: str | None, relation: str, blocking: bool, color) -> ObjectInstance:
    w, h, d = size
    P = Parts(base[0], base[1], base[2], yaw)
    CATEGORY_BUILDERS[category](P, w, h, d, color, room.rng)
    ex, ez = (w, d) if yaw % 180 == 0 else (d, w)
    obj = ObjectInstance(id=len(room.objects), category=category, position=[r4(v) for v in base],
                         size=[r4(ex), r4(h), r4(ez)], yaw=yaw, parent=parent, relation=relation,
                         blocking=blocking, color=[r4(c) for c in color], parts=P.parts)
    room.objects.append(obj)
    return obj


def _try_on(room: _Room, rule, parent, size, color, relation: str) -> bool:
    rng = room.rng
    w, h, d = size
    if isinstance(parent, ObjectInstance):  # e.g. a pot on a burner
        key = ("obj", parent.id)
        if room.occupied.get(key):
            return False
        x, y, z = parent.position
        room.occupied[key] = [parent.footprint]
        _add_object(room, rule.category, (x, y + parent.size[1], z), size, parent.yaw,
                    f"{parent.category}#{parent.id}", relation, False, color)
        return True
    yaw = parent.yaw
    if rule.category == "Book" and parent.kind != "shelves":
        w, h, d = 0.22, 0.05, 0.28  # lying flat
    ex, ez = (w, d) if yaw % 180 == 0 else (d, w)
    boards = list(range(len(parent.surfaces)))
    if rule.category in ("Microwave", "CoffeeMachine", "Television") and parent.kind == "shelves":
        return False
    for _ in range(25):
        if not boards:
            return False
        si = boards[int(rng.integers(len(boards)))]
        x0, z0, x1, z1, y = parent.surfaces[si]
        if parent.kind == "shelves" and si + 1 < len(parent.surfaces) and parent.surfaces[si + 1][4] - y < h + 0.03:
            continue
        if x1 - x0 < ex or z1 - z0 < ez:
            return False
        if rule.category in ("Television", "Sink") or relation == "in":
            cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
            if rule.category == "Sink":
                axis_len = (x1 - x0) if yaw % 180 == 0 else (z1 - z0)
                off = rng.uniform(-1, 1) * max(0.0, axis_len / 2 - w / 2 - 0.05)
                cx, cz = (cx + off, cz) if yaw % 180 == 0 else (cx, cz + off)
        else:
            cx, cz = rng.uniform(x0 + ex / 2, x1 - ex / 2), rng.uniform(z0 + ez / 2, z1 - ez / 2)
        rect = [cx - ex / 2, cz - ez / 2, cx + ex / 2, cz + ez / 2]
        key = (parent.name, si)
        used = room.occupied.setdefault(key, [])
        if any(_overlap(rect, u, 0.03) for u in used):
            continue
        used.append(rect)
        _add_object(room, rule.category, (cx, y, cz), (w, h, d), yaw, parent.name, relation, False,
                    color)
        return True
    return False


def _try_floor(room: _Room, rule, parent: Furniture, size, color, relation: str) -> bool:
    rng = room.rng
    w, h, d = size
    x0, z0, x1, z1 = parent.footprint
    fx, fz = _front_vec(parent.yaw)
    m = 0.03
    cands = []
    if relation == "slot":
        cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
        cands.append((cx, cz, parent.yaw))
    elif relation == "front":
        yaw = (parent.yaw + 180) % 360
        cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
        sides = [(fx, fz)] if parent.kind == "desk" else [(0, 1), (0, -1), (1, 0), (-1, 0)]
        for sx, sz in sides:
            hx, hz = (x1 - x0) / 2, (z1 - z0) / 2
            off = 0.5 * d + 0.03
            for along in (0.0, -0.3, 0.3):
                px = cx + sx * (hx + off) + (along * (1 - abs(sx)))
                pz = cz + sz * (hz + off) + (along * (1 - abs(sz)))
                face = {(0, 1): 180, (0, -1): 0, (1, 0): 270, (-1, 0): 90}[(sx, sz)]
                cands.append((px, pz, face if parent.kind != "desk" else yaw))
    else:  # floor_near: beside the parent's ends, against its wall, or by its front corners
        ex, ez = w, d
        back = (x0 + x1) / 2 - fx * ((x1 - x0) / 2), (z0 + z1) / 2 - fz * ((z1 - z0) / 2)
        if fx == 0:  # parent runs along x
            zc = back[1] + fz * (ez / 2 + 0.02)
            cands += [(x0 - ex / 2 - m, zc, parent.yaw), (x1 + ex / 2 + m, zc, parent.yaw)]
            zf = (z1 if fz > 0 else z0) + fz * (ez / 2 + m)
            cands += [(x0 + ex / 2, zf, parent.yaw), (x1 - ex / 2, zf, parent.yaw)]
        else:
            xc = back[0] + fx * (ex / 2 + 0.02)
            cands += [(xc, z0 - ez / 2 - m, parent.yaw), (xc, z1 + ez / 2 + m, parent.yaw)]
            xf = (x1 if fx > 0 else x0) + fx * (ex / 2 + m)
            cands += [(xf, z0 + ez / 2, parent.yaw), (xf, z1 - ez / 2, parent.yaw)]
        order = rng.permutation(len(cands))
        cands = [cands[i] for i in order]
    for cx, cz, yaw in cands:
        ex, ez = (w, d) if yaw % 180 == 0 else (d, w)
        rect = [cx - ex / 2, cz - ez / 2, cx + ex / 2, cz + ez / 2]
        if relation == "slot" or room.fits(rect, gap=0.0 if relation == "front" else 0.02):
            _add_object(room, rule.category, (cx, 0.0, cz), size, yaw, parent.name, relation,
                        rule.blocking, color)
            return True
    return False


def _try_wall(room: _Room, rule, door: dict, size, color) -> bool:
    w, h, d = size
    wall = door["wall"]
    n = room.wall_len(wall)
    along = door["along"]
    side = 1 if room.rng.random() < 0.5 else -1
    for s in (side, -side):
        t = along + s * (door["width"] / 2 + 0.22)
        if 0.15 < t < n - 0.15:
            yaw = WALL_YAW[wall]
            fx, fz = _front_vec(yaw)
            x, z = {"south": (t, 0.0), "north": (t, room.L), "west": (0.0, t), "east": (room.W, t)}[wall]
            base = (x + fx * d / 2, 1.2, z + fz * d / 2)
            _add_object(room, rule.category, base, size, yaw, "door", "wall", False, color)
            return True
    return False


def _place_objects(room: _Room, door: dict) -> None:
    rng = room.rng
    for rule in RULES:
        p = rule.presence.get(room.room_type, 0.0)
        if p <= 0 or rng.random() >= p:
            continue
        count = int(rng.integers(rule.count[0], rule.count[1] + 1))
        color = jitter(rule.color, rng, 0.1)
        for _ in range(count):
            scale = rng.uniform(0.92, 1.08)
            size = tuple(s * scale for s in rule.size)
            done = False
            for relation, parent_kind in rule.anchors:
                if relation == "wall":
                    done = _try_wall(room, rule, door, size, color)
                elif relation == "burner":
                    done = _try_burner(room, rule, size, color)
                else:
                    parents = [f for f in room.furniture if f.kind == parent_kind]
                    parents += [o for o in room.objects if o.category == parent_kind]
                    if not parents:
                        continue
                    order = rng.permutation(len(parents))
                    for i in order:
                        par = parents[i]
                        if relation in ("on", "in"):
                            done = _try_on(room, rule, par, size, color, relation)
                        else:
                            done = _try_floor(room, rule, par, size, color, relation)
                        if done:
                            break
                if done:
                    break


def _try_burner(room: _Room, rule, size, color) -> bool:
    stoves = [f for f in room.furniture if f.kind == "stove"]
    if not stoves:
        return False
    stove = stoves[0]
    x0, z0, x1, z1 = stove.footprint
    cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
    used = room.occupied.setdefault((stove.name, "burners"), [])
    slots = [(-0.18, -0.14), (0.18, -0.14), (-0.18, 0.14), (0.18, 0.14)]
    # Front burners first (local +z is the stove's front).
    for lx, lz in sorted(slots, key=lambda s: -s[1]):
        if (lx, lz) in used:
            continue
        P = Parts(cx, 0.0, cz, stove.yaw)
        wx, _, wz = P._world(lx, 0.0, lz)
        used.append((lx, lz))
        _add_object(room, rule.category, (wx, stove.height, wz), size, stove.yaw, stove.name,
                    "burner", False, color)
        return True
    return False


# ---------------------------------------------------------------- walls, style


def _style(rng: np.random.Generator) -> dict:
    walls = ((0.92, 0.9, 0.85), (0.85, 0.88, 0.9), (0.9, 0.86, 0.78), (0.8, 0.85, 0.8),
             (0.93, 0.82, 0.78), (0.75, 0.8, 0.88))
    floors = ((0.55, 0.4, 0.28), (0.7, 0.58, 0.42), (0.45, 0.45, 0.47), (0.78, 0.76, 0.72),
              (0.35, 0.28, 0.22), (0.6, 0.6, 0.55))
    wall = jitter(walls[int(rng.integers(len(walls)))], rng, 0.04)
    floor = jitter(floors[int(rng.integers(len(floors)))], rng, 0.05)
    az = rng.uniform(0, 2 * math.pi)
    light = [r4(math.cos(az) * 0.6), r4(math.sin(az) * 0.6), r4(rng.uniform(0.8, 1.2))]
    return {"wall_rgba": [*wall, 1.0], "floor_rgba": [*floor, 1.0],
            "ceiling_rgba": [*mix(wall, (1, 1, 1), 0.6), 1.0],
            "door_rgba": [*jitter((0.5, 0.35, 0.22), rng, 0.1), 1.0],
            "light_direction": light}


def _shell(W: float, L: float, style: dict, door: dict) -> list[dict]:
    t = 0.1
    parts = []

    def box(cx, cy, cz, hx, hy, hz, rgba):
        parts.append({"shape": "box", "center": [r4(cx), r4(cy), r4(cz)],
                      "half": [r4(hx), r4(hy), r4(hz)], "rgba": rgba})

    H = WALL_HEIGHT
    box(W / 2, -0.05, L / 2, W / 2 + t, 0.05, L / 2 + t, style["floor_rgba"])
    box(W / 2, H + 0.05, L / 2, W / 2 + t, 0.05, L / 2 + t, style["ceiling_rgba"])
    wall, base = style["wall_rgba"], [*shade(style["wall_rgba"][:3], 0.7), 1.0]
    box(W / 2, H / 2, -t / 2, W / 2 + t, H / 2, t / 2, wall)
    box(W / 2, H / 2, L + t / 2, W / 2 + t, H / 2, t / 2, wall)
    box(-t / 2, H / 2, L / 2, t / 2, H / 2, L / 2 + t, wall)
    box(W + t / 2, H / 2, L / 2, t / 2, H / 2, L / 2 + t, wall)
    # Skirting boards help read the floor/wall edge.
    box(W / 2, 0.04, 0.005, W / 2, 0.04, 0.005, base)
    box(W / 2, 0.04, L - 0.005, W / 2, 0.04, 0.005, base)
    box(0.005, 0.04, L / 2, 0.005, 0.04, L / 2, base)
    box(W - 0.005, 0.04, L / 2, 0.005, 0.04, L / 2, base)
    x, z = door["center"]
    hw = door["width"] / 2
    if door["wall"] in ("south", "north"):
        box(x, 1.025, z, hw, 1.025, 0.02, style["door_rgba"])
        box(x + hw * 0.7, 1.0, z + (0.03 if door["wall"] == "south" else -0.03), 0.03, 0.02, 0.02,
            [0.8, 0.75, 0.4, 1.0])
    else:
        box(x, 1.025, z, 0.02, 1.025, hw, style["door_rgba"])
        box(x + (0.03 if door["wall"] == "west" else -0.03), 1.0, z + hw * 0.7, 0.02, 0.02, 0.03,
            [0.8, 0.75, 0.4, 1.0])
    return parts


# ---------------------------------------------------------------- visibility


def _visible_ids(spec: SceneSpec, config: SceneConfig) -> set[int]:
    """Object ids seen well enough from some free grid pose (by rendering)."""
    from toolkit.scenes.world import SceneWorld

    free = free_positions(spec)
    s = config.check_image_size
    need = config.check_pixel_margin * MIN_TARGET_PIXEL_FRACTION * s * s
    reach = SUCCESS_DISTANCE - config.check_distance_margin
    seen: set[int] = set()
    tried: set[tuple] = set()
    with SceneWorld(spec, s) as world:
        for obj in spec.objects:
            if obj.id in seen:
                continue
            fx0, fz0, fx1, fz1 = obj.footprint
            dx = np.maximum(np.maximum(fx0 - free[:, 0], free[:, 0] - fx1), 0)
            dz = np.maximum(np.maximum(fz0 - free[:, 1], free[:, 1] - fz1), 0)
            horiz = np.hypot(dx, dz)
            top = obj.position[1] + obj.size[1]
            near = np.nonzero(horiz <= reach)[0]
            near = near[np.argsort(horiz[near], kind="stable")][:10]
            horizons = (30, 0) if top < 1.2 else (0, 30)
            for i in near:
                x, z = free[i]
                bearing = math.degrees(math.atan2(obj.position[0] - x, obj.position[2] - z)) % 360
                rot = ROTATIONS[int(round(bearing / 45)) % 8]
                for hz in horizons:
                    if (x, z, rot, hz) in tried:
                        continue
                    tried.add((x, z, rot, hz))
                    frame = world.render(float(x), float(z), rot, hz)
                    ids, counts = np.unique(frame.instance[frame.instance >= 0], return_counts=True)
                    for iid, cnt in zip(ids.tolist(), counts.tolist()):
                        if iid in seen or cnt < need:
                            continue
                        if float(frame.distance[frame.instance == iid].min()) <= reach:
                            seen.add(iid)
                    if obj.id in seen:
                        break
                if obj.id in seen:
                    break
    return seen


def _drop(spec: SceneSpec, keep: set[int]) -> None:
    kept = [o for o in spec.objects if o.id in keep]
    remap = {o.id: i for i, o in enumerate(kept)}
    for o in kept:
        if o.parent and "#" in o.parent:
            cat, pid = o.parent.split("#")
            o.parent = f"{cat}#{remap[int(pid)]}" if int(pid) in remap else None
        o.id = remap[o.id]
    spec.objects = kept


# ---------------------------------------------------------------- entry point


def _attempt(room_type: str, seed: int, config: SceneConfig, attempt: int) -> SceneSpec:
    rng = _rng(room_type, seed, attempt)
    (lo, hi), floor_min = ROOM_SIZES[room_type]
    W = r4(max(floor_min, round(rng.uniform(lo, hi) * config.size_scale / 0.05) * 0.05))
    L = r4(max(floor_min, round(rng.uniform(lo, hi) * config.size_scale / 0.05) * 0.05))
    room = _Room(room_type, W, L, rng)
    door_wall = WALLS[int(rng.integers(4))]
    n = room.wall_len(door_wall)
    dw = 0.9
    along = r4(rng.uniform(0.35 + dw / 2, n - 0.35 - dw / 2))
    cx, cz = {"south": (along, 0.0), "north": (along, L), "west": (0.0, along),
              "east": (W, along)}[door_wall]
    door = {"wall": door_wall, "center": [r4(cx), r4(cz)], "width": dw, "along": along}
    room.keepout.append(room.wall_rect(door_wall, along - dw / 2 - 0.1, dw + 0.2, 0.9))
    # The light switch by the door must stay reachable: keep the wall beside it clear too.
    room.keepout.append(room.wall_rect(door_wall, along - dw / 2 - 0.45, dw + 0.9, 0.35))
    LAYOUTS[room_type](room, door_wall)
    _place_objects(room, door)
    style = _style(rng)
    spec = SceneSpec(room_type=room_type, seed=seed, config=asdict(config),
                     generator_version=GENERATOR_VERSION, attempt=attempt, width=W, length=L,
                     wall_height=WALL_HEIGHT, style=style, door=door, furniture=room.furniture,
                     objects=room.objects, parts=_shell(W, L, style, door))
    if len(spec.categories) < config.min_targets:
        raise _Retry
    xs, zs, mask = free_mask(spec)
    if mask.sum() < 4 or num_components(mask) != 1:
        raise _Retry
    seen = _visible_ids(spec, config)
    if len(seen) < len(spec.objects):
        _drop(spec, seen)
        if len(spec.categories) < config.min_targets:
            raise _Retry
        xs, zs, mask = free_mask(spec)
        if num_components(mask) != 1:
            raise _Retry
    return spec


DEFAULT_CONFIG = SceneConfig()


def generate_scene(room_type: str, seed: int, config: SceneConfig = DEFAULT_CONFIG) -> SceneSpec:
    """The room ``(room_type, seed, config)``; identical inputs give an identical spec."""
    if room_type not in ROOM_TYPES:
        raise CrgnavError(f"unknown room type {room_type!r} (choose from {', '.join(ROOM_TYPES)})")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise CrgnavError(f"seed must be a non-negative integer, got {seed!r}")
    if config.size_scale <= 0:
        raise CrgnavError(f"size_scale must be positive, got {config.size_scale}")
    for attempt in range(max(1, config.max_resample)):
        try:
            return _attempt(room_type, int(seed), config, attempt)
        except _Retry:
            continue
    raise CrgnavError(f"could not generate a valid {room_type} for seed {seed} in "
                      f"{config.max_resample} attempts (try a larger size_scale)")
