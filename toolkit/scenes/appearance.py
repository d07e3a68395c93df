"""What things look like: coloured boxes, cylinders and spheres per category and furniture kind.

Every builder draws into a :class:`Parts` in the object's local frame: origin at the centre
of its base, +z towards its front, y up; sizes are (w, h, d) = (width, height, depth).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def r4(v: float) -> float:
    return round(float(v), 4)


def shade(c, k: float) -> list[float]:
    return [r4(min(1.0, max(0.0, a * k))) for a in c]


def mix(c, d, t: float) -> list[float]:
    return [r4(a * (1 - t) + b * t) for a, b in zip(c, d)]


def jitter(c, rng: np.random.Generator, amount: float = 0.08) -> list[float]:
    """Per-scene variation: mostly brightness, a little hue (so a colour family stays itself)."""
    b = rng.uniform(-amount, amount)
    return [r4(min(1.0, max(0.0, a + b + rng.uniform(-amount, amount) / 3))) for a in c]


class Parts:
    """Collects world-frame part dicts for a thing at (x, y, z) facing ``yaw`` (multiple of 90)."""

    def __init__(self, x: float, y: float, z: float, yaw: int):
        self.x, self.y, self.z = x, y, z
        self.yaw = int(yaw) % 360
        self.c = round(np.cos(np.radians(self.yaw)))
        self.s = round(np.sin(np.radians(self.yaw)))
        self.parts: list[dict] = []

    def _world(self, lx: float, ly: float, lz: float) -> list[float]:
        wx = lx * self.c + lz * self.s
        wz = -lx * self.s + lz * self.c
        return [r4(self.x + wx), r4(self.y + ly), r4(self.z + wz)]

    def box(self, lx, ly, lz, w, h, d, rgb) -> None:
        """A box centred at local (lx, ly, lz) with full sizes (w, h, d)."""
        hx, hz = (w / 2, d / 2) if self.yaw in (0, 180) else (d / 2, w / 2)
        self.parts.append({"shape": "box", "center": self._world(lx, ly, lz),
                           "half": [r4(hx), r4(h / 2), r4(hz)], "rgba": [*map(r4, rgb), 1.0]})

    def cyl(self, lx, ly, lz, radius, h, rgb) -> None:
        """A vertical cylinder centred at local (lx, ly, lz)."""
        self.parts.append({"shape": "cylinder", "center": self._world(lx, ly, lz),
                           "radius": r4(radius), "height": r4(h), "rgba": [*map(r4, rgb), 1.0]})

    def sphere(self, lx, ly, lz, radius, rgb) -> None:
        self.parts.append({"shape": "sphere", "center": self._world(lx, ly, lz),
                           "radius": r4(radius), "rgba": [*map(r4, rgb), 1.0]})


Builder = Callable[[Parts, float, float, float, list, np.random.Generator], None]

# ---------------------------------------------------------------- categories


def _alarm_clock(P, w, h, d, c, rng):
    P.box(0, h * 0.45, 0, w, h * 0.9, d, c)
    P.box(0, h * 0.45, d / 2 + 0.004, w * 0.75, h * 0.65, 0.008, [0.95, 0.95, 0.9])
    P.box(0, h * 0.45, d / 2 + 0.01, w * 0.06, h * 0.3, 0.004, [0.05, 0.05, 0.05])
    for sx in (-1, 1):
        P.sphere(sx * w * 0.3, h * 0.92, 0, h * 0.14, shade(c, 1.2))


def _book(P, w, h, d, c, rng):
    # Standing (on shelves) when taller than wide, else lying flat.
    P.box(0, h / 2, 0, w, h, d, c)
    P.box(0, h / 2, 0.004, w * 0.8 if h > w else w * 0.96, h * 0.96 if h > w else h * 0.8, d,
          [0.93, 0.9, 0.82])
    P.box(0, h * 0.75 if h > w else h / 2, d / 2 + 0.003, w * 1.01, h * 0.08 if h > w else h * 1.01,
          0.004, shade(c, 1.6))


def _bowl(P, w, h, d, c, rng):
    r = w / 2
    P.cyl(0, h * 0.15, 0, r * 0.55, h * 0.3, shade(c, 0.8))
    P.cyl(0, h * 0.6, 0, r, h * 0.8, c)
    P.cyl(0, h * 0.97, 0, r * 0.82, 0.012, shade(c, 0.55))


def _cellphone(P, w, h, d, c, rng):
    P.box(0, h / 2, 0, w, h, d, c)
    P.box(0, h + 0.002, 0, w * 0.85, 0.004, d * 0.85, [0.2, 0.55, 0.9])


def _chair(P, w, h, d, c, rng):
    seat = 0.46
    P.box(0, seat, 0, w, 0.05, d, c)
    for sx in (-1, 1):
        for sz in (-1, 1):
            P.box(sx * (w / 2 - 0.03), seat / 2, sz * (d / 2 - 0.03), 0.04, seat, 0.04, shade(c, 0.7))
    P.box(0, (seat + h) / 2 + 0.02, -d / 2 + 0.025, w, h - seat - 0.04, 0.05, shade(c, 0.9))


def _coffee_machine(P, w, h, d, c, rng):
    P.box(0, 0.02, 0, w, 0.04, d, c)
    P.box(0, h / 2, -d * 0.25, w, h, d * 0.5, c)
    P.box(0, h * 0.85, d * 0.1, w, h * 0.3, d * 0.7, c)
    P.cyl(0, h * 0.25, d * 0.15, w * 0.3, h * 0.4, [0.45, 0.3, 0.2])
    P.box(0, h * 0.88, d * 0.46, w * 0.5, h * 0.12, 0.01, [0.2, 0.7, 0.9])


def _desk_lamp(P, w, h, d, c, rng):
    P.cyl(0, 0.015, 0, w * 0.4, 0.03, [0.15, 0.15, 0.15])
    P.cyl(0, h * 0.4, 0, 0.012, h * 0.75, [0.2, 0.2, 0.2])
    P.cyl(0, h * 0.85, 0, w / 2, h * 0.3, c)
    P.cyl(0, h * 0.71, 0, w * 0.42, 0.01, [1.0, 1.0, 0.85])


def _floor_lamp(P, w, h, d, c, rng):
    P.cyl(0, 0.015, 0, w * 0.35, 0.03, [0.15, 0.15, 0.15])
    P.cyl(0, h * 0.42, 0, 0.018, h * 0.82, [0.18, 0.18, 0.18])
    P.cyl(0, h - 0.17, 0, w / 2, 0.34, c)


def _fridge(P, w, h, d, c, rng):
    P.box(0, h / 2, 0, w, h, d, c)
    P.box(0, h * 0.62, d / 2 + 0.004, w * 0.98, 0.015, 0.01, shade(c, 0.6))
    for y0, y1 in ((0.66, 0.95), (0.1, 0.55)):
        P.box(w * 0.38, h * (y0 + y1) / 2, d / 2 + 0.03, 0.03, h * (y1 - y0) * 0.6, 0.04,
              [0.3, 0.3, 0.32])


def _garbage_can(P, w, h, d, c, rng):
    P.cyl(0, h * 0.47, 0, w / 2, h * 0.94, c)
    P.cyl(0, h * 0.97, 0, w / 2 + 0.01, h * 0.06, shade(c, 0.6))


def _kettle(P, w, h, d, c, rng):
    P.cyl(0, h * 0.35, 0, w * 0.36, h * 0.7, c)
    P.sphere(0, h * 0.7, 0, w * 0.3, c)
    P.box(0, h * 0.65, -w * 0.4, 0.03, h * 0.45, 0.05, [0.1, 0.1, 0.1])
    P.box(0, h * 0.55, w * 0.42, 0.035, 0.035, 0.09, c)
    P.sphere(0, h * 0.95, 0, 0.025, [0.1, 0.1, 0.1])


def _laptop(P, w, h, d, c, rng):
    P.box(0, 0.01, 0, w, 0.02, d, c)
    P.box(0, 0.021, d * 0.1, w * 0.85, 0.003, d * 0.5, [0.12, 0.12, 0.12])
    P.box(0, h / 2 + 0.01, -d / 2 + 0.01, w, h - 0.02, 0.015, c)
    P.box(0, h / 2 + 0.01, -d / 2 + 0.02, w * 0.9, (h - 0.02) * 0.85, 0.004, [0.25, 0.5, 0.85])


def _light_switch(P, w, h, d, c, rng):
    P.box(0, h / 2, 0, w, h, d, c)
    P.box(0, h / 2, d / 2 + 0.006, w * 0.3, h * 0.4, 0.012, [0.97, 0.97, 0.95])


def _microwave(P, w, h, d, c, rng):
    P.box(0, h / 2, 0, w, h, d, c)
    P.box(-w * 0.12, h / 2, d / 2 + 0.004, w * 0.62, h * 0.7, 0.008, [0.08, 0.08, 0.1])
    P.box(w * 0.36, h / 2, d / 2 + 0.004, w * 0.18, h * 0.7, 0.008, shade(c, 0.6))


def _pan(P, w, h, d, c, rng):
    r = d / 2
    P.cyl(-w / 2 + r, h / 2, 0, r, h, c)
    P.cyl(-w / 2 + r, h - 0.004, 0, r * 0.85, 0.01, shade(c, 1.8))
    P.box(-w / 2 + 2 * r + (w - 2 * r) / 2, h * 0.7, 0, w - 2 * r, 0.025, 0.035, [0.15, 0.1, 0.08])


def _plate(P, w, h, d, c, rng):
    P.cyl(0, h / 2, 0, w / 2, h, c)
    P.cyl(0, h + 0.001, 0, w * 0.3, 0.003, shade(c, 0.88))


def _pot(P, w, h, d, c, rng):
    r = d / 2
    P.cyl(0, h / 2, 0, r, h, c)
    P.cyl(0, h + 0.006, 0, r * 1.02, 0.012, shade(c, 0.75))
    P.sphere(0, h + 0.02, 0, 0.02, [0.1, 0.1, 0.1])
    for sx in (-1, 1):
        P.box(sx * (r + 0.02), h * 0.8, 0, 0.05, 0.025, 0.06, [0.1, 0.1, 0.1])


def _remote(P, w, h, d, c, rng):
    P.box(0, h / 2, 0, w, h, d, c)
    P.box(0, h + 0.002, d * 0.3, w * 0.5, 0.004, w * 0.5, [0.85, 0.15, 0.15])
    P.box(0, h + 0.002, -d * 0.1, w * 0.6, 0.004, d * 0.4, [0.5, 0.5, 0.55])


def _sink(P, w, h, d, c, rng):
    # Base at the counter top; the rim sits just above it, the basin reads as a dark well.
    P.box(0, 0.006, 0, w, 0.012, d, c)
    P.box(0, 0.013, 0.02, w * 0.8, 0.004, d * 0.7, shade(c, 0.45))
    P.cyl(0, 0.12, -d / 2 + 0.05, 0.022, 0.24, [0.8, 0.8, 0.82])
    P.box(0, 0.23, -d / 2 + 0.12, 0.035, 0.03, 0.16, [0.8, 0.8, 0.82])


def _stove_burner(P, w, h, d, c, rng):
    P.cyl(0, h / 2, 0, w / 2, h, c)
    P.cyl(0, h + 0.002, 0, w * 0.38, 0.004, [0.75, 0.15, 0.1])
    P.cyl(0, h + 0.004, 0, w * 0.22, 0.004, [0.2, 0.2, 0.2])


def _television(P, w, h, d, c, rng):
    P.box(0, 0.015, 0, w * 0.35, 0.03, 0.2, [0.1, 0.1, 0.1])
    P.box(0, 0.07, 0, 0.06, 0.1, 0.04, [0.1, 0.1, 0.1])
    P.box(0, 0.12 + (h - 0.12) / 2, 0, w, h - 0.12, d, c)
    P.box(0, 0.12 + (h - 0.12) / 2, d / 2 + 0.004, w * 0.94, (h - 0.12) * 0.9, 0.006,
          jitter([0.15, 0.3, 0.5], rng, 0.1))


def _toaster(P, w, h, d, c, rng):
    P.box(0, h / 2, 0, w, h, d, c)
    for sx in (-1, 1):
        P.box(sx * w * 0.2, h + 0.002, 0, w * 0.12, 0.004, d * 0.7, [0.05, 0.05, 0.05])
    P.box(w / 2 + 0.01, h * 0.7, 0, 0.02, 0.03, 0.04, [0.1, 0.1, 0.1])


CATEGORY_BUILDERS: dict[str, Builder] = {
    "AlarmClock": _alarm_clock, "Book": _book, "Bowl": _bowl, "CellPhone": _cellphone,
    "Chair": _chair, "CoffeeMachine": _coffee_machine, "DeskLamp": _desk_lamp,
    "FloorLamp": _floor_lamp, "Fridge": _fridge, "GarbageCan": _garbage_can, "Kettle": _kettle,
    "Laptop": _laptop, "LightSwitch": _light_switch, "Microwave": _microwave, "Pan": _pan,
    "Plate": _plate, "Pot": _pot, "RemoteControl": _remote, "Sink": _sink,
    "StoveBurner": _stove_burner, "Television": _television, "Toaster": _toaster,
}

# ---------------------------------------------------------------- furniture

FURNITURE_COLORS: dict[str, tuple[float, float, float]] = {
    "counter": (0.55, 0.42, 0.3), "stove": (0.8, 0.8, 0.82), "table": (0.5, 0.33, 0.2),
    "desk": (0.62, 0.5, 0.36), "sofa": (0.35, 0.4, 0.55), "bed": (0.45, 0.3, 0.22),
    "shelves": (0.42, 0.3, 0.2), "nightstand": (0.5, 0.36, 0.24), "tv_stand": (0.25, 0.22, 0.2),
    "coffee_table": (0.4, 0.28, 0.18), "side_table": (0.45, 0.32, 0.2), "dresser": (0.6, 0.45, 0.32),
    "vanity": (0.85, 0.85, 0.82), "toilet": (0.96, 0.96, 0.96), "bathtub": (0.95, 0.95, 0.97),
    "fridge_slot": (0.0, 0.0, 0.0),
}
COUNTER_TOPS = ((0.2, 0.2, 0.22), (0.85, 0.85, 0.82), (0.45, 0.45, 0.48), (0.7, 0.6, 0.5))


def _cabinet(P, w, h, d, c, top, doors: int) -> None:
    P.box(0, 0.05, 0.02, w - 0.02, 0.1, d - 0.06, shade(c, 0.4))  # recessed toe kick
    P.box(0, (h - 0.04) / 2 + 0.05, 0, w, h - 0.14, d, c)
    P.box(0, h - 0.02, 0.01, w, 0.04, d + 0.02, top)
    for i in range(doors):
        x = -w / 2 + (i + 0.5) * w / doors
        P.box(x, h * 0.52, d / 2 + 0.004, w / doors - 0.04, h * 0.72, 0.008, shade(c, 1.15))
        P.box(x + w / doors * 0.35, h * 0.75, d / 2 + 0.012, 0.02, 0.1, 0.01, [0.2, 0.2, 0.2])


def build_furniture(kind: str, P: Parts, w: float, h: float, d: float, c, rng,
                    top=None) -> None:
    top = top if top is not None else shade(c, 0.7)
    if kind in ("counter", "vanity"):
        _cabinet(P, w, h, d, c, top, max(1, round(w / 0.5)))
        if kind == "vanity":
            P.box(0, 1.55, -d / 2 + 0.01, min(w * 0.8, 0.8), 0.7, 0.01, [0.75, 0.85, 0.9])  # mirror
    elif kind == "stove":
        P.box(0, h / 2, 0, w, h, d, c)
        P.box(0, h - 0.005, 0, w, 0.01, d, [0.1, 0.1, 0.1])
        P.box(0, h * 0.45, d / 2 + 0.004, w * 0.85, h * 0.5, 0.008, [0.15, 0.15, 0.17])
        P.box(0, h * 0.85, d / 2 + 0.004, w * 0.9, 0.05, 0.008, shade(c, 0.7))
    elif kind in ("table", "desk", "coffee_table", "side_table"):
        P.box(0, h - 0.02, 0, w, 0.04, d, c)
        for sx in (-1, 1):
            for sz in (-1, 1):
                P.box(sx * (w / 2 - 0.05), (h - 0.04) / 2, sz * (d / 2 - 0.05), 0.05, h - 0.04, 0.05,
                      shade(c, 0.75))
        if kind == "desk":
            P.box(w * 0.3, h - 0.1, 0, w * 0.35, 0.12, d - 0.04, shade(c, 0.9))
    elif kind == "sofa":
        seat = 0.45
        P.box(0, seat / 2 - 0.05, 0.05, w, seat - 0.1, d - 0.1, shade(c, 0.8))
        P.box(0, 0.05, 0.05, w, 0.1, d - 0.1, shade(c, 0.4))
        n = 3 if w > 2.0 else 2
        cw = (w - 0.3) / n
        for i in range(n):
            P.box(-w / 2 + 0.15 + (i + 0.5) * cw, seat - 0.05, 0.08, cw - 0.02, 0.1, d - 0.3, c)
        P.box(0, (seat + h) / 2 - 0.05, -d / 2 + 0.1, w, h - seat + 0.1, 0.2, shade(c, 0.9))
        for sx in (-1, 1):
            P.box(sx * (w / 2 - 0.075), 0.3, 0.0, 0.15, 0.6, d, shade(c, 0.85))
    elif kind == "bed":
        mattress = 0.55
        P.box(0, 0.15, 0, w, 0.3, d, c)
        P.box(0, 0.42, 0.02, w - 0.04, 0.24, d - 0.06, [0.95, 0.95, 0.93])
        blanket = jitter([0.35, 0.5, 0.7], rng, 0.25)
        P.box(0, mattress - 0.02, 0.22, w - 0.02, 0.06, d * 0.6, blanket)
        P.box(0, 1.0 / 2 + 0.0, -d / 2 + 0.04, w, 1.0, 0.08, shade(c, 0.9))
        for sx in ((-0.25, 0.25) if w > 1.2 else (0.0,)):
            P.box(sx * w, mattress + 0.05, -d / 2 + 0.3, w * 0.38, 0.12, 0.35, [0.98, 0.98, 0.98])
    elif kind == "shelves":
        t = 0.03
        P.box(0, h / 2, -d / 2 + 0.01, w, h, 0.02, shade(c, 0.8))
        for sx in (-1, 1):
            P.box(sx * (w / 2 - t / 2), h / 2, 0, t, h, d, c)
        for y in shelf_boards(h):
            P.box(0, y - t / 2, 0, w - 2 * t, t, d, c)
    elif kind in ("nightstand", "dresser", "tv_stand"):
        P.box(0, h / 2, 0, w, h, d, c)
        rows = 1 if kind == "tv_stand" else (2 if kind == "nightstand" else 3)
        for i in range(rows):
            y = h * (i + 0.5) / rows
            P.box(0, y, d / 2 + 0.004, w - 0.05, h / rows - 0.04, 0.008, shade(c, 1.2))
            P.box(0, y, d / 2 + 0.012, 0.1, 0.02, 0.01, [0.2, 0.2, 0.2])
    elif kind == "toilet":
        P.cyl(0, 0.2, 0.08, 0.15, 0.4, c)
        P.cyl(0, 0.41, 0.1, w / 2, 0.03, shade(c, 0.97))
        P.box(0, 0.6, -d / 2 + 0.09, w, 0.38, 0.18, c)
    elif kind == "bathtub":
        P.box(0, h / 2, 0, w, h, d, c)
        P.box(0, h - 0.005, 0, w - 0.12, 0.012, d - 0.12, [0.7, 0.8, 0.85])
        P.cyl(w / 2 - 0.12, h + 0.12, -d / 2 + 0.08, 0.02, 0.24, [0.8, 0.8, 0.82])
    elif kind == "fridge_slot":
        pass
    else:
        raise ValueError(f"unknown furniture kind {kind!r}")


def shelf_boards(h: float) -> list[float]:
    """Top heights of a bookcase's boards (the bottom board and every ~0.4 m)."""
    n = max(2, int((h - 0.1) / 0.4) + 1)
    return [round(0.08 + i * (h - 0.12) / (n - 1) * (n - 1) / n, 4) for i in range(n)]
