"""Training data: crops (hand-checked indices and intrinsics), the segmented input, augmentations,
and the per-instance dataset on the shared tiny generated IC-BIN split, its targets recomputed
independently from the EXR depth, K and the GT pose."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from dltpose.learn import augment as aug
from dltpose.geometry import dense_maps as gtmaps
from dltpose.bop import layout
from dltpose.bop.camera import load_scene_camera
from dltpose.bop.gt_exr import read_gt_exr
from dltpose.bop.images import read_depth, read_mask, read_rgb
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.learn.crop import apply_crop, backproject_crop, crop_box, crop_indices
from dltpose.learn.inputs import encode_image
from dltpose.learn.samples import (ImageGroupedSampler, InstanceDataset, collate_batch, complete_scenes, index_instances,
                             load_object_specs)
from dltpose.errors import BopFormatError, DatasetNotFoundError, DltposeError
from dltpose.geometry.keypoints import KeypointSet, load_keypoints, save_keypoints

S = 32   # crop size used on the tiny split (its images are 160 x 120)


# --- crops ----------------------------------------------------------------------------------------

def square_mask(H, W, r0, r1, c0, c1):
    m = np.zeros((H, W), dtype=bool)
    m[r0:r1 + 1, c0:c1 + 1] = True
    return m


def test_crop_box_and_indices_by_hand():
    m = square_mask(40, 50, 20, 29, 10, 19)               # 10 x 10 px, pixel extent [10, 20) x [20, 30)
    box = crop_box(m, pad=1.2)
    assert box == pytest.approx((9.0, 19.0, 12.0))       # centre (15, 25), side 12
    info = crop_indices(box, 4, 40, 50)                   # s = 3: floor(9 + 1.5 + 3 j)
    assert info.src_cols.tolist() == [10, 13, 16, 19] and info.src_rows.tolist() == [20, 23, 26, 29]
    assert info.src_rows.dtype == np.int64 and info.box_xywh.tolist() == [9, 19, 12, 12] and info.size == 4

    img = np.arange(40 * 50).reshape(40, 50)
    assert apply_crop(img, info)[1, 2] == img[23, 16]

    # beyond the image: side 10 around [0, 5)^2 -> x0 = -2.5, s = 2: floor(-1.5), floor(0.5), ...
    info = crop_indices(crop_box(square_mask(40, 50, 0, 4, 0, 4), pad=2.0), 5, 40, 50)
    assert info.src_cols.tolist() == [-1, 0, 2, 4, 6] and info.src_rows.tolist() == [-1, 0, 2, 4, 6]
    rgb = np.full((40, 50, 3), 7, dtype=np.uint8)
    c = apply_crop(rgb, info, fill=0)
    assert c.shape == (5, 5, 3) and c.dtype == np.uint8
    assert (c[0] == 0).all() and (c[:, 0] == 0).all() and (c[1:, 1:] == 7).all()

    # a single pixel at (row 5, col 5) gets the minimum side 8 around its centre (5.5, 5.5)
    assert crop_box(square_mask(40, 50, 5, 5, 5, 5)) == pytest.approx((1.5, 1.5, 8.0))
    with pytest.raises(ValueError, match="empty"):
        crop_box(np.zeros((4, 4), bool))


def test_crop_intrinsics_project_to_the_sampled_pixel():
    K = np.array([[500.0, 0.0, 320.5], [0.0, 480.0, 240.25], [0.0, 0.0, 1.0]])
    box = (9.0, 19.0, 12.0)
    info = crop_indices(box, 4, 480, 640, K)
    # original pixel (u 13, v 23) is crop pixel (j 1, i 1), and crop centres sit on original centres
    z = 700.0
    P = z * np.linalg.solve(K, [13.0, 23.0, 1.0])
    q = info.K_crop @ P
    assert q[:2] / q[2] == pytest.approx([1.0, 1.0], abs=1e-9)
    # any point: crop coordinate = (u - x0 + 0.5) / s - 0.5 with s = 3
    rng = np.random.default_rng(0)
    pts = rng.uniform([-100, -100, 300], [100, 100, 900], size=(20, 3))
    uv = pts @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    ij = pts @ info.K_crop.T
    ij = ij[:, :2] / ij[:, 2:]
    assert ij[:, 0] == pytest.approx((uv[:, 0] - 9.0 + 0.5) / 3.0 - 0.5)
    assert ij[:, 1] == pytest.approx((uv[:, 1] - 19.0 + 0.5) / 3.0 - 0.5)
    # with K None, K_crop is the original -> crop pixel map A, and K_crop(K) = A K
    A = crop_indices(box, 4, 480, 640).K_crop
    assert np.allclose(A @ K, info.K_crop)


def test_backproject_crop_is_the_backprojection_of_the_sampled_pixels():
    K = np.array([[300.0, 0.0, 80.0], [0.0, 310.0, 60.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(1)
    depth = rng.uniform(400, 900, size=(120, 160)).astype(np.float32)
    depth[50:55, :] = 0
    info = crop_indices((30.3, 41.7, 37.0), 16, 120, 160, K)
    pts = backproject_crop(apply_crop(depth, info), info, K)
    ref, rows, cols = gtmaps.backproject(depth, K)
    full = np.zeros((120, 160, 3))
    full[rows, cols] = ref
    assert np.allclose(pts, full[info.src_rows[:, None], info.src_cols[None, :]])
    assert (pts[apply_crop(depth, info) == 0] == 0).all()


def test_input_is_segmented_and_normalised_by_hand():
    rgb = np.zeros((6, 6, 3), dtype=np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 255, 51, 102
    depth = np.full((6, 6), 5000.0, dtype=np.float32)       # far background, outside the mask
    mask = square_mask(6, 6, 1, 3, 1, 3)
    depth[1, 1], depth[2, 2], depth[3, 3] = 800.0, 1000.0, 900.0   # min 800, max 1000
    depth[1, 2] = 0.0                                        # no measurement inside the mask
    mask_rest = mask.copy()
    mask_rest[[1, 2, 3, 1], [1, 2, 3, 2]] = False
    depth[mask_rest] = 850.0
    info = crop_indices((0.0, 0.0, 6.0), 6, 6, 6)           # identity crop
    assert info.src_cols.tolist() == list(range(6))
    x = encode_image(rgb, depth, mask, info, np.eye(3), 1.0, "minmax")
    assert x.shape == (4, 6, 6) and x.dtype == np.float32
    assert (x[:, ~mask] == 0).all()                          # segmented: 0 outside the mask
    assert np.allclose(x[0][mask], 1.0) and np.allclose(x[1][mask], 0.2) and np.allclose(x[2][mask], 0.4)
    assert x[3, 1, 1] == 0.0 and x[3, 2, 2] == 1.0 and x[3, 3, 3] == pytest.approx(0.5)
    assert x[3, 1, 2] == 0.0 and np.allclose(x[3][mask_rest], 0.25)
    const = encode_image(rgb, np.full((6, 6), 700.0, np.float32), mask, info, np.eye(3), 1.0, "minmax")
    assert np.allclose(const[3][mask], 0.5) and (const[3][~mask] == 0).all()


# --- augmentations --------------------------------------------------------------------------------

def test_mask_morphology_by_hand():
    m = square_mask(10, 10, 3, 6, 3, 6)                       # 4 x 4
    assert aug.morph_mask(m, 1).sum() == 36 and aug.morph_mask(m, 1)[2:8, 2:8].all()
    assert aug.morph_mask(m, -1).sum() == 4 and aug.morph_mask(m, -1)[4:6, 4:6].all()
    assert (aug.morph_mask(m, -3) == m).all()                 # would vanish: left as it was
    assert (aug.morph_mask(m, 0) == m).all()


def test_depth_augmentations_only_touch_what_they_claim():
    rng = np.random.default_rng(2)
    d = np.full((20, 20), 800.0, dtype=np.float32)
    d[:, 10:] = 900.0                                         # a 100 mm step between columns 9 and 10
    d[0, 0] = 0.0
    holes = aug.depth_holes(d, np.random.default_rng(3))
    changed = holes != d
    assert changed.any() and (holes[changed] == 0).all()
    assert np.array_equal(aug.depth_noise(d, rng, sigma_mm=0.0, edge_dropout=0.0), d)
    dropped = aug.depth_noise(d, rng, sigma_mm=0.0, edge_dropout=1.0, edge_jump_mm=20.0)
    expect = d.copy()
    expect[:, 9:11] = 0.0                                     # both sides of the step
    expect[0, 1] = expect[1, 0] = 0.0                         # neighbours of the hole
    assert np.array_equal(dropped, expect)
    noisy = aug.depth_noise(d, np.random.default_rng(4), sigma_mm=3.0, edge_dropout=0.0)
    assert noisy[0, 0] == 0.0 and 0 < np.abs(noisy - d).max() < 20


def test_depth_edges_against_a_loop_over_neighbours():
    rng = np.random.default_rng(5)
    d = rng.uniform(500, 540, (9, 11)).astype(np.float32)
    d[rng.random(d.shape) < 0.15] = 0.0
    d[:, 6:] += 60.0
    H, W = d.shape
    want = np.zeros(d.shape, dtype=bool)
    for r in range(H):
        for c in range(W):
            if d[r, c] <= 0:
                continue
            for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                n = d[min(max(rr, 0), H - 1), min(max(cc, 0), W - 1)]       # the border repeats
                want[r, c] |= bool(n <= 0 or abs(n - d[r, c]) > 20.0)
    assert np.array_equal(aug.depth_edges(d, 20.0), want)


def test_normal_values_from_the_bank():
    bank = aug.normal_bank(4096, seed=3)
    assert bank.dtype == np.float32 and abs(bank.mean()) < 0.05 and abs(bank.std() - 1) < 0.05
    assert np.array_equal(bank, aug.normal_bank(4096, seed=3)) and not np.array_equal(bank, aug.normal_bank(4096, 4))
    a = aug.standard_normal(np.random.default_rng(1), (8, 16), bank)
    start = int(np.random.default_rng(1).integers(0, 4096 - 128 + 1))
    assert np.array_equal(a, bank[start:start + 128].reshape(8, 16))
    a[:] = 0
    assert bank[start] != 0                                   # a copy, the bank stays
    big = aug.standard_normal(np.random.default_rng(1), (80, 80), bank)     # longer than the bank
    assert big.shape == (80, 80) and big.dtype == np.float32 and abs(big.std() - 1) < 0.05


def test_colour_adjustments():
    rng = np.random.default_rng(5)
    rgb = rng.uniform(0.1, 0.9, size=(8, 8, 3)).astype(np.float32)
    assert np.allclose(aug.adjust_colour(rgb), rgb)
    grey = np.full((2, 2, 3), 0.4, np.float32)
    assert np.allclose(aug.adjust_colour(grey, hue_deg=60), grey, atol=1e-6)   # hue keeps grey
    rot = aug.adjust_colour(np.array([[[0.6, 0.3, 0.1]]], np.float32), hue_deg=120)
    assert np.allclose(rot, [[[0.1, 0.6, 0.3]]], atol=1e-6)                    # 120 deg cycles R -> G
    assert np.allclose(aug.adjust_colour(rgb, brightness=0.5), rgb * 0.5)
    assert np.allclose(aug.adjust_colour(rgb, saturation=0.0), (rgb @ aug._LUMA)[..., None].repeat(3, -1))


def test_augmenter_is_seeded_and_validates_its_config():
    rng = np.random.default_rng(6)
    rgb = rng.uniform(0, 1, (16, 16, 3)).astype(np.float32)
    depth = rng.uniform(500, 600, (16, 16)).astype(np.float32)
    mask = square_mask(16, 16, 4, 11, 4, 11)
    a = aug.Augmenter(aug.AugmentConfig(p_box=1, p_mask=1, p_colour=1, p_blur=1, p_noise=1, p_depth_noise=1,
                                        p_depth_holes=1))
    r1 = a(rgb, depth, mask, np.random.default_rng(7))
    r2 = a(rgb, depth, mask, np.random.default_rng(7))
    r3 = a(rgb, depth, mask, np.random.default_rng(8))
    assert all(np.array_equal(x, y) for x, y in zip(r1, r2))
    assert not np.array_equal(r1[0], r3[0]) and not np.array_equal(r1[1], r3[1])
    assert a.box((1.0, 2.0, 10.0), np.random.default_rng(9)) == a.box((1.0, 2.0, 10.0), np.random.default_rng(9))
    off = aug.Augmenter(aug.AugmentConfig.off())(rgb, depth, mask, np.random.default_rng(7))
    assert all(np.array_equal(x, y) for x, y in zip(off, (rgb, depth, mask)))
    with pytest.raises(DltposeError, match="'p_colr'"):
        aug.Augmenter({"p_colr": 0.5})
    with pytest.raises(DltposeError, match="'p_blur'"):
        aug.AugmentConfig.from_dict({"p_blur": 2.0})
    with pytest.raises(DltposeError, match="'hue_deg' must be >= 0"):
        aug.AugmentConfig.from_dict({"hue_deg": -4.0})
    assert aug.AugmentConfig.parse_settings(["hue_deg=4", " p_colour=0.5"]) == {"hue_deg": 4.0, "p_colour": 0.5}
    assert aug.AugmentConfig.parse_settings("hue_deg=4, p_colour=.5") == {"hue_deg": 4.0, "p_colour": 0.5}
    for bad, msg in ((["hue_deg"], "expected KEY=VALUE"), (["hue_deg=four"], "'four' is not a number"),
                     (["hue=4"], "unknown key(s) 'hue'")):
        with pytest.raises(DltposeError, match=re.escape(msg)):
            aug.AugmentConfig.parse_settings(bad)


# --- the dataset on the tiny generated split ------------------------------------------------------

@pytest.fixture
def data(tiny_split) -> Path:
    """``OUT/icbin`` of the shared tiny split (train_pbr: 2 scenes x 2 frames); read only."""
    return tiny_split / "icbin"


def visible_instances(data: Path, min_visib: float = 0.1) -> list[tuple[int, int, int, int]]:
    """(scene_id, im_id, gt_id, obj_id) of every train_pbr instance with visible pixels and
    ``visib_fract >= min_visib``, read from scene_gt(_info).json, in scene, image, gt order."""
    out = []
    for sid in layout.scene_ids(data / "train_pbr"):
        scene = layout.scene_dir(data / "train_pbr", sid)
        infos, gts = load_scene_gt_info(layout.scene_gt_info_path(scene)), load_scene_gt(layout.scene_gt_path(scene))
        out += [(sid, im, g, gts[im][g].obj_id) for im in sorted(infos) for g, i in enumerate(infos[im])
                if i.visib_fract >= min_visib and i.px_count_visib > 0]
    return out


class Truth:
    """Independent reads of one instance's files: PNG mask, EXR, K and pose."""

    def __init__(self, data: Path, scene_id: int, im_id: int, gt_id: int):
        scene = layout.scene_dir(data / "train_pbr", scene_id)
        self.cam = load_scene_camera(layout.scene_camera_path(scene))[im_id]
        self.pose = load_scene_gt(layout.scene_gt_path(scene))[im_id][gt_id]
        self.exr = read_gt_exr(layout.gt_exr_path(scene, im_id))
        self.mask = read_mask(layout.mask_path(scene, im_id, gt_id, visib=True))
        self.rgb = read_rgb(layout.image_path(scene, im_id))
        self.depth = read_depth(layout.depth_path(scene, im_id), self.cam.depth_scale)

    def radial_mm(self, rows: np.ndarray, cols: np.ndarray, keypoints: np.ndarray, R=None, t=None):
        """(S, S, N_k) ||p - k|| mm with p back-projected by hand from the EXR depth at the given
        original pixels (object frame of the pose (R, t), default the GT pose), and the target
        mask (visible mask PNG and depth > 0)."""
        K = self.cam.K
        R = self.pose.R if R is None else R
        t = self.pose.t_mm if t is None else t
        u, v = np.meshgrid(cols, rows)
        z = self.exr.depth_mm[v, u].astype(np.float64)
        tmask = self.mask[v, u] & (z > 0) & (u >= 0) & (v >= 0)
        x = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
        p = (x - t) @ R                                       # R^T (x - t), row vectors
        d = np.linalg.norm(p[:, :, None, :] - keypoints[None, None], axis=-1)
        return d * tmask[..., None], tmask


