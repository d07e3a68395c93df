"""Atomic file writes: a reader never sees half a file, a crash never loses the old one."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from toolkit.errors import CrgnavError


def ensure_writable_dir(path: Path) -> None:
    """Create ``path``'s parent folder, or fail with one clear line."""
    parent = Path(path).resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CrgnavError(f"cannot create folder {parent}: {exc.strerror}") from None
    try:  # a real write: access() says yes to root everywhere, /proc and read-only mounts included
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as exc:
        raise CrgnavError(f"folder {parent} is not writable ({exc.strerror or exc})") from None


def check_output_file(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Fail before any work if ``path`` cannot become a file: a folder, an unwritable file or
    folder, a parent that cannot be created."""
    path = Path(path)
    if path.is_dir():
        raise CrgnavError(f"{flag} {path} is a folder; give a file path")
    ensure_writable_dir(path)
    if path.exists() and not os.access(path, os.W_OK):
        raise CrgnavError(f"{flag} {path} is not writable")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it over ``path`` only on success."""
    path = Path(path)
    ensure_writable_dir(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.resolve().parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600; give the file normal modes
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_json(path: str | os.PathLike, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def append_jsonl(path: str | os.PathLike, obj: Any) -> None:
    """Append one JSON line (a log: appending is safe enough, a torn last line is skipped)."""
    with open(path, "a") as fh:
        fh.write(json.dumps(obj) + "\n")


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    rows = []
    if not Path(path).exists():
        return rows
    for line in Path(path).read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            rows.append(json.loads(line))
    return rows


def save_torch(path: str | os.PathLike, obj: Any) -> None:
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def check_zip_members(path: Path) -> None:
    """A torch file is a zip archive with a CRC-32 per member: recompute them all, so that a
    flipped byte inside a weight is an error instead of a model that loads and scores."""
    import zipfile

    if not zipfile.is_zipfile(path):
        return  # torch's legacy format, or not a torch file: torch.load says which
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise CrgnavError(f"{path} is not a readable checkpoint ({' '.join(str(exc).split())[:120]})") from None
    if bad is not None:
        raise CrgnavError(f"{path} is corrupt: its member {bad} fails its CRC check (a damaged copy; "
                          "copy it again or use another checkpoint)")


def load_torch(path: str | os.PathLike) -> Any:
    """Load a checkpoint safely: ``weights_only=True`` can never execute code from the file."""
    import pickle

    import torch

    path = Path(path)
    if not path.is_file():
        raise CrgnavError(f"checkpoint not found: {path}")
    check_zip_members(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # objects beyond tensors, numbers, strings, lists and dicts
        raise CrgnavError(f"{path} is not a crgnav checkpoint, or was saved with code (objects other "
                          f"than tensors, numbers, strings and dicts), which crgnav never loads") from None
    except (RuntimeError, EOFError, OSError, ValueError):
        raise CrgnavError(f"{path} is not a crgnav checkpoint (truncated, or not a torch file)") from None
