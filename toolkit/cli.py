"""The ``toolkit`` command line: one sub-command per pipeline stage.

Each command lives in its own module with ``add_arguments(parser)`` and ``run(args) -> int``;
modules import heavy libraries (torch, pybullet) inside ``run`` so ``toolkit --help`` is quick.

Errors: an expected failure (a :class:`~toolkit.errors.CrgnavError`, or an ``OSError`` such as
a full disk or a missing permission) becomes one ``error:`` line naming the file and the
problem, exit status 2. Anything else is a bug in crgnav: one line as well, exit status 70,
and ``--debug`` (or ``CRGNAV_DEBUG=1``) shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from toolkit import __version__
from toolkit.errors import CrgnavError

# name -> (module, one-line help). Order is the order of the pipeline.
COMMANDS: dict[str, tuple[str, str]] = {
    "preview-scene": ("toolkit.scenes.preview", "render a top-down map and egocentric views of a room"),
    "build-dataset": ("toolkit.offline.build", "build an offline state-graph dataset (HDF5)"),
    "inspect": ("toolkit.offline.inspect", "summarize and validate a dataset file"),
    "merge": ("toolkit.offline.merge", "merge dataset files of one recipe (shards, other room counts) into one"),
    "room-stats": ("toolkit.offline.roomstats", "room sizes, objects and path lengths per room type and split"),
    "import-ai2thor": ("toolkit.interop.ai2thor.importer", "a crgnav dataset from AI2-THOR offline scene folders"),
    "export-ai2thor": ("toolkit.interop.ai2thor.exporter", "a crgnav dataset as AI2-THOR offline scene folders"),
    "evaluate": ("toolkit.evaluate", "score an agent on a split's fixed evaluation episodes"),
    "pretrain": ("pretrain.train", "supervised pretraining on Dijkstra expert trajectories"),
    "finetune": ("rl.train", "A3C fine-tuning over the offline graph"),
    "quickstart": ("toolkit.quickstart", "the whole pipeline on a preset: build, pretrain, finetune, evaluate, figures"),
    "visualize": ("toolkit.visualize", "figures: adjacency, attention, region maps, trajectories, curves"),
}


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit status 2), like every other error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """All commands are listed; only ``selected`` is imported (keeps ``--help`` instant)."""
    parser = _Parser(prog="toolkit", description="crgnav: object-goal navigation on a laptop.",
                     epilog="Bad input is reported in one line (exit status 2); an unexpected internal "
                            "error too (exit status 70): --debug or CRGNAV_DEBUG=1 shows its traceback.")
    parser.add_argument("--version", action="version", version=f"crgnav {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="show the Python traceback of an error (also: environment variable CRGNAV_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(selected if selected in COMMANDS else None)
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    debug = args.debug or os.environ.get("CRGNAV_DEBUG", "") not in ("", "0")
    prefix = f"toolkit {args.command}: error:"
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print(f"toolkit {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # ``toolkit inspect X | head``: the reader left, nothing is wrong
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except Exception as exc:
        if debug:
            raise
        if isinstance(exc, CrgnavError):
            print(f"{prefix} {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, OSError):
            print(f"{prefix} {os_error_line(exc)}", file=sys.stderr)
            return 2
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        print(f"{prefix} internal error {type(exc).__name__}: {first} (a bug in crgnav; rerun with "
              f"--debug or CRGNAV_DEBUG=1 for the traceback)", file=sys.stderr)
        return 70


def os_error_line(exc: OSError) -> str:
    """``PATH: reason`` for an OSError (disk full, permission denied, a folder given as a file),
    on one line: HDF5's messages span lines."""
    text = str(exc).strip()
    reason = exc.strerror or text or type(exc).__name__
    reason = " ".join(str(reason).split())[:300]
    return f"{exc.filename}: {reason}" if exc.filename is not None else reason


if __name__ == "__main__":
    sys.exit(main())
