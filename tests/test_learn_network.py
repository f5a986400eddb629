"""RadialNet (dltpose.learn.network) and the DLTPose losses (dltpose.learn.losses)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import one_sample_targets
import torchvision

from dltpose.learn.losses import (LossWeights, hard_bins, nocs_affines_from_rotations, nocs_loss,
                            pseudo_symmetric_loss, radial_loss, soft_bins, stack_affines,
                            straight_through_bins, total_loss)
from dltpose.learn.network import (BACKBONES, SLIM_BACKBONES, TORCHVISION_BACKBONES, PretrainedWeightsError,
                                   RadialNet, SlimResNet, build_network, count_parameters, network_config)


def rot(axis: str, deg: float) -> np.ndarray:
    """(4, 4) rotation about a coordinate axis through the origin."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    m = np.eye(4)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def full_mask(b=1, h=8, w=8):
    return torch.ones(b, 1, h, w, dtype=torch.bool)


# --------------------------------------------------------------------------- L_R

def test_radial_loss_of_constant_offset_is_the_offset_and_ignores_unmasked_pixels():
    g = torch.Generator().manual_seed(0)
    target = torch.rand(2, 4, 8, 8, generator=g) * 3
    mask = torch.zeros(2, 1, 8, 8, dtype=torch.bool)
    mask[0, 0, 2:5, 1:6] = True
    mask[1, 0, 4:, :] = True
    pred = target + 0.3
    pred_out = torch.where(mask, pred, torch.full_like(pred, 100.0))  # garbage outside the mask
    target_nan = torch.where(mask, target, torch.full_like(target, float("nan")))
    assert radial_loss(pred_out, target_nan, mask).item() == pytest.approx(0.3, abs=1e-6)
    # a negative offset of the same size gives the same value (absolute error)
    assert radial_loss(target - 0.3, target, mask).item() == pytest.approx(0.3, abs=1e-6)
    # only masked pixels count: 0.3 on sample 0's 15 pixels, 0 on sample 1's 32 pixels
    pred2 = target.clone()
    pred2[0] += 0.3
    assert radial_loss(pred2, target, mask).item() == pytest.approx(0.3 * 15 / 47, abs=1e-6)
    assert radial_loss(pred2, target, mask, reduction="mean").item() == pytest.approx(0.15, abs=1e-6)
    assert radial_loss(pred2, target, mask, reduction="none").tolist() == pytest.approx([0.3, 0.0], abs=1e-6)


def test_radial_loss_empty_mask_is_zero_with_grad():
    pred = torch.rand(1, 2, 8, 8, requires_grad=True)
    loss = radial_loss(pred, torch.rand(1, 2, 8, 8), torch.zeros(1, 1, 8, 8))
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.all(pred.grad == 0)


# --------------------------------------------------------------------------- L_C

def test_nocs_soft_l1_values_by_hand_and_continuity():
    target = torch.full((1, 3, 4, 4), 0.5)
    mask = full_mask(1, 4, 4)
    for d, expected in ((0.05, 5 * 0.05 ** 2), (-0.05, 5 * 0.05 ** 2), (0.3, 0.25), (-0.3, 0.25)):
        assert nocs_loss(target + d, target, mask).item() == pytest.approx(expected, rel=1e-5)
    below = nocs_loss(target + (0.1 - 1e-4), target, mask).item()
    above = nocs_loss(target + (0.1 + 1e-4), target, mask).item()
    assert below == pytest.approx(0.05, abs=2e-4) and above == pytest.approx(0.05, abs=2e-4)
    # per coordinate, mean over the 3 coordinates: an error on one axis only counts 1/3
    pred = target.clone()
    pred[:, 0] += 0.3
    assert nocs_loss(pred, target, mask).item() == pytest.approx(0.25 / 3, rel=1e-5)


def test_nocs_loss_respects_mask():
    g = torch.Generator().manual_seed(1)
    pred, target = torch.rand(2, 3, 8, 8, generator=g), torch.rand(2, 3, 8, 8, generator=g)
    mask = torch.rand(2, 1, 8, 8, generator=g) > 0.5
    base = nocs_loss(pred, target, mask)
    pred2 = torch.where(mask, pred, pred + 5.0)
    assert nocs_loss(pred2, target, mask).item() == pytest.approx(base.item(), rel=1e-6)


# --------------------------------------------------------------------------- L_P

