"""``datagen.annotate``: the ground-truth EXRs of a BOP split that the generator did not make.

The known answer is a generated split: copied into the form of an official train_pbr release (JPEG
RGB, no gt/, no keypoints/, no markers), annotation must give back the generator's EXRs, and
training must run on the copy."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO, official_train_pbr, run_module
from dltpose.bop import layout
from dltpose.bop.gt_exr import read_gt_exr
from dltpose.bop.images import read_mask
from dltpose.bop.models_info import load_models_info
from dltpose.bop.scene_gt import load_scene_gt

ANNOTATE = "datagen.annotate"


@pytest.fixture
def official(tiny_split, tmp_path):
    """The tiny split's train_pbr in the official form at ``tmp_path/bop/icbin``."""
    return official_train_pbr(tiny_split / "icbin", tmp_path / "bop" / "icbin")


def annotate(root, *extra):
    return run_module(ANNOTATE, "--bop-path", str(root), "--dataset", "icbin", "--split", "train_pbr", *extra)


def visible_labels(scene, im_id: int, n: int) -> np.ndarray:
    """GT id + 1 of every pixel from the split's mask_visib files (0 outside all)."""
    lab = None
    for k in range(n):
        m = read_mask(layout.mask_path(scene, im_id, k, visib=True))
        lab = np.zeros(m.shape, np.uint32) if lab is None else lab
        lab[m] = k + 1
    return lab


