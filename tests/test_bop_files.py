"""Round trips of every BOP file: what is written reads back equal, in BOP's documented structure."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from conftest import random_rotations
from dltpose import bop
from dltpose.bop.ply import Mesh, dumps_ply, read_ply


def test_camera_json_round_trip_and_bop_keys(tmp_path):
    cam = bop.CameraIntrinsics.from_params(550.0, 540.0, 316.0, 244.0, 640, 480, 0.1)
    p = tmp_path / "camera.json"
    bop.save_camera(p, cam)
    raw = json.loads(p.read_text())
    assert raw == {"cx": 316.0, "cy": 244.0, "depth_scale": 0.1, "fx": 550.0, "fy": 540.0, "height": 480, "width": 640}
    back = bop.load_camera(p)
    assert np.array_equal(back.K, [[550, 0, 316], [0, 540, 244], [0, 0, 1]])
    assert (back.width, back.height, back.depth_scale) == (640, 480, 0.1)


def test_scene_camera_round_trip_keeps_extra_fields(tmp_path, rng):
    R = random_rotations(rng, 2)
    cams = {
        0: bop.SceneCamera(np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]]), 1.0),
        7: bop.SceneCamera(np.diag([1075.65, 1073.9, 1.0]), 0.1, R[0], np.array([1.5, -20.25, 700.0]),
                           {"elev": 45, "mode": 0}),
    }
    p = tmp_path / "scene_camera.json"
    bop.save_scene_camera(p, cams)
    raw = json.loads(p.read_text())
    assert set(raw) == {"0", "7"} and len(raw["7"]["cam_K"]) == 9 and raw["7"]["elev"] == 45
    assert raw["7"]["cam_R_w2c"] == R[0].ravel().tolist()          # row-wise
    back = bop.load_scene_camera(p)
    assert back[0].R_w2c is None and back[0].depth_scale == 1.0
    assert np.array_equal(back[7].R_w2c, R[0]) and np.array_equal(back[7].t_w2c_mm, [1.5, -20.25, 700.0])
    assert back[7].extra == {"elev": 45, "mode": 0}
    text = p.read_bytes()
    bop.save_scene_camera(p, back)
    assert p.read_bytes() == text                                     # lossless and deterministic


def test_scene_gt_round_trip_exact(tmp_path, rng):
    R = random_rotations(rng, 5)
    gt = {im: [bop.GtPose(obj, R[(im + k) % 5], rng.normal(size=3) * 100 + [0, 0, 800])
               for k, obj in enumerate([1, 2, 2])] for im in (0, 3, 12)}
    p = tmp_path / "scene_gt.json"
    bop.save_scene_gt(p, gt)
    raw = json.loads(p.read_text())
    assert list(raw) == ["0", "3", "12"]
    assert set(raw["3"][0]) == {"cam_R_m2c", "cam_t_m2c", "obj_id"}
    back = bop.load_scene_gt(p)
    for im in gt:
        for a, b in zip(gt[im], back[im]):
            assert a.obj_id == b.obj_id and np.array_equal(a.R, b.R) and np.array_equal(a.t_mm, b.t_mm)
    # x_cam = R x_model + t: the 4x4 form agrees with the pair
    T = back[3][1].T
    x = np.array([10.0, -5.0, 2.0])
    assert np.allclose(T[:3, :3] @ x + T[:3, 3], back[3][1].R @ x + back[3][1].t_mm)


def test_scene_gt_info_round_trip(tmp_path):
    info = {0: [bop.GtInfo([10, 20, 30, 40], [12, 22, 20, 30], 1200, 1100, 600, 0.5),
                bop.GtInfo([-1, -1, -1, -1], [-1, -1, -1, -1], 0, 0, 0, 0.0)]}
    p = tmp_path / "scene_gt_info.json"
    bop.save_scene_gt_info(p, info)
    raw = json.loads(p.read_text())
    assert raw["0"][0] == {"bbox_obj": [10, 20, 30, 40], "bbox_visib": [12, 22, 20, 30], "px_count_all": 1200,
                           "px_count_valid": 1100, "px_count_visib": 600, "visib_fract": 0.5}
    assert bop.load_scene_gt_info(p) == info


def test_targets_round_trip(tmp_path):
    targets = [bop.Target(1, 0, 1, 3), bop.Target(1, 0, 2, 1), bop.Target(3, 17, 2, 5)]
    p = tmp_path / "test_targets_bop19.json"
    bop.save_targets(p, targets)
    assert json.loads(p.read_text())[2] == {"im_id": 17, "inst_count": 5, "obj_id": 2, "scene_id": 3}
    assert bop.load_targets(p) == targets


def test_models_info_round_trip_with_symmetries(tmp_path):
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    flip[:3, 3] = [0.5, 0.0, 0.0]
    infos = {1: bop.ModelInfo(103.5, np.array([-40.0, -40.0, -50.0]), np.array([80.0, 80.0, 100.0]),
                              symmetries_continuous=[bop.ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3))]),
             2: bop.ModelInfo(170.25, np.array([-30.0, -45.0, -65.0]), np.array([60.0, 90.0, 130.0]),
                              symmetries_discrete=[flip])}
    p = tmp_path / "models_info.json"
    bop.save_models_info(p, infos)
    raw = json.loads(p.read_text())
    assert raw["2"]["symmetries_discrete"][0] == flip.ravel().tolist()   # 4x4 row-wise, t in mm
    assert raw["1"]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    assert raw["1"]["min_x"] == -40.0 and raw["2"]["size_y"] == 90.0
    back = bop.load_models_info(p)
    assert back[1].is_symmetric and back[2].is_symmetric
    assert np.array_equal(back[2].symmetries_discrete[0], flip)
    assert back[1].diameter_mm == 103.5 and np.array_equal(back[2].size_mm, [60, 90, 130])


def test_results_csv_round_trip(tmp_path, rng):
    R = random_rotations(rng, 3)
    est = [bop.PoseEstimate(1, 0, 1, 0.9, R[0], np.array([1.0, 2.0, 800.0]), 0.25),
           bop.PoseEstimate(1, 0, 2, 0.5, R[1], np.array([-10.5, 2.0, 700.0]), 0.25),
           bop.PoseEstimate(2, 5, 1, 0.1, R[2], np.array([0.0, 0.0, 1000.0]), -1.0)]
    name = bop.results_filename("dltpose", "icbin", "test")
    assert name == "dltpose_icbin-test.csv"
    p = tmp_path / name
    bop.save_results(p, est)
    lines = p.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = lines[1].split(",")
    assert len(fields) == 7 and len(fields[4].split()) == 9 and len(fields[5].split()) == 3
    back = bop.load_results(p, known_obj_ids=[1, 2])
    for a, b in zip(est, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time_s) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time_s)
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t_mm, b.t_mm)
    assert bop.parse_results_filename(p) == ("dltpose", "icbin", "test")
    assert bop.parse_results_filename("m1_tless-test_primesense.csv") == ("m1", "tless", "test_primesense")


def test_depth_png_stores_mm_over_depth_scale(tmp_path):
    depth_mm = np.array([[0.0, 1234.5], [650.04, 6553.5]])
    p = tmp_path / "depth" / "000000.png"
    bop.write_depth(p, depth_mm, depth_scale=0.1)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)                   # independent reader
    assert raw.dtype == np.uint16 and raw.tolist() == [[0, 12345], [6500, 65535]]
    back = bop.read_depth(p, depth_scale=0.1)
    assert back.dtype == np.float32
    assert np.allclose(back, [[0.0, 1234.5], [650.0, 6553.5]], atol=1e-3)
    with pytest.raises(ValueError, match="does not fit a 16-bit PNG"):
        bop.write_depth(tmp_path / "d2.png", np.full((2, 2), 7000.0), depth_scale=0.1)
    assert not (tmp_path / "d2.png").exists()


def test_depth_png_encoder_is_standard_png(rng):
    """The depth encoder's filtered rows, written out by hand for a 2 x 2 image, and real-sized
    images that libpng (OpenCV) and Pillow decode to the exact values."""
    import io
    import zlib

    from PIL import Image

    from dltpose.bop.images import encode_depth_png
    data = encode_depth_png(np.array([[1, 258], [3, 256]], np.uint16))
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    assert data[16:29] == bytes([0, 0, 0, 2, 0, 0, 0, 2, 16, 0, 0, 0, 0])      # 2 x 2, 16-bit grey
    idat_len = int.from_bytes(data[33:37], "big")
    # Rows big-endian, each after its filter byte 2 (Up): row 1 minus row 0, byte by byte mod 256.
    assert zlib.decompress(data[41:41 + idat_len]) == bytes([2, 0, 1, 1, 2, 2, 0, 2, 0, 254])
    smooth = (3000 + 40 * np.add.outer(np.arange(120), np.arange(160)) % 60000).astype(np.uint16)
    for img in (rng.integers(0, 65536, (37, 53), dtype=np.uint16), smooth, np.zeros((5, 7), np.uint16)):
        png = encode_depth_png(img)
        dec = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        assert dec.dtype == np.uint16 and np.array_equal(dec, img)
        assert np.array_equal(np.array(Image.open(io.BytesIO(png))).astype(np.uint16), img)


def test_mask_and_rgb_round_trip(tmp_path, rng):
    mask = rng.random((48, 64)) > 0.5
    p = tmp_path / "mask_visib" / "000003_000001.png"
    assert p == bop.mask_path(tmp_path, 3, 1, visib=True)
    bop.write_mask(p, mask)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint8 and set(np.unique(raw)) <= {0, 255}
    assert np.array_equal(bop.read_mask(p), mask)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    bop.write_rgb(tmp_path / "rgb.png", rgb)
    assert np.array_equal(bop.read_rgb(tmp_path / "rgb.png"), rgb)
    assert np.array_equal(cv2.imread(str(tmp_path / "rgb.png"))[..., ::-1], rgb)   # stored as RGB, not BGR
    smooth = np.zeros((48, 64, 3), np.uint8)
    smooth[..., 0] = 200
    bop.write_rgb(tmp_path / "rgb.jpg", smooth)
    assert np.abs(bop.read_rgb(tmp_path / "rgb.jpg").astype(int) - smooth).max() <= 3


def test_mask_png_encoder_stores_runs_compactly():
    """A 640x480 mask is runs of 0 and 255: deflate's run-length strategy stores a disc in under
    1 KB and an empty mask in under 400 bytes (its default strategy at level 1 takes 2.5 KB and
    1.4 KB)."""
    from dltpose.bop.images import encode_mask_png
    yy, xx = np.mgrid[:480, :640]
    disc = (yy - 240) ** 2 + (xx - 320) ** 2 < 80 ** 2
    assert len(encode_mask_png(disc)) < 1000
    assert len(encode_mask_png(np.zeros((480, 640), bool))) < 400


def test_mask_png_encoder_is_standard_png(rng):
    """The spliced-stream mask encoder gives PNGs that libpng (OpenCV) and zlib decode to the
    exact mask, for masks touching the first/last rows, single pixels, empty and full ones."""
    import zlib
    from dltpose.bop.images import encode_mask_png
    H, W = 37, 53
    cases = [np.zeros((H, W), bool), np.ones((H, W), bool), rng.random((H, W)) > 0.7]
    for r, c in [(0, 0), (H - 1, W - 1), (0, W - 1), (H // 2, 3)]:
        m = np.zeros((H, W), bool)
        m[r, c] = True
        cases.append(m)
    band = np.zeros((H, W), bool)
    band[10:20, 5:40] = True
    cases.append(band)
    for m in cases:
        data = encode_mask_png(m)
        dec = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert dec is not None and dec.dtype == np.uint8 and dec.shape == (H, W)
        assert np.array_equal(dec, np.where(m, 255, 0))
        idat_len = int.from_bytes(data[33:37], "big")
        raw = zlib.decompress(data[41:41 + idat_len])          # checks the Adler-32 too
        assert len(raw) == H * (W + 1)


def _tetra() -> Mesh:
    v = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 100.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return Mesh(v, f, normals=v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1),
                colors=np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]], np.uint8),
                uv=np.array([[0, 0], [1, 0], [0, 1], [0.5, 0.5]]), texture_file="tex.png")


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip(tmp_path, binary):
    m = _tetra()
    p = tmp_path / "obj_000001.ply"
    bop.write_ply(p, m, binary=binary)
    back = read_ply(p)
    assert np.allclose(back.vertices, m.vertices) and np.array_equal(back.faces, m.faces)
    assert np.allclose(back.normals, m.normals, atol=1e-6) and np.array_equal(back.colors, m.colors)
    assert np.allclose(back.uv, m.uv) and back.texture_file == "tex.png"
    assert dumps_ply(m, binary) == p.read_bytes()                       # deterministic


def test_ply_reads_quads_and_big_endian(tmp_path):
    ascii_quad = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                  "element face 1\nproperty list uchar int vertex_index\nend_header\n"
                  "0 0 0\n10 0 0\n10 10 0\n0 10 0\n4 0 1 2 3\n")
    (tmp_path / "q.ply").write_text(ascii_quad)
    m = read_ply(tmp_path / "q.ply")
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    head = ("ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
            "property double z\nelement face 1\nproperty list uchar uint vertex_indices\nend_header\n").encode()
    body = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]], ">f8").tobytes() + b"\x03" + np.array([0, 2, 1], ">u4").tobytes()
    (tmp_path / "be.ply").write_bytes(head + body)
    m = read_ply(tmp_path / "be.ply")
    assert m.vertices.tolist() == [[1, 2, 3], [4, 5, 6], [7, 8, 9]] and m.faces.tolist() == [[0, 2, 1]]


def test_real_scan_reads_with_uv(ycbv_models):
    m = bop.load_model(ycbv_models / "obj_000001.ply")
    assert m.vertices.shape == (9951, 3) and m.faces.shape == (15728, 3)
    # the PLY names its texture; the fixtures ship no PNG, so the loaded model is untextured
    assert m.uv is not None and read_ply(ycbv_models / "obj_000001.ply").texture_file == "obj_000001.png"
    assert (ycbv_models / "obj_000001.png").is_file() or m.texture_file is None
    assert np.allclose(m.vertices[0], [-45.0355, -22.5, -66.936])


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "scene_gt.json"
    with pytest.raises(RuntimeError):
        with bop.atomic_path(target) as tmp:
            tmp.write_text("{half")
            raise RuntimeError("crash while writing")
    assert list(tmp_path.iterdir()) == []
    bop.save_json(target, {"0": []})
    assert [p.name for p in tmp_path.iterdir()] == ["scene_gt.json"]


def test_layout_paths(tmp_path):
    s = bop.scene_dir(tmp_path / "icbin" / "train_pbr", 3)
    assert s.name == "000003"
    assert bop.rgb_path(s, 12).as_posix().endswith("000003/rgb/000012.png")
    assert bop.depth_path(s, 12).as_posix().endswith("000003/depth/000012.png")
    assert bop.mask_path(s, 12, 4).as_posix().endswith("000003/mask/000012_000004.png")
    assert bop.model_path(tmp_path, 2).name == "obj_000002.ply"
    for i in (3, 1):
        bop.scene_dir(tmp_path, i).mkdir()
    (tmp_path / "notes").mkdir()
    assert bop.scene_ids(tmp_path) == [1, 3]