BOX_MIN = np.array([-30.0, -20.0, -10.0])
BOX_SIZE = np.array([60.0, 40.0, 20.0])  # three different sides: pi rotations are its symmetries


def bin_centre_nocs(n_bins=10, b=1, h=8, w=8, seed=0):
    """(B, 3, H, W) NOCS at bin centres (so that pi rotations keep them at bin centres)."""
    g = torch.Generator().manual_seed(seed)
    k = torch.randint(0, n_bins, (b, 3, h, w), generator=g).float()
    return (k + 0.5) / n_bins


def apply_model_transform(nocs: torch.Tensor, t4: np.ndarray) -> torch.Tensor:
    """NOCS of T p for the model points p whose NOCS are given (via mm), (B, 3, H, W)."""
    mn = torch.tensor(BOX_MIN, dtype=torch.float64).view(1, 3, 1, 1)
    sz = torch.tensor(BOX_SIZE, dtype=torch.float64).view(1, 3, 1, 1)
    p = nocs.double() * sz + mn
    tt = torch.tensor(t4, dtype=torch.float64)
    q = torch.einsum("ij,bjhw->bihw", tt[:3, :3], p) + tt[:3, 3].view(1, 3, 1, 1)
    return ((q - mn) / sz).float()


def test_nocs_affines_match_model_frame_transforms():
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    t4 = np.eye(4)
    t4[:3, :3], t4[:3, 3] = q, [5.0, -7.0, 2.0]
    aff = nocs_affines_from_rotations(np.stack([t4, rot("z", 180)]), BOX_MIN, BOX_SIZE)
    assert aff.shape == (3, 3, 4) and aff.dtype == torch.float32
    assert torch.allclose(aff[0], torch.eye(3, 4))  # identity prepended
    nocs = torch.rand(1, 3, 4, 4, generator=torch.Generator().manual_seed(0))
    for i, t in ((1, t4), (2, rot("z", 180))):
        mapped = torch.einsum("ij,bjhw->bihw", aff[i, :, :3], nocs) + aff[i, :, 3].view(1, 3, 1, 1)
        assert torch.allclose(mapped, apply_model_transform(nocs, t), atol=1e-5)
    # pi about z for a box centred at the origin: x -> 1 - x, y -> 1 - y, z -> z
    expected = torch.tensor([[-1.0, 0, 0, 1], [0, -1, 0, 1], [0, 0, 1, 0]])
    assert torch.allclose(aff[2], expected, atol=1e-6)
    assert nocs_affines_from_rotations(np.zeros((0, 4, 4)), BOX_MIN, BOX_SIZE).shape == (1, 3, 4)
    with pytest.raises(ValueError, match="size_mm"):
        nocs_affines_from_rotations(rot("z", 180)[None], BOX_MIN, [60.0, 0.0, 20.0])


@pytest.mark.parametrize("estimator", ["straight_through", "soft"])
def test_pseudo_symmetric_loss_zero_for_identical_maps(estimator):
    nocs = torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(2))
    loss = pseudo_symmetric_loss(nocs, nocs.clone(), full_mask(2), estimator=estimator)
    assert loss.item() == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("estimator", ["straight_through", "soft"])
def test_pseudo_symmetric_loss_min_over_listed_symmetries(estimator):
    pred = bin_centre_nocs()
    theta = rot("z", 180)
    target = apply_model_transform(pred, theta)  # the same surface labelled under the symmetric pose
    mask = full_mask()
    listed = nocs_affines_from_rotations(theta[None], BOX_MIN, BOX_SIZE)[None]  # (1, 2, 3, 4)
    other = nocs_affines_from_rotations(rot("x", 180)[None], BOX_MIN, BOX_SIZE)[None]
    ident_only = pseudo_symmetric_loss(pred, target, mask, None, estimator=estimator)
    with_theta = pseudo_symmetric_loss(pred, target, mask, listed, estimator=estimator)
    without_theta = pseudo_symmetric_loss(pred, target, mask, other, estimator=estimator)
    assert with_theta.item() == pytest.approx(0.0, abs=1e-6)
    assert ident_only.item() > 0.05 and without_theta.item() > 0.05
    # normalised by n_b^2: a one-bin error on one axis everywhere costs exactly 1 / n_b^2
    shifted = pred.clone()
    shifted[:, 0] = (shifted[:, 0] + 0.1).clamp(max=0.95)
    exact = (hard_bins(shifted, 10) - hard_bins(pred, 10)).pow(2).sum(1).mean() / 100
    got = pseudo_symmetric_loss(shifted, pred, mask, estimator="straight_through")
    assert got.item() == pytest.approx(exact.item(), rel=1e-6) and exact.item() > 0
    raw = pseudo_symmetric_loss(shifted, pred, mask, normalize=False)
    assert raw.item() == pytest.approx(100 * exact.item(), rel=1e-6)