def np_(t: torch.Tensor) -> np.ndarray:
    return t.numpy()


def test_index_follows_scene_gt_info(data):
    refs = index_instances(data, "train_pbr", min_visib=0.1)
    expect = visible_instances(data)
    assert [(r.scene_id, r.im_id, r.gt_id, r.obj_id) for r in refs] == expect and len(expect) > 5
    assert len({r[0] for r in expect}) == 2                   # both scenes are indexed
    assert {r.obj_id for r in index_instances(data, "train_pbr", [2])} == {2}
    assert len(index_instances(data, "train_pbr", min_visib=0.9)) < len(refs)


def test_objects_keypoints_and_symmetry(data):
    specs = load_object_specs(data)
    assert sorted(specs) == [1, 2]
    assert specs[1].symmetric and specs[1].pairs == []                   # the cup: continuous symmetry
    assert not specs[2].symmetric and specs[2].pairs == []               # the carton
    assert np.array_equal(specs[2].keypoints, load_keypoints(data / "keypoints" / "obj_000002.json").keypoints)


def test_samples_input_and_targets_against_independent_reads(data):
    ds = InstanceDataset(data, "train_pbr", crop_size=S)
    specs = load_object_specs(data)
    seen = {1: 0, 2: 0}
    for i in range(len(ds)):
        s = ds[i]
        ref = ds.refs[i]
        tr = Truth(data, ref.scene_id, ref.im_id, ref.gt_id)
        assert int(s["obj_id"]) == ref.obj_id and int(s["obj_index"]) == ref.obj_id - 1 and int(s["index"]) == i
        # the input: the crop of the PNG files around the visible-mask PNG
        info = crop_indices(crop_box(tr.mask, 1.2), S, *tr.mask.shape, tr.cam.K)
        assert np.array_equal(np_(s["src_rows"]), info.src_rows) and np.array_equal(np_(s["src_cols"]), info.src_cols)
        assert np.allclose(np_(s["K_crop"]), info.K_crop)
        assert np.array_equal(np_(s["input"]), encode_image(tr.rgb, tr.depth, tr.mask, info, tr.cam.K, 1.0, "minmax"))
        assert np.array_equal(np_(s["mask"])[0], apply_crop(tr.mask, info, fill=False))
        # targets: radial in dm = ||p - k|| / 100 in the object frame of the target pose: the GT
        # pose for the carton; for the cup (continuous symmetry about z through the origin) the GT
        # pose turned about z so that the camera centre lies on the model's +x half-plane
        spec = specs[ref.obj_id]
        R_t, t_t = np_(s["R_target"]).astype(np.float64), np_(s["t_target_mm"]).astype(np.float64)
        assert np.allclose(np_(s["R_gt"]), tr.pose.R, atol=1e-6) and np.allclose(np_(s["t_gt_mm"]), tr.pose.t_mm)
        if ref.obj_id == 1:
            turn = tr.pose.R.T @ R_t                                  # a rotation about the model z axis
            assert np.allclose(turn[2], [0, 0, 1], atol=1e-5) and np.allclose(turn[:, 2], [0, 0, 1], atol=1e-5)
            assert np.allclose(t_t, tr.pose.t_mm, atol=1e-3)
            c = -R_t.T @ t_t                                          # camera centre, target frame
            assert abs(c[1]) < 1e-3 * np.linalg.norm(c) and c[0] > 0
        else:
            assert np.allclose(R_t, tr.pose.R, atol=1e-6) and np.allclose(t_t, tr.pose.t_mm, atol=1e-4)
        radial, tmask = tr.radial_mm(info.src_rows, info.src_cols, spec.keypoints, R_t, t_t)
        assert np.array_equal(np_(s["target_mask"])[0], tmask) and tmask.sum() > 0
        assert np.allclose(np_(s["radial"]), np.moveaxis(radial, -1, 0) / 100.0, rtol=1e-4, atol=1e-4)
        # NOCS of the same points, 0 off the target mask; the visible pixels lie inside the unit box
        nocs = np_(s["nocs"])
        assert (nocs[:, ~tmask] == 0).all() and nocs[:, tmask].min() > -1e-3 and nocs[:, tmask].max() < 1 + 1e-3
        seen[ref.obj_id] += 1
    assert seen[1] >= 2 and seen[2] >= 2


