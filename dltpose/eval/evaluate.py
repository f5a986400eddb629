"""Evaluate a BOP'19 results CSV against a BOP-layout split: errors per (estimate, GT) pair, then
:func:`dltpose.eval.scoring.score_all`.

Data (all BOP layout, mm): ``ROOT/DATASET/SPLIT/SCENE/{scene_gt,scene_gt_info,scene_camera}.json``
and ``depth/IMID.png`` (the test depth, for VSD), models from ``ROOT/DATASET/models_eval`` when the
dataset has it, else ``ROOT/DATASET/models`` (with their ``models_info.json``: diameters and
symmetries). A folder written by ``datagen.render --out ROOT`` is such a root.

Work is split by image: each image's estimates kept by :func:`select_estimates` are scored
against every GT instance of the same object in it. Each pose is rendered once per image (the
estimate's and each GT's distance image, lazily and only where VSD's sphere-projection test
needs it) and reused for all taus and all pairs, and MSSD / MSPD are vectorised over the
object's symmetries. Images go to ``workers`` processes; the result does not depend on how many.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from dltpose.bop import layout
from dltpose.bop.camera import load_camera, load_scene_camera
from dltpose.bop.images import read_depth
from dltpose.bop.models import load_model
from dltpose.bop.models_info import ModelInfo, load_models_info
from dltpose.bop.results import PoseEstimate, load_results
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.bop.targets import Target, default_targets, read_targets
from dltpose.cli import note
from dltpose.errors import BopFormatError, DatasetNotFoundError
from dltpose.eval import errors as E
from dltpose.eval.depth_render import DepthRenderer
from dltpose.eval.scoring import (MSPD_REF_WIDTH, MSPD_THS, MSSD_THS, EstimateErrors, gt_entries,
                                  score_all, select_estimates, targets_from_gt)

TIMING_KEYS = ("load", "render", "vsd", "mssd", "mspd", "add", "adi")


@dataclass
class ImageTask:
    """One image's work: its kept estimates and its GT instances (poses model -> camera, mm)."""
    scene_id: int
    im_id: int
    depth_path: str
    depth_scale: float
    K: np.ndarray
    estimates: list[tuple[int, PoseEstimate]]
    gts: list[tuple[int, int, np.ndarray, np.ndarray]]    # (gt_id, obj_id, R, t_mm)


@dataclass
class ObjectModel:
    """What the errors need of one object: ``pts`` (N, 3) mm (the model's vertices), its
    symmetry transforms (S, 4, 4), diameter mm, and a depth renderer of its mesh."""
    pts: np.ndarray
    syms: np.ndarray
    diameter_mm: float
    renderer: DepthRenderer


@dataclass
class Evaluation:
    """Everything :func:`evaluate` found: the scores (JSON-ready) and the run's facts."""
    scores: dict
    meta: dict
    timings_s: dict = field(default_factory=dict)


def models_folder(dataset_dir: Path, make: bool = True) -> Path:
    """The models the pose errors use: ``models_eval`` (BOP's evaluation meshes, uniformly
    resampled) when the dataset has one for every model; else, with ``make``, it is made there
    first (:mod:`dltpose.datasets.models_eval`, once: a cache beside the models), else (declined, or
    the folder cannot be written) ``models``, said in one line."""
    from dltpose.datasets.models_eval import ensure_models_eval, models_eval_dir
    models, ev = dataset_dir / "models", models_eval_dir(dataset_dir)
    ids = layout.model_ids(models)
    if ids and all(layout.model_path(ev, i).is_file() for i in ids):
        return ev
    if not ids:                        # no rendering models: BOP's evaluation models alone, if any
        return ev if any(ev.glob("obj_*.ply")) else models
    if not make:
        note(f"{dataset_dir.name} has no models_eval/: scoring on the rendering models {models} "
             f"(BOP scores on uniformly resampled ones; make them with python -m dltpose.datasets.models_eval "
             f"--models {models})")
        return models
    try:
        made = ensure_models_eval(models, ev)
    except OSError as exc:
        note(f"cannot write {ev} ({exc.strerror}): scoring on the rendering models {models}")
        return models
    note(f"made {ev} (the evaluation models of objects {made}, uniformly remeshed; reused from now on)")
    return ev


def load_object_models(models_dir: Path, infos: dict[int, ModelInfo], obj_ids: Iterable[int]) -> dict[int, ObjectModel]:
    out = {}
    for obj_id in sorted(set(obj_ids)):
        if obj_id not in infos:
            raise BopFormatError(layout.models_info_path(models_dir), f"'{obj_id}'", "no entry for an object that is evaluated")
        mesh = load_model(layout.model_path(models_dir, obj_id))
        out[obj_id] = ObjectModel(np.asarray(mesh.vertices, dtype=np.float64), E.symmetry_transforms(infos[obj_id]),
                                  float(infos[obj_id].diameter_mm), DepthRenderer(mesh.vertices, mesh.faces))
    return out


