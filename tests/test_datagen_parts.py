"""datagen pieces that need no renderer: sampling, textures, COCO RLE, the GT EXR, gt_info."""
from __future__ import annotations

import numpy as np
import pytest

from datagen.instance_info import gt_info
from datagen.job import scaled_camera
from datagen.scene import TextureSpec
from datagen.scene.sample import look_at, sample_scene, sample_views, scene_rng
from datagen.scene.textures import make_texture
from dltpose.bop.camera import CameraIntrinsics
from dltpose.bop.coco import bbox_xywh, rle_decode, rle_encode
from dltpose.bop.gt_exr import GtFrame, read_gt_exr, write_gt_exr
from dltpose.errors import BopFormatError


def test_scene_sampling_is_deterministic_and_follows_the_recipe(icbin):
    a, b, c = sample_scene(icbin, 3, 7), sample_scene(icbin, 3, 7), sample_scene(icbin, 4, 7)
    assert [o.name for o in a.objects] == [o.name for o in b.objects]
    assert all(np.array_equal(x.pose, y.pose) for x, y in zip(a.objects, b.objects))
    assert [o.name for o in a.objects] != [o.name for o in c.objects] or not np.array_equal(a.objects[0].pose, c.objects[0].pose)
    r = icbin.preset.recipe
    assert r.instances[0] <= len(a.targets) <= r.instances[1]
    assert a.objects[:len(a.targets)] == a.targets                       # targets first (scene_gt order)
    assert len(a.statics) == 10 and a.scene_type == "bin"           # bin (5 boxes) in a room (5)
    for o in a.targets:
        R = o.pose[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert abs(o.pose[0, 3]) < r.bin_size_mm[0] / 2 and abs(o.pose[1, 3]) < r.bin_size_mm[1] / 2
    # independent streams: the layout of scene 3 does not depend on scene 4 existing
    assert scene_rng(7, 3, "layout").random() == scene_rng(7, 3, "layout").random() != scene_rng(7, 3, "views").random()


def test_views_look_at_points_of_interest_within_range(icbin):
    scene = sample_scene(icbin, 0, 0)
    r = icbin.preset.recipe
    views = sample_views(scene, 8, 0, r.camera_radius_m, r.camera_elevation_deg)
    pois = np.array([o.pose[:3, 3] for o in scene.targets])
    for v in views:
        R = v.R_w2c
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        c = v.center_mm
        cam = pois @ R.T + v.t_w2c_mm
        j = np.argmin(np.abs(cam[:, 0]) + np.abs(cam[:, 1]))             # the point of interest is on the axis
        assert abs(cam[j, 0]) < 1e-6 and abs(cam[j, 1]) < 1e-6
        assert r.camera_radius_m[0] * 1000 - 1e-6 <= cam[j, 2] <= r.camera_radius_m[1] * 1000 + 1e-6
        elev = np.degrees(np.arcsin((c - pois[j])[2] / cam[j, 2]))
        assert r.camera_elevation_deg[0] - 1e-6 <= elev <= r.camera_elevation_deg[1] + 1e-6


def test_look_at_by_hand():
    v = look_at(np.array([1000.0, 0, 0]), np.zeros(3))
    # Facing world -x with world z up: image right (camera x) is world +y, image down (camera y)
    # is world -z, the optical axis (camera z) world -x.
    assert np.allclose(v.R_w2c, [[0, 1, 0], [0, 0, -1], [-1, 0, 0]])
    assert np.allclose(v.R_w2c @ np.zeros(3) + v.t_w2c_mm, [0, 0, 1000])


def test_textures_are_deterministic_and_varied():
    for kind in ("noise", "checker", "wood", "marble"):
        spec = TextureSpec(kind, ((0.1, 0.1, 0.1), (0.9, 0.8, 0.7)), 4.0, 11, 64)
        a = make_texture(spec)
        assert a.shape == (64, 64, 3) and a.dtype == np.uint8 and a.std() > 10
        make_texture.cache_clear()
        assert np.array_equal(a, make_texture(spec))
    with pytest.raises(ValueError, match="unknown texture kind"):
        make_texture(TextureSpec("stripes", ((0, 0, 0), (1, 1, 1))))


def test_coco_rle_round_trip_and_column_major(rng):
    m = np.zeros((3, 4), bool)
    m[0, 0] = m[1, 0] = m[2, 2] = True
    # column-major: col0 = 1,1,0 ; col1 = 0,0,0 ; col2 = 0,0,1 ; col3 = 0,0,0
    assert rle_encode(m) == {"counts": [0, 2, 6, 1, 3], "size": [3, 4]}
    for _ in range(5):
        mask = rng.random((37, 23)) > 0.6
        assert np.array_equal(rle_decode(rle_encode(mask)), mask)
    assert bbox_xywh(m) == [0, 0, 3, 3] and bbox_xywh(np.zeros((2, 2), bool)) == [-1, -1, -1, -1]


def test_gt_info_as_bop_computes_it():
    full = np.zeros((10, 10), bool)
    full[2:6, 3:8] = True                    # 20 px
    vis = full.copy()
    vis[2:4, 3:8] = False                    # 10 px visible
    depth = np.ones((10, 10), np.float32)
    depth[5, 7] = 0                          # one full-mask pixel without depth
    i = gt_info(full, vis, depth)
    assert (i.px_count_all, i.px_count_valid, i.px_count_visib, i.visib_fract) == (20, 19, 10, 0.5)
    assert i.bbox_obj == [3, 2, 5, 4] and i.bbox_visib == [3, 4, 5, 2]
    e = gt_info(np.zeros((4, 4), bool), np.zeros((4, 4), bool), depth[:4, :4])
    assert e.visib_fract == 0.0 and e.bbox_obj == [-1, -1, -1, -1]


def test_gt_exr_round_trip_bitwise_and_errors(tmp_path, rng):
    f = GtFrame(rng.random((12, 16), dtype=np.float32) * 900, rng.integers(0, 4, (12, 16)).astype(np.uint32),
                rng.random((12, 16, 5), dtype=np.float32) * 200, rng.random((12, 16, 3), dtype=np.float32))
    write_gt_exr(tmp_path / "gt" / "000000.exr", f)
    g = read_gt_exr(tmp_path / "gt" / "000000.exr")
    for k in ("depth_mm", "instance", "radial_mm", "nocs"):
        assert np.array_equal(getattr(f, k), getattr(g, k)), k
    import OpenEXR
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {"depth": f.depth_mm}) as x:
        x.write(str(tmp_path / "bad.exr"))
    with pytest.raises(BopFormatError, match="channel 'instance'.*missing"):
        read_gt_exr(tmp_path / "bad.exr")
    (tmp_path / "junk.exr").write_bytes(b"nope")
    with pytest.raises(BopFormatError, match="not a readable EXR"):
        read_gt_exr(tmp_path / "junk.exr")