def test_pseudo_symmetric_loss_identity_padding_and_per_sample_min():
    theta = rot("z", 180)
    pred = bin_centre_nocs(b=2)
    target = torch.cat([apply_model_transform(pred[:1], theta), pred[1:]])
    sym = nocs_affines_from_rotations(theta[None], BOX_MIN, BOX_SIZE)        # (2, 3, 4)
    none = nocs_affines_from_rotations(np.zeros((0, 4, 4)), BOX_MIN, BOX_SIZE)  # (1, 3, 4)
    aff = stack_affines([sym, none])
    assert aff.shape == (2, 2, 3, 4) and torch.allclose(aff[1, 1], torch.eye(3, 4))
    per = pseudo_symmetric_loss(pred, target, full_mask(2), aff, reduction="none")
    assert per.tolist() == pytest.approx([0.0, 0.0], abs=1e-6)
    # sample 0 without its symmetry is penalised, sample 1 is not affected
    per2 = pseudo_symmetric_loss(pred, target, full_mask(2), None, reduction="none")
    assert per2[0] > 0.05 and per2[1] == 0


def test_pseudo_symmetric_gradient_nonzero_but_plain_floor_gives_none():
    torch.manual_seed(0)
    target = torch.rand(1, 3, 8, 8)
    pred0 = (target + 0.25 * torch.randn(1, 3, 8, 8)).clamp(0, 1)
    mask = full_mask()
    # a plain floor: the loss is piecewise constant, its gradient is zero everywhere
    plain = pred0.clone().requires_grad_(True)
    ((hard_bins(plain, 10) - hard_bins(target, 10)) ** 2 * mask).mean().backward()
    assert plain.grad is not None and torch.count_nonzero(plain.grad) == 0
    for estimator in ("straight_through", "soft"):
        pred = pred0.clone().requires_grad_(True)
        loss = pseudo_symmetric_loss(pred, target, mask, estimator=estimator)
        loss.backward()
        assert torch.count_nonzero(pred.grad) > 0.5 * pred.numel()
        # a gradient step lowers the (hard) loss
        with torch.no_grad():
            stepped = pred - 0.05 * pred.grad / pred.grad.abs().max()
        before = pseudo_symmetric_loss(pred0, target, mask).item()
        after = pseudo_symmetric_loss(stepped, target, mask).item()
        assert after < before


def test_bin_estimators_forward_values():
    x = torch.tensor([0.0, 0.05, 0.15, 0.55, 0.999, 1.0, 1.3, -0.2])
    assert hard_bins(x, 10).tolist() == [0, 0, 1, 5, 9, 9, 9, 0]
    xs = x.clone().requires_grad_(True)
    st = straight_through_bins(xs, 10)
    assert st.tolist() == pytest.approx([0, 0, 1, 5, 9, 9, 9, 0], abs=1e-5)
    st.sum().backward()
    assert torch.allclose(xs.grad, torch.full_like(x, 10.0))
    centres = (torch.arange(10) + 0.5) / 10
    assert torch.allclose(soft_bins(centres, 10, 0.05), torch.arange(10).float(), atol=1e-4)


# --------------------------------------------------------------------------- total loss

