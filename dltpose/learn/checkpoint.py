"""Training utilities shared by the detector and the DLTPose training loops.

* :func:`save_checkpoint` / :func:`load_checkpoint`: a checkpoint is a ``dict`` written with
  ``torch.save`` through a temporary name and a rename, so a crash never leaves a half-written
  ``last.pt``. It is read back with ``weights_only=True`` (no arbitrary code runs on load), so
  it may only hold tensors, numbers, strings, lists, tuples, dicts and None:
  :func:`rng_state` is built to fit.
* :func:`rng_state` / :func:`set_rng_state`: the states of Python's ``random``, numpy's global
  generator, torch's CPU generator and (when available) every CUDA generator, so that a resumed
  run draws the same numbers as an uninterrupted one.
* :func:`seed_everything`: seed all of them from one integer.
* :func:`check_finite`: stop training with a one-line :class:`NonFiniteLossError` (a
  :class:`~dltpose.errors.DltposeError`) naming the step and the loss that became NaN or Inf.
"""
from __future__ import annotations

import math
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dltpose.bop.fileio import atomic_path
from dltpose.errors import DltposeError


class CheckpointError(DltposeError):
    """A checkpoint file is missing, unreadable, or is not the kind of checkpoint expected."""

    def __init__(self, path: str | Path, message: str):
        self.path = Path(path)
        super().__init__(f"{self.path}: {message}")


class NonFiniteLossError(DltposeError):
    """A loss (or gradient norm) became NaN or infinite during training."""


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write ``state`` to ``path`` with ``torch.save``, atomically (temporary name + rename)."""
    if not isinstance(state, dict):
        raise TypeError(f"a checkpoint state must be a dict, got {type(state).__name__}")
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`; tensors are mapped to ``map_location``.

    A missing, truncated or foreign file raises :class:`CheckpointError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "checkpoint file not found")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, OSError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(path, f"not a readable checkpoint (truncated or corrupt?): {first}") from None
    if not isinstance(state, dict):
        raise CheckpointError(path, f"expected a checkpoint dict, found {type(state).__name__}")
    return state


def rng_state() -> dict[str, Any]:
    """The states of every global random generator, as plain lists and tensors (see module doc)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {"kind": kind, "keys": keys.tolist(), "pos": int(pos), "has_gauss": int(has_gauss),
                  "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _as_tuple(x: Any) -> Any:
    """Python's random state nests tuples; a round trip through some loaders turns them into lists."""
    return tuple(_as_tuple(v) for v in x) if isinstance(x, (list, tuple)) else x


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore the generators saved by :func:`rng_state`. CUDA states are restored when CUDA is
    available and the saved state has as many devices; otherwise they are left alone."""
    try:
        random.setstate(_as_tuple(state["python"]))
        n = state["numpy"]
        np.random.set_state((n["kind"], np.asarray(n["keys"], dtype=np.uint32), int(n["pos"]),
                             int(n["has_gauss"]), float(n["cached_gaussian"])))
        torch.set_rng_state(state["torch"].cpu())
    except (KeyError, TypeError, ValueError) as exc:
        raise DltposeError(f"the saved random-generator state is incomplete or malformed ({exc!r})") from None
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in cuda])


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, numpy's global generator and torch (CPU and every CUDA device)."""
    seed = int(seed)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def check_finite(loss: torch.Tensor | float, step: int, what: str, hint: str = "") -> None:
    """Raise :class:`NonFiniteLossError` if ``loss`` (a number or a tensor of any shape) holds a
    NaN or an Inf. The message names ``what`` (e.g. ``"loss_mask"``) and the training ``step``;
    ``hint`` is appended (e.g. ``"lower --lr"``)."""
    if isinstance(loss, torch.Tensor):
        bad = not bool(torch.isfinite(loss.detach()).all())
        value = loss.detach().flatten()[0].item() if loss.numel() == 1 else "a tensor with non-finite entries"
    else:
        value = float(loss)
        bad = not math.isfinite(value)
    if bad:
        msg = f"training diverged: {what} is {value} at step {step}"
        raise NonFiniteLossError(f"{msg}; {hint}" if hint else msg)