def test_annotation_reproduces_the_generators_exrs_and_training_runs_on_it(tiny_split, official, tmp_path):
    src = tiny_split / "icbin"
    assert not (official / "keypoints").exists() and not list(official.rglob("*.exr"))
    assert not list(official.rglob("rgb/*.png")) and list(official.rglob("rgb/*.jpg"))
    r = annotate(official.parent, "--keypoints", str(src / "keypoints"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "annotated 4 frames of 2 scenes" in r.stdout
    assert "the model does not reach 0 (0.000 %), another model in front 0 (0.000 %)" in r.stdout
    assert (official / "keypoints" / "obj_000001.json").read_text() == (src / "keypoints" / "obj_000001.json").read_text()
    sizes = {i: info.size_mm for i, info in load_models_info(layout.models_info_path(src / "models")).items()}
    n_vis = n_exact = 0
    worst = 0.0
    for sid in (0, 1):
        a, b = layout.scene_dir(src / "train_pbr", sid), layout.scene_dir(official / "train_pbr", sid)
        assert json.loads((b / "gt" / ".annotated").read_text())["frames"] == 2
        gts = load_scene_gt(layout.scene_gt_path(a))
        for im, poses in gts.items():
            g0, g1 = read_gt_exr(layout.gt_exr_path(a, im)), read_gt_exr(layout.gt_exr_path(b, im))
            # the instance channel is the split's mask_visib (here everywhere), and the generator's
            assert np.mean(g1.instance == visible_labels(b, im, len(poses))) >= 0.999
            assert np.array_equal(g1.instance, g0.instance)
            vis = g0.instance > 0
            obj = np.array([0] + [p.obj_id for p in poses])[g0.instance[vis]]
            nocs_mm = np.abs(g0.nocs[vis] - g1.nocs[vis]) * np.array([sizes[o] for o in obj]).reshape(-1, 3)   # mm
            err = np.maximum(np.abs(g0.radial_mm[vis] - g1.radial_mm[vis]).max(1), nocs_mm.max(1))
            n_vis += vis.sum()
            n_exact += (err <= 1e-3).sum()
            worst = max(worst, float(err.max(initial=0)))
            assert np.all(g1.depth_mm[~vis & (g1.instance == 0)] >= 0)
    # The targets' depth is computed in float64 from the triangle each pixel sees, so the two
    # renders (model -> world -> camera against model -> camera) agree to float32 rounding.
    assert n_vis > 1000 and n_exact == n_vis, (n_exact, n_vis, worst)

    out = tmp_path / "run"
    r = run_module("dltpose.train", "--data", str(official.parent), "--dataset", "icbin", "--backbone", "resnet18",
                   "--decoder-width", "8", "--crop-size", "32", "--batch-size", "4", "--epochs", "1",
                   "--max-steps", "2", "--obj-ids", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    assert (out / "models" / "obj_000002" / "best.pt").is_file()


def test_training_an_unannotated_split_says_to_annotate(official, tiny_split, tmp_path):
    r = run_module("dltpose.train", "--data", str(official.parent), "--dataset", "icbin", "--backbone", "resnet18",
                   "--crop-size", "32", "--epochs", "1", "--max-steps", "1", "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "keypoints/obj_000001.json" in err[0] and "python -m datagen.annotate --bop-path" in err[0]
    shutil.copytree(tiny_split / "icbin" / "keypoints", official / "keypoints")     # keypoints, but no EXRs
    r = run_module("dltpose.train", "--data", str(official.parent), "--dataset", "icbin", "--backbone", "resnet18",
                   "--crop-size", "32", "--epochs", "1", "--max-steps", "1", "--out", str(tmp_path / "run"))
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.returncode == 2 and len(err) == 1 and "gt/000000.exr" in err[0] and "datagen.annotate" in err[0]
    assert not (tmp_path / "run").exists()


def test_annotation_computes_keypoints_and_refuses_other_ones_for_annotated_scenes(official, tiny_split):
    r = annotate(official.parent, "--seed", "4", "--shard", "1/2")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "annotated 2 frames of 1 scenes" in r.stdout            # scene 1 only
    assert not (official / "train_pbr" / "000000" / "gt").exists()
    # computed with the generator's rule and seed: the generator's keypoints
    assert (json.loads((official / "keypoints" / "obj_000002.json").read_text())
            == json.loads((tiny_split / "icbin" / "keypoints" / "obj_000002.json").read_text()))
    other = official.parent / "other_keypoints"
    shutil.copytree(official / "keypoints", other)
    doc = json.loads((other / "obj_000002.json").read_text())
    doc["keypoints"][0][0] += 1.0
    (other / "obj_000002.json").write_text(json.dumps(doc))
    r = annotate(official.parent, "--keypoints", str(other))
    assert r.returncode == 2 and "differs from" in r.stderr and "--overwrite" in r.stderr
    assert not (official / "train_pbr" / "000000" / "gt").exists()    # checked before any work


def test_annotation_errors_name_the_file(official):
    mask = layout.mask_path(official / "train_pbr" / "000001", 1, 0, visib=True)
    mask.unlink()
    r = annotate(official.parent)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert str(mask) in r.stderr and "mask_visib" in r.stderr
    assert not list(official.rglob("*.exr"))                          # nothing written
    r = run_module(ANNOTATE, "--bop-path", str(official.parent), "--dataset", "nope", "--split", "train_pbr")
    assert r.returncode == 2 and "nope/models/models_info.json" in r.stderr


def test_annotation_killed_mid_scene_resumes_with_what_it_wrote(tiny_split, tmp_path):
    """SIGKILL once a scene has some of its EXRs: the kill lands mid-scene (killed by the signal, the
    scene without its marker), and the rerun keeps those EXRs, does the rest and says so."""
    root = tmp_path / "bop"
    official = official_train_pbr(tiny_split / "icbin", root / "icbin", repeat=12)      # 24 frames a scene
    env = {k: v for k, v in os.environ.items() if k != "BOP_PATH"}
    cmd = [sys.executable, "-m", ANNOTATE, "--bop-path", str(root), "--dataset", "icbin", "--split", "train_pbr",
           "--keypoints", str(tiny_split / "icbin" / "keypoints")]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    gt0 = official / "train_pbr" / "000000" / "gt"
    t0 = time.time()
    while len(list(gt0.glob("*.exr"))) < 2 and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    written = len(list(gt0.glob("*.exr")))
    assert 2 <= written < 24 and not (gt0 / ".annotated").exists()
    for p in gt0.glob("*.exr"):                          # atomic: no half-written EXR under its name
        read_gt_exr(p)
    r = run_module(*cmd[2:])
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"annotated {48 - written} frames of 2 scenes" in r.stdout and f"kept {written} EXRs" in r.stdout
    for sid in (0, 1):
        d = official / "train_pbr" / f"{sid:06d}"
        assert len(list((d / "gt").glob("*.exr"))) == 24 and (d / "gt" / ".annotated").is_file()
        assert not list((d / "gt").glob(".*.tmp"))      # the killed write's temporary file is gone
    # the kept ones are whole: the same as a repeated frame written after the rerun
    a, b = read_gt_exr(layout.gt_exr_path(official / "train_pbr" / "000000", 0)), \
        read_gt_exr(layout.gt_exr_path(official / "train_pbr" / "000000", 22))
    assert np.array_equal(a.radial_mm, b.radial_mm) and np.array_equal(a.instance, b.instance)
    r = run_module(*cmd[2:])
    assert r.returncode == 0 and "2 of 2 scenes already annotated" in r.stderr