def test_cup_targets_do_not_depend_on_the_unseen_turn_about_its_axis(data, monkeypatch):
    """Turning the recorded cup poses about the symmetry axis (the same images) leaves every target
    unchanged; without the canonical pose the radial maps would change."""
    a = InstanceDataset(data, "train_pbr", [1], crop_size=S)
    b = InstanceDataset(data, "train_pbr", [1], crop_size=S)
    rng = np.random.default_rng(4)
    for i in range(len(b)):
        phi = rng.uniform(0.5, 2 * np.pi - 0.5)
        Rz = np.array([[np.cos(phi), -np.sin(phi), 0], [np.sin(phi), np.cos(phi), 0], [0, 0, 1]])
        b._R[i] = b._R[i] @ Rz
    for i in range(len(a)):
        sa, sb = a[i], b[i]
        assert not np.allclose(np_(sa["R_gt"]), np_(sb["R_gt"]), atol=1e-3)
        assert np.allclose(np_(sa["radial"]), np_(sb["radial"]), atol=1e-4)
        assert np.allclose(np_(sa["nocs"]), np_(sb["nocs"]), atol=1e-5)
    # with the continuous symmetry removed from models_info the targets' pose is the recorded one,
    # which the turn changes
    for ds in (a, b):
        monkeypatch.setattr(ds.specs[1].info, "symmetries_continuous", [])
    assert all(not np.allclose(np_(a[i]["R_target"]), np_(b[i]["R_target"]), atol=1e-3) for i in range(len(a)))