def make_batch(b=2, nk=4, h=8, w=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    batch = {"radial": torch.rand(b, nk, h, w, generator=g) * 2, "nocs": torch.rand(b, 3, h, w, generator=g),
             "target_mask": torch.rand(b, 1, h, w, generator=g) > 0.3}
    pred = {"radial": torch.rand(b, nk, h, w, generator=g) * 2, "nocs": torch.rand(b, 3, h, w, generator=g)}
    return pred, batch


def test_loss_weights_defaults():
    assert LossWeights.for_object(False).as_tensor().tolist() == pytest.approx([0.6, 0.2, 0.2])
    assert LossWeights.for_object(True).as_tensor().tolist() == [1.0, 0.0, 0.0]
    assert LossWeights.for_object(True, symmetric_weights=(0.8, 0.2, 0.0)).nocs == 0.2
    with pytest.raises(ValueError, match="radial"):
        LossWeights(-1.0, 0.0, 0.0)


def test_total_loss_symmetric_weights_ignore_nocs():
    pred, batch = make_batch()
    w = LossWeights.for_object(True).as_tensor().expand(2, 3)
    nocs = pred["nocs"].clone().requires_grad_(True)
    total, parts = total_loss({"radial": pred["radial"], "nocs": nocs}, batch, w)
    assert total.item() == pytest.approx(radial_loss(pred["radial"], batch["radial"],
                                                     batch["target_mask"], reduction="mean").item(), rel=1e-6)
    total2, _ = total_loss({"radial": pred["radial"], "nocs": nocs + 0.7}, batch, w)
    assert total2.item() == total.item()
    assert parts["nocs"] == 0 and parts["pseudo_symmetric"] == 0


def test_total_loss_mixes_per_sample_weights():
    pred, batch = make_batch()
    batch["nocs"][0] = float("nan")  # sample 0 is symmetric: its NOCS are undefined
    w = torch.stack([LossWeights.for_object(True).as_tensor(), LossWeights.for_object(False).as_tensor()])
    nocs = pred["nocs"].clone().requires_grad_(True)
    total, parts = total_loss({"radial": pred["radial"], "nocs": nocs}, batch, w)
    m = batch["target_mask"]
    lr = radial_loss(pred["radial"], batch["radial"], m, reduction="none")
    lc = nocs_loss(pred["nocs"][1:], batch["nocs"][1:], m[1:])
    lp = pseudo_symmetric_loss(pred["nocs"][1:], batch["nocs"][1:], m[1:])
    expected = (lr[0] + 0.6 * lr[1] + 0.2 * lc + 0.2 * lp) / 2
    assert total.item() == pytest.approx(expected.item(), rel=1e-5)
    assert parts["nocs"].item() == pytest.approx(lc.item(), rel=1e-5)
    total.backward()
    assert torch.isfinite(nocs.grad).all()
    assert torch.count_nonzero(nocs.grad[0]) == 0 and torch.count_nonzero(nocs.grad[1]) > 0


# --------------------------------------------------------------------------- network

def test_network_shapes_nonnegative_radial_and_size_check():
    torch.manual_seed(0)
    net = RadialNet(n_keypoints=4, backbone="resnet18").eval()
    x = torch.randn(2, 4, 64, 96)
    with torch.no_grad():
        out = net(x)
    assert out["radial"].shape == (2, 4, 64, 96) and out["nocs"].shape == (2, 3, 64, 96)
    assert (out["radial"] >= 0).all() and out["radial"].min() > 0  # softplus: never exactly 0
    for bad in ((2, 4, 64, 80), (2, 4, 33, 64), (2, 3, 64, 64)):
        with pytest.raises(ValueError):
            net(torch.zeros(bad))


def test_network_obj_index_selects_group():
    torch.manual_seed(0)
    net = RadialNet(n_keypoints=5, backbone="resnet18", n_objects=3, decoder_width=8).eval()
    assert net.head.out_channels == 3 * 8
    x = torch.randn(3, 4, 64, 64)
    idx = torch.tensor([2, 0, 1])
    with torch.no_grad():
        out = net(x, idx)
        full = net.head_all(x)  # (B, 3, 8, H, W)
    assert full.shape == (3, 3, 8, 64, 64)
    for b, o in enumerate(idx.tolist()):
        assert torch.allclose(out["radial"][b], torch.nn.functional.softplus(full[b, o, :5]), atol=1e-6)
        assert torch.allclose(out["nocs"][b], full[b, o, 5:], atol=1e-6)
        other = (o + 1) % 3
        assert not torch.allclose(out["nocs"][b], full[b, other, 5:], atol=1e-4)
    with pytest.raises(ValueError, match="obj_index"):
        net(x)
    with pytest.raises(ValueError, match="obj_index"):
        net(x, torch.tensor([0, 1, 3]))


def test_network_relu_activation_starts_alive():
    torch.manual_seed(0)
    net = RadialNet(n_keypoints=4, decoder_width=8, radial_activation="relu").eval()
    with torch.no_grad():
        r = net(torch.randn(1, 4, 64, 64))["radial"]
    assert (r >= 0).all() and (r > 0).float().mean() > 0.99


def test_state_dict_keys_config_roundtrip_and_parameter_count():
    torch.manual_seed(0)
    net = RadialNet(n_keypoints=4, backbone="resnet18", n_objects=2)
    keys = net.state_dict().keys()
    for k in ("encoder.conv1.weight", "encoder.layer4.1.bn2.running_var", "input_block.0.weight",
              "decoder.0.conv.0.0.weight", "decoder.4.conv.1.1.bias", "head.weight", "head.bias"):
        assert k in keys
    assert not any(k.startswith("encoder.fc") for k in keys)
    cfg = network_config(net)
    assert cfg == {"n_keypoints": 4, "backbone": "resnet18", "n_objects": 2, "in_channels": 4,
                   "decoder_width": None, "radial_activation": "softplus"}
    rebuilt = build_network(cfg)
    rebuilt.load_state_dict(net.state_dict(), strict=True)
    with pytest.raises(ValueError, match="unknown network config"):
        build_network({**cfg, "bogus": 1})
    # encoder = torchvision resnet18 without fc (11,689,512 - 513,000) plus conv1's 4th channel
    assert count_parameters(net.encoder) == 11_689_512 - 513_000 + 64 * 49
    assert count_parameters(net) == sum(p.numel() for p in net.parameters())
    assert net.decoder_widths == (256, 128, 64, 64, 32)
    assert TORCHVISION_BACKBONES == ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152")
    assert BACKBONES == TORCHVISION_BACKBONES + SLIM_BACKBONES
    with pytest.raises(ValueError, match="backbone"):
        RadialNet(4, backbone="vgg16")
    sync = torch.nn.SyncBatchNorm.convert_sync_batchnorm(rebuilt)
    assert any(isinstance(m, torch.nn.SyncBatchNorm) for m in sync.modules())


def test_pretrained_loading_adapts_conv1(tmp_path):
    torch.manual_seed(0)
    ref = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)
    net = RadialNet(n_keypoints=4, backbone="resnet18", decoder_width=8, pretrained=path)
    w, w_ref = net.encoder.conv1.weight.detach(), ref.conv1.weight.detach()
    assert w.shape == (64, 4, 7, 7)
    assert torch.equal(w[:, :3], w_ref)
    assert torch.allclose(w[:, 3], w_ref.mean(dim=1))
    assert torch.equal(net.encoder.layer3[1].conv2.weight, ref.layer3[1].conv2.weight)
    assert torch.equal(net.encoder.bn1.running_var, ref.bn1.running_var)