# --- per image (runs in workers) ----------------------------------------------------------------

_WORKER: dict = {}


def _init_worker(models_dir: str, infos: dict[int, ModelInfo], obj_ids: list[int], delta_mm: float,
                 taus: Sequence[float]) -> None:
    _WORKER.update(models=load_object_models(Path(models_dir), infos, obj_ids), delta_mm=float(delta_mm),
                   taus=np.asarray(taus, dtype=np.float64))


def image_errors(task: ImageTask) -> tuple[list[EstimateErrors], dict[str, float], int]:
    """Errors of the task's estimates w.r.t. the GTs of their object; returns them, the seconds
    spent per kind of work, and the image width in px."""
    models, delta, taus = _WORKER["models"], _WORKER["delta_mm"], _WORKER["taus"]
    tm = dict.fromkeys(TIMING_KEYS, 0.0)
    t0 = time.perf_counter()
    depth = read_depth(task.depth_path, task.depth_scale)
    H, W = depth.shape
    dist_test = E.depth_to_dist(depth, task.K)
    tm["load"] += time.perf_counter() - t0
    rendered: dict = {}

    def dist_of(key, obj_id: int, R: np.ndarray, t: np.ndarray):
        def get() -> np.ndarray:
            if key not in rendered:
                t1 = time.perf_counter()
                rendered[key] = E.render_dist(models[obj_id].renderer, R, t, task.K, W, H)
                tm["render"] += time.perf_counter() - t1
            return rendered[key]
        return get

    # Errors beyond every threshold of correctness may come back as inf (exact otherwise):
    # MSSD above 0.5 x diameter, MSPD above 50 px at width 640 (1 % margin against rounding).
    mspd_stop = 1.01 * max(MSPD_THS) * W / MSPD_REF_WIDTH
    out = []
    for est_id, e in task.estimates:
        m = models[e.obj_id]
        gts = [g for g in task.gts if g[1] == e.obj_id]
        G = len(gts)
        vsd = np.ones((G, len(taus)))
        mssd, mspd, add, adi = (np.full(G, math.inf) for _ in range(4))
        d_est = dist_of(("est", est_id), e.obj_id, e.R, e.t_mm)
        tree = None
        for j, (gt_id, obj_id, R_g, t_g) in enumerate(gts):
            t1 = time.perf_counter()
            vsd[j] = E.vsd_bop(e.t_mm, t_g, m.diameter_mm, d_est, dist_of(("gt", gt_id), obj_id, R_g, t_g),
                               dist_test, delta, taus)
            t2 = time.perf_counter()
            mssd[j] = E.mssd_bop(e.R, e.t_mm, R_g, t_g, m.pts, m.syms, m.diameter_mm,
                                 stop_above=1.01 * max(MSSD_THS) * m.diameter_mm)
            t3 = time.perf_counter()
            mspd[j] = E.mspd(e.R, e.t_mm, R_g, t_g, task.K, m.pts, m.syms, stop_above=mspd_stop)
            t4 = time.perf_counter()
            add[j] = E.add_bop(e.R, e.t_mm, R_g, t_g, m.pts, m.diameter_mm)
            t5 = time.perf_counter()
            if E.spheres_overlap(m.diameter_mm, e.t_mm, t_g):     # the toolkit's inf shortcut, as adi_bop
                if tree is None:
                    tree = cKDTree(E.transform_points(e.R, e.t_mm, m.pts))
                adi[j] = E.adi_tree(tree, R_g, t_g, m.pts)
            t6 = time.perf_counter()
            tm["vsd"] += t2 - t1
            tm["mssd"] += t3 - t2
            tm["mspd"] += t4 - t3
            tm["add"] += t5 - t4
            tm["adi"] += t6 - t5
        out.append(EstimateErrors(task.scene_id, task.im_id, e.obj_id, est_id, float(e.score),
                                  np.array([g[0] for g in gts], dtype=np.int64), vsd, mssd, mspd, add, adi))
    tm["vsd"] -= tm["render"]          # rendering happens inside the VSD calls: count it once, apart
    return out, tm, W


# --- driver -------------------------------------------------------------------------------------