def test_discrete_symmetry_targets_use_the_canonical_twin(data, monkeypatch):
    """With a discrete symmetry instead (a half-turn H about the cup's z axis), the targets come from
    whichever of R and R H has the larger trace (the twin nearest the camera axes), recomputed from
    the EXR depth; recording every pose as its twin (the same images) changes no target."""
    H = np.diag([-1.0, -1.0, 1.0])
    a = InstanceDataset(data, "train_pbr", [1], crop_size=S)
    b = InstanceDataset(data, "train_pbr", [1], crop_size=S)
    for ds in (a, b):
        monkeypatch.setattr(ds.specs[1].info, "symmetries_continuous", [])
        monkeypatch.setattr(ds.specs[1].info, "symmetries_discrete", [np.diag([-1.0, -1.0, 1.0, 1.0])])
    for i in range(len(b)):
        b._R[i] = b._R[i] @ H
    b._from_exr[1] = False        # its EXR holds the maps of the poses a records, not of the twins
    twins = 0
    for i in range(len(a)):
        sa, sb, ref = a[i], b[i], a.refs[i]
        tr = Truth(data, ref.scene_id, ref.im_id, ref.gt_id)
        R = tr.pose.R if np.trace(tr.pose.R) >= np.trace(tr.pose.R @ H) else tr.pose.R @ H
        twins += R is not tr.pose.R
        assert np.allclose(np_(sa["R_target"]), R, atol=1e-6)
        info = crop_indices(crop_box(tr.mask, 1.2), S, *tr.mask.shape, tr.cam.K)
        radial, _ = tr.radial_mm(info.src_rows, info.src_cols, a.specs[1].keypoints, R, tr.pose.t_mm)
        assert np.allclose(np_(sa["radial"]), np.moveaxis(radial, -1, 0) / 100.0, rtol=1e-5, atol=1e-5)
        assert np.abs(np_(sb["radial"]) - np_(sa["radial"])).max() < 1e-4        # dm: EXR against recomputed
        assert np.abs(np_(sb["nocs"]) - np_(sa["nocs"])).max() < 1e-4
    assert 0 < twins < len(a)       # both twins are chosen for some instances


