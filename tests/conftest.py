"""Shared fixtures. Real YCB-V scans live in ../shared/fixtures/ycbv beside the checkout."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

# Test workers share the cores (``./dev.sh test`` runs two): one worker's torch, OpenMP and Mesa
# llvmpipe thread pools must not spin on the other's core. Set before anything starts a pool, and
# inherited by the commands the tests run.
if os.environ.get("PYTEST_XDIST_WORKER"):
    _threads = str(max(1, (os.cpu_count() or 1) // max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))))
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS"):
        os.environ.setdefault(_var, _threads)

import numpy as np
import pytest

# bpy must be imported before pymeshlab: pymeshlab bundles an older Embree, and once it is loaded
# `import bpy` fails with "undefined symbol: rtcGetSceneTraversable" (the reverse order works).
import bpy  # noqa: F401,E402

REPO = Path(__file__).resolve().parent.parent
SHARED_YCBV = REPO.parent / "shared" / "fixtures" / "ycbv" / "models"


@pytest.fixture
def ycbv_models() -> Path:
    if not (SHARED_YCBV / "obj_000001.ply").is_file():
        pytest.skip(f"real YCB-V scans not found at {SHARED_YCBV} (the shared/ folder beside the checkout)")
    return SHARED_YCBV


@pytest.fixture(scope="session")
def icbin():
    """The plain IC-BIN stand-ins' dataset source (``icbinplain``: a cup symmetric about its axis,
    as the real one; no BOP root)."""
    from dltpose.datasets import open_dataset
    return open_dataset("icbinplain")


@pytest.fixture(scope="session")
def plain_icbin_root(tmp_path_factory) -> Path:
    """A BOP root whose ``icbin/models`` (and ``models_eval``) are the plain stand-ins: IC-BIN
    under the name ``icbin`` with a symmetric cup, as with the real models (the default built-in
    stand-ins without a root are the printed ones, which break the cup's symmetry)."""
    import shutil
    from dltpose.assets import ICBIN_PLAIN_MODELS_DIR
    root = tmp_path_factory.mktemp("plain_icbin_root")
    for sub in ("models", "models_eval"):
        shutil.copytree(ICBIN_PLAIN_MODELS_DIR.parent / sub, root / "icbin" / sub)
    return root


@pytest.fixture(scope="session")
def carton():
    """The built-in IC-BIN juice carton (object 2) as a Mesh, mm."""
    from dltpose.datasets.builtin_models import make_juice_carton
    return make_juice_carton()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def no_bop_path(monkeypatch):
    """Tests control the BOP root explicitly; a user's BOP_PATH must not leak in."""
    monkeypatch.delenv("BOP_PATH", raising=False)


def one_sample_targets(size: int = 64) -> tuple[dict, "torch.Tensor"]:
    """The hand-made training targets of one (1, ., size, size) sample for the fit-one-sample
    tests: four smooth radial maps (dm) and three NOCS maps on a disc-shaped target mask, and the
    asymmetric object's loss weights (1, 3)."""
    import torch
    from dltpose.learn.losses import LossWeights
    yy, xx = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    mask = ((yy - 0.5) ** 2 + (xx - 0.5) ** 2 < 0.12)[None, None]
    batch = {"radial": torch.stack([1 + xx, 2 - yy, 1 + xx * yy, torch.full_like(xx, 0.5)])[None],
             "nocs": torch.stack([xx, yy, 1 - xx])[None], "target_mask": mask}
    return batch, LossWeights.for_object(False).as_tensor()[None]


def run_module(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m ARGS`` in the repository, capturing output."""
    e = dict(os.environ)
    e.pop("BOP_PATH", None)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, env=e,
                          timeout=300)


# The shared tiny split: (split folder, seed), rendered in this order into one --out folder. The
# training split comes first, so its seed also picks the keypoints that both splits' radial maps
# use (the second render keeps the keypoints/ it finds).
TINY_SPLIT_RENDERS = (("train_pbr", 4), ("test", 11))
TINY_SPLIT_SCENES, TINY_SPLIT_FRAMES, TINY_SPLIT_SCALE = 2, 2, 0.25


def _digests(root: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``root``."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def render_split(tmp_path_factory, plain_icbin_root):
    """The suite's one split factory: ``render_split(("train_pbr", 4), ("test", 11), dataset="icbin",
    scenes=2, frames=2, scale=0.25, bop_path=None)`` renders each (split, seed) with ``python -m
    datagen.render --renderer pyrender`` into one ``--out`` folder and returns it. ``icbin`` without
    a ``bop_path`` renders the plain stand-ins (:func:`plain_icbin_root`), the suite's IC-BIN. Each distinct set
    of arguments is rendered once per session and shared, read-only (a test that writes copies
    first); at the end of the session every shared folder is checked against its bytes after
    rendering, so a test that wrote into one fails."""
    made: dict[tuple, tuple[Path, dict[str, str]]] = {}

    def render(*renders: tuple[str, int], dataset: str = "icbin", scenes: int = 2, frames: int = 2,
               scale: float = 0.25, bop_path: Path | None = None) -> Path:
        if dataset == "icbin" and bop_path is None:
            bop_path = plain_icbin_root
        key = (tuple(renders), dataset, scenes, frames, float(scale), str(bop_path))
        if key not in made:
            out = tmp_path_factory.mktemp(f"split_{dataset}")
            for split, seed in renders:
                extra = ["--bop-path", str(bop_path)] if bop_path is not None else []
                r = run_module("datagen.render", "--dataset", dataset, "--renderer", "pyrender", *extra,
                               "--scenes", str(scenes), "--frames-per-scene", str(frames), "--image-scale",
                               str(scale), "--seed", str(seed), "--split", split, "--out", str(out))
                assert r.returncode == 0, r.stderr[-2000:]
            made[key] = (out, _digests(out))
        return made[key][0]

    yield render
    for out, rendered in made.values():
        now = _digests(out)
        changed = sorted(k for k in rendered.keys() | now.keys() if rendered.get(k) != now.get(k))
        assert not changed, f"tests wrote into the shared split {out}: {changed[:20]}"


@pytest.fixture(scope="session")
def tiny_split(render_split) -> Path:
    """The ``--out`` folder of a tiny IC-BIN render, made once per test session and shared, read-only,
    by the tests of the learned half and the evaluation (:func:`render_split`).

    Contents (``python -m datagen.render --dataset icbin --bop-path PLAIN_ROOT --renderer pyrender
    --image-scale 0.25 --scenes 2 --frames-per-scene 2``, images 160 x 120 px, the plain stand-in
    models 1 and 2 (:func:`plain_icbin_root`))::

        OUT/icbin/camera.json, models/ (obj_000001.ply, obj_000002.ply, models_info.json),
                  keypoints/ (obj_000001.json, obj_000002.json: computed with seed 4)
        OUT/icbin/train_pbr/000000, 000001   --seed 4, 2 frames each (rgb, depth, mask, mask_visib, gt EXR,
                                             scene_gt*.json, scene_camera.json, scene_gt_coco.json)
        OUT/icbin/test/000000, 000001        --seed 11, 2 frames each, same files

    Tests must not write into it: one that edits, deletes or adds files copies what it needs into
    its own ``tmp_path`` first (``shutil.copytree``)."""
    return render_split(*TINY_SPLIT_RENDERS, scenes=TINY_SPLIT_SCENES, frames=TINY_SPLIT_FRAMES,
                        scale=TINY_SPLIT_SCALE)


TINY_RUN_CROP = 32


@pytest.fixture(scope="session")
def tiny_run(tiny_split, tmp_path_factory) -> Path:
    """A run folder with one network for both objects trained for 4 steps on the tiny split's
    train_pbr (crop 32, decoder width 8, instances at least 90 % visible): barely trained, which
    is what the diagnosis baselines must be able to show, and a real network for the tests of the
    pose stage's inputs. Shared, read-only."""
    from dltpose.train import TrainConfig, train
    out = tmp_path_factory.mktemp("tiny_run")
    train(TrainConfig(data=str(tiny_split), per_dataset=True, epochs=1, batch_size=4, crop_size=TINY_RUN_CROP,
                      max_steps=4, decoder_width=8, min_visib=0.9, val_fraction=0.0, device="cpu", out=str(out)))
    return out


def copy_frames(dataset_dir: Path, dst: Path, split: str, scene_id: int, im_ids: list[int]) -> Path:
    """Copy ``dataset_dir`` (``OUT/DATASET``) to ``dst`` with only the frames ``im_ids`` of one scene
    of ``split``: camera.json, models/, keypoints/, and that scene's image files and JSON files
    (scene_gt, scene_gt_info, scene_camera, scene_gt_coco) cut down to those frames. Returns ``dst``."""
    keep = {f"{i:06d}" for i in im_ids}
    dst.mkdir(parents=True)
    shutil.copy2(dataset_dir / "camera.json", dst / "camera.json")
    for sub in ("models", "keypoints"):
        shutil.copytree(dataset_dir / sub, dst / sub)
    name = f"{scene_id:06d}"
    src_scene, dst_scene = dataset_dir / split / name, dst / split / name
    # Per-frame files are IMID.png / IMID.exr, masks IMID_GTID.png.
    shutil.copytree(src_scene, dst_scene, ignore=lambda d, names: [
        n for n in names if Path(d) != src_scene and n.split(".")[0].split("_")[0] not in keep])
    for f in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
        doc = json.loads((src_scene / f).read_text())
        (dst_scene / f).write_text(json.dumps({k: v for k, v in doc.items() if int(k) in im_ids}))
    coco = json.loads((src_scene / "scene_gt_coco.json").read_text())
    coco["images"] = [im for im in coco["images"] if im["id"] in im_ids]
    coco["annotations"] = [a for a in coco["annotations"] if a["image_id"] in im_ids]
    (dst_scene / "scene_gt_coco.json").write_text(json.dumps(coco))
    return dst


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3, 3) uniformly random rotations (QR of Gaussian matrices, det fixed to +1)."""
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def floor_scene(bodies: list):
    """A physics scene of ``bodies`` (SceneObjects) above a 600 x 600 x 10 mm floor whose top is
    at z = 0, region +-300 mm in x and y (IC-BIN's camera; no lights)."""
    from datagen.scene import Material, Scene, SceneObject
    from datagen.scene.sample import box_mesh, pose
    from dltpose.datasets import open_dataset

    floor = SceneObject("floor", "static", pose(np.eye(3), np.array([0.0, 0.0, -5.0])), Material(),
                        mesh=box_mesh((600.0, 600.0, 10.0)))
    return Scene(dataset="test", scene_id=7, seed=0, camera=open_dataset("icbin").preset.camera,
                 objects=list(bodies) + [floor], lights=[], bounds_mm=(300.0, 300.0, 1000.0))


def official_train_pbr(dataset_dir: Path, dst: Path, split: str = "train_pbr", repeat: int = 1) -> Path:
    """Copy a generated ``OUT/DATASET`` into the form of an official BOP ``train_pbr`` release at
    ``dst`` (``ROOT/DATASET``): RGB as ``rgb/IMID.jpg``, no ``gt/`` EXRs, no ``keypoints/``, no
    writer markers (so scenes are complete as published), only ``split``. With ``repeat`` > 1
    every scene lists its frames ``repeat`` times under new image ids (same files, same poses), a
    longer split for tests that need one. Returns ``dst``."""
    from dltpose.bop import layout
    from dltpose.bop.images import read_rgb, write_rgb

    dst.mkdir(parents=True)
    shutil.copy2(dataset_dir / "camera.json", dst / "camera.json")
    shutil.copytree(dataset_dir / "models", dst / "models")
    for sid in layout.scene_ids(dataset_dir / split):
        src, out = layout.scene_dir(dataset_dir / split, sid), layout.scene_dir(dst / split, sid)
        docs = {f: json.loads((src / f).read_text()) for f in ("scene_gt.json", "scene_gt_info.json",
                                                                "scene_camera.json")}
        ims = sorted(int(k) for k in docs["scene_camera.json"])
        n = len(ims)
        new = {f: {} for f in docs}
        for r in range(repeat):
            for j, im in enumerate(ims):
                nid = r * n + j
                for f, d in docs.items():
                    new[f][str(nid)] = d[str(im)]
                write_rgb(layout.rgb_path(out, nid, ".jpg"), read_rgb(layout.image_path(src, im)))
                (out / "depth").mkdir(exist_ok=True)
                shutil.copy2(layout.depth_path(src, im), layout.depth_path(out, nid))
                for k in range(len(docs["scene_gt.json"][str(im)])):
                    for visib in (False, True):
                        p = layout.mask_path(out, nid, k, visib=visib)
                        p.parent.mkdir(exist_ok=True)
                        shutil.copy2(layout.mask_path(src, im, k, visib=visib), p)
        for f, d in new.items():
            (out / f).write_text(json.dumps(d))
    return dst


#: The official test-set layouts the fixtures imitate: dataset folder name -> (split folder, camera
#: files, image form, targets file, depth_scale per image (cycled), models_eval/).
OFFICIAL_TEST_LAYOUTS = {
    "tless": ("test_primesense", ("camera_primesense.json",), "rgb", "test_targets_bop19.json", (0.1,), True),
    "itodd": ("test", ("camera.json",), "gray", "test_targets_bop24.json", (0.1,), False),
    "ycbv": ("test", ("camera_uw.json", "camera_cmu.json"), "rgb", "test_targets_bop19.json", (0.1, 0.2), False),
}


def official_test_set(dataset_dir: Path, root: Path, name: str, split: str = "test") -> Path:
    """Copy a generated split (``dataset_dir/split``) into the layout of an official BOP test set
    named ``name`` (a key of :data:`OFFICIAL_TEST_LAYOUTS`) at ``root/name``, with the files real
    releases have and generated data does not: the dataset's camera files instead of camera.json
    (T-LESS's camera_primesense.json, YCB-V's camera_uw.json and camera_cmu.json), the split folder
    it uses (test_primesense), its image form (ITODD: 8-bit gray/IMID.tif), per-image
    depth_scale (the depth PNGs re-quantised), a targets file (BOP'19 form, or BOP'24's images
    only) and, for T-LESS, models_eval/; no gt/, keypoints/, masks of other splits or markers.
    Returns ``root/name``."""
    import cv2

    from dltpose.bop import layout
    from dltpose.bop.images import read_depth, read_rgb, write_depth, write_rgb
    from dltpose.bop.targets import Target, save_targets
    from dltpose.eval.scoring import targets_from_gt
    from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info

    out_split, cameras, image_form, targets_file, scales, models_eval = OFFICIAL_TEST_LAYOUTS[name]
    dst = root / name
    dst.mkdir(parents=True)
    cam = json.loads((dataset_dir / "camera.json").read_text())
    for c in cameras:
        (dst / c).write_text(json.dumps({**cam, "depth_scale": scales[0]}))
    shutil.copytree(dataset_dir / "models", dst / "models")
    if models_eval:
        shutil.copytree(dataset_dir / "models", dst / "models_eval")
    gts, infos = {}, {}
    n = 0
    for sid in layout.scene_ids(dataset_dir / split):
        src, out = layout.scene_dir(dataset_dir / split, sid), layout.scene_dir(dst / out_split, sid)
        out.mkdir(parents=True)
        for f in ("scene_gt.json", "scene_gt_info.json"):
            shutil.copy2(src / f, out / f)
        for sub in ("mask", "mask_visib"):
            shutil.copytree(src / sub, out / sub)
        cams = json.loads((src / "scene_camera.json").read_text())
        for key in sorted(cams, key=int):
            im = int(key)
            scale = scales[n % len(scales)]
            n += 1
            old = cams[key]["depth_scale"]
            write_depth(layout.depth_path(out, im), read_depth(layout.depth_path(src, im), old), scale)
            cams[key]["depth_scale"] = scale
            rgb = read_rgb(layout.image_path(src, im))
            if image_form == "gray":
                p = out / "gray" / f"{im:06d}.tif"
                p.parent.mkdir(exist_ok=True)
                assert cv2.imwrite(str(p), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
            else:
                write_rgb(layout.rgb_path(out, im), rgb)
        (out / "scene_camera.json").write_text(json.dumps(cams))
        gts[sid], infos[sid] = load_scene_gt(layout.scene_gt_path(out)), load_scene_gt_info(layout.scene_gt_info_path(out))
    targets = targets_from_gt(gts, infos)
    last = max((t.scene_id, t.im_id) for t in targets)
    targets = [t for t in targets if (t.scene_id, t.im_id) != last]     # real targets leave images out too
    if targets_file.endswith("bop24.json"):
        images = sorted({(t.scene_id, t.im_id) for t in targets})
        (dst / targets_file).write_text(json.dumps([{"im_id": i, "scene_id": s} for s, i in images]))
    else:
        save_targets(dst / targets_file, [Target(t.scene_id, t.im_id, t.obj_id, t.inst_count) for t in targets])
    return dst


# The order the test files are handed to the workers (``./dev.sh test`` runs two, a file each at a
# time): the longest first, so that the short ones fill the end instead of one long file running
# alone; then the rest alphabetically; last the files that run Blender in-process (Cycles, rigid
# bodies), because a torch convolution in a process after a Cycles render crashes it, so no file
# that runs torch may follow them in a worker.
FIRST_FILES = ("test_learn_train.py", "test_pipeline.py", "test_datagen_render.py", "test_annotate.py",
               "test_bop_layouts.py", "test_symmetric_targets.py", "test_render_ray.py", "test_detector.py")
LAST_FILES = ("test_physics.py", "test_convex_contacts.py", "test_render_blender.py", "test_pbr_textures.py")


def pytest_collection_modifyitems(config, items):
    def rank(item) -> tuple:
        name = item.path.name
        if name in FIRST_FILES:
            return (0, FIRST_FILES.index(name))
        if name in LAST_FILES:
            return (2, LAST_FILES.index(name))
        return (1, 0)
    items.sort(key=rank)             # stable: files keep their tests' order, the rest stays alphabetical
