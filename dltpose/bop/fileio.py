"""Atomic file writes and JSON files in BOP's layout, with errors that name the file."""
from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from dltpose.errors import BopFormatError


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    The temporary file lives in the same folder (so the rename is atomic on POSIX) and is removed
    if the body raises, so a crash never leaves a half-written file under the final name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o644)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary name and a rename."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_bytes(path: str | Path, data: bytes, atomic: bool = True) -> None:
    """Write ``data`` to ``path``: through a temporary name and a rename (``atomic``), or
    straight to it (parent folders made when missing). Straight writes are for a caller whose
    whole folder counts as unfinished until it marks it done (a generated scene:
    :func:`dltpose.bop.layout.scene_is_complete`); they save the temporary file, the chmod and
    the rename, which cost as much as encoding a mask PNG."""
    if atomic:
        write_bytes_atomic(path, data)
        return
    path = Path(path)
    try:
        fh = open(path, "wb")
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(path, "wb")
    with fh:
        fh.write(data)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def load_json(path: str | Path) -> Any:
    """Read a JSON file; a missing, unreadable or malformed file raises :class:`BopFormatError`
    naming the file, the line and the column."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BopFormatError(path, None, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BopFormatError(path, None, f"cannot read file ({exc})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        hint = " (the file looks truncated)" if exc.pos >= len(text.rstrip()) else ""
        raise BopFormatError(path, None,
                             f"not valid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}{hint}") from None


def dumps_bop(obj: Any) -> str:
    """Serialise as BOP's tools do: one top-level key (or list item) per line, compact inside.

    Floats keep Python's shortest round-trip repr, so writing is deterministic and lossless."""
    def compact(v: Any) -> str:
        return json.dumps(v, separators=(", ", ": "), allow_nan=False)

    if isinstance(obj, dict):
        if not obj:
            return "{}\n"
        lines = [f"  {json.dumps(str(k))}: {compact(v)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(lines) + "\n}\n"
    if isinstance(obj, list):
        if not obj:
            return "[]\n"
        return "[\n" + ",\n".join(f"  {compact(v)}" for v in obj) + "\n]\n"
    return compact(obj) + "\n"


def save_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as BOP-style JSON, atomically."""
    write_text_atomic(path, dumps_bop(obj))
