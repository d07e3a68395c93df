"""The learned detector of ``learned`` perception: a small fully convolutional network on the frame.

Trained once per build, before any scene is detected, on frames of the **training rooms
only** (:func:`training_rooms`), with the renderer's segmentation as labels; then run over
every state of every split. The network (:func:`network`) reads the RGB frame and gives a
softmax over the 22 categories and background on each cell of a stride-4 grid (32 x 32 at
128 px): three stride-2 convolutions, two dilated ones for context at stride 8, upsampled and
joined with the stride-4 map, a 3x3 and a 1x1 head. A frame's candidates are the connected
regions of cells that agree on a category (:func:`decode`): a box, the best cell's
probability as score, the region's area; up to :data:`MAX_CANDIDATES` per frame, best first.
So a category can be missed (no cell wins), confused (cells won by another), doubled (two
regions) or hallucinated, and the node rows are filled from the candidates by the rule every
mode shares (``toolkit.offline.perception.choose_rows``). Each candidate's appearance
feature is the build's backbone (layer3) pooled in its box, as for every perception.

Why a network of its own: the build's backbone is a randomly initialized ResNet18 (no
weights are downloaded), and a linear head on its maps (this module's version 1) reached
mAP@0.5 0.008 on the ``realistic`` recipe's val rooms; this network, trained on the same
2,992 frames, reaches 0.124 (docs/dataset.md, "Perception").

Deterministic: training frames are a seeded draw, and training is seeded minibatch Adam in
one thread, so every run of a recipe (a resumed build, a shard on another host with the same
torch) trains the same weights; their sha256 is the detector's identity in the file's
``perception`` attribute and in the observation contract. Probabilities are rounded to
float16 before decoding, as the file stores maps, so a thread count's rounding does not reach
the candidates.
"""

from __future__ import annotations

import hashlib
import time

import numpy as np

from toolkit.constants import NUM_CATEGORIES
from toolkit.offline.schema import MAX_CANDIDATES

# MAX_CANDIDATES: candidates per frame (DETR keeps 100 at 300 px; these frames are 32-128 px)
DETECTOR_VERSION = 2
TRAIN_ROOMS = 4  # training rooms per room type the detector learns from
TRAIN_FRAMES = 3000  # frames drawn from them, evenly per room
TRAIN_EPOCHS = 16
BATCH_SIZE = 64
LEARNING_RATE = 3e-3  # the one-cycle schedule's peak
STRIDE = 4  # pixels per grid cell
WIDTHS = (16, 32, 64)  # channels at strides 2, 4, 8
CELL_SHARE = 0.25  # a cell is labelled with the category covering at least this share of it
MIN_SCORE = 0.3  # cells whose winning probability is below this are background
BACKGROUND = NUM_CATEGORIES  # the head's last class
SIZE_BINS = (("small", 0.0, 0.01), ("medium", 0.01, 0.1), ("large", 0.1, 1.01))  # box area, fraction of the image


def network():
    """The untrained cell network (a ``torch.nn.Module``: (B, 3, H, W) normalized RGB ->
    (B, 23, ceil(H / 4), ceil(W / 4)) logits)."""
    import torch
    from torch import nn

    a, b, c = WIDTHS

    class CellNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.fine = nn.Sequential(nn.Conv2d(3, a, 3, 2, 1), nn.ReLU(), nn.Conv2d(a, b, 3, 2, 1), nn.ReLU())
            self.coarse = nn.Sequential(nn.Conv2d(b, c, 3, 2, 1), nn.ReLU(),
                                        nn.Conv2d(c, c, 3, 1, 1), nn.ReLU(),
                                        nn.Conv2d(c, c, 3, 1, 2, dilation=2), nn.ReLU())
            self.head = nn.Sequential(nn.Conv2d(b + c, 48, 3, 1, 1), nn.ReLU(), nn.Conv2d(48, BACKGROUND + 1, 1))

        def forward(self, x):
            fine = self.fine(x)
            coarse = nn.functional.interpolate(self.coarse(fine), size=fine.shape[2:], mode="nearest")
            return self.head(torch.cat([fine, coarse], 1))

    return CellNet()


def normalized(rgb: np.ndarray):
    """(B, H, W, 3) uint8 frames as the network's (B, 3, H, W) float32 input."""
    import torch

    return (torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float() / 255.0 - 0.5) / 0.25