def test_pretrained_bad_files_raise_naming_the_file(tmp_path):
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(PretrainedWeightsError, match="junk.pth"):
        RadialNet(4, decoder_width=8, pretrained=junk)
    with pytest.raises(PretrainedWeightsError, match="missing.pth"):
        RadialNet(4, decoder_width=8, pretrained=tmp_path / "missing.pth")
    other = tmp_path / "r18_for_r34.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), other)
    with pytest.raises(PretrainedWeightsError, match="r18_for_r34.pth.*resnet34"):
        RadialNet(4, backbone="resnet34", decoder_width=8, pretrained=other)
    renamed = tmp_path / "renamed.pth"
    torch.save({"backbone." + k: v for k, v in torchvision.models.resnet18(weights=None).state_dict().items()},
               renamed)
    with pytest.raises(PretrainedWeightsError, match="renamed.pth"):
        RadialNet(4, decoder_width=8, pretrained=renamed)


def test_overfit_one_sample():
    torch.manual_seed(0)
    net = RadialNet(n_keypoints=4, backbone="resnet18")
    x = torch.randn(1, 4, 64, 64)
    batch, w = one_sample_targets()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        loss, _ = total_loss(net(x), batch, w)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    assert min(losses[-5:]) < losses[0] / 5


# --------------------------------------------------------------------------- slim backbones

SLIM = ("resnet18-w0.5", "resnet18-w0.25", "resnet10-w0.5", "resnet10-w0.25")
#: (stem, layer1, layer2, layer3, layer4) channels and BasicBlocks per stage of each slim backbone
SLIM_WIDTHS = {"resnet18-w0.5": ((32, 32, 64, 128, 256), 2), "resnet18-w0.25": ((16, 16, 32, 64, 128), 2),
               "resnet10-w0.5": ((32, 32, 64, 128, 256), 1), "resnet10-w0.25": ((16, 16, 32, 64, 128), 1)}


