"""Perception for the offline dataset: the ResNet18 backbone, candidates and node rows.

The paper uses DETR detections and SARPN depth. Here a recipe's ``perception`` decides the
candidates: ``oracle`` (every visible instance of the renderer's segmentation, exact),
``noisy`` (the oracle degraded by :class:`NoiseConfig`) or ``learned``
(``toolkit.offline.detector``). In every mode a category's node row is its best candidate
by :func:`choose_rows`, which reads only what a detector outputs; goals are ground truth
(:func:`ground_truth`). The appearance vector is the backbone's map pooled inside the box:
the same node layout as the authors' code.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from toolkit.constants import MIN_TARGET_PIXEL_FRACTION, NUM_CATEGORIES, SUCCESS_DISTANCE
from toolkit.errors import CrgnavError
from toolkit.io import sha256_file

FEATURE_CHANNELS = 512  # ResNet18 layer4
APPEARANCE_DIM = 256  # ResNet18 layer3: twice layer4's resolution, so boxes pool meaningfully
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


SMALL_AREA = 0.01  # noisy perception: a detection of this area (1 % of the image) is "small"


@dataclass(frozen=True)
class NoiseConfig:
    """The parametric detector-noise model of ``noisy`` perception; all zeros is the exact oracle."""

    miss_prob: float = 0.0  # a visible category is dropped with this probability
    box_jitter: float = 0.0  # std of the box-corner noise, as a fraction of the image size
    false_positive_rate: float = 0.0  # expected hallucinated categories per frame
    depth_noise: float = 0.0  # std of the relative error of a detection's depth
    # extra miss probability of a vanishingly small detection; it falls as exp(-area / SMALL_AREA)
    small_miss_prob: float = 0.0

    @classmethod
    def of(cls, cfg) -> NoiseConfig:
        """The noise model of a build config (``toolkit.offline.presets.BuildConfig``)."""
        return cls(cfg.miss_prob, cfg.box_jitter, cfg.false_positive_rate, cfg.depth_noise, cfg.small_miss_prob)

    @property
    def enabled(self) -> bool:
        return any(v > 0 for v in asdict(self).values())

    def miss_probability(self, area: float) -> float:
        """The chance a true detection of ``area`` (fraction of the image) is dropped."""
        return self.miss_prob + (1 - self.miss_prob) * self.small_miss_prob * float(np.exp(-area / SMALL_AREA))

    def validate(self) -> None:
        for name in ("miss_prob", "small_miss_prob", "depth_noise"):
            if not 0 <= getattr(self, name) <= 1:
                raise CrgnavError(f"noise {name} must be in [0, 1], got {getattr(self, name)}")
        if self.box_jitter < 0 or self.false_positive_rate < 0:
            raise CrgnavError("noise box jitter and false-positive rate must be >= 0")


# ---------------------------------------------------------------------- backbone
def feature_hw(image_size: int) -> tuple[int, int]:
    """Spatial size of ResNet18's layer4 map for a square image (stride 32, ceil)."""
    side = image_size
    for _ in range(5):
        side = (side + 1) // 2
    return side, side


def load_backbone(weights: str, seed: int):
    """ResNet18 up to layer4, and a JSON-able identity recorded in the file.

    ``weights`` is ``random`` (seeded, works offline), ``imagenet`` (torchvision's weights,
    from the local cache or downloaded) or a path to a state dict.
    """
    import torch
    import torchvision

    if weights == "random":
        torch.manual_seed(seed)
        model = torchvision.models.resnet18(weights=None)
        identity = {"arch": "resnet18", "weights": "random", "seed": seed}
    elif weights == "imagenet":
        enum = torchvision.models.ResNet18_Weights.IMAGENET1K_V1
        cache = Path(torch.hub.get_dir()) / "checkpoints" / Path(enum.url).name
        try:
            model = torchvision.models.resnet18(weights=enum)
        except Exception as exc:  # no network, or a broken cache
            raise CrgnavError(
                f"ImageNet weights for ResNet18 are not cached at {cache} and could not be "
                f"downloaded ({type(exc).__name__}); copy {Path(enum.url).name} there from a "
                "machine with internet, pass --backbone PATH to a state dict, or use "
                "--backbone random"
            ) from None
        identity = {"arch": "resnet18", "weights": "imagenet", "source": enum.url}
    else:
        path = Path(weights)
        if not path.is_file():
            raise CrgnavError(f"backbone must be 'random', 'imagenet' or a state-dict file; {path} not found")
        model = torchvision.models.resnet18(weights=None)
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            model.load_state_dict(state)
        except Exception as exc:
            raise CrgnavError(f"{path} is not a ResNet18 state dict ({str(exc).splitlines()[0][:120]})") from None
        digest = sha256_file(path)[:16]
        identity = {"arch": "resnet18", "weights": "file", "path": str(path), "sha256": digest}
    model.eval()
    return model, identity