class CellDetector:
    """A trained network: its weights (numpy, picklable to build workers) and identity."""

    def __init__(self, state: dict[str, np.ndarray], identity: dict):
        self.state, self.identity = state, identity  # identity: JSON-able: arch, version, frames, scenes, sha256
        self._net = None

    def __getstate__(self):
        return {"state": self.state, "identity": self.identity}

    def __setstate__(self, d):
        self.__init__(d["state"], d["identity"])

    def probabilities(self, rgb: np.ndarray, batch: int = 128) -> np.ndarray:
        """(B, 23, ceil(H / 4), ceil(W / 4)) float32 class probabilities of (B, H, W, 3) uint8 frames,
        rounded to float16."""
        import torch

        if self._net is None:
            self._net = network().eval()
            self._net.load_state_dict({k: torch.from_numpy(v) for k, v in self.state.items()})
        out = []
        with torch.inference_mode():
            for start in range(0, len(rgb), batch):
                out.append(torch.softmax(self._net(normalized(rgb[start:start + batch])), 1).numpy())
        return np.concatenate(out).astype(np.float16).astype(np.float32)


def cell_labels(category: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """(gh, gw) int64 label of each cell: the category covering most of it (at least
    :data:`CELL_SHARE`), else :data:`BACKGROUND`."""
    h, w = category.shape
    gh, gw = grid
    out = np.full(grid, BACKGROUND, np.int64)
    ys = np.linspace(0, h, gh + 1).round().astype(int)
    xs = np.linspace(0, w, gw + 1).round().astype(int)
    for i in range(gh):
        for j in range(gw):
            cell = category[ys[i]:ys[i + 1], xs[j]:xs[j + 1]].ravel()
            cell = cell[cell >= 0]
            if cell.size == 0:
                continue
            counts = np.bincount(cell, minlength=NUM_CATEGORIES)
            c = int(np.argmax(counts))
            if counts[c] >= CELL_SHARE * (ys[i + 1] - ys[i]) * (xs[j + 1] - xs[j]):
                out[i, j] = c
    return out


def decode(prob: np.ndarray, depth: np.ndarray) -> dict[str, np.ndarray]:
    """One frame's candidates from its (23, gh, gw) probabilities: ``labels``, ``scores``,
    ``boxes`` (normalized), ``areas`` (region cells as a fraction of the grid) and ``depths``
    (mean depth in the box), at most :data:`MAX_CANDIDATES`, best score first."""
    from scipy.ndimage import find_objects, label

    _, gh, gw = prob.shape
    h, w = depth.shape
    best = prob.argmax(axis=0)
    top = prob.max(axis=0)
    rows = []
    for c in np.unique(best[(best != BACKGROUND) & (top >= MIN_SCORE)]):
        regions, n = label((best == c) & (top >= MIN_SCORE))
        for k, sl in enumerate(find_objects(regions)):
            mask = regions[sl] == k + 1
            score = float(prob[c][sl][mask].max())
            box = (sl[1].start / gw, sl[0].start / gh, sl[1].stop / gw, sl[0].stop / gh)
            y1, y2 = int(box[1] * h), max(int(round(box[3] * h)), int(box[1] * h) + 1)
            x1, x2 = int(box[0] * w), max(int(round(box[2] * w)), int(box[0] * w) + 1)
            rows.append((score, int(c), box, mask.sum() / (gh * gw), float(depth[y1:y2, x1:x2].mean())))
    rows.sort(key=lambda r: (-r[0], r[1], r[2]))
    rows = rows[:MAX_CANDIDATES]
    n = len(rows)
    return {"labels": np.array([r[1] for r in rows], np.int64),
            "scores": np.array([r[0] for r in rows], np.float32),
            "boxes": np.array([r[2] for r in rows], np.float32).reshape(n, 4),
            "areas": np.array([r[3] for r in rows], np.float32),
            "depths": np.array([r[4] for r in rows], np.float32)}


# ---------------------------------------------------------------------- training
def training_rooms(cfg) -> list[tuple[str, str, str, int]]:
    """The plan rows (scene_id, room_type, split, seed) the detector learns from: the first
    :data:`TRAIN_ROOMS` **training** rooms of each room type of ``cfg``'s recipe, whatever
    the build's own scene counts (a room of the recipe is the same in every build of it), so
    the detector, like every scene, is a function of the recipe alone."""
    from dataclasses import replace

    from toolkit.offline.presets import scene_plan

    return scene_plan(replace(cfg, train_scenes=TRAIN_ROOMS, val_scenes=0, test_scenes=0))


def sample_states(cfg, room_type: str, seed: int, count: int, salt: int):
    """(spec, states, sorted indices of ``count`` states drawn by seed) of one room."""
    from toolkit.offline.graph import grid_states
    from toolkit.scenes import SceneConfig, free_positions, generate_scene

    spec = generate_scene(room_type, seed, SceneConfig(size_scale=cfg.scene_scale(room_type)))
    states = grid_states(free_positions(spec))
    rng = np.random.default_rng([cfg.seed, seed, salt])
    pick = np.sort(rng.choice(len(states), size=min(len(states), count), replace=False))
    return spec, states, pick


def render_states(spec, states, image_size: int):
    from toolkit.scenes import SceneWorld

    with SceneWorld(spec, image_size) as world:
        return [world.render(float(x), float(z), int(r), int(h)) for x, z, r, h in states]


def train_detector(cfg, progress: bool = False) -> CellDetector:
    """The detector of ``cfg``'s recipe, trained on frames of its training rooms
    (:func:`training_rooms`): seeded minibatch Adam with a one-cycle schedule, horizontal
    flips, cross-entropy per cell with class weights that balance background against the
    objects, in one thread."""
    import torch

    t0 = time.perf_counter()
    rooms = training_rooms(cfg)
    per_room = max(1, TRAIN_FRAMES // len(rooms))
    rgb, labels = [], []
    side = -(-cfg.image_size // STRIDE)  # the network's grid: two stride-2 convolutions, padded
    grid = (side, side)
    for _, room_type, split, seed in rooms:
        assert split == "train"
        spec, states, pick = sample_states(cfg, room_type, seed, per_room, salt=7)
        for f in render_states(spec, states[pick], cfg.image_size):
            rgb.append(f.rgb)
            labels.append(cell_labels(f.category, grid))
    render_s = time.perf_counter() - t0
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same sums in the same order on every run
    try:
        torch.manual_seed(cfg.seed)
        net = network()
        x, y = normalized(np.stack(rgb)), torch.from_numpy(np.stack(labels))
        counts = torch.bincount(y.ravel(), minlength=BACKGROUND + 1).float()
        class_w = torch.where(counts > 0, counts.sum() / (counts.clamp(min=1) * (counts > 0).sum()), 0.0).sqrt()
        batches = max(1, len(x) // BATCH_SIZE)
        opt = torch.optim.Adam(net.parameters(), lr=LEARNING_RATE)
        schedule = torch.optim.lr_scheduler.OneCycleLR(opt, LEARNING_RATE, total_steps=TRAIN_EPOCHS * batches)
        gen = torch.Generator().manual_seed(cfg.seed)
        for _ in range(TRAIN_EPOCHS):
            order = torch.randperm(len(x), generator=gen)
            for i in range(batches):
                idx = order[i * BATCH_SIZE:(i + 1) * BATCH_SIZE]
                flip = torch.rand(len(idx), generator=gen) < 0.5
                xb = torch.where(flip[:, None, None, None], x[idx].flip(-1), x[idx])
                yb = torch.where(flip[:, None, None], y[idx].flip(-1), y[idx])
                loss = torch.nn.functional.cross_entropy(net(xb), yb, weight=class_w)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                schedule.step()
        state = {k: v.detach().numpy().copy() for k, v in net.state_dict().items()}
    finally:
        torch.set_num_threads(threads)
    digest = hashlib.sha256(b"".join(state[k].tobytes() for k in sorted(state))).hexdigest()[:16]
    identity = {"arch": "cell-cnn", "version": DETECTOR_VERSION, "input": "rgb", "stride": STRIDE,
                "max_candidates": MAX_CANDIDATES, "train_frames": len(rgb), "epochs": TRAIN_EPOCHS,
                "train_scenes": [row[0] for row in rooms], "sha256": digest}
    if progress:
        print(f"detector: trained on {len(rgb)} frames of {len(rooms)} training rooms in "
              f"{time.perf_counter() - t0:.0f}s (rendering {render_s:.0f}s)")
    return CellDetector(state, identity)


# ---------------------------------------------------------------------- quality
def average_precision(scores: np.ndarray, hits: np.ndarray, positives: int) -> float:
    """All-point interpolated AP (PASCAL VOC 2010+) of detections ``scores`` whose matches to
    the ``positives`` ground-truth objects are ``hits``."""
    if positives == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    tp = np.cumsum(hits[order])
    fp = np.cumsum(~hits[order])
    recall = tp / positives
    precision = tp / np.maximum(tp + fp, 1)
    r = np.concatenate([[0.0], recall, [recall[-1] if len(recall) else 0.0]])
    p = np.concatenate([[0.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    return float(np.sum((r[1:] - r[:-1]) * p[1:]))


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) IoU of x1, y1, x2, y2 boxes."""
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=-1)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], axis=-1)  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-12)


def match_frame(cands: dict, truth: dict, threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(hits per candidate, found per ground-truth instance): greedy matching by score at
    IoU >= ``threshold`` within each category, each instance matched at most once."""
    hits = np.zeros(len(cands["labels"]), bool)
    found = np.zeros(len(truth["labels"]), bool)
    if len(hits) and len(found):
        overlap = iou(cands["boxes"], truth["boxes"])
        for k in np.argsort(-cands["scores"], kind="stable"):
            ok = (truth["labels"] == cands["labels"][k]) & ~found & (overlap[k] >= threshold)
            if ok.any():
                j = int(np.flatnonzero(ok)[np.argmax(overlap[k][ok])])
                hits[k], found[j] = True, True
    return hits, found


def detector_quality(cfg, detector: CellDetector, split: str = "val", frames: int = 1000) -> dict:
    """mAP@0.5 over the categories present, and recall per category and size bin
    (:data:`SIZE_BINS`, by true box area), on a seeded draw of ``frames`` states of the
    ``split`` rooms of ``cfg``'s plan; ground truth is every visible instance's exact box."""
    from toolkit.constants import CATEGORIES
    from toolkit.offline.perception import oracle_candidates
    from toolkit.offline.presets import scene_plan

    rooms = [row for row in scene_plan(cfg) if row[2] == split]
    scores: list[list[float]] = [[] for _ in range(NUM_CATEGORIES)]
    hits: list[list[bool]] = [[] for _ in range(NUM_CATEGORIES)]
    positives = np.zeros(NUM_CATEGORIES, np.int64)
    size_found = np.zeros((NUM_CATEGORIES, len(SIZE_BINS)), np.int64)
    size_total = np.zeros((NUM_CATEGORIES, len(SIZE_BINS)), np.int64)
    used = 0
    for _, room_type, _, seed in rooms:
        spec, states, pick = sample_states(cfg, room_type, seed, max(1, frames // max(len(rooms), 1)), salt=11)
        batch = render_states(spec, states[pick], cfg.image_size)
        for start in range(0, len(batch), 128):
            chunk = batch[start:start + 128]
            prob = detector.probabilities(np.stack([f.rgb for f in chunk]))
            for k, f in enumerate(chunk):
                used += 1
                cands = decode(prob[k], f.depth)
                if not (f.instance >= 0).any():
                    truth = {"labels": np.zeros(0, np.int64), "boxes": np.zeros((0, 4), np.float32)}
                else:
                    truth = oracle_candidates(f.instance, f.category, f.depth, f.distance)
                hit, found = match_frame(cands, truth)
                for c, sc, h in zip(cands["labels"], cands["scores"], hit):
                    scores[c].append(float(sc))
                    hits[c].append(bool(h))
                area = np.prod(truth["boxes"][:, 2:] - truth["boxes"][:, :2], axis=-1)
                for c, a, fd in zip(truth["labels"], area, found):
                    positives[c] += 1
                    b = next(i for i, (_, lo, hi) in enumerate(SIZE_BINS) if lo <= a < hi)
                    size_total[c, b] += 1
                    size_found[c, b] += int(fd)
    ap = {CATEGORIES[c]: average_precision(np.array(scores[c]), np.array(hits[c], bool), int(positives[c]))
          for c in range(NUM_CATEGORIES) if positives[c] > 0}
    recall = {CATEGORIES[c]: {name: (float(size_found[c, b] / size_total[c, b]) if size_total[c, b] else None)
                              for b, (name, _, _) in enumerate(SIZE_BINS)}
              for c in range(NUM_CATEGORIES) if positives[c] > 0}
    overall = {name: (float(size_found[:, b].sum() / size_total[:, b].sum()) if size_total[:, b].sum() else None)
               for b, (name, _, _) in enumerate(SIZE_BINS)}
    return {"split": split, "frames": used, "mAP50": float(np.mean(list(ap.values()))) if ap else float("nan"),
            "ap50": ap, "recall_by_size": recall, "recall_by_size_all": overall,
            "false_positives_per_frame": float(sum((~np.array(h, bool)).sum() for h in hits) / max(used, 1))}
