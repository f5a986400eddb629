"""The training step's precision: bfloat16 convolutions with a float32 head, channels-last weights."""
from __future__ import annotations

import math

import pytest
import torch
from conftest import one_sample_targets

from dltpose.errors import DltposeError
from dltpose.learn.losses import total_loss
from dltpose.learn.network import RadialNet
from dltpose.learn.precision import (PRECISIONS, channels_last, check_precision, place_model, resolve_precision,
                                     step_autocast)

CPU = torch.device("cpu")


def _net(head="radial", seed=0):
    torch.manual_seed(seed)
    kw = dict(head="offsets", diameters_mm=[150.0]) if head == "offsets" else {}
    net = RadialNet(n_keypoints=4, backbone="resnet10-w0.25", in_channels=6, decoder_width=8, **kw)
    return net.eval()


def test_precisions_and_the_unknown_one():
    assert PRECISIONS == ("fp32", "bf16", "auto")
    assert check_precision("bf16") == "bf16"
    with pytest.raises(DltposeError, match="'fp16'.*fp32, bf16, auto"):
        check_precision("fp16")
    with pytest.raises(DltposeError, match="resolved precision"):
        step_autocast(CPU, "auto")


def test_auto_is_bf16_only_where_the_cpu_has_bfloat16(monkeypatch):
    import dltpose.learn.precision as P
    assert resolve_precision("fp32", CPU) == "fp32" and resolve_precision("bf16", CPU) == "bf16"
    for has, want in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(P, "cpu_has_bf16", lambda: has)
        assert resolve_precision("auto", CPU) == want
    assert resolve_precision("auto", torch.device("meta")) == "fp32"


def test_channels_last_changes_the_layout_not_the_outputs():
    net = _net()
    x = torch.randn(2, 6, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = net(x)
        cl = place_model(_net(), CPU)
        conv = cl.encoder.conv1.weight
        assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
        xc = channels_last(x, CPU)
        assert xc.is_contiguous(memory_format=torch.channels_last) and torch.equal(xc, x)
        out = cl(xc)
    for k in ("radial", "nocs"):
        assert torch.allclose(out[k], ref[k], rtol=1e-4, atol=1e-5), k


@pytest.mark.parametrize("head", ["radial", "offsets"])
def test_bf16_step_keeps_the_head_in_float32_and_stays_near_the_float32_outputs(head):
    """Under the bf16 autocast the convolutions run in bfloat16, the head's input and output are
    float32, and the radial maps differ from the float32 network's by what bfloat16 features
    cost (well under 1 %), not by a rounding of the maps themselves."""
    net = place_model(_net(head), CPU)
    x = torch.rand(2, 6, 64, 64, generator=torch.Generator().manual_seed(2)) - 0.5
    seen = {}

    def record(name):
        def hook(module, args, output=None):
            seen.setdefault(name, (args[0] if output is None else output).dtype)   # returns None: nothing replaced
        return hook

    net.head.register_forward_pre_hook(record("head_in"))
    net.decoder[0].register_forward_hook(record("decoder"))
    with torch.no_grad():
        ref = net(channels_last(x, CPU))
        seen.clear()
        with step_autocast(CPU, "bf16"):
            out = net(channels_last(x, CPU))
    assert seen == {"decoder": torch.bfloat16, "head_in": torch.float32}
    assert out["radial"].dtype == out["nocs"].dtype == torch.float32
    rel = ((out["radial"] - ref["radial"]).abs().mean() / ref["radial"].abs().mean()).item()
    assert 0 < rel < 0.01
    with torch.no_grad(), step_autocast(CPU, "fp32"):
        assert torch.equal(net(channels_last(x, CPU))["radial"], ref["radial"])


def test_bf16_training_step_learns_one_sample():
    """The bf16 step's gradients reach float32 weights: 30 steps fit one sample as float32 does."""
    net = place_model(_net(), CPU).train()
    x = channels_last(torch.randn(1, 6, 64, 64, generator=torch.Generator().manual_seed(3)), CPU)
    batch, w = one_sample_targets()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        with step_autocast(CPU, "bf16"):
            pred = net(x)
        loss, _ = total_loss(pred, batch, w)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(p.dtype == torch.float32 for p in net.parameters())
    assert all(math.isfinite(v) for v in losses)
    assert min(losses[-5:]) < losses[0] / 4