class Backbone:
    """Runs ResNet18 on uint8 frames; returns (layer3, layer4) maps as float32 arrays.

    ``device`` ("cpu", "cuda:0", ...): where the pass runs, in fp32 on every device (the
    frames go there as uint8, the maps come back to the host); a GPU's maps equal the CPU's
    up to float rounding, which the file's float16 storage mostly absorbs.
    """

    def __init__(self, weights: str, seed: int, device: str = "cpu"):
        import torch

        self.device = torch.device(device)
        self.model, self.identity = load_backbone(weights, seed)
        self.model.to(self.device)
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)

    def __call__(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(layer3, layer4) maps of (B, H, W, 3) uint8 frames."""
        import torch

        from toolkit.device import to_device

        m = self.model
        with torch.inference_mode():
            x = to_device(torch.from_numpy(np.ascontiguousarray(rgb)), self.device)  # (B, H, W, 3) uint8
            x = x.permute(0, 3, 1, 2).float() / 255.0
            x = (x - self._mean) / self._std
            x = m.maxpool(m.relu(m.bn1(m.conv1(x))))
            l3 = m.layer3(m.layer2(m.layer1(x)))
            l4 = m.layer4(l3)
        # float(): a no-op unless under autocast
        return tuple(t.float().cpu().numpy() for t in (l3, l4))


# ---------------------------------------------------------------------- detections
# How a dataset's node rows were chosen among a category's candidates (the file's
# ``perception`` attribute records it). ``score`` is what a real detector allows: the
# highest score, then the largest area, then the nearest, then the first candidate.
# ``success-first`` is the rule of files built before the attribute existed: the oracle
# preferred the instance that passes the success test, so the Done decision saw a goal
# instance picked by the ground truth.
ROW_RULE = "score"
LEGACY_ROW_RULE = "success-first"


@dataclass
class Detections:
    """Per-frame detection rows (the observation) and ground-truth visibility, one row per category.

    The rows (boxes .. area) come from the candidates by :func:`choose_rows`; ``pixels``,
    ``distance`` and ``goal`` are the ground truth of the category's instance that decides
    the success test (one that passes it when any does), never read by a model.
    """

    boxes: np.ndarray  # (N, 4) float32 normalized x1, y1, x2, y2
    confidence: np.ndarray  # (N,) float32
    depth: np.ndarray  # (N,) float32 mean depth in the box
    present: np.ndarray  # (N,) bool
    area: np.ndarray  # (N,) float32 the row's mask area, fraction of the image
    pixels: np.ndarray  # (N,) int32 visible pixels of the goal-deciding instance
    distance: np.ndarray  # (N,) float32 nearest visible pixel of the goal-deciding instance
    goal: np.ndarray  # (N,) bool Done succeeds for that category here


def empty_detections() -> Detections:
    return Detections(
        boxes=np.zeros((NUM_CATEGORIES, 4), np.float32),
        confidence=np.zeros(NUM_CATEGORIES, np.float32),
        depth=np.zeros(NUM_CATEGORIES, np.float32),
        present=np.zeros(NUM_CATEGORIES, bool),
        area=np.zeros(NUM_CATEGORIES, np.float32),
        pixels=np.zeros(NUM_CATEGORIES, np.int32),
        distance=np.full(NUM_CATEGORIES, np.inf, np.float32),
        goal=np.zeros(NUM_CATEGORIES, bool),
    )


def choose_rows(labels: np.ndarray, scores: np.ndarray, areas: np.ndarray, depths: np.ndarray) -> np.ndarray:
    """(N,) int: the candidate that fills each category's node row, -1 where none has the label.

    The rule of :data:`ROW_RULE`, the same for every perception mode: highest score, then
    largest area, then nearest (smallest depth), then the lowest candidate index. It reads
    nothing but what a detector outputs.
    """
    rows = np.full(NUM_CATEGORIES, -1, np.int64)
    order = np.lexsort((np.arange(len(labels)), depths, -areas, -scores))  # last key is primary
    for k in order[::-1]:  # the best candidate is written last
        if labels[k] >= 0:
            rows[labels[k]] = k
    return rows


def oracle_candidates(instance: np.ndarray, category: np.ndarray, depth: np.ndarray,
                      distance: np.ndarray) -> dict[str, np.ndarray]:
    """Every visible instance of one frame as a candidate with score 1 and its exact box.

    Returns ``labels``, ``scores``, ``boxes`` (normalized), ``areas`` (visible pixels as a
    fraction of the image), ``depths`` (mean depth in the box), and the ground truth
    ``pixels`` and ``min_distance`` of each instance, in order of instance id.
    """
    h, w = instance.shape
    flat_inst = instance.ravel()
    visible = flat_inst >= 0
    ids = flat_inst[visible]
    uniq, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
    n = len(uniq)
    min_dist = np.full(n, np.inf, np.float32)
    np.minimum.at(min_dist, inverse, distance.ravel()[visible])
    labels = np.zeros(n, np.int64)
    labels[inverse] = category.ravel()[visible]
    boxes = np.zeros((n, 4), np.float32)
    depths = np.zeros(n, np.float32)
    for k, i in enumerate(uniq):
        ys, xs = np.nonzero(instance == i)
        x1, x2, y1, y2 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
        boxes[k] = (x1 / w, y1 / h, x2 / w, y2 / h)
        depths[k] = float(depth[y1:y2, x1:x2].mean())
    return {"labels": labels, "scores": np.ones(n, np.float32), "boxes": boxes,
            "areas": (counts / (h * w)).astype(np.float32), "depths": depths,
            "pixels": counts.astype(np.int32), "min_distance": min_dist}


def ground_truth(cands: dict[str, np.ndarray], out: Detections, threshold: float) -> None:
    """Fill ``out.goal``, ``pixels`` and ``distance`` from the oracle candidates: per category,
    the instance that passes the success test when one does, else the most visible one (then
    the lowest id). Success and L_opt are ground truth; this never touches a node row."""
    labels, pixels, dist = cands["labels"], cands["pixels"], cands["min_distance"]
    success = (pixels >= threshold) & (dist <= SUCCESS_DISTANCE)
    order = np.lexsort((np.arange(len(labels)), -pixels, ~success))
    for k in order[::-1]:
        c = labels[k]
        out.goal[c], out.pixels[c], out.distance[c] = success[k], pixels[k], dist[k]


def fill_rows(out: Detections, labels, scores, boxes, areas, depths) -> np.ndarray:
    """Write the node rows chosen by :func:`choose_rows` into ``out``; return the choice."""
    rows = choose_rows(labels, scores, areas, depths)
    for c in np.flatnonzero(rows >= 0):
        k = rows[c]
        out.boxes[c], out.confidence[c], out.depth[c] = boxes[k], scores[k], depths[k]
        out.area[c], out.present[c] = areas[k], True
    return rows


def detect(instance: np.ndarray, category: np.ndarray, depth: np.ndarray, distance: np.ndarray) -> Detections:
    """Oracle detections from one frame's segmentation: every visible instance is a candidate
    with score 1 and its exact box, the rows chosen by :func:`choose_rows` (so the most
    visible instance, then the nearest); goals are the ground truth (:func:`ground_truth`), so
    ``goal == (pixels >= threshold) & (distance <= 1.5 m)`` holds row by row."""
    h, w = instance.shape
    out = empty_detections()
    if not (instance >= 0).any():
        return out
    cands = oracle_candidates(instance, category, depth, distance)
    fill_rows(out, cands["labels"], cands["scores"], cands["boxes"], cands["areas"], cands["depths"])
    ground_truth(cands, out, MIN_TARGET_PIXEL_FRACTION * h * w)
    return out


def apply_noise(det: Detections, depth: np.ndarray, noise: NoiseConfig, rng: np.random.Generator) -> None:
    """Degrade detections in place (size-dependent misses, box jitter, depth error, false
    positives); goals stay exact."""
    if not noise.enabled:
        return
    h, w = depth.shape
    for c in np.flatnonzero(det.present):
        if rng.random() < noise.miss_probability(float(det.area[c])):
            det.present[c] = False
            det.boxes[c] = 0
            det.confidence[c] = 0
            det.depth[c] = 0
            det.area[c] = 0
            continue
        if noise.depth_noise > 0:
            det.depth[c] = max(0.0, float(det.depth[c]) * (1.0 + rng.normal(0.0, noise.depth_noise)))
        box = det.boxes[c] + rng.normal(0.0, noise.box_jitter, 4).astype(np.float32)
        box = np.clip(box, 0.0, 1.0)
        x1, x2 = sorted((box[0], box[2]))
        y1, y2 = sorted((box[1], box[3]))
        det.boxes[c] = (x1, y1, max(x2, x1 + 1.0 / w), max(y2, y1 + 1.0 / h))
        det.confidence[c] = float(rng.uniform(0.6, 1.0))
    for _ in range(rng.poisson(noise.false_positive_rate)):
        c = int(rng.integers(NUM_CATEGORIES))
        if det.present[c]:
            continue
        cx, cy = rng.uniform(0.1, 0.9, 2)
        bw, bh = rng.uniform(0.05, 0.3, 2)
        x1, y1 = max(0.0, cx - bw / 2), max(0.0, cy - bh / 2)
        x2, y2 = min(1.0, cx + bw / 2), min(1.0, cy + bh / 2)
        det.boxes[c] = (x1, y1, x2, y2)
        det.present[c] = True
        det.confidence[c] = float(rng.uniform(0.3, 0.7))
        det.depth[c] = float(depth[int(y1 * h) : max(int(y2 * h), int(y1 * h) + 1),
                                   int(x1 * w) : max(int(x2 * w), int(x1 * w) + 1)].mean())


def pool_boxes(fmap: np.ndarray, boxes: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Average ``fmap`` (C, h, w) over each present box's cells: (N, C)."""
    c, fh, fw = fmap.shape
    out = np.zeros((len(boxes), c), np.float32)
    for k in np.flatnonzero(present):
        x1, y1, x2, y2 = boxes[k]
        i0, i1 = int(np.floor(y1 * fh)), max(int(np.ceil(y2 * fh)), int(np.floor(y1 * fh)) + 1)
        j0, j1 = int(np.floor(x1 * fw)), max(int(np.ceil(x2 * fw)), int(np.floor(x1 * fw)) + 1)
        out[k] = fmap[:, min(i0, fh - 1) : min(i1, fh), min(j0, fw - 1) : min(j1, fw)].mean(axis=(1, 2))
    return out


def noise_json(noise: NoiseConfig) -> str:
    return json.dumps(asdict(noise) | {"enabled": noise.enabled})


# ---------------------------------------------------------------------- the file's perception
def perception_json(cfg, detector: dict | None = None) -> str:
    """The ``perception`` file attribute of a build of ``cfg``: its mode, the row rule, and
    the noise model (noisy) or the detector's identity (learned)."""
    record: dict = {"mode": cfg.perception, "rule": ROW_RULE}
    if cfg.perception == "noisy":
        record["noise"] = asdict(NoiseConfig.of(cfg))
    if detector is not None:
        record["detector"] = detector
    return json.dumps(record, sort_keys=True)


def perception_of(attrs) -> dict:
    """A file's perception record; a file built before recipes named one (no ``perception``
    attribute) reads as ``{"mode": "legacy", "rule": "success-first", "noise": enabled}``."""
    from toolkit.offline.schema import PERCEPTION_ATTR

    if PERCEPTION_ATTR in attrs:
        try:
            record = json.loads(attrs[PERCEPTION_ATTR])
        except (TypeError, ValueError):
            raise CrgnavError(f"the {PERCEPTION_ATTR} attribute does not parse "
                              f"({str(attrs[PERCEPTION_ATTR])[:40]!r})") from None
        if not isinstance(record, dict) or not isinstance(record.get("mode"), str):
            raise CrgnavError(f"the {PERCEPTION_ATTR} attribute is not a perception record (no mode)")
        return record
    try:
        noisy = bool(json.loads(attrs.get("noise", "{}")).get("enabled", False))
    except (TypeError, ValueError, AttributeError):
        noisy = False
    return {"mode": "legacy", "rule": LEGACY_ROW_RULE, "noise": noisy}


def contract_perception(attrs) -> dict:
    """What of a file's perception a model's observations depend on: the mode, the row rule
    and the detector (learned); the noise levels may differ (one model, several noise levels)."""
    record = perception_of(attrs)
    out = {"mode": record["mode"], "rule": record.get("rule")}
    detector = record.get("detector")
    if isinstance(detector, dict):
        out["detector"] = detector.get("sha256")
    return out