def test_other_keypoints_are_recomputed_exactly(data, tmp_path):
    rng = np.random.default_rng(10)
    kdir = tmp_path / "kp5"
    new = {}
    for obj_id in (1, 2):
        new[obj_id] = rng.uniform(-80, 80, size=(5, 3))
        save_keypoints(kdir / f"obj_{obj_id:06d}.json", KeypointSet(new[obj_id], "test", obj_id=obj_id))
    ds = InstanceDataset(data, "train_pbr", crop_size=S, keypoints_dir=kdir)
    assert ds.num_keypoints == 5 and not any(ds._from_exr.values())
    for i in range(0, len(ds), 3):
        s, ref = ds[i], ds.refs[i]
        tr = Truth(data, ref.scene_id, ref.im_id, ref.gt_id)
        full = gtmaps.radial_map(tr.exr.depth_mm, tr.exr.instance == ref.gt_id + 1, tr.cam.K,
                                 np_(s["R_target"]).astype(np.float64), np_(s["t_target_mm"]).astype(np.float64),
                                 new[ref.obj_id])
        info = crop_indices(crop_box(tr.mask), S, *tr.mask.shape, tr.cam.K)
        expect = np.moveaxis(apply_crop(full, info), -1, 0) / 100.0
        assert s["radial"].shape == (5, S, S)
        assert np.allclose(np_(s["radial"]), expect, rtol=1e-6, atol=1e-6)


