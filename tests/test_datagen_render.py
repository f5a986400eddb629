"""End-to-end: datagen.render writes exact ground truth in the BOP layout, deterministically,
identically across shards and workers, resumably, and refuses bad input with one clear error."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, run_module
from dltpose import bop
from dltpose.bop import layout
from dltpose.bop.coco import rle_decode
from dltpose.bop.gt_exr import read_gt_exr
from dltpose.geometry.keypoints import load_keypoints

ARGS = ["--dataset", "icbin", "--renderer", "pyrender", "--scenes", "2", "--frames-per-scene", "2",
        "--image-scale", "0.25", "--seed", "5"]


def render(out: Path, *extra: str) -> subprocess.CompletedProcess:
    r = run_module("datagen.render", *ARGS, "--out", str(out), *extra)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    """ARGS rendered once: the reference the other runs must equal (the default IC-BIN, the printed
    stand-ins; the suite's shared factory renders the plain ones)."""
    out = tmp_path_factory.mktemp("run_a")
    render(out)
    return out


def test_layout_and_files(run_a):
    d = run_a / "icbin"
    assert (d / "camera.json").is_file() and (d / "models" / "models_info.json").is_file()
    assert (d / "keypoints" / "obj_000001.json").is_file() and (d / "models" / "obj_000002.ply").is_file()
    s = d / "train_pbr" / "000000"
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json", "scene_gt_coco.json", ".complete"):
        assert (s / name).is_file(), name
    gt = bop.load_scene_gt(s / "scene_gt.json")
    assert sorted(gt) == [0, 1]
    n = len(gt[0])
    for im in (0, 1):
        assert layout.rgb_path(s, im, ".jpg").is_file() and layout.depth_path(s, im).is_file()
        assert not layout.rgb_path(s, im).exists()                   # train_pbr RGB is JPEG only, as BOP's
        assert layout.gt_exr_path(s, im).is_file()
        for k in range(n):
            assert layout.mask_path(s, im, k).is_file() and layout.mask_path(s, im, k, visib=True).is_file()
    cam = bop.load_camera(d / "camera.json")
    assert (cam.width, cam.height) == (160, 120)


def _back_project(depth: np.ndarray, K: np.ndarray, rows, cols) -> np.ndarray:
    z = depth[rows, cols].astype(np.float64)
    return np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=1)


def test_ground_truth_agrees_with_independent_recomputation(run_a):
    d = run_a / "icbin"
    infos = bop.load_models_info(d / "models" / "models_info.json")
    kps = {i: load_keypoints(d / "keypoints" / f"obj_{i:06d}.json").keypoints for i in infos}
    checked = 0
    for sid in (0, 1):
        s = d / "train_pbr" / f"{sid:06d}"
        cams = bop.load_scene_camera(s / "scene_camera.json")
        gts = bop.load_scene_gt(s / "scene_gt.json")
        ginfo = bop.load_scene_gt_info(s / "scene_gt_info.json")
        coco = json.loads((s / "scene_gt_coco.json").read_text())
        for im, poses in gts.items():
            g = read_gt_exr(layout.gt_exr_path(s, im))
            K = cams[im].K
            depth_png = bop.read_depth(layout.depth_path(s, im), cams[im].depth_scale)
            assert np.abs(depth_png - g.depth_mm).max() <= cams[im].depth_scale / 2 + 1e-3
            for k, p in enumerate(poses):
                sel = g.instance == k + 1
                full = bop.read_mask(layout.mask_path(s, im, k))
                visib = bop.read_mask(layout.mask_path(s, im, k, visib=True))
                assert np.array_equal(visib, sel) and not (visib & ~full).any()
                info = ginfo[im][k]
                assert info.px_count_visib == sel.sum() and info.px_count_all == full.sum()
                assert np.isclose(info.visib_fract, sel.sum() / max(full.sum(), 1))
                rows, cols = np.nonzero(sel)
                if len(rows) == 0:
                    continue
                obj = (_back_project(g.depth_mm, K, rows, cols) - p.t_mm) @ p.R
                radial = np.linalg.norm(obj[:, None] - kps[p.obj_id][None], axis=2)
                assert np.abs(g.radial_mm[rows, cols] - radial).max() < 1e-3
                nocs = (obj - infos[p.obj_id].min_mm) / infos[p.obj_id].size_mm
                assert np.abs(g.nocs[rows, cols] - nocs).max() < 1e-5
                # every pixel's 3D point lies on the model's surface in the annotated pose: its exact
                # distance to the nearest triangle, the maximum over the pixels (not the median)
                mesh = bop.load_model(d / "models" / f"obj_{p.obj_id:06d}.ply")
                assert _surface_distance(mesh, obj).max() < 0.05
                checked += 1
            assert (g.radial_mm[g.instance == 0] == 0).all() and (g.nocs[g.instance == 0] == 0).all()
            for a in (a for a in coco["annotations"] if a["image_id"] == im):
                k = next(i for i, p in enumerate(poses) if True and ginfo[im][i].bbox_visib == a["bbox"]
                         and p.obj_id == a["category_id"])
                assert np.array_equal(rle_decode(a["segmentation"]), g.instance == k + 1)
    assert checked > 5


