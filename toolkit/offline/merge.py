"""``toolkit merge``: combine files of one recipe (``--shard K/N`` shards, or builds with other scene counts) into one.

Every input is validated as ``toolkit inspect`` does (a full read, checksums verified) before
anything is written. ``--out`` is written like every dataset (:mod:`toolkit.offline.writer`):
checked and locked first, a killed merge's temporary removed, assembled into a temporary
file renamed over ``OUT``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from toolkit.errors import CrgnavError
from toolkit.offline import schema


def merge(inputs: list[Path], out: Path, quick: bool = False) -> int:
    """Merge files of one recipe (shards, or builds with other scene counts) into ``out``
    (atomically); returns the number of scenes."""
    from toolkit.io import NO_SPACE
    from toolkit.offline.dataset import check_file, complete_scene_ids, read_attrs
    from toolkit.offline.inspect import inspect_file
    from toolkit.offline.writer import assemble, held_output, no_space_line, recipe_of

    out = Path(out)
    if out.resolve() in {Path(p).resolve() for p in inputs}:
        raise CrgnavError("--out must not be one of the inputs")
    with held_output(out):
        attrs = None
        configs = set()
        sources: dict[str, Path] = {}
        for path in inputs:
            info = inspect_file(path, quick=quick)
            if not info["valid"]:
                raise CrgnavError(f"{path} is not a valid dataset ({info['problems'][0]}; "
                                  f"{len(info['problems'])} problems, see toolkit inspect); refusing to merge")
            with check_file(path) as fh:
                a = read_attrs(fh)
                if attrs is None:
                    attrs, first = a, path
                elif recipe_of(a) != recipe_of(attrs):
                    raise CrgnavError(f"{path} was built from a different recipe than {first}; refusing to merge")
                configs.add(a["config_fingerprint"])
                for scene_id in complete_scene_ids(fh):
                    sources.setdefault(scene_id, path)  # one recipe: a scene in two files is identical
        attrs = dict(attrs)
        if len(configs) > 1:
            attrs.update(counts_attributes(attrs, sorted(sources)))
        attrs.update(recipe_fingerprint=recipe_of(attrs), schema_version=schema.SCHEMA_VERSION)
        try:
            assemble(out, attrs, [(p, sid) for sid, p in sources.items()])
        except OSError as exc:
            if exc.errno not in NO_SPACE:
                raise
            raise CrgnavError(no_space_line(exc, out, parts=False)) from None
    return len(sources)


def counts_attributes(attrs: dict, scene_ids: list[str]) -> dict:
    """The build config attributes of a merge of builds with other scene counts: the recipe
    with the counts of the scenes the merged file holds (the highest index + 1 per split)."""
    from toolkit.offline.presets import COUNT_FIELDS, config_from_json

    counts = dict.fromkeys(COUNT_FIELDS, 0)
    for scene_id in scene_ids:
        _, split, index = scene_id.rsplit("_", 2)
        counts[f"{split}_scenes"] = max(counts[f"{split}_scenes"], int(index) + 1)
    cfg = replace(config_from_json(attrs["build_config"]), **counts)
    return {"build_config": json.dumps(cfg.to_dict()), "config_fingerprint": cfg.fingerprint()}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", type=Path, nargs="+", help="files of one recipe to merge (shards, or builds with other scene counts)")
    p.add_argument("--out", type=Path, required=True, help="merged output file")
    p.add_argument("--quick", action="store_true",
                   help="validate the inputs without reading their features, appearance and images")


def run(args: argparse.Namespace) -> int:
    n = merge(args.inputs, args.out, quick=args.quick)
    print(f"wrote {args.out}: {n} scenes from {len(args.inputs)} files")
    return 0