def test_augmentation_is_reproducible_and_leaves_targets_exact(data):
    cfg = dict(p_mask=1.0, mask_max_px=2, p_colour=1.0, p_noise=1.0, p_depth_noise=1.0, p_depth_holes=0.5)
    a = InstanceDataset(data, "train_pbr", crop_size=S, augment=cfg, seed=1)
    b = InstanceDataset(data, "train_pbr", crop_size=S, augment=cfg, seed=1, cache_frames=0)
    plain = InstanceDataset(data, "train_pbr", crop_size=S)
    n = len(a)
    first = [a[i] for i in range(n)]
    for i in reversed(range(n)):                 # other order, no cache: the same bytes
        assert all(torch.equal(first[i][k], v) for k, v in b[i].items())
    a.set_epoch(1)
    assert not torch.equal(a[0]["input"], first[0]["input"])
    a.set_epoch(0)
    assert torch.equal(a[0]["input"], first[0]["input"])
    other = InstanceDataset(data, "train_pbr", crop_size=S, augment=cfg, seed=2)
    assert not torch.equal(other[0]["input"], first[0]["input"])

    mask_changed = narrowed = 0
    for i in range(n):
        s, ref = first[i], a.refs[i]
        tr = Truth(data, ref.scene_id, ref.im_id, ref.gt_id)
        spec = a.specs[ref.obj_id]
        radial, tmask = tr.radial_mm(np_(s["src_rows"]), np_(s["src_cols"]), spec.keypoints,
                                     np_(s["R_target"]).astype(np.float64), np_(s["t_target_mm"]).astype(np.float64))
        # the loss goes where inference uses the prediction: the exact GT mask within the
        # augmented input mask, where the augmented depth is measured
        used = tmask & (np_(s["mask"])[0] > 0) & (np_(s["depth_mm"])[0] > 0)
        assert np.array_equal(np_(s["target_mask"])[0], used)
        narrowed += int(used.sum() < tmask.sum())
        assert np.allclose(np_(s["radial"]), np.moveaxis(radial * used[..., None], -1, 0) / 100,
                           rtol=1e-5, atol=1e-5)
        mask_changed += not torch.equal(s["mask"], plain[i]["mask"])
        assert not torch.equal(s["input"], plain[i]["input"])
        x = np_(s["input"])
        assert (x[:, np_(s["mask"])[0] == 0] == 0).all() and x.min() >= 0 and x.max() <= 1
    assert mask_changed >= n // 3
    assert narrowed >= 1                    # erosion and depth holes did take pixels out of the loss

    nobox = InstanceDataset(data, "train_pbr", crop_size=S, augment={**cfg, "p_box": 0.0}, seed=1)
    for i in range(0, n, 4):
        s, p = nobox[i], plain[i]
        for k in ("src_rows", "src_cols", "K_crop", "R_gt", "t_gt_mm"):
            assert torch.equal(s[k], p[k]), k
        m = s["target_mask"]                  # within the plain one; the same targets there
        assert bool((m <= p["target_mask"]).all())
        for k in ("radial", "nocs"):
            assert torch.equal(s[k], p[k] * m), k