def test_slim_backbone_names():
    assert SLIM_BACKBONES == SLIM
    assert set(SLIM_WIDTHS) == set(SLIM)


@pytest.mark.parametrize("backbone", SLIM)
@pytest.mark.parametrize("crop", [32, 64])
def test_slim_backbones_output_shapes(backbone, crop):
    torch.manual_seed(0)
    for dw in (None, 8):
        net = RadialNet(n_keypoints=4, backbone=backbone, n_objects=2, in_channels=6, decoder_width=dw).eval()
        with torch.no_grad():
            out = net(torch.randn(3, 6, crop, crop), torch.tensor([0, 1, 1]))
        assert out["radial"].shape == (3, 4, crop, crop) and out["nocs"].shape == (3, 3, crop, crop)
        assert (out["radial"] > 0).all() and torch.isfinite(out["nocs"]).all()


@pytest.mark.parametrize("backbone", SLIM)
def test_slim_encoder_stage_widths_strides_and_default_decoder(backbone):
    torch.manual_seed(0)
    (c_stem, c1, c2, c3, c4), n_blocks = SLIM_WIDTHS[backbone]
    net = RadialNet(n_keypoints=4, backbone=backbone, in_channels=6).eval()
    e = net.encoder
    assert isinstance(e, SlimResNet)
    x = torch.randn(1, 6, 64, 96)
    with torch.no_grad():
        s2 = e.relu(e.bn1(e.conv1(x)))
        s4 = e.layer1(e.maxpool(s2))
        s8 = e.layer2(s4)
        s16 = e.layer3(s8)
        s32 = e.layer4(s16)
        s1 = net.input_block(x)
    assert tuple(s2.shape) == (1, c_stem, 32, 48)
    assert tuple(s4.shape) == (1, c1, 16, 24)
    assert tuple(s8.shape) == (1, c2, 8, 12)
    assert tuple(s16.shape) == (1, c3, 4, 6)
    assert tuple(s32.shape) == (1, c4, 2, 3)
    assert s1.shape[1] == c1 // 2  # the input block: 32 x M
    assert all(len(getattr(e, f"layer{i}")) == n_blocks for i in range(1, 5))
    # the default decoder takes the skips' widths, which scale with the encoder
    assert net.decoder_widths == (c3, c2, c1, c_stem, c1 // 2)
    assert RadialNet(4, backbone=backbone, decoder_width=8).decoder_widths == (64, 32, 16, 8, 8)
    # torchvision's module names, so the state-dict keys (and the decoder's skip wiring) are unchanged
    keys = set(net.state_dict())
    assert {"encoder.conv1.weight", "encoder.bn1.running_mean", "encoder.layer1.0.conv1.weight",
            "encoder.layer2.0.downsample.0.weight", "encoder.layer4.0.bn2.bias"} <= keys
    assert not any(k.startswith(("encoder.fc", "encoder.avgpool")) for k in keys)


def _basic_block_params(c_in: int, c: int, downsample: bool) -> int:
    """A BasicBlock's parameters by hand: two 3x3 convs without bias, two BNs (weight + bias), and
    the 1x1 conv + BN of its downsample."""
    n = 9 * c_in * c + 9 * c * c + 2 * (2 * c)
    return n + (c_in * c + 2 * c if downsample else 0)


def test_slim_parameter_count_by_hand():
    torch.manual_seed(0)
    net = RadialNet(n_keypoints=4, backbone="resnet10-w0.5", in_channels=6, decoder_width=8)
    stem = 6 * 32 * 7 * 7 + 2 * 32                     # conv1 (no bias) + bn1
    blocks = (_basic_block_params(32, 32, False) + _basic_block_params(32, 64, True)
              + _basic_block_params(64, 128, True) + _basic_block_params(128, 256, True))
    assert count_parameters(net.encoder) == stem + blocks == 1_234_944
    # resnet18-w0.25: two blocks per stage, only each stage's first one (past layer1) has a downsample
    net = RadialNet(n_keypoints=4, backbone="resnet18-w0.25", in_channels=4)
    stem = 4 * 16 * 49 + 2 * 16
    blocks = sum(_basic_block_params(a, b, d) + _basic_block_params(b, b, False)
                 for a, b, d in ((16, 16, False), (16, 32, True), (32, 64, True), (64, 128, True)))
    assert count_parameters(net.encoder) == stem + blocks
    # the same class at width 1 is torchvision's ResNet-18 trunk, tensor for tensor
    ref = torchvision.models.resnet18(weights=None)
    full = SlimResNet(3, 64, (64, 128, 256, 512), (2, 2, 2, 2))
    ref_shapes = {k: v.shape for k, v in ref.state_dict().items() if not k.startswith("fc.")}
    assert {k: v.shape for k, v in full.state_dict().items()} == ref_shapes
    assert count_parameters(full) == 11_689_512 - 513_000


def test_bad_backbone_names_raise_one_clear_error():
    for bad in ("resnet18-w0.3", "resnet10", "resnet34-w0.5", "mobilenet", "resnet18-w0.50"):
        with pytest.raises(ValueError, match=r"unknown backbone .*resnet18-w0\.25.*resnet10-w0\.5"):
            RadialNet(4, backbone=bad)
        with pytest.raises(ValueError, match="unknown backbone"):
            build_network({"n_keypoints": 4, "backbone": bad})


def test_pretrained_weights_fit_torchvision_backbones_only(tmp_path):
    path = tmp_path / "resnet18.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    with pytest.raises(PretrainedWeightsError, match="resnet18.pth.*torchvision backbones.*resnet18-w0.5"):
        RadialNet(4, backbone="resnet18-w0.5", pretrained=path)
    with pytest.raises(PretrainedWeightsError, match="random weights"):
        RadialNet(4, backbone="resnet10-w0.25", pretrained=tmp_path / "missing.pth")


def test_slim_checkpoint_and_model_card_round_trip_through_inference_loading(tmp_path):
    """A run folder with a slim network (checkpoint + model card as training writes them) loads
    through dltpose.infer's own path into the same network: same config, same outputs."""
    from dltpose import runs
    from dltpose.infer.models import load_pose_models
    from dltpose.learn.checkpoint import save_checkpoint
    from dltpose.learn.model_card import KIND, ModelCard, ObjectCard

    torch.manual_seed(0)
    net = RadialNet(n_keypoints=4, backbone="resnet18-w0.25", n_objects=2, in_channels=6)
    net.train()
    with torch.no_grad():                        # BN running statistics away from their initial values
        for _ in range(3):
            net(torch.randn(4, 6, 32, 32), torch.tensor([0, 1, 0, 1]))
    net.eval()
    folder = runs.model_dir(tmp_path, runs.model_name([1, 2], True))
    folder.mkdir(parents=True)
    save_checkpoint(runs.last_checkpoint(folder), {"kind": KIND, "obj_ids": [1, 2], "network": network_config(net),
                                                   "model": net.state_dict(), "crop_size": 32})
    kp = np.arange(12, dtype=np.float64).reshape(4, 3)
    card = ModelCard(name=folder.name, dataset="icbin", obj_ids=[1, 2], network=network_config(net), crop_size=32,
                     pad=1.2, objects={o: ObjectCard(kp, [], False, 50.0) for o in (1, 2)},
                     parameters=count_parameters(net), input="xyz")
    card.save(runs.model_card_path(folder))
    assert ModelCard.load(runs.model_card_path(folder)).network["backbone"] == "resnet18-w0.25"

    models = load_pose_models(tmp_path, torch.device("cpu"))
    assert set(models) == {1, 2} and models[1] is models[2]
    loaded = models[1].net
    assert network_config(loaded) == network_config(net)
    assert isinstance(loaded.encoder, SlimResNet) and loaded.decoder_widths == net.decoder_widths
    x = torch.randn(3, 6, 64, 64, generator=torch.Generator().manual_seed(1))
    idx = torch.tensor([1, 0, 1])
    with torch.no_grad():
        a, b = net(x, idx), loaded(x, idx)
    assert torch.equal(a["radial"], b["radial"]) and torch.equal(a["nocs"], b["nocs"])
    # and the card's config alone rebuilds the architecture (shapes of every tensor)
    rebuilt = build_network(ModelCard.load(runs.model_card_path(folder)).network)
    assert {k: v.shape for k, v in rebuilt.state_dict().items()} == {k: v.shape for k, v in net.state_dict().items()}
