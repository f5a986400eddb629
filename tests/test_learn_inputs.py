"""The metric network inputs (xyz, xyzrel), the twin minimum of L_R, the model card's input field and the
cosine schedule, each against hand-computed values."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from dltpose.errors import BopFormatError, DltposeError
from dltpose.learn.crop import crop_indices
from dltpose.learn.inputs import encode_crop, input_channels, xyz_channels
from dltpose.learn.losses import nocs_affines_from_rotations, radial_loss, total_loss, twin_radial_loss
from dltpose.learn.model_card import ModelCard
from dltpose.train.loop import _Cosine

K = np.array([[100.0, 0.0, 3.0], [0.0, 100.0, 3.0], [0.0, 0.0, 1.0]])


def test_xyz_channels_by_hand():
    """A 4 x 4 crop of an 8 x 8 image at box (2, 2, 4): crop pixel (i, j) samples original
    (2 + i, 2 + j). Depth 500 mm on a plane except one pixel at 520 mm, diameter 50 mm."""
    info = crop_indices((2.0, 2.0, 4.0), 4, 8, 8)
    depth = np.full((4, 4), 500.0, dtype=np.float32)
    depth[0, 0] = 520.0
    mask = np.ones((4, 4), dtype=bool)
    mask[3, 3] = False                     # off the mask: 0
    depth[3, 2] = 0.0                      # no depth: 0
    x = xyz_channels(depth, mask, info, K, 50.0)
    sel = mask & (depth > 0)
    u = (2 + np.arange(4))[None, :].repeat(4, 0)
    v = (2 + np.arange(4))[:, None].repeat(4, 1)
    X = np.stack([(u - 3.0) * depth / 100.0, (v - 3.0) * depth / 100.0, depth], axis=0)
    med = np.median(X[:, sel], axis=1)
    want = np.where(sel, (X - med[:, None, None]) / 50.0, 0.0)
    np.testing.assert_allclose(x, want, atol=1e-6)
    # by hand: crop pixel (1, 1) samples original (3, 3), on the optical axis: x = y = 0 mm;
    # the median of the 14 used z values is 500, the median x of columns 2..5 at 500 mm is 0.
    assert x[2, 1, 1] == 0.0 and abs(x[2, 0, 0] - 20.0 / 50.0) < 1e-6
    assert x[:, 3, 3].tolist() == [0.0, 0.0, 0.0] and x[:, 3, 2].tolist() == [0.0, 0.0, 0.0]


def test_xyz_clips_far_background_and_encode_stacks_rgb():
    info = crop_indices((2.0, 2.0, 4.0), 4, 8, 8)
    depth = np.full((4, 4), 500.0, dtype=np.float32)
    depth[0, 0] = 900.0                     # a background pixel inside a too-large mask
    mask = np.ones((4, 4), dtype=bool)
    x = xyz_channels(depth, mask, info, K, 50.0)
    assert x[2, 0, 0] == 1.0                # 400 mm / 50 mm = 8 diameters, clipped to 1
    rgb = np.full((4, 4, 3), 0.25, dtype=np.float32)
    enc = encode_crop(rgb, depth, mask, info, K, 50.0, "xyz")
    assert enc.shape == (input_channels("xyz"), 4, 4) and np.allclose(enc[:3], 0.25)
    np.testing.assert_array_equal(enc[3:], x)
    assert encode_crop(rgb, depth, mask, info, K, 50.0, "minmax").shape == (4, 4, 4)
    with pytest.raises(DltposeError, match="unknown network input"):
        encode_crop(rgb, depth, mask, info, K, 50.0, "rgbd")


def test_relative_colour_by_hand_and_invariant_to_a_tint():
    """Two colours on a 2 x 2 mask of a 4 x 4 crop: the mask's mean colour reads 0.5, a channel at
    twice its mean 1 (and above it clipped to 1), off the mask 0; a tint and a brightness that
    scale each channel leave the channels as they were."""
    info = crop_indices((2.0, 2.0, 4.0), 4, 8, 8)
    depth = np.full((4, 4), 500.0, dtype=np.float32)
    mask = np.zeros((4, 4), dtype=bool)
    mask[1:3, 1:3] = True
    rgb = np.full((4, 4, 3), 0.9, dtype=np.float32)                  # off the mask: not in the mean
    rgb[1:3, 1] = (0.6, 0.2, 0.1)
    rgb[1:3, 2] = (0.2, 0.2, 0.3)                                     # mean (0.4, 0.2, 0.2)
    enc = encode_crop(rgb, depth, mask, info, K, 50.0, "xyzrel")
    assert enc.shape == (input_channels("xyzrel"), 4, 4) == (9, 4, 4)
    np.testing.assert_array_equal(enc[:6], encode_crop(rgb, depth, mask, info, K, 50.0, "xyz"))
    np.testing.assert_allclose(enc[6:, 1, 1], [0.75, 0.5, 0.25], atol=1e-6)
    np.testing.assert_allclose(enc[6:, 2, 2], [0.25, 0.5, 0.75], atol=1e-6)
    assert np.all(enc[6:][:, ~mask] == 0.0)
    tinted = rgb * np.array([0.7, 1.0, 0.8], dtype=np.float32) * 0.9
    np.testing.assert_allclose(encode_crop(tinted, depth, mask, info, K, 50.0, "xyzrel")[6:], enc[6:], atol=1e-6)
    rgb[1:3, 1:3, 0] = 0.0
    rgb[1, 1, 0] = 0.9                                                # red: 0.9 against a mean of 0.225
    assert encode_crop(rgb, depth, mask, info, K, 50.0, "xyzrel")[6, 1, 1] == 1.0
    black = encode_crop(np.zeros_like(rgb), depth, mask, info, K, 50.0, "xyzrel")
    assert np.all(black[6:] == 0.0)


def _radial_dm(points_mm: np.ndarray, keypoints_mm: np.ndarray) -> np.ndarray:
    """(N_k, P) distances (dm) of (P, 3) points to (N_k, 3) keypoints, computed directly."""
    return np.sqrt(((points_mm[None, :, :] - keypoints_mm[:, None, :]) ** 2).sum(-1)) / 100.0


def test_twin_radial_loss_identity_matches_l1_and_twin_gives_zero():
    rng = np.random.default_rng(3)
    box_min, box_size = np.array([-30.0, -30.0, -68.0]), np.array([60.0, 60.0, 136.0])
    kp = rng.uniform(-50, 50, size=(4, 3))
    H = W = 4
    pts = box_min + box_size * rng.uniform(0, 1, size=(H * W, 3))          # object points, mm
    nocs = ((pts - box_min) / box_size).T.reshape(1, 3, H, W)
    truth = _radial_dm(pts, kp).reshape(1, 4, H, W)
    half_turn = np.eye(4)
    half_turn[:3, :3] = np.diag([-1.0, -1.0, 1.0])                         # 180 deg about z
    turned = pts @ half_turn[:3, :3].T                                      # the twin's points
    twin = _radial_dm(turned, kp).reshape(1, 4, H, W)
    mask = torch.ones(1, 1, H, W)
    aff = nocs_affines_from_rotations(half_turn[None], box_min, box_size)[None]   # (1, 2, 3, 4)
    args = (torch.tensor(nocs, dtype=torch.float32), mask, aff, torch.tensor(box_min[None], dtype=torch.float32),
            torch.tensor(box_size[None], dtype=torch.float32), torch.tensor(kp[None], dtype=torch.float32))
    pred_off = torch.tensor(truth + 0.05, dtype=torch.float32)
    # identity only: L1 to the maps recomputed from the NOCS, i.e. the plain radial loss
    l_id = twin_radial_loss(pred_off, args[0], mask, aff[:, :1], *args[3:])
    assert abs(float(l_id) - 0.05) < 1e-5
    assert abs(float(l_id) - float(radial_loss(pred_off, torch.tensor(truth, dtype=torch.float32), mask))) < 1e-5
    # predicting the twin's maps costs nothing with the twin listed, and their L1 without it
    pred_twin = torch.tensor(twin, dtype=torch.float32)
    assert float(twin_radial_loss(pred_twin, *args)) < 1e-5
    expect = float(np.abs(twin - truth).mean())
    assert expect > 0.05 and abs(float(twin_radial_loss(pred_twin, args[0], mask, aff[:, :1], *args[3:])) - expect) < 1e-5
    # total_loss uses it for the samples marked, and L_R's plain form otherwise
    batch = {"radial": torch.tensor(truth, dtype=torch.float32), "nocs": args[0], "target_mask": mask}
    pred = {"radial": pred_twin, "nocs": args[0]}
    tw = {"use": torch.tensor([True]), "box_min_mm": args[3], "box_size_mm": args[4], "keypoints_mm": args[5]}
    with_twins, _ = total_loss(pred, batch, torch.tensor([1.0, 0.0, 0.0]), aff, twins=tw)
    without, _ = total_loss(pred, batch, torch.tensor([1.0, 0.0, 0.0]), aff, twins={**tw, "use": torch.tensor([False])})
    assert float(with_twins) < 1e-5 and abs(float(without) - expect) < 1e-5


def _card(tmp_path, **extra) -> "Path":
    kp = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]]
    d = {"kind": "dltpose-radialnet", "name": "m", "dataset": "icbin", "obj_ids": [1],
         "network": {"backbone": "resnet18", "n_keypoints": 4, "in_channels": 4}, "crop_size": 64, "pad": 1.2,
         "objects": {"1": {"keypoints_mm": kp, "pairs": [], "symmetric": False, "diameter_mm": 100.0}}, **extra}
    p = tmp_path / "model.json"
    p.write_text(json.dumps(d), encoding="utf-8")
    return p


def test_model_card_input_field(tmp_path):
    assert ModelCard.load(_card(tmp_path)).input == "minmax"           # cards without it: the paper's input
    assert ModelCard.load(_card(tmp_path, input="minmax")).input == "minmax"
    with pytest.raises(BopFormatError, match=r"'in_channels'.*'xyz' has 6 channels"):
        ModelCard.load(_card(tmp_path, input="xyz"))
    with pytest.raises(BopFormatError, match=r"model\.json.*'input'.*unknown input encoding 'depth'"):
        ModelCard.load(_card(tmp_path, input="depth"))


def test_cosine_schedule_values():
    f = _Cosine(10)
    assert f(0) == 1.0 and abs(f(5) - 0.5) < 1e-12 and f(10) == 0.0 and f(12) == 0.0
    assert abs(f(2) - 0.5 * (1 + math.cos(math.pi * 0.2))) < 1e-12


def test_offsets_head_is_the_distance_to_predicted_keypoints():
    """With the head's weights zeroed, each keypoint's position is its bias: the radial map of
    pixel p is diameter / 100 * |xyz(p) - bias_k| in dm, computed here by hand for one pixel."""
    from dltpose.learn.network import RadialNet, build_network, network_config
    net = RadialNet(4, n_objects=2, in_channels=6, decoder_width=4, head="offsets", diameters_mm=[100.0, 200.0]).eval()
    bias = torch.zeros(2, 4 * 3 + 3)
    bias[1, :12] = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, -0.3], [0.5, 0.5, 0.5]]).reshape(-1)
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.copy_(bias.reshape(-1))
    x = torch.zeros(1, 6, 32, 32)
    x[0, 3:6, 5, 7] = torch.tensor([0.4, -0.2, 0.1])
    out = net(x, torch.tensor([1]))
    r = out["radial"][0, :, 5, 7]
    by_hand = [200.0 / 100.0 * math.dist((0.4, -0.2, 0.1), k) for k in
               ((0.1, 0.0, 0.0), (0.0, 0.2, 0.0), (0.0, 0.0, -0.3), (0.5, 0.5, 0.5))]
    np.testing.assert_allclose(r.detach().numpy(), by_hand, rtol=1e-5)
    assert out["nocs"].shape == (1, 3, 32, 32)
    cfg = network_config(net)
    assert cfg["head"] == "offsets" and cfg["diameters_mm"] == [100.0, 200.0]
    assert "head" not in network_config(RadialNet(4, decoder_width=4))      # the paper's head: unchanged config
    with pytest.raises(ValueError, match="xyz input"):
        build_network({"n_keypoints": 4, "in_channels": 4, "head": "offsets", "diameters_mm": [1.0]})