def test_gt_exr_is_written_at_its_zstd_level_and_straight_writes_match(tmp_path, rng):
    import ctypes

    import OpenEXR

    from dltpose.bop.gt_exr import ZSTD_LEVEL

    H, W = 96, 128
    f = GtFrame(rng.random((H, W), dtype=np.float32) * 900, rng.integers(0, 4, (H, W)).astype(np.uint32),
                rng.random((H, W, 4), dtype=np.float32) * 200, rng.random((H, W, 3), dtype=np.float32))
    write_gt_exr(tmp_path / "a.exr", f)
    lib = ctypes.CDLL(OpenEXR.__file__)          # the library the binding writes with
    level = ctypes.c_int(-1)
    lib.exr_get_default_zstd_compression_level(ctypes.byref(level))
    assert level.value == ZSTD_LEVEL == 4
    write_gt_exr(tmp_path / "b.exr", f, atomic=False)
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()
    # the binding's own default level (5) compresses the same pixels into other bytes
    lib.exr_set_default_zstd_compression_level(5)
    try:
        with OpenEXR.File({"compression": OpenEXR.ZSTD_COMPRESSION, "type": OpenEXR.scanlineimage},
                          {"depth": f.depth_mm}) as x:
            x.write(str(tmp_path / "c5.exr"))
    finally:
        lib.exr_set_default_zstd_compression_level(ZSTD_LEVEL)
    with OpenEXR.File({"compression": OpenEXR.ZSTD_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {"depth": f.depth_mm}) as x:
        x.write(str(tmp_path / "c2.exr"))
    assert (tmp_path / "c5.exr").read_bytes() != (tmp_path / "c2.exr").read_bytes()
    assert np.array_equal(read_exr_depth(tmp_path / "c5.exr"), read_exr_depth(tmp_path / "c2.exr"))


def test_gt_exr_bytes_do_not_depend_on_the_zstd_the_process_loaded(tmp_path, rng):
    """A libzstd.so.1 in the global namespace (OpenGL's, or pymeshlab's bundled copy) interposes
    the OpenEXR binding's own zstd; the level is chosen so that every copy writes the same bytes."""
    import glob
    import subprocess
    import sys
    from pathlib import Path

    site = Path(np.__file__).resolve().parent.parent
    libs = sorted({*glob.glob(str(site / "pymeshlab" / "lib" / "libzstd.so*")),
                   *glob.glob(str(site / "pillow.libs" / "libzstd*")), *glob.glob("/usr/lib/*/libzstd.so.1")})
    assert any("pymeshlab" in x for x in libs)       # 1.4.8: the copy that differs at levels 1-3
    f = GtFrame(rng.random((64, 96), dtype=np.float32) * 900, rng.integers(0, 4, (64, 96)).astype(np.uint32),
                rng.random((64, 96, 4), dtype=np.float32) * 200, rng.random((64, 96, 3), dtype=np.float32))
    np.savez(tmp_path / "f.npz", depth=f.depth_mm, instance=f.instance, radial=f.radial_mm, nocs=f.nocs)
    code = ("import ctypes, sys, numpy as np\n"
            "if sys.argv[1]: ctypes.CDLL(sys.argv[1], mode=ctypes.RTLD_GLOBAL)\n"
            "from dltpose.bop.gt_exr import GtFrame, write_gt_exr\n"
            "a = np.load(sys.argv[2])\n"
            "write_gt_exr(sys.argv[3], GtFrame(a['depth'], a['instance'], a['radial'], a['nocs']))\n")
    out = {}
    for i, lib in enumerate(["", *libs]):
        dst = tmp_path / f"{i}.exr"
        subprocess.run([sys.executable, "-c", code, lib, str(tmp_path / "f.npz"), str(dst)], check=True)
        out[lib or "own"] = dst.read_bytes()
    assert len(set(out.values())) == 1, sorted(out)
    g = read_gt_exr(tmp_path / "0.exr")
    assert np.array_equal(g.radial_mm, f.radial_mm) and np.array_equal(g.instance, f.instance)


def read_exr_depth(path):
    import OpenEXR

    with OpenEXR.File(str(path)) as x:
        return np.array(x.channels()["depth"].pixels)


def test_scaled_camera_keeps_pixel_centres():
    cam = CameraIntrinsics.from_params(550, 540, 316, 244, 640, 480)
    s = scaled_camera(cam, 0.25)
    assert (s.width, s.height) == (160, 120) and np.isclose(s.fx, 137.5)
    # the image centre of pixel corners maps to itself: (c + 0.5) scales with the image
    assert np.isclose(s.cx, (316 + 0.5) * 0.25 - 0.5) and np.isclose(s.cy, (244 + 0.5) * 0.25 - 0.5)


def test_instance_pixels_lists_each_instance_in_row_major_order(rng):
    from datagen.instance_info import instance_pixels
    inst = np.array([[0, 2, 1], [9, 1, 2]], np.uint32)        # 9: not one of the 2 instances
    (r1, c1), (r2, c2) = instance_pixels(inst, 2)
    assert (r1.tolist(), c1.tolist(), r2.tolist(), c2.tolist()) == ([0, 1], [2, 1], [0, 1], [1, 2])
    # ids far above n (here past 16 bits) are left out, whatever the key width the sort uses
    inst = rng.integers(0, 6, (60, 70)).astype(np.uint32)
    inst[inst == 5] = 70001
    for n in (3, 70002):
        pix = instance_pixels(inst, n)
        for k in (0, 1, 2, 3, 70000):
            if k < n:
                assert [a.tolist() for a in pix[k]] == [a.tolist() for a in np.nonzero(inst == k + 1)]


def test_gt_info_from_pixels_equals_the_mask_computation(rng):
    from datagen.instance_info import gt_info_from_pixels, instance_pixels
    inst = rng.integers(0, 4, (40, 50)).astype(np.uint32)
    inst[:10] = 0
    depth = rng.random((40, 50)).astype(np.float32)
    depth[rng.random((40, 50)) < 0.1] = 0
    pix = instance_pixels(inst, 4)
    for k in range(4):
        full = (inst == k + 1) | (rng.random((40, 50)) < 0.05)
        full[:, :3] = False
        assert gt_info_from_pixels(full, *pix[k], depth) == gt_info(full, inst == k + 1, depth)
