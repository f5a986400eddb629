"""The arithmetic of a training step: float32, or the network's convolutions in bfloat16.

    from dltpose.learn.precision import place_model, step_autocast
    model = place_model(build_network(cfg), device)
    with step_autocast(device, "bf16"):
        pred = model(channels_last(x, device), obj_index)

``bf16`` runs the convolutions under ``torch.autocast`` with bfloat16 (``auto``: where the device
has bfloat16 arithmetic, AVX512-BF16 or AMX on a CPU; float32 elsewhere); the network's head
(:meth:`dltpose.learn.network.RadialNet.head_all`), the losses, the weights and the optimiser stay
float32, and validation and inference run in float32 whatever the training took. On a CPU the
weights and inputs are laid out channels-last, where oneDNN's convolutions run faster (the same
weights and, to rounding, the same outputs). ``python -m bench.train --precisions fp32,bf16``
measures both side by side.

Torch is imported inside the functions: :data:`PRECISIONS` is read by the pipeline's
configuration, which does not load torch.
"""
from __future__ import annotations

from contextlib import AbstractContextManager

from dltpose.errors import DltposeError

#: The training-step precisions (``dltpose.train --precision``, the pipeline's ``train.precision``):
#: ``auto`` is ``bf16`` where the device has bfloat16 arithmetic (:func:`resolve_precision`), else ``fp32``.
PRECISIONS = ("fp32", "bf16", "auto")


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise DltposeError(f"unknown training precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
    return precision


def resolve_precision(precision: str, device) -> str:
    """``"fp32"`` or ``"bf16"``: ``precision``, with ``"auto"`` made ``"bf16"`` on a CPU with
    bfloat16 instructions or a CUDA device that supports bfloat16, ``"fp32"`` elsewhere (emulated
    bfloat16 is slower than float32)."""
    if check_precision(precision) != "auto":
        return precision
    if device.type == "cpu":
        return "bf16" if cpu_has_bf16() else "fp32"
    if device.type == "cuda":
        import torch
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "fp32"


def cpu_has_bf16() -> bool:
    """True when this CPU has bfloat16 instructions (AVX512-BF16 or AMX) for oneDNN."""
    import torch
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def place_model(model, device):
    """``model`` on ``device`` (a ``torch.device``), channels-last on a CPU."""
    import torch
    model = model.to(device)
    return model.to(memory_format=torch.channels_last) if device.type == "cpu" else model


def channels_last(x, device):
    """The input batch ``x`` (B, C, H, W) laid out as :func:`place_model` lays out the weights."""
    import torch
    return x.contiguous(memory_format=torch.channels_last) if device.type == "cpu" else x


def step_autocast(device, precision: str) -> AbstractContextManager:
    """The autocast context of a training step's forward pass on ``device`` at ``precision``."""
    import torch
    if check_precision(precision) == "auto":
        raise DltposeError("step_autocast needs a resolved precision (resolve_precision), not 'auto'")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