def test_window_store_gives_the_same_bytes_within_its_budget(data):
    """A store of decoded windows changes nothing but speed: with it, with none and with one too
    small for every window, two augmented epochs give the same bytes; a full store reads no
    frame after the first epoch."""
    cfg = dict(p_mask=1.0, p_colour=1.0, p_noise=1.0, p_depth_noise=1.0, p_depth_holes=0.5)
    none = InstanceDataset(data, "train_pbr", crop_size=S, augment=cfg, seed=1)
    full = InstanceDataset(data, "train_pbr", crop_size=S, augment=cfg, seed=1, store_mb=64)
    n = len(none)
    one = full.window(0).nbytes
    small = InstanceDataset(data, "train_pbr", crop_size=S, augment=cfg, seed=1, store_mb=2.5 * one / 2 ** 20)
    for epoch in (0, 1):
        for ds in (none, full, small):
            ds.set_epoch(epoch)
        if epoch == 1:
            misses = full.cache_stats["misses"]
        for i in range(n):
            a = none[i]
            for other in (full, small):
                b = other[i]
                assert all(torch.equal(a[k], b[k]) for k in a), i
    assert full.cache_stats["misses"] == misses              # epoch 1 came from the store
    assert full.store_stats["windows"] == n and not full.store_stats["full"]
    assert small.store_stats["full"] and 1 <= small.store_stats["windows"] < n
    assert small.store_stats["bytes"] <= small.store_budget
    assert none.store_stats["windows"] == 0
    with pytest.raises(DltposeError, match="store_mb"):
        InstanceDataset(data, "train_pbr", crop_size=S, store_mb=-1)


def test_crops_beyond_an_instances_window_read_its_frame(data):
    """A box wider than the augmenter can make reaches past the stored window: the crop is then
    taken from the whole frame, and still equals the files read by hand."""
    ds = InstanceDataset(data, "train_pbr", crop_size=S, store_mb=64)
    specs = load_object_specs(data)
    for i in range(0, len(ds), 3):
        ref = ds.refs[i]
        tr = Truth(data, ref.scene_id, ref.im_id, ref.gt_id)
        x0, y0, side = crop_box(tr.mask, 1.2)
        box = (x0 - side, y0 - 0.5 * side, 2.5 * side)
        info = crop_indices(box, S, *tr.mask.shape, tr.cam.K)
        assert ds.window(i).crop(info) is None                # outside the stored window
        w, u8, f32 = ds._crop(i, info)
        assert np.array_equal(u8[..., :3], apply_crop(tr.rgb, info))
        assert np.array_equal(u8[..., 3] > 0, apply_crop(tr.mask, info, fill=False))
        assert np.array_equal(f32[..., 0], apply_crop(tr.depth, info))
        radial, tmask = tr.radial_mm(info.src_rows, info.src_cols, specs[ref.obj_id].keypoints, w.R_t, w.t_t_mm)
        assert np.array_equal(u8[..., 4] > 0, tmask)
        assert np.allclose(ds.radial_target(ref.scene_id, ref.im_id, ref.gt_id, info),
                           np.moveaxis(radial, -1, 0) / 100.0, rtol=1e-5, atol=1e-5)