def average_time_per_image(estimates: Sequence[PoseEstimate]) -> float:
    """Mean over images of the CSV's per-image time (s); -1 when any image has no time (< 0)."""
    times: dict[tuple[int, int], float] = {}
    for e in estimates:
        times[(e.scene_id, e.im_id)] = float(e.time_s)
    if not times or min(times.values()) < 0:
        return -1.0
    return float(np.mean(list(times.values())))


def check_estimates_exist(estimates: Sequence[PoseEstimate], results_path: Path, split_dir: Path,
                          obj_ids: set[int], allow_missing: bool = False) -> list[PoseEstimate]:
    """The estimates whose scene is a complete scene of ``split_dir``, whose image that scene's
    scene_camera.json lists, and whose object is in ``obj_ids``. Any other raises BopFormatError
    naming the first and counting them all; with ``allow_missing`` they are dropped with one warning
    (and if none is left, that is still an error)."""
    scenes = set(layout.complete_scene_ids(split_dir))
    images: dict[int, set[int]] = {}
    bad = {"scene": [], "image": [], "object": []}
    kept = []
    for e in estimates:
        sid, im = int(e.scene_id), int(e.im_id)
        if sid not in scenes:
            bad["scene"].append(e)
            continue
        if sid not in images:
            images[sid] = set(load_scene_camera(layout.scene_camera_path(layout.scene_dir(split_dir, sid))))
        if im not in images[sid]:
            bad["image"].append(e)
        elif int(e.obj_id) not in obj_ids:
            bad["object"].append(e)
        else:
            kept.append(e)
    n_bad = sum(len(v) for v in bad.values())
    if not n_bad:
        return list(estimates)
    counts = ", ".join(f"{len(v)} name {k}s it does not have" for k, v in bad.items() if v)
    first = next(v[0] for v in bad.values() if v)
    what = (f"{n_bad} of {len(estimates)} estimates do not match split {split_dir} ({counts}; the first: scene "
            f"{first.scene_id}, image {first.im_id}, object {first.obj_id}; its complete scenes: "
            f"{_ranges(sorted(scenes))})")
    if not allow_missing or not kept:
        hint = "" if allow_missing else "; is it the right split? --allow-missing drops them with a warning"
        raise BopFormatError(results_path, None, what + hint)
    note(f"{results_path}: {what}: dropped")
    return kept