def _surface_distance(mesh, pts: np.ndarray, chunk: int = 64) -> np.ndarray:
    """(N,) exact distance (mm) of each point to the nearest triangle of ``mesh`` (all pairs)."""
    from trimesh.triangles import closest_point
    tri = mesh.vertices[mesh.faces]
    out = np.empty(len(pts))
    for a in range(0, len(pts), chunk):
        q = pts[a:a + chunk]
        c = closest_point(np.tile(tri, (len(q), 1, 1)), np.repeat(q, len(tri), axis=0))
        out[a:a + chunk] = np.linalg.norm(c - np.repeat(q, len(tri), axis=0), axis=1).reshape(len(q), -1).min(1)
    return out


def test_same_bytes_across_shards_and_workers(run_a, tmp_path):
    render(tmp_path / "s", "--shard", "0/2")
    render(tmp_path / "s", "--shard", "1/2")
    assert digest(tmp_path / "s") == digest(run_a)
    render(tmp_path / "w", "--workers", "2")
    assert digest(tmp_path / "w") == digest(run_a)


def test_workers_start_when_this_process_has_imported_bpy(tmp_path):
    """Making a root's missing models_eval/ imports bpy in the parent, which puts Blender's
    scripts/modules (a pure-Python ``bpy``) on the path that spawned workers inherit; the
    workers must still import the real module and render."""
    import shutil
    root = tmp_path / "root"
    shutil.copytree(REPO / "assets" / "icbin" / "models", root / "icbin" / "models")
    r = run_module("datagen.render", "--dataset", "icbin", "--bop-path", str(root), "--renderer", "pyrender",
                   "--scenes", "2", "--frames-per-scene", "1", "--image-scale", "0.25", "--seed", "5",
                   "--workers", "2", "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "made the evaluation models" in r.stderr
    assert len(list((tmp_path / "out" / "icbin" / "train_pbr").glob("*/scene_gt.json"))) == 2


def test_osmesa_fallback_gives_the_same_bytes_as_egl(run_a, tmp_path):
    """OSMesa (with the PyOpenGL that dev.sh keeps apart from pyrender's pin) is a drop-in for
    EGL: the run says which GL it uses and writes exactly the same files."""
    r = render(tmp_path / "o", "--gl", "osmesa")
    assert "offscreen GL: osmesa (PyOpenGL 3.1.10)" in r.stderr
    assert digest(tmp_path / "o") == digest(run_a)
    r = run_module("datagen.render", *ARGS, "--out", str(tmp_path / "x"), env={"PYOPENGL_PLATFORM": "glx9"})
    assert r.returncode == 2 and "PYOPENGL_PLATFORM" in r.stderr and "Traceback" not in r.stderr


def test_resume_after_kill_gives_the_same_result(run_a, tmp_path):
    """SIGKILL while scene 1 is being written (scene 0 complete): the kill lands mid-scene (scene 1
    holds the writer's .incomplete and no .complete), the rerun says it skips scene 0 and writes
    scene 1 alone, and the result is byte-identical to an uninterrupted run."""
    out = tmp_path / "k"
    env = dict(os.environ)
    env.pop("BOP_PATH", None)
    proc = subprocess.Popen([sys.executable, "-m", "datagen.render", *ARGS, "--out", str(out)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    split = out / "icbin" / "train_pbr"
    busy = split / "000001" / ".incomplete"
    t0 = time.time()
    while not busy.exists() and time.time() - t0 < 240 and proc.poll() is None:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL                                 # killed, not finished
    assert (split / "000000" / ".complete").is_file()
    assert busy.exists() and not (split / "000001" / ".complete").exists()   # left mid-scene
    r = render(out)
    assert "1 of 2 scenes already complete" in r.stderr and "wrote 2 frames of 1 scenes" in r.stdout
    assert digest(out) == digest(run_a)


def test_bad_input_errors(tmp_path, ycbv_models):
    r = run_module("datagen.render", "--dataset", "nosuch", "--out", str(tmp_path))
    assert r.returncode == 2 and "unknown dataset 'nosuch'" in r.stderr and "Traceback" not in r.stderr
    models = tmp_path / "root" / "broken" / "models"
    models.mkdir(parents=True)
    (models / "obj_000001.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n")
    r = run_module("datagen.render", "--dataset", "broken", "--bop-path", str(tmp_path / "root"), "--renderer", "pyrender",
                   "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "obj_000001.ply" in r.stderr and "Traceback" not in r.stderr
    # A bin far too small for the objects: physics places nothing, which is an error, not empty GT.
    tiny = tmp_path / "root" / "tiny"
    (tiny / "models").mkdir(parents=True)
    (tiny / "models" / "obj_000001.ply").write_bytes((ycbv_models / "obj_000002.ply").read_bytes())
    (tiny / "dataset.yaml").write_text("recipe: {scene: bin, bin_size_mm: [40, 40, 30], instances: [2, 2], distractors: [0, 0]}\n")
    r = run_module("datagen.render", "--dataset", "tiny", "--bop-path", str(tmp_path / "root"), "--renderer", "pyrender",
                   "--scenes", "1", "--frames-per-scene", "1", "--image-scale", "0.25", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "scene 0" in r.stderr
    assert not (tmp_path / "o" / "tiny" / "train_pbr" / "000000" / ".complete").exists()


def test_regt_recomputes_radial_channels(run_a, tmp_path):
    import shutil
    data = tmp_path / "icbin"
    shutil.copytree(run_a / "icbin", data)
    kp = tmp_path / "kp"
    r = run_module("dltpose.geometry.keypoints", "--models", str(data / "models"), "--method", "bbox", "--num", "6", "--out", str(kp))
    assert r.returncode == 0, r.stderr
    r = run_module("datagen.regt", "--data", str(data), "--keypoints", str(kp))
    assert r.returncode == 0, r.stderr
    s = data / "train_pbr" / "000000"
    g = read_gt_exr(layout.gt_exr_path(s, 0))
    old = read_gt_exr(layout.gt_exr_path(run_a / "icbin" / "train_pbr" / "000000", 0))
    assert g.radial_mm.shape[2] == 6 and np.array_equal(g.depth_mm, old.depth_mm) and np.array_equal(g.nocs, old.nocs)
    p = bop.load_scene_gt(s / "scene_gt.json")[0][0]
    cam = bop.load_scene_camera(s / "scene_camera.json")[0]
    rows, cols = np.nonzero(g.instance == 1)
    obj = (_back_project(g.depth_mm, cam.K, rows, cols) - p.t_mm) @ p.R
    k6 = load_keypoints(kp / f"obj_{p.obj_id:06d}.json").keypoints
    assert np.abs(g.radial_mm[rows, cols] - np.linalg.norm(obj[:, None] - k6[None], axis=2)).max() < 1e-3
    assert load_keypoints(data / "keypoints" / f"obj_{p.obj_id:06d}.json").keypoints.shape == (6, 3)


def test_any_bop_root_renders(tmp_path, ycbv_models):
    """A custom dataset (real YCB-V scans in BOP layout, no models_info.json) renders end to end."""
    root = tmp_path / "root"
    (root / "scans" / "models").mkdir(parents=True)
    for i in (1, 2):
        (root / "scans" / "models" / f"obj_00000{i}.ply").write_bytes((ycbv_models / f"obj_00000{i}.ply").read_bytes())
    r = run_module("datagen.render", "--dataset", "scans", "--bop-path", str(root), "--renderer", "pyrender",
                   "--scenes", "1", "--frames-per-scene", "1", "--image-scale", "0.25", "--out", str(tmp_path / "o"))
    assert r.returncode == 0, r.stderr[-3000:]
    s = tmp_path / "o" / "scans" / "train_pbr" / "000000"
    assert (s / ".complete").is_file()
    gt = bop.load_scene_gt(s / "scene_gt.json")[0]
    assert gt and {p.obj_id for p in gt} <= {1, 2}
    info = bop.load_models_info(tmp_path / "o" / "scans" / "models" / "models_info.json")
    assert abs(info[1].diameter_mm - 172.063) < 5e-4


def test_rgb_files_are_jpeg_in_train_splits_and_png_elsewhere(run_a, tmp_path):
    from datagen.render import main
    from datagen.writer import rgb_extension
    from dltpose.bop.images import read_rgb

    assert [rgb_extension(s) for s in ("train_pbr", "train", "test", "val")] == [".jpg", ".jpg", ".png", ".png"]
    assert rgb_extension("test", "jpg") == ".jpg" and rgb_extension("train_pbr", "png") == ".png"
    with pytest.raises(ValueError, match="rgb_format"):
        rgb_extension("train_pbr", "tif")
    s = run_a / "icbin" / "train_pbr" / "000000"
    coco = json.loads((s / "scene_gt_coco.json").read_text())
    assert [im["file_name"] for im in coco["images"]] == ["rgb/000000.jpg", "rgb/000001.jpg"]
    # The same frame as lossless PNG (--rgb-format png): the JPEG is within quality 95's error of it,
    # and the ground truth does not depend on the choice.
    one = ["--dataset", "icbin", "--renderer", "pyrender", "--scenes", "1", "--frames-per-scene", "2",
           "--image-scale", "0.25", "--seed", "5"]
    assert main([*one, "--out", str(tmp_path / "png"), "--rgb-format", "png"]) == 0
    p = tmp_path / "png" / "icbin" / "train_pbr" / "000000"
    assert sorted(x.name for x in (p / "rgb").iterdir()) == ["000000.png", "000001.png"]
    exact, lossy = read_rgb(layout.rgb_path(p, 0)).astype(float), read_rgb(layout.rgb_path(s, 0, ".jpg")).astype(float)
    err = np.abs(exact - lossy)
    assert 0 < err.mean() < 2.5 and err.max() < 40          # 4:4:4 (4:2:0 here: mean 4, max over 80)
    for f in ("depth/000000.png", "gt/000000.exr", "mask_visib/000000_000000.png", "scene_gt_info.json"):
        assert (p / f).read_bytes() == (s / f).read_bytes(), f
    assert main([*one, "--frames-per-scene", "1", "--split", "test", "--out", str(tmp_path / "t")]) == 0
    assert [x.name for x in (tmp_path / "t" / "icbin" / "test" / "000000" / "rgb").iterdir()] == ["000000.png"]


def test_a_scene_worker_runs_blas_on_one_thread_while_open(tiny_split):
    from threadpoolctl import ThreadpoolController, threadpool_limits

    from datagen.job import Job, SceneWorker

    def blas_threads():
        return [(i["filepath"], i["num_threads"]) for i in ThreadpoolController().info() if i["user_api"] == "blas"]

    with threadpool_limits(limits=2, user_api="blas"):
        before = blas_threads()
        assert max(n for _, n in before) == min(2, os.cpu_count())     # numpy's OpenBLAS
        worker = SceneWorker(Job("icbin", None, str(tiny_split), "train_pbr", 4, 1, "pyrender", {}, 0.25))
        try:
            assert {n for _, n in blas_threads()} == {1}
        finally:
            worker.close()
        assert blas_threads() == before