def test_default_dataloader_batches_and_grouped_sampler(data):
    ds = InstanceDataset(data, "train_pbr", crop_size=S, augment={}, cache_frames=1)
    n_images = len({(s, im) for s, im, _, _ in visible_instances(data)})     # frames with an instance
    assert n_images >= 2
    sampler = ImageGroupedSampler(ds, seed=4)
    order = list(sampler)
    assert sorted(order) == list(range(len(ds)))
    images = [(ds.refs[i].scene_id, ds.refs[i].im_id) for i in order]
    assert len([k for j, k in enumerate(images) if j == 0 or k != images[j - 1]]) == n_images  # contiguous per image
    sampler.set_epoch(1)
    assert list(sampler) != order
    loader = torch.utils.data.DataLoader(ds, batch_size=4, sampler=ImageGroupedSampler(ds, seed=4), num_workers=0)
    batches = list(loader)
    assert ds.cache_stats["misses"] == n_images and ds.cache_stats["hits"] == len(ds) - n_images
    b = batches[0]
    assert b["input"].shape == (4, 4, S, S) and b["radial"].shape == (4, 4, S, S) and b["K_crop"].shape == (4, 3, 3)
    assert b["obj_id"].dtype == torch.int64 and b["obj_id"].shape == (4,) and b["src_rows"].shape == (4, S)
    assert sum(len(x["index"]) for x in batches) == len(ds)
    # two images per group: batches mix both, and a cache of two frames still decodes each once
    mixed = InstanceDataset(data, "train_pbr", crop_size=S, augment={}, cache_frames=2)
    sampler = ImageGroupedSampler(mixed, seed=4, images_per_group=2)
    order = list(sampler)
    assert sorted(order) == list(range(len(ds)))
    images = [(mixed.refs[i].scene_id, mixed.refs[i].im_id) for i in order]
    assert len([k for j, k in enumerate(images) if j == 0 or k != images[j - 1]]) > n_images   # interleaved
    assert list(ImageGroupedSampler(mixed, seed=4, images_per_group=2)) == order         # seeded
    assert ImageGroupedSampler(ds, seed=4, images_per_group=1).__iter__().__next__() == list(ImageGroupedSampler(ds, seed=4))[0]
    for i in order:
        mixed[i]
    assert mixed.cache_stats["misses"] == n_images
    with pytest.raises(DltposeError, match="images_per_group"):
        ImageGroupedSampler(ds, images_per_group=0)


def test_clear_errors(data, tmp_path):
    with pytest.raises(DatasetNotFoundError, match="val_pbr: split folder not found"):
        InstanceDataset(data, "val_pbr")
    with pytest.raises(DatasetNotFoundError, match=r"scene\(s\) \[7\] not found"):
        index_instances(data, "train_pbr", scene_ids=[7])
    split = tmp_path / "split"
    (split / "000000").mkdir(parents=True)
    (split / "000000" / "scene_gt_info.json").write_text("{}")
    (split / "000001").mkdir()                                           # being written: skipped
    assert complete_scenes(split) == [0]
    with pytest.raises(DatasetNotFoundError, match="no complete scene"):
        complete_scenes(tmp_path)
    with pytest.raises(BopFormatError, match=r"obj_000001\.json: file not found"):
        InstanceDataset(data, "train_pbr", keypoints_dir=tmp_path / "nokp")
    with pytest.raises(BopFormatError, match="object 9"):
        load_object_specs(data, [9])
    with pytest.raises(DltposeError, match="no instances"):
        InstanceDataset(data, "train_pbr", min_visib=1.01)
    bad = tmp_path / "kp_bad"
    bad.mkdir()
    (bad / "obj_000001.json").write_text(json.dumps({"keypoints": [[0, 0, 0]]}))
    with pytest.raises(BopFormatError, match="'keypoints'"):
        InstanceDataset(data, "train_pbr", [1], keypoints_dir=bad)


def test_a_batch_is_its_samples_stacked(data):
    """Samples made together (the DataLoader's path) are the samples made one by one, stacked as
    torch's default collate stacks them: batching mixes nothing between samples, and a loader
    with either collate gives the same batch."""
    cfg = dict(p_mask=1.0, p_colour=1.0, p_blur=0.5, p_noise=1.0, p_depth_noise=1.0, p_depth_holes=0.5)
    ds = InstanceDataset(data, "train_pbr", crop_size=S, augment=cfg, seed=3, input_mode="xyz")
    order = [5, 0, 3, 1, 4, 2][:len(ds)]
    batch = collate_batch(ds.__getitems__(order))
    alone = torch.utils.data.default_collate([ds[i] for i in order])
    assert set(batch) == set(alone)
    for k in alone:
        assert batch[k].dtype == alone[k].dtype and torch.equal(batch[k], alone[k]), k
    loader = torch.utils.data.DataLoader(ds, batch_size=len(order), sampler=order)
    fast = torch.utils.data.DataLoader(ds, batch_size=len(order), sampler=order, collate_fn=collate_batch)
    for a, b in zip(loader, fast):
        assert all(torch.equal(a[k], b[k]) for k in alone)
    one = ds.__getitems__([order[0]])
    assert len(one) == 1 and all(torch.equal(one[0][k], alone[k][0]) for k in alone)
