"""Shared behaviour of the command-line entry points: one-line errors and exit codes, notices, and
the one ``--device`` choice."""
from __future__ import annotations

import sys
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
