"""Dataclass configs as command lines: one frozen dataclass per stage is also its ``--help``.

A field's help is its ``metadata["help"]`` or, as in CleanRL's configs, the string literal
right after the field. ``bool`` fields become switches (``--x`` when False by default,
``--no-x`` when True), ``int | None`` fields take an int, ``metadata["choices"]`` restricts.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import textwrap
from typing import Any

_TYPES = {"int": int, "float": float, "str": str}


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass (the string literal after each field)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)):
            docs[node.target.id] = " ".join(str(nxt.value.value).split())
    return docs


def _default(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return f.default


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type,
                            required: tuple[str, ...] = ("dataset",)) -> None:
    """One option per field of ``cls``; ``required`` fields have no default."""
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        flag = f.name.replace("_", "-")
        help_text = str(f.metadata.get("help", docs.get(f.name, ""))).replace("%", "%%")
        default = _default(f)
        type_name = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if type_name == "bool":
            if default:
                parser.add_argument(f"--no-{flag}", dest=f.name, action="store_false", help=help_text)
            else:
                parser.add_argument(f"--{flag}", dest=f.name, action="store_true", help=help_text)
            continue
        kind = _TYPES.get(type_name.replace(" | None", "").strip(), str)
        kwargs: dict[str, Any] = {"type": kind, "default": default, "dest": f.name}
        if f.name in required:
            kwargs.update(required=True, default=None, metavar="FILE")
        elif default not in (None, "") and "default" not in help_text:
            help_text += f" (default {default})"
        if "choices" in f.metadata:
            kwargs["choices"] = f.metadata["choices"]
        parser.add_argument(f"--{flag}", help=help_text, **kwargs)


def dataclass_from_args(cls: type, args: argparse.Namespace) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in vars(args).items() if k in names})
