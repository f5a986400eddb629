"""Shared behaviour of the command-line entry points: one-line errors and exit codes, notices, the
output-folder check, and the one ``--device`` choice."""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path
from typing import Callable, Sequence

from dltpose.errors import DltposeError


def run_cli(main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None) -> None:
    """Run ``main(argv)`` and exit: 0 on success, 2 with one ``error: ...`` line for bad input,
    130 on Ctrl-C. Programming errors still raise with their traceback."""
    try:
        code = main(argv)
    except DltposeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(code or 0)


def note(message: str) -> None:
    """Print a one-line notice for the user on stderr (kept off stdout, which may be piped)."""
    print(f"[dltpose] {message}", file=sys.stderr, flush=True)


def _output_dir_problem(path: Path) -> str | None:
    """Why ``path`` cannot be (or be made) a writable folder, in words; None when it can."""
    base = path
    while not base.exists() and base.parent != base:
        base = base.parent
    if base.exists() and not base.is_dir():
        return "is a file, not a folder" if base == path else f"lies under {base}, which is a file, not a folder"
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-probe-", dir=base)
    except OSError as e:
        return f"cannot write in {base} ({e.strerror or e})"
    os.close(fd)
    os.unlink(probe)
    return None


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """Check, before any work, that ``path`` is a folder that can be written, or can be made: it
    must not be a file, its nearest existing ancestor must be a folder, and a probe file must be
    creatable there (the probe is removed; nothing else is written). Raises DltposeError naming
    ``option``, the path and the operating system's reason. Returns ``Path(path)``."""
    path = Path(path)
    problem = _output_dir_problem(path)
    if problem:
        raise DltposeError(f"{option} {path}: {problem}; choose another output folder")
    return path


def check_output_file(path: str | Path, option: str = "--out") -> Path:
    """:func:`check_output_dir` for an output file: ``path`` must not be a folder, and its folder
    must be writable (or makeable). Returns ``Path(path)``."""
    path = Path(path)
    if path.is_dir():
        raise DltposeError(f"{option} {path}: is a folder; give a file name")
    problem = _output_dir_problem(path.parent)
    if problem:
        raise DltposeError(f"{option} {path}: its folder {path.parent} {problem}; choose another output file")
    return path


DEVICE_HELP = "auto (CUDA when available, else CPU), cpu, cuda or cuda:N"


def device_name(text: str) -> str:
    """Check a ``--device`` value (``auto``, ``cpu``, ``cuda`` or ``cuda:N``) without importing
    torch; for argparse's ``type=``."""
    t = str(text).strip().lower()
    if t in ("auto", "cpu", "cuda") or (t.startswith("cuda:") and t[5:].isdigit()):
        return t
    raise ValueError(f"--device {text!r}: expected {DEVICE_HELP}")


def add_device_argument(parser, default: str | None = "auto") -> None:
    """The one ``--device`` option of every command that runs a network (``default`` None: not
    given, for commands that take unset options from a checkpoint; it then means auto)."""
    import argparse

    def _check(text: str) -> str:
        try:
            return device_name(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parser.add_argument("--device", type=_check, default=default, metavar="auto|cpu|cuda[:N]",
                        help=f"{DEVICE_HELP} (default {default or 'auto'})")


def choose_device(name: str | None = "auto"):
    """The torch device for a ``--device`` value (None means auto); CUDA asked for but absent, or
    a CUDA index beyond the devices present, is a :class:`DltposeError` saying so."""
    import torch
    name = device_name(name or "auto")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise DltposeError(f"--device {name}: CUDA is not available here (torch {torch.__version__})")
    dev = torch.device(name)
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise DltposeError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) present")
    return dev
