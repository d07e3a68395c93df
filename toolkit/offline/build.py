"""``toolkit build-dataset``: render every state of every scene into one HDF5 file.

:class:`BuildSource` is the procedural scene source of the dataset writer
(:mod:`toolkit.offline.writer`): per scene a room from the generator, every state rendered,
passed through the backbone and detected. The writer does the rest: each scene goes to its
own part file (``OUT.parts/ID.h5``, written atomically), and the output is assembled from
finished parts into a temporary file that is renamed over ``OUT``. So ``OUT`` is always a
valid file of complete scenes, Ctrl-C assembles what is finished, and rerunning the same
command skips finished scenes.

Scenes are identified by recipe (the config without its scene counts, see
``BuildConfig.recipe_fingerprint``): building a recipe with more scenes into the same
``OUT``, or with ``--reuse`` of another file of the recipe, builds only the new scenes.
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import ClassVar

import numpy as np

from toolkit.cliconfig import add_dataclass_arguments, check_fields, dataclass_from_args, option
from toolkit.constants import (
    CRGNAV_CITATION,
    DATA_LICENSE,
    MIN_TARGET_PIXEL_FRACTION,
    NUM_CATEGORIES,
)
from toolkit.errors import CrgnavError
from toolkit.offline.presets import COUNT_FIELDS, BuildConfig, load_preset, scene_plan, split_counts
from toolkit.offline.writer import SceneData, dataset_attributes

CHUNK = 128  # states rendered and passed through the backbone together
TIMING_KEYS = ("render", "backbone", "detections", "graph", "write")


@dataclass(frozen=True)
class SceneTask:
    scene_id: str
    room_type: str
    split: str
    seed: int


# ---------------------------------------------------------------------- one scene
_BACKBONES: dict = {}


def _backbone(cfg: BuildConfig, device: str = "cpu"):
    from toolkit.offline.perception import Backbone

    key = (cfg.backbone, cfg.seed, device)
    if key not in _BACKBONES:
        _BACKBONES[key] = Backbone(cfg.backbone, cfg.seed, device)
    return _BACKBONES[key]


def render_scene(task: SceneTask, cfg: BuildConfig, device: str = "cpu", detector=None) -> SceneData:
    """One scene's arrays: every state rendered, passed through the backbone and detected;
    ``info["timing"]`` splits the seconds. ``device``: where the backbone pass runs (not part
    of the build config: the file is the same). ``detector``: the trained
    ``toolkit.offline.detector.CellDetector`` of a learned-perception recipe, whose
    candidates are stored (``candidates/*``) and fill the node rows."""
    from toolkit.offline.detector import decode
    from toolkit.offline.graph import (
        goal_distances,
        grid_states,
        grid_transitions,
        names,
        sample_episodes,
        scene_graph,
    )
    from toolkit.offline.perception import (
        NoiseConfig,
        apply_noise,
        detect,
        empty_detections,
        fill_rows,
        ground_truth,
        oracle_candidates,
        pool_boxes,
    )
    from toolkit.offline.schema import MAX_CANDIDATES
    from toolkit.scenes import SceneConfig, SceneWorld, free_positions, generate_scene

    timing = dict.fromkeys(TIMING_KEYS, 0.0)
    t0 = time.perf_counter()
    spec = generate_scene(task.room_type, task.seed, SceneConfig(size_scale=cfg.scene_scale(task.room_type)))
    positions = free_positions(spec)
    states = grid_states(positions)
    transitions = grid_transitions(positions)
    timing["graph"] += time.perf_counter() - t0
    s = len(states)
    backbone = _backbone(cfg, device)
    noise = NoiseConfig.of(cfg)
    arrays: dict[str, np.ndarray] = {}
    features = appearance = None
    boxes = np.zeros((s, NUM_CATEGORIES, 4), np.float32)
    conf = np.zeros((s, NUM_CATEGORIES), np.float32)
    depth_mean = np.zeros((s, NUM_CATEGORIES), np.float32)
    present = np.zeros((s, NUM_CATEGORIES), bool)
    pixels = np.zeros((s, NUM_CATEGORIES), np.int32)
    distance = np.full((s, NUM_CATEGORIES), np.inf, np.float32)
    goal = np.zeros((s, NUM_CATEGORIES), bool)
    learned = cfg.perception == "learned"
    if learned and detector is None:
        raise CrgnavError("perception 'learned' needs the recipe's trained detector (build_dataset trains it)")
    if learned:
        k_max = MAX_CANDIDATES
        cand = {"candidates/boxes": np.zeros((s, k_max, 4), np.float32),
                "candidates/score": np.zeros((s, k_max), np.float32),
                "candidates/label": np.full((s, k_max), -1, np.int16),
                "candidates/depth": np.zeros((s, k_max), np.float32)}
        cand_appearance = None
    size = cfg.image_size
    if cfg.keep_images:
        arrays["rgb"] = np.zeros((s, size, size, 3), np.uint8)
        arrays["depth"] = np.zeros((s, size, size), np.float16)
    with SceneWorld(spec, size) as world:
        for start in range(0, s, CHUNK):
            stop = min(s, start + CHUNK)
            t = time.perf_counter()
            frames = [world.render(float(x), float(z), int(r), int(h)) for x, z, r, h in states[start:stop]]
            timing["render"] += time.perf_counter() - t
            t = time.perf_counter()
            rgb = np.stack([f.rgb for f in frames])
            l3, l4 = backbone(rgb)
            timing["backbone"] += time.perf_counter() - t
            t = time.perf_counter()
            if features is None:
                features = np.zeros((s, *l4.shape[1:]), np.float16)
                appearance = np.zeros((s, NUM_CATEGORIES, l3.shape[1]), np.float16)
                if learned:
                    cand_appearance = np.zeros((s, MAX_CANDIDATES, l3.shape[1]), np.float16)
            features[start:stop] = l4
            prob = detector.probabilities(rgb) if learned else None
            for k, frame in enumerate(frames):
                i = start + k
                if learned:  # rows from the detector's candidates; goals from the renderer
                    c = decode(prob[k], frame.depth)
                    n = len(c["labels"])
                    det = empty_detections()
                    fill_rows(det, c["labels"], c["scores"], c["boxes"], c["areas"], c["depths"])
                    if (frame.instance >= 0).any():
                        h, w = frame.instance.shape
                        ground_truth(oracle_candidates(frame.instance, frame.category, frame.depth, frame.distance),
                                     det, MIN_TARGET_PIXEL_FRACTION * h * w)
                    cand["candidates/boxes"][i, :n] = c["boxes"]
                    cand["candidates/score"][i, :n] = c["scores"]
                    cand["candidates/label"][i, :n] = c["labels"]
                    cand["candidates/depth"][i, :n] = c["depths"]
                    cand_appearance[i, :n] = pool_boxes(l3[k], c["boxes"], np.ones(n, bool))
                else:
                    det = detect(frame.instance, frame.category, frame.depth, frame.distance)
                if noise.enabled:
                    apply_noise(det, frame.depth, noise, np.random.default_rng([cfg.seed, task.seed, i]))
                boxes[i], conf[i], depth_mean[i], present[i] = det.boxes, det.confidence, det.depth, det.present
                pixels[i], distance[i], goal[i] = det.pixels, det.distance, det.goal
                appearance[i] = pool_boxes(l3[k], det.boxes, det.present)
                if cfg.keep_images:
                    arrays["rgb"][i] = frame.rgb
                    arrays["depth"][i] = frame.depth
            timing["detections"] += time.perf_counter() - t
    t = time.perf_counter()
    graph = scene_graph(states, transitions)
    dist = goal_distances(graph, goal)
    episodes = None
    if task.split != "train":
        episodes = sample_episodes(states, goal, dist, cfg.episodes_per_scene, [cfg.seed, task.seed])
    timing["graph"] += time.perf_counter() - t
    arrays.update({
        "states": states, "transitions": transitions, "goal": goal, "distance": dist,
        "features": features, "detections/boxes": boxes, "detections/confidence": conf,
        "detections/depth": depth_mean, "detections/present": present,
        "detections/appearance": appearance, "visibility/pixels": pixels,
        "visibility/distance": distance,
    })
    if learned:
        arrays.update(cand)
        arrays["candidates/appearance"] = cand_appearance
    attrs = {"room_type": task.room_type, "split": task.split, "seed": task.seed, "spec": spec.to_json()}
    return SceneData(task.scene_id, attrs, arrays, names(states), episodes, {"timing": timing})


def build_scene(task: SceneTask, cfg: BuildConfig, parts_dir: Path, device: str = "cpu", detector=None) -> dict:
    """Build one scene into its part ``parts_dir/ID.h5``; return its size and timing split."""
    from toolkit.offline.writer import write_part

    data = render_scene(task, cfg, device, detector)
    t = time.perf_counter()
    write_part(Path(parts_dir) / f"{task.scene_id}.h5", data, cfg.recipe_fingerprint())
    timing = data.info["timing"]
    timing["write"] += time.perf_counter() - t
    return {"scene_id": task.scene_id, "states": len(data.names), "timing": timing}


def _worker_init(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _build_one(args) -> dict:
    task, cfg, parts_dir, device = args
    return build_scene(task, cfg, Path(parts_dir), device)


@functools.lru_cache(maxsize=4)
def _tasks(cfg: BuildConfig) -> dict[str, SceneTask]:
    return {row[0]: SceneTask(*row) for row in scene_plan(cfg)}


@dataclass(frozen=True)
class BuildSource:
    """The scenes of a build recipe (every ``shard[1]``-th one from ``shard[0]``), each rendered
    and passed through the backbone on ``device``: the procedural source of
    :func:`toolkit.offline.writer.write_dataset`. ``detector``: the trained detector of a
    learned-perception recipe (``toolkit.offline.detector.train_detector``)."""

    cfg: BuildConfig
    shard: tuple[int, int] = (1, 1)
    device: str = "cpu"
    detector: object = None
    label: ClassVar[str] = "build-dataset"
    noun: ClassVar[str] = "build"
    config_word: ClassVar[str] = "recipe"

    def scene_ids(self) -> list[str]:
        k, n = self.shard
        return [row[0] for i, row in enumerate(scene_plan(self.cfg)) if i % n == k - 1]

    def recipe_fingerprint(self) -> str:
        return self.cfg.recipe_fingerprint()

    def config_fingerprint(self) -> str:
        return self.cfg.fingerprint()

    def prepare(self) -> None:
        _backbone(self.cfg, self.device)  # bad weights fail here, before workers start

    def worker_init(self, threads: int) -> None:
        _worker_init(threads)

    def scene(self, scene_id: str) -> SceneData:
        return render_scene(_tasks(self.cfg)[scene_id], self.cfg, self.device, self.detector)

    def file_attributes(self, feature_shape, appearance_dim: int) -> dict:
        from toolkit.offline.perception import NoiseConfig, noise_json, perception_json
        from toolkit.scenes import GENERATOR_VERSION

        cfg = self.cfg
        return dataset_attributes(
            image_size=cfg.image_size, feature_shape=feature_shape, appearance_dim=appearance_dim,
            backbone=_backbone(cfg, self.device).identity,
            noise=noise_json(NoiseConfig.of(cfg)),
            perception=perception_json(cfg, self.detector.identity if self.detector is not None else None),
            config=cfg.to_dict(), config_fingerprint=cfg.fingerprint(), recipe_fingerprint=cfg.recipe_fingerprint(),
            generator_version=str(GENERATOR_VERSION), license=DATA_LICENSE, citation=CRGNAV_CITATION)


def parse_shard(spec: str | None) -> tuple[int, int]:
    if spec is None:
        return 1, 1
    try:
        k, n = (int(v) for v in spec.split("/"))
    except ValueError:
        raise CrgnavError(f"bad shard spec {spec!r}; expected K/N such as 1/4") from None
    if not (n >= 1 and 1 <= k <= n):
        raise CrgnavError(f"bad shard spec {spec!r}; need 1 <= K <= N")
    return k, n


def build_dataset(cfg: BuildConfig, out: Path, workers: int = 1, shard: tuple[int, int] = (1, 1),
                  force: bool = False, progress: bool = True, reuse: list[Path] = (), device: str = "cpu") -> dict:
    """Build (or resume, or grow) ``out``; return a summary with states/s and the timing split.

    Scenes come from, in this order: ``out`` itself (same recipe), the ``reuse`` files (same
    recipe), finished parts of an interrupted run, and new builds (``workers`` processes).
    ``device`` ("cpu", "cuda:N"): where the backbone pass runs, in every worker. The file is
    written by :func:`toolkit.offline.writer.write_dataset` (one writer per ``out``, parts
    removed only once ``out`` is verified to hold them).
    """
    from toolkit.offline.writer import write_dataset

    cfg.validate()
    if not BuildSource(cfg, shard, device).scene_ids():
        raise CrgnavError(f"shard {shard[0]}/{shard[1]} has no scenes")
    detector, detector_s = None, 0.0
    if cfg.perception == "learned":  # one detector per recipe, before any scene is detected
        from toolkit.offline.detector import train_detector

        t = time.perf_counter()
        detector = train_detector(cfg, progress=progress)
        detector_s = time.perf_counter() - t
    source = BuildSource(cfg, shard, device, detector)
    try:
        summary = write_dataset(source, out, workers=workers, force=force, progress=progress, reuse=reuse)
    except KeyboardInterrupt as exc:
        if exc.args and isinstance(exc.args[0], dict):
            raise KeyboardInterrupt(_build_summary(exc.args[0])) from None
        raise
    out_summary = _build_summary(summary)
    if detector is not None:
        from toolkit.offline.detector import detector_quality

        t = time.perf_counter()
        out_summary["detector"] = {"identity": detector.identity, "train_s": detector_s,
                                   "quality": detector_quality(cfg, detector)}
        out_summary["detector"]["quality_s"] = time.perf_counter() - t
    return out_summary


def _build_summary(summary: dict) -> dict:
    totals = dict.fromkeys(TIMING_KEYS, 0.0)
    for res in summary["results"]:
        for key in TIMING_KEYS:
            totals[key] += res["timing"][key]
        totals["write"] += res["write_s"]
    states = sum(res["states"] for res in summary["results"])
    wall = summary["wall_s"]
    return {"out": summary["out"], "scenes": summary["scenes"], "planned": summary["planned"],
            "built_now": len(summary["results"]), "reused": summary["reused"], "states_built_now": states,
            "wall_s": wall, "states_per_s": states / wall if wall > 0 and states else 0.0, "timing_s": totals,
            "interrupted": summary["interrupted"], "assembled": summary["assembled"]}


def detector_line(report: dict) -> str:
    """The build summary's line on its learned detector: val mAP@0.5, recall by size, cost."""
    q = report["quality"]
    recall = ", ".join(f"{k} {v:.2f}" if v is not None else f"{k} -" for k, v in q["recall_by_size_all"].items())
    return (f"detector: mAP@0.5 {q['mAP50']:.3f} on {q['frames']} {q['split']} frames; recall by size {recall}; "
            f"{q['false_positives_per_frame']:.2f} false positives a frame; trained in {report['train_s']:.1f}s "
            f"on {report['identity']['train_frames']} frames of {len(report['identity']['train_scenes'])} "
            f"training rooms, scored in {report['quality_s']:.1f}s")


def _run(todo, cfg, parts_dir, workers, build=None, device: str = "cpu"):
    """(results as they finish, the pool to close or None): ``build`` (default: one scene
    into a part) over the tasks, in this process or in ``workers`` spawned processes."""
    from toolkit.offline.writer import run_jobs

    jobs = [(t, cfg, str(parts_dir), device) for t in todo]
    return run_jobs(build or _build_one, jobs, workers, _worker_init)


# ---------------------------------------------------------------------- CLI
@dataclass(frozen=True)
class BuildDatasetConfig:
    """Options of ``toolkit build-dataset`` (field docstrings are the ``--help`` texts). The
    recipe fields resolve to the :class:`BuildConfig` that decides the dataset's content
    (:meth:`recipe`; the file's ``build_config`` attribute records it); the others say where
    and how the file is built."""

    preset: str = "smoke"
    """recipe: a preset of toolkit/presets (smoke, standard, standard-96, paper, ...) or a .json path"""
    out: str | None = option(None, path=True)
    """output file (default: datasets/build/PRESET.h5)"""
    scenes_per_type: int | None = option(None, min=3)
    """scenes per room type, split 4:1:1 into train/val/test"""
    train_scenes: int | None = option(None, min=0, metavar="N")
    """training scenes per room type (val and test scenes stay the recipe's)"""
    val_scenes: int | None = option(None, min=0, metavar="N")
    """val scenes per room type (the other splits stay the recipe's)"""
    test_scenes: int | None = option(None, min=0, metavar="N")
    """test scenes per room type (the other splits stay the recipe's): more test rooms for tighter intervals"""
    reuse: tuple[str, ...] = option((), repeat=True, metavar="FILE", path=True)
    """copy the scenes this build shares with FILE (built from the same recipe, any scene counts)
    instead of building them; repeatable"""
    image_size: int | None = option(None, min=32, max=512)
    """square render size in pixels (default: the recipe's)"""
    seed: int | None = option(None, min=0)
    """build seed: scene layouts, episodes, random backbone (default: the recipe's)"""
    workers: int = option(os.cpu_count() or 1, min=1)
    """parallel scene builders (default: cores)"""
    backbone: str | None = None
    """ResNet18 weights: random | imagenet | PATH to a state dict (default: the recipe's)"""
    keep_images: bool | None = None
    """also store RGB and depth, for visualization (default: the recipe's)"""
    perception: str | None = option(None, choices=("oracle", "noisy", "learned"))
    """where the node rows come from: oracle | noisy | learned (default: the recipe's; --noise implies noisy)"""
    noise: str | None = option(None, metavar="MISS,JITTER,FP")
    """detector noise of noisy perception: miss probability, box jitter, false positives per frame"""
    shard: str | None = option(None, metavar="K/N")
    """build only the K-th of N disjoint scene subsets"""
    device: str = "auto"
    """where the backbone (ResNet18) pass runs: auto (CUDA when present, else the CPU), cpu, cuda or cuda:N"""
    force: bool = False
    """rebuild from scratch"""
    progress: bool = True
    """progress bars"""

    def recipe(self) -> BuildConfig:
        """The preset with these options' overrides, checked (:meth:`BuildConfig.validate`)."""
        from toolkit.offline.perception import NoiseConfig

        cfg = load_preset(self.preset)
        overrides: dict = {}
        if self.scenes_per_type is not None:
            overrides.update(zip(COUNT_FIELDS, split_counts(self.scenes_per_type)))
        for name in (*COUNT_FIELDS, "image_size", "seed", "backbone", "keep_images", "perception"):
            if getattr(self, name) is not None:
                overrides[name] = getattr(self, name)
        if self.noise:
            try:
                miss, jitter, fp = (float(v) for v in self.noise.split(","))
            except ValueError:
                raise CrgnavError(f"bad --noise {self.noise!r}; expected MISS,JITTER,FP such as 0.1,0.02,0.2") from None
            overrides.update(miss_prob=miss, box_jitter=jitter, false_positive_rate=fp)
            overrides.setdefault("perception", "noisy")
        cfg = replace(cfg, **overrides)
        NoiseConfig.of(cfg).validate()
        cfg.validate()
        return cfg

    def out_path(self, recipe: BuildConfig) -> Path:
        return Path(self.out) if self.out else Path("datasets/build") / f"{recipe.preset}.h5"

    def validate(self) -> BuildDatasetConfig:
        """Every option checked, the recipe resolved: one error line before any work."""
        from toolkit.limits import check_workers

        check_fields(self)
        self.recipe()
        parse_shard(self.shard)
        check_workers(self.workers)
        if self.backbone not in (None, "random", "imagenet") and not Path(self.backbone).is_file():
            raise CrgnavError(f"--backbone must be 'random', 'imagenet' or a state-dict file; {self.backbone} not found")
        return self


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(p, BuildDatasetConfig, required=())


def config_from_args(args: argparse.Namespace) -> BuildDatasetConfig:
    return dataclass_from_args(BuildDatasetConfig, args).validate()


def run(args: argparse.Namespace) -> int:
    from toolkit.device import resolve_device

    options = config_from_args(args)
    cfg = options.recipe()
    device = str(resolve_device(options.device))
    out = options.out_path(cfg)
    try:
        summary = build_dataset(cfg, out, workers=options.workers, shard=parse_shard(options.shard),
                                force=options.force, progress=options.progress,
                                reuse=[Path(r) for r in options.reuse], device=device)
    except KeyboardInterrupt as exc:
        s = exc.args[0] if exc.args and isinstance(exc.args[0], dict) else None
        done = f"{s['scenes']} of {s['planned']} scenes are in {out}; " if s else ""
        print(f"build-dataset: interrupted; {done}rerun the same command to continue")
        return 130
    if not summary["assembled"]:
        print(f"{summary['out']} is up to date: {summary['scenes']} scenes (--force rebuilds)")
        return 0
    t = summary["timing_s"]
    split = ", ".join(f"{k} {v:.1f}s" for k, v in t.items())
    reused = f"{summary['reused']} reused, " if summary["reused"] else ""
    print(f"wrote {summary['out']}: {summary['scenes']} scenes "
          f"({reused}{summary['built_now']} built now, {summary['states_built_now']} states, "
          f"{summary['states_per_s']:.0f} states/s; {split})")
    if "detector" in summary:
        print(detector_line(summary["detector"]))
    return 0