def _ranges(ids: list[int]) -> str:
    """``0-3, 7`` for [0, 1, 2, 3, 7]; ``none`` for []."""
    if not ids:
        return "none"
    out, start, prev = [], ids[0], ids[0]
    for i in ids[1:] + [None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(str(start) if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(out)


def evaluate(results_path: str | Path, dataset_dir: str | Path, split: str = "test", *,
             targets_path: str | Path | None = None, workers: int = 1, delta_mm: float | None = None,
             progress: bool = True, allow_missing: bool = False, make_models_eval: bool = True) -> Evaluation:
    """Score a BOP'19 results CSV against ``dataset_dir/split`` (see the module docstring).

    Targets: ``targets_path``, else the dataset's own file for a test split
    (:func:`dltpose.bop.targets.default_targets`: ``test_targets_bop19.json``, else
    ``test_targets_bop24.json``), else every object with an instance of visib_fract >= 0.1 in each
    image (:func:`targets_from_gt`; so too for the images a BOP'24 file lists). ``delta_mm``: VSD's tolerance (default by dataset name:
    15 mm, 5 for ITODD).

    Models: :func:`models_folder` (``models_eval/``, made once when missing unless
    ``make_models_eval`` is False). An empty results file (the header alone) is an error, and so are estimates that name a scene,
    image or object the split does not have (:func:`check_estimates_exist`); with
    ``allow_missing`` those are dropped with one warning that counts them."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    dataset_dir, results_path = Path(dataset_dir), Path(results_path)
    split_dir = dataset_dir / split
    if not split_dir.is_dir():
        raise DatasetNotFoundError(f"{split_dir} not found: expected the split {split!r} of {dataset_dir.name} "
                                   f"in the BOP layout (DATASET/SPLIT/SCENE_ID/...)")
    models_dir = models_folder(dataset_dir, make_models_eval)
    infos = load_models_info(layout.models_info_path(models_dir))
    estimates = load_results(results_path, known_obj_ids=None if allow_missing else infos.keys())
    if not estimates:
        raise BopFormatError(results_path, None, "no estimates: the file holds the header line only")
    estimates = check_estimates_exist(estimates, results_path, split_dir, set(infos), allow_missing)

    if targets_path is None:
        targets_path = default_targets(dataset_dir, split)
    scene_ids = layout.complete_scene_ids(split_dir)
    targets, target_images = None, None
    if targets_path is not None:
        targets, target_images = read_targets(targets_path)
        scene_ids = sorted({s for s, _ in target_images})
    gt, gt_info, cams = {}, {}, {}
    for sid in scene_ids:
        sdir = layout.scene_dir(split_dir, sid)
        if not sdir.is_dir():
            raise DatasetNotFoundError(f"{sdir} not found: the targets name scene {sid} of split {split!r}")
        gt[sid] = load_scene_gt(layout.scene_gt_path(sdir))
        gt_info[sid] = load_scene_gt_info(layout.scene_gt_info_path(sdir))
        cams[sid] = load_scene_camera(layout.scene_camera_path(sdir))
    if targets is None:                 # no file, or a BOP'24 one: every annotated object of the images
        keep = None if target_images is None else set(target_images)
        targets = targets_from_gt({s: {i: v for i, v in g.items() if keep is None or (s, i) in keep}
                                   for s, g in gt.items()}, gt_info)
    _check_targets(targets, infos, targets_path)
    gts = gt_entries(gt, gt_info, targets)
    kept = select_estimates(estimates, targets)

    by_image: dict[tuple[int, int], list[tuple[int, PoseEstimate]]] = {}
    for est_id, e in kept:
        by_image.setdefault((e.scene_id, e.im_id), []).append((est_id, e))
    tasks = []
    for (sid, im), ests in sorted(by_image.items()):
        cam = cams[sid].get(im)
        if cam is None:
            raise BopFormatError(layout.scene_camera_path(layout.scene_dir(split_dir, sid)), f"'{im}'",
                                 "no camera for an image that has targets")
        poses = [(g, p.obj_id, p.R, p.t_mm) for g, p in enumerate(gt[sid][im])]
        tasks.append(ImageTask(sid, im, str(layout.depth_path(layout.scene_dir(split_dir, sid), im)),
                               float(cam.depth_scale), np.asarray(cam.K, dtype=np.float64), ests, poses))
    obj_ids = sorted({e.obj_id for _, e in kept})
    delta = E.vsd_delta_mm(dataset_dir.name) if delta_mm is None else float(delta_mm)
    init = (str(models_dir), infos, obj_ids, delta, E.VSD_TAUS)

    errs: list[EstimateErrors] = []
    widths: dict[tuple[int, int], int] = {}
    timings = dict.fromkeys(TIMING_KEYS, 0.0)
    bar = tqdm(total=len(tasks), unit="image", desc="eval", file=sys.stderr, disable=None if progress else True)

    def collect(task: ImageTask, res) -> None:
        out, tm, width = res
        errs.extend(out)
        widths[(task.scene_id, task.im_id)] = width
        for k, v in tm.items():
            timings[k] += v
        bar.update(1)

    try:
        if workers <= 1 or len(tasks) <= 1:
            _init_worker(*init)
            for task in tasks:
                collect(task, image_errors(task))
        else:
            with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=init) as pool:
                for task, res in zip(tasks, pool.imap(image_errors, tasks, chunksize=1)):
                    collect(task, res)
    finally:
        bar.close()

    default_width = _default_width(dataset_dir, widths, split)
    for g in gts:
        widths.setdefault((g.scene_id, g.im_id), default_width)
    symmetric = {i for i, info in infos.items() if info.is_symmetric}
    scores = score_all(gts, errs, {i: infos[i].diameter_mm for i in infos}, widths, symmetric)
    meta = {"results": str(results_path), "dataset": dataset_dir.name, "split": split,
            "dataset_dir": str(dataset_dir), "models": str(models_dir),
            "targets": str(targets_path) if targets_path else "enumerated from scene_gt_info (visib_fract >= 0.1)",
            "n_images": len({(t.scene_id, t.im_id) for t in targets}), "n_estimates_in_file": len(estimates),
            "n_estimates_evaluated": len(kept), "vsd_delta_mm": delta, "vsd_taus": [float(x) for x in E.VSD_TAUS],
            "average_time_per_image_s": average_time_per_image(estimates), "workers": int(workers),
            "eval_time_s": time.perf_counter() - t_start}
    return Evaluation(scores, meta, timings)


def _check_targets(targets: list[Target], infos: dict[int, ModelInfo], path) -> None:
    for t in targets:
        if t.obj_id not in infos:
            raise BopFormatError(path or "<targets>", f"scene {t.scene_id} image {t.im_id}",
                                 f"object {t.obj_id} has no model / models_info entry")


def _default_width(dataset_dir: Path, widths: dict, split: str | None = None) -> int:
    cam = layout.dataset_camera_path(dataset_dir, split)
    if cam is not None:
        return int(load_camera(cam).width)
    if widths:
        return int(next(iter(widths.values())))
    return 640
