"""Scene benchmark: generate + build one room per type, then render time at 128 and 224 px.

Run: ``python benchmarks/bench_scenes.py``. Generation includes the generator's own
connectivity and visibility checks; "build" is creating the PyBullet world.
"""

from __future__ import annotations

import time

from toolkit.constants import ROOM_TYPES, ROTATIONS
from toolkit.scenes import SceneWorld, free_positions, generate_scene


def main() -> None:
    print(f"{'room':12s} {'generate':>9s} {'build':>8s} {'objects':>8s} {'free cells':>10s}")
    specs = []
    for rt in ROOM_TYPES:
        t0 = time.perf_counter()
        spec = generate_scene(rt, 0)
        t1 = time.perf_counter()
        world = SceneWorld(spec, 128)
        t2 = time.perf_counter()
        world.close()
        specs.append(spec)
        print(f"{rt:12s} {t1 - t0:8.3f}s {t2 - t1:7.3f}s {len(spec.objects):8d} "
              f"{len(free_positions(spec)):10d}")
    for size in (128, 224):
        n, total = 0, 0.0
        for spec in specs:
            free = free_positions(spec)[::7][:8]
            with SceneWorld(spec, size) as world:
                world.render(*free[0], 0, 0)  # warm-up
                t0 = time.perf_counter()
                for x, z in free:
                    for rot in ROTATIONS[::2]:
                        world.render(float(x), float(z), rot, 30 if rot % 90 else 0)
                        n += 1
                total += time.perf_counter() - t0
        print(f"render {size}px: {1000 * total / n:.2f} ms/image ({n} images, all room types)")


if __name__ == "__main__":
    main()
