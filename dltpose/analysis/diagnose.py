"""The diagnosis of a trained run: what the network itself contributes, beside baselines on the
same instances, and (optionally) the error budget of the pose stage.

Per image of the split (ground-truth masks always: this measures the network, not the detector)
every *predictor* runs through the same pose stage, :func:`dltpose.infer.estimate.estimate_image`
(crop -> radial maps -> DLT -> RANSAC-Umeyama -> ICP), on the same crops:

* ``network``: the run's trained network(s) (``RUN/models/NAME``, best.pt else last.pt);
* ``untrained``: the same architecture (the model card's network configuration), randomly
  initialised with ``torch.manual_seed(SEED)`` where SEED is the training seed the card records
  (else ``--seed``): for a run trained in one process, the very weights its training started from;
* ``mean-radius``: each crop's TRUE per-channel mean radius over its target pixels, constant over
  the crop (built from the oracle targets): what a network that learnt only each crop's mean
  would output;
* ``oracle``: the training targets themselves (:class:`dltpose.infer.models.OracleRadial`), the
  pose stage's upper bound;
* with the error budget, ``noise-Smm``: the oracle's maps plus Gaussian noise N(0, S^2) mm,
  independent per target pixel and channel, seeded per instance (through the pose stage without
  ICP only).

Measured per object and predictor (:func:`diagnose`'s document; lengths mm):

* ``radial_mae_mm``: per channel, the mean |predicted - target| radius over all target pixels
  (GT visible mask AND exact depth) of the object's instances;
* ``surface_error_mm``: percentiles (p10 ... p90) over all pose-stage pixels of the distance
  between the DLT's object points and the true ones (the pixel's exact EXR depth back-projected
  into the frame the targets are computed in; for objects with discrete symmetries, the
  symmetric copy nearest the prediction);
* ``ransac_success``: the fraction of instances where RANSAC found a consensus (no least-squares
  fallback; :func:`dltpose.infer.estimate.pose_from_radial` returns ratio 0 exactly then, so the
  pre-ICP score is 0);
* ``rotation_error_deg_p50``, ``translation_error_mm_p50``: the median over instances of the pre-
  ICP pose error, symmetry-aware (:func:`dltpose.analysis.structure.pose_error`);
* ``AR`` and ``AR_noicp``: BOP'19 AR of the object (:func:`dltpose.eval.evaluate.evaluate` of the
  predictor's results CSV, after and before ICP, on the processed images);
* ``rigid_residual_mm_p50``, ``spread_ratio_p50``, ``turned_better``: the error's structure
  (:mod:`dltpose.analysis.structure`): median over instances of the RMS left after the best rigid
  fit of the predicted points to the true ones, median spread ratio, and the fraction of
  instances whose predicted points lie nearer the true points turned by one of the shape's
  half-turns than the true points (``turned_rms_ratio_p50``: the median of the RMS to the nearest
  turned copy over the RMS to the truth; near 1 the comparison is a toss-up, as for collapsed
  points, whose distance to either is the true points' spread).
"""
from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from dltpose import runs
from dltpose.bop import layout
from dltpose.bop.camera import load_scene_camera
from dltpose.bop.fileio import save_json
from dltpose.bop.images import read_depth, read_rgb
from dltpose.bop.models_info import load_models_info
from dltpose.bop.results import PoseEstimate, results_filename, save_results
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.bop.targets import Target, default_targets, read_targets, save_targets
from dltpose.cli import note
from dltpose.detector.oracle import oracle_detections
from dltpose.errors import DatasetNotFoundError, DltposeError
from dltpose.eval.errors import symmetry_transforms
from dltpose.eval.scoring import targets_from_gt
from dltpose.infer.command import image_list
from dltpose.infer.estimate import estimate_image
from dltpose.infer.models import OracleRadial, PoseModel, load_pose_models, load_surfaces, oracle_radial_models
from dltpose.learn.model_card import ModelCard
from dltpose.learn.network import build_network
from dltpose.learn.samples import RADIAL_UNIT_MM
from dltpose.pose.icp_starts import half_turns

from dltpose.analysis.structure import (backproject_pixels, pose_error, rigid_residual_mm, spread_ratio,
                                        to_object_frame, turned_fit)
from dltpose.analysis.surface import percentile_table

PREDICTORS = ("network", "untrained", "mean-radius", "oracle")
SIGMAS_MM = (1.0, 2.0, 5.0, 10.0, 20.0)
SURFACE_PERCENTILES = (10, 25, 50, 75, 90)
#: angular step (rad) of a continuous symmetry's transforms in the pose error: BOP's 0.01 leaves
#: up to 0.29 deg of discretisation error, this up to 0.03 deg
POSE_SYM_STEP_RAD = 0.001
#: mean absolute value of N(0, sigma^2) over sigma: Gaussian noise of sigma has radial MAE 0.798 sigma
MAE_PER_SIGMA = math.sqrt(2.0 / math.pi)


def noise_name(sigma_mm: float) -> str:
    """``noise-Smm``: the predictor (and results-file method) name of the oracle + N(0, S^2) mm."""
    return f"noise-{sigma_mm:g}mm"


# --- predictors -----------------------------------------------------------------------------------

class TargetCache:
    """The oracle's radial targets (N_k, S, S) dm per (instance, crop), computed once per image
    and shared by the predictors built from them and the radial-error measurement."""

    def __init__(self, oracles: dict[int, OracleRadial]):
        self.oracles = oracles
        self._cache: dict[tuple, np.ndarray] = {}

    def clear(self) -> None:
        self._cache.clear()

    def get(self, obj_id: int, scene_id: int, im_id: int, gt_id: int, info) -> np.ndarray:
        key = (int(obj_id), int(scene_id), int(im_id), int(gt_id), info.size, tuple(np.round(info.box_xywh, 6)))
        t = self._cache.get(key)
        if t is None:
            t = self.oracles[obj_id].targets.radial_target(scene_id, im_id, gt_id, info)
            self._cache[key] = t
        return t


@dataclass
class Recorded:
    """A model for :func:`estimate_image` that wraps another (the same crop size, padding,
    keypoints and diameters) and keeps, per instance (scene_id, im_id, gt_id), the radial maps
    (N_k, S, S) dm it gave and the crop (:class:`dltpose.learn.crop.CropInfo`) they are on."""
    name: str
    base: object                      # PoseModel | OracleRadial
    outputs: dict = field(default_factory=dict)

    def __getattr__(self, key):       # crop_size, pad, keypoints_mm, diameter_mm, obj_ids
        if key == "base":
            raise AttributeError(key)
        return getattr(self.base, key)

    def radial(self, inputs, detections, crops, image, device) -> np.ndarray:
        return self.base.predict(inputs, detections, crops, image, device)

    def predict(self, inputs: np.ndarray, detections: list, crops: list, image, device) -> np.ndarray:
        out = np.asarray(self.radial(inputs, detections, crops, image, device), dtype=np.float32)
        for k, (d, c) in enumerate(zip(detections, crops)):
            self.outputs[(int(image[0]), int(image[1]), int(d.gt_id))] = (out[k], c)
        return out


@dataclass
class MeanRadius(Recorded):
    """Each crop's true per-channel mean radius over its target pixels, constant over the crop."""
    cache: TargetCache | None = None

    def radial(self, inputs, detections, crops, image, device) -> np.ndarray:
        out = []
        for d, c in zip(detections, crops):
            t = self.cache.get(d.obj_id, image[0], image[1], d.gt_id, c)
            out.append(np.broadcast_to(mean_radius_dm(t)[:, None, None], t.shape).copy())
        return np.stack(out)


@dataclass
class NoisyRadial(Recorded):
    """The oracle's maps plus N(0, sigma^2) mm on the target pixels, per channel and pixel; the
    noise of an instance is drawn from ``default_rng([seed, round(1000 sigma), scene, im, gt_id])``."""
    cache: TargetCache | None = None
    sigma_mm: float = 0.0
    seed: int = 0

    def radial(self, inputs, detections, crops, image, device) -> np.ndarray:
        out = []
        for d, c in zip(detections, crops):
            t = self.cache.get(d.obj_id, image[0], image[1], d.gt_id, c)
            rng = np.random.default_rng([self.seed, int(round(1000 * self.sigma_mm)), int(image[0]), int(image[1]),
                                         int(d.gt_id)])
            noise = rng.normal(scale=self.sigma_mm / RADIAL_UNIT_MM, size=t.shape).astype(np.float32)
            out.append(t + noise * target_pixels(t)[None])
        return np.stack(out)


def target_pixels(target_dm: np.ndarray) -> np.ndarray:
    """(S, S) bool: the target pixels of an oracle target (N_k, S, S) (0 off the target mask; a
    true radius is > 0 to at least one keypoint)."""
    return (np.asarray(target_dm) > 0).any(axis=0)


def mean_radius_dm(target_dm: np.ndarray) -> np.ndarray:
    """(N_k,) per-channel mean of a target (N_k, S, S) dm over its target pixels (0 without any)."""
    m = target_pixels(target_dm)
    if not m.any():
        return np.zeros(target_dm.shape[0], dtype=np.float32)
    return np.asarray(target_dm)[:, m].mean(axis=1).astype(np.float32)


def untrained_models(run: Path, trained: dict[int, PoseModel], device: torch.device, seed: int) -> dict[int, PoseModel]:
    """``{obj_id: PoseModel}`` like ``trained`` but each network rebuilt from its model card's
    network configuration with ``torch.manual_seed(card seed, else seed)`` (global RNG state
    left as it was), in eval mode."""
    out: dict[int, PoseModel] = {}
    for f in runs.trained_model_dirs(run):
        card = ModelCard.load(runs.model_card_path(f))
        s = int(card.config.get("seed", seed)) if isinstance(card.config, dict) else int(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(s)
            net = build_network(dict(card.network)).to(device)
        net.eval()
        pm = next((m for m in trained.values() if m.name == f.name), None)
        if pm is None:
            continue
        u = replace(pm, net=net)
        for o in pm.obj_ids:
            out[o] = u
    return out


# --- per-instance measurements --------------------------------------------------------------------

@dataclass
class Tally:
    """What one predictor measured on one object, summed over its instances."""
    abs_sum_mm: np.ndarray | None = None          # (N_k,) sum of |pred - target| mm over target pixels
    n_pixels: int = 0
    surface: list = field(default_factory=list)   # (P,) arrays mm
    instances: list = field(default_factory=list)  # per-instance dicts

    def add_radial(self, pred_dm: np.ndarray, target_dm: np.ndarray) -> float:
        m = target_pixels(target_dm)
        err = np.abs(np.asarray(pred_dm, dtype=np.float64)[:, m] - np.asarray(target_dm, dtype=np.float64)[:, m])
        err *= RADIAL_UNIT_MM
        s = err.sum(axis=1)
        self.abs_sum_mm = s if self.abs_sum_mm is None else self.abs_sum_mm + s
        self.n_pixels += int(m.sum())
        return float(err.mean()) if m.any() else math.nan


def _nanmedian(v) -> float | None:
    a = np.asarray([x for x in v if x is not None and np.isfinite(x)], dtype=np.float64)
    return float(np.median(a)) if a.size else None


def _mean(v) -> float | None:
    a = np.asarray([x for x in v if x is not None], dtype=np.float64)
    return float(a.mean()) if a.size else None


def summarise(t: Tally) -> dict:
    """The per-object block of one predictor (see the module docstring)."""
    inst = t.instances
    surf = np.concatenate(t.surface) if t.surface else np.zeros(0)
    mae = (t.abs_sum_mm / t.n_pixels).tolist() if t.abs_sum_mm is not None and t.n_pixels else None
    return {
        "instances": len(inst),
        "radial_mae_mm": mae,
        "radial_mae_mm_mean": float(np.mean(mae)) if mae else None,
        "target_pixels": int(t.n_pixels),
        "surface_error_mm": percentile_table(surf, SURFACE_PERCENTILES) if surf.size else None,
        "ransac_success": _mean([float(i["ransac_ok"]) for i in inst]),
        "rotation_error_deg_p50": _nanmedian([i["rotation_error_deg"] for i in inst]),
        "translation_error_mm_p50": _nanmedian([i["translation_error_mm"] for i in inst]),
        "rotation_within_15deg": _mean([float(i["rotation_error_deg"] < 15.0) for i in inst]),
        "rigid_residual_mm_p50": _nanmedian([i["rigid_residual_mm"] for i in inst]),
        "spread_ratio_p50": _nanmedian([i["spread_ratio"] for i in inst]),
        "turned_better": _mean([float(i["turned_better"]) for i in inst]),
        "turned_rms_ratio_p50": _nanmedian([i["rms_to_turned_mm"] / i["rms_to_true_mm"] for i in inst
                                            if i["rms_to_true_mm"] and np.isfinite(i["rms_to_turned_mm"])]),
    }


@dataclass
class ObjectTruth:
    """What the measurements need of one object: its target spec (target pose), the discrete
    symmetric copies the DLT may return (4, 4 inverses, identity first), the BOP symmetry
    transforms (S, 4, 4) for the pose error, and the shape's half-turns."""
    spec: object
    copies: np.ndarray
    syms: np.ndarray
    turns: list


def object_truths(oracles: dict[int, OracleRadial], surfaces: dict, infos: dict) -> dict[int, ObjectTruth]:
    out = {}
    for o, orc in oracles.items():
        spec = orc.targets.specs[o]
        info = infos.get(o, spec.info)
        copies = [np.eye(4)] + [np.linalg.inv(np.asarray(T, dtype=np.float64).reshape(4, 4))
                                for T in info.symmetries_discrete]
        out[o] = ObjectTruth(spec, np.stack(copies), symmetry_transforms(info, POSE_SYM_STEP_RAD),
                             half_turns(surfaces[o].pts, info))
    return out


def measure_instance(p, truth: ObjectTruth, gt_pose, K: np.ndarray, exr_depth_mm: np.ndarray,
                     tally: Tally, radial: tuple | None, target_dm: np.ndarray | None, key: tuple) -> None:
    """Add one :class:`~dltpose.infer.estimate.InstancePose` ``p`` of GT instance ``gt_pose`` to ``tally``."""
    rec = {"scene_id": key[0], "im_id": key[1], "gt_id": key[2], "points": int(len(p.obj_pts))}
    rec["radial_mae_mm"] = tally.add_radial(radial[0], target_dm) if radial is not None else None
    cam, ok = backproject_pixels(p.pixels, exr_depth_mm, K)
    R_t, t_t = truth.spec.target_pose(gt_pose.R, gt_pose.t_mm)
    q = to_object_frame(cam[ok], R_t, t_t)
    pred = np.asarray(p.obj_pts, dtype=np.float64)[ok]
    cands = [q @ T[:3, :3].T + T[:3, 3] for T in truth.copies]
    errs = [np.linalg.norm(pred - c, axis=1) for c in cands]
    k = int(np.argmin([e.mean() if e.size else 0.0 for e in errs]))
    q, e = cands[k], errs[k]
    tally.surface.append(e)
    rec["surface_error_mm_p50"] = float(np.median(e)) if e.size else None
    rec["rigid_residual_mm"] = rigid_residual_mm(pred, q) if len(q) else math.nan
    rec["spread_ratio"] = spread_ratio(pred, q) if len(q) else math.nan
    better, d0, d1 = turned_fit(pred, q, truth.turns) if len(q) else (False, math.nan, math.nan)
    rec["turned_better"], rec["rms_to_true_mm"], rec["rms_to_turned_mm"] = better, d0, d1
    rec["ransac_ok"] = bool(p.score_noicp > 0)
    rec["rotation_error_deg"], rec["translation_error_mm"] = pose_error(p.R_noicp, p.t_noicp_mm, gt_pose.R,
                                                                        gt_pose.t_mm, truth.syms)
    tally.instances.append(rec)


def gt_id_of(pixels_rc: np.ndarray, instance_map: np.ndarray) -> int:
    """The GT id of an instance from its pose-stage pixels: the most common value of the EXR's
    instance channel there (gt_id + 1) minus 1."""
    v = instance_map[pixels_rc[:, 0], pixels_rc[:, 1]].astype(np.int64)
    return int(np.bincount(v[v > 0]).argmax()) - 1 if (v > 0).any() else -1


# --- the run --------------------------------------------------------------------------------------

@dataclass
class Predictor:
    name: str
    models: dict                       # obj_id -> Recorded
    use_icp: bool
    budget: bool = False               # an error-budget row (no ICP)
    sigma_mm: float | None = None
    tallies: dict = field(default_factory=dict)
    estimates: list = field(default_factory=list)
    estimates_noicp: list = field(default_factory=list)
    seconds: float = 0.0


def _eval_targets(dataset_dir: Path, split: str, images: list, gts: dict, gt_infos: dict, obj_ids) -> list[Target]:
    """The targets of the processed images and served objects: the test split's BOP'19 targets
    file's (:func:`dltpose.bop.targets.default_targets`), else every object with an instance of
    visib_fract >= 0.1."""
    keep = set(images)
    path = default_targets(dataset_dir, split)
    ts = read_targets(path)[0] if path is not None else None
    if ts is None:
        ts = targets_from_gt({s: {i: v for i, v in g.items() if (s, i) in keep} for s, g in gts.items()},
                             gt_infos)
    return [t for t in ts if (t.scene_id, t.im_id) in keep and t.obj_id in obj_ids]


def _evaluate(csv: Path, ests: list, dataset_dir: Path, split: str, targets_path: Path, eval_dir: Path) -> dict:
    from dltpose.eval.evaluate import evaluate
    save_results(csv, ests)
    if not ests:
        return {"AR": 0.0, "per_object": {}}
    ev = evaluate(csv, dataset_dir, split, targets_path=targets_path, progress=False)
    doc = {"meta": ev.meta, **ev.scores}
    save_json(eval_dir / "scores.json", doc)
    return ev.scores


def _ar(scores: dict, obj_id: int) -> dict:
    s = scores.get("per_object", {}).get(str(obj_id))
    if s is None:
        return {"AR": 0.0, "AR_VSD": 0.0, "AR_MSSD": 0.0, "AR_MSPD": 0.0}
    return {k: float(s[k]) for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")}


def diagnose(run: Path, data: Path, dataset: str = "icbin", split: str = "test", *, max_images: int | None = None,
             error_budget: bool = False, sigmas_mm: Sequence[float] = SIGMAS_MM, out: Path | None = None,
             device: str | torch.device = "cpu", seed: int = 0,
             snapshots: Sequence[tuple[str, dict]] = (), icp: bool = True) -> dict:
    """The diagnosis document of ``run`` on ``data/dataset/split`` (see the module docstring);
    with ``out``, also writes OUT/results/*.csv, OUT/eval/METHOD/scores.json (and, with the error
    budget, OUT/error_budget.png). ``snapshots``: more predictors, (name, ``{obj_id: PoseModel}``)
    each, scored like the network (a learning curve's points, :mod:`dltpose.analysis.curve`);
    ``icp=False`` skips ICP for every predictor (its AR is then reported as None)."""
    t_start = time.perf_counter()
    run, data = Path(run), Path(data)
    dataset_dir = data / dataset
    split_dir = dataset_dir / split
    if not split_dir.is_dir():
        raise DatasetNotFoundError(f"{split_dir} not found: --data is a BOP root (or datagen.render's --out) holding "
                                   f"{dataset}/{split}/")
    if not run.is_dir():
        raise DatasetNotFoundError(f"{run}: run folder not found (the --out of python -m dltpose.train)")
    device = torch.device(device) if not isinstance(device, torch.device) else device
    trained = load_pose_models(run, device)
    models_dir = dataset_dir / "models"
    infos = load_models_info(layout.models_info_path(models_dir))
    obj_ids = sorted(o for o in trained if o in infos)
    if not obj_ids:
        raise DltposeError(f"{run}: its networks serve objects {sorted(trained)}, none of which {models_dir} lists")
    untrained = untrained_models(run, trained, device, seed)

    # One oracle per (crop size, padding) of the networks, so that every predictor sees the same crops.
    by_crop: dict[tuple, OracleRadial] = {}
    oracles: dict[int, OracleRadial] = {}
    for o in obj_ids:
        key = (trained[o].crop_size, trained[o].pad)
        if key not in by_crop:
            by_crop[key] = oracle_radial_models(dataset_dir, split, key[0], key[1])[o]
            by_crop[key].name = f"oracle-radial-{key[0]}-{key[1]:g}"
        oracles[o] = by_crop[key]
        if o not in oracles[o].keypoints_mm:
            raise DltposeError(f"{dataset_dir}: no keypoints for object {o} (the run's network serves it)")
        kd, kn = oracles[o].keypoints_mm[o], trained[o].keypoints_mm[o]
        if kd.shape != kn.shape or not np.allclose(kd, kn, atol=1e-4):
            raise DltposeError(f"{run}: the network of object {o} was trained with other keypoints than "
                               f"{layout.keypoints_dir(dataset_dir)} (the split's radial targets): diagnose it on "
                               f"data rendered with its keypoints")
    cache = TargetCache(oracles)

    def wrap(kind, models: dict, **kw) -> dict:
        made: dict[int, Recorded] = {}
        by_base: dict[int, Recorded] = {}
        for o in obj_ids:
            b = models[o]
            if id(b) not in by_base:
                by_base[id(b)] = kind(name=b.name, base=b, **kw)
            made[o] = by_base[id(b)]
        return made

    preds = [Predictor("network", wrap(Recorded, trained), icp),
             Predictor("untrained", wrap(Recorded, untrained), icp),
             Predictor("mean-radius", wrap(MeanRadius, oracles, cache=cache), icp),
             Predictor("oracle", wrap(Recorded, oracles), icp)]
    preds += [Predictor(label, wrap(Recorded, models), icp) for label, models in snapshots]
    if error_budget:
        preds += [Predictor(noise_name(s), wrap(NoisyRadial, oracles, cache=cache, sigma_mm=float(s), seed=int(seed)),
                            False, budget=True, sigma_mm=float(s)) for s in sigmas_mm]
    surfaces = load_surfaces(models_dir, obj_ids, seed=seed, infos=infos)
    truths = object_truths(oracles, surfaces, infos)

    images = image_list(split_dir, default_targets(dataset_dir, split))
    if max_images is not None:
        images = images[:max_images]
    if not images:
        raise DatasetNotFoundError(f"{split_dir}: no images")
    gts, gt_infos, cams = {}, {}, {}
    note(f"diagnosis of {run} on {dataset}/{split}: {len(images)} images, predictors "
         f"{', '.join(p.name for p in preds)}")
    for sid, im in images:
        sdir = layout.scene_dir(split_dir, sid)
        if sid not in gts:
            gts[sid] = load_scene_gt(layout.scene_gt_path(sdir))
            gt_infos[sid] = load_scene_gt_info(layout.scene_gt_info_path(sdir))
            cams[sid] = load_scene_camera(layout.scene_camera_path(sdir))
        cam = cams[sid][im]
        rgb = read_rgb(layout.image_path(sdir, im))
        depth = read_depth(layout.depth_path(sdir, im), cam.depth_scale)
        dets = [d for d in oracle_detections(sdir, im, gts[sid], gt_infos[sid]) if d.obj_id in obj_ids]
        if not dets:
            continue
        exr = next(iter(oracles.values())).targets.frame(sid, im).gt
        K = np.asarray(cam.K, dtype=np.float64)
        cache.clear()
        for pr in preds:
            for m in pr.models.values():
                m.outputs.clear()
            t0 = time.perf_counter()
            poses, _ = estimate_image(rgb, depth, K, dets, pr.models, surfaces, device, use_icp=pr.use_icp, seed=seed,
                                      image=(sid, im))
            dt = time.perf_counter() - t0
            pr.seconds += dt
            for p in poses:
                gt_id = gt_id_of(p.pixels, exr.instance)
                if gt_id < 0 or gt_id >= len(gts[sid][im]):
                    continue
                key = (sid, im, gt_id)
                rec = pr.models[p.obj_id].outputs.get(key)
                target = cache.get(p.obj_id, sid, im, gt_id, rec[1]) if rec is not None else None
                measure_instance(p, truths[p.obj_id], gts[sid][im][gt_id], K, exr.depth_mm,
                                 pr.tallies.setdefault(p.obj_id, Tally()), rec, target, key)
                pr.estimates.append(PoseEstimate(sid, im, p.obj_id, p.score, p.R, p.t_mm, dt))
                pr.estimates_noicp.append(PoseEstimate(sid, im, p.obj_id, p.score_noicp, p.R_noicp, p.t_noicp_mm, dt))
    t_pose = time.perf_counter() - t_start

    with tempfile.TemporaryDirectory(prefix="dltpose-diagnose-") as tmp:
        base = Path(out) if out is not None else Path(tmp)
        targets_path = base / "targets.json"
        save_targets(targets_path, _eval_targets(dataset_dir, split, images, gts, gt_infos, set(obj_ids)))
        scores: dict[str, dict] = {}
        files = {}
        for pr in preds:
            runs_ = [("noicp", f"{pr.name}-noicp", pr.estimates_noicp)]
            if pr.use_icp:
                runs_.insert(0, ("icp", pr.name, pr.estimates))
            for kind, method, ests in runs_:
                csv = base / "results" / results_filename(method, dataset, split)
                scores[f"{pr.name}/{kind}"] = _evaluate(csv, ests, dataset_dir, split, targets_path,
                                                        base / "eval" / method)
                files[method] = str(csv)
    t_eval = time.perf_counter() - t_start - t_pose

    doc = {"run": str(run), "data": str(data), "dataset": dataset, "split": split, "images": len(images),
           "seed": int(seed), "oracle_masks": True, "crop_sizes": {str(o): trained[o].crop_size for o in obj_ids},
           "predictors": [p.name for p in preds if not p.budget], "objects": {}, "overall": {}}
    for pr in preds:
        if pr.budget:
            continue
        doc["overall"][pr.name] = {"AR": float(scores[f"{pr.name}/icp"].get("AR", 0.0)) if icp else None,
                                   "AR_noicp": float(scores[f"{pr.name}/noicp"].get("AR", 0.0))}
    for o in obj_ids:
        block = {"instances": len(preds[0].tallies.get(o, Tally()).instances), "predictors": {}}
        for pr in preds:
            if pr.budget:
                continue
            s = summarise(pr.tallies.get(o, Tally()))
            s["scores"] = _ar(scores[f"{pr.name}/icp"], o) if icp else None
            s["scores_noicp"] = _ar(scores[f"{pr.name}/noicp"], o)
            s["AR"], s["AR_noicp"] = (s["scores"]["AR"] if icp else None), s["scores_noicp"]["AR"]
            s["per_instance"] = pr.tallies.get(o, Tally()).instances
            block["predictors"][pr.name] = s
        doc["objects"][str(o)] = block
    if error_budget:
        doc["error_budget"] = budget_block(preds, scores, obj_ids, doc, sigmas_mm)
    doc["seconds"] = {"pose_stage": t_pose, "evaluation": t_eval,
                      "per_predictor": {p.name: p.seconds for p in preds}}
    if out is not None:
        if error_budget:
            doc["error_budget"]["plot"] = str(plot_error_budget(doc, runs.error_budget_plot_path(out)))
        doc["files"] = {"results": files, "targets": str(Path(out) / "targets.json"),
                        "diagnosis": str(runs.diagnosis_path(out))}
        save_json(runs.diagnosis_path(out), clean(doc))
    doc["seconds"]["total"] = time.perf_counter() - t_start
    return clean(doc)


# --- the error budget -----------------------------------------------------------------------------

def sigma_at(value: float, sigmas: Sequence[float], values: Sequence[float], falling: bool = True) -> float | None:
    """The sigma (mm) where the piecewise-linear curve ``values(sigmas)`` (sigmas ascending) first
    reaches ``value``: falling curves (AR) from above, rising ones (MAE) from below; the first
    sigma when ``value`` is already passed there, None beyond the last."""
    s = [float(x) for x in sigmas]
    v = [float(x) for x in values]
    sign = 1.0 if falling else -1.0
    if sign * (v[0] - value) <= 0:
        return s[0]
    for k in range(1, len(s)):
        if sign * (v[k] - value) <= 0:
            a, b = v[k - 1], v[k]
            return s[k - 1] + (s[k] - s[k - 1]) * ((a - value) / (a - b) if a != b else 0.0)
    return None


def interpolate(x: float, xs: Sequence[float], ys: Sequence[float]) -> float | None:
    """ys(x) piecewise linear on ascending xs; None outside [xs[0], xs[-1]]."""
    if x < xs[0] or x > xs[-1]:
        return None
    return float(np.interp(x, xs, ys))


def budget_block(preds: list[Predictor], scores: dict, obj_ids, doc: dict, sigmas_mm) -> dict:
    """Per object: AR without ICP of the oracle (sigma 0) and each noisy oracle, the same
    measurements as the diagnosis for each row, the network's row, and the network's equivalent
    sigmas: that of Gaussian noise with the network's radial MAE (MAE / sqrt(2 / pi)) and that at
    which the noisy oracle's AR without ICP falls to the network's."""
    out = {"sigmas_mm": [float(s) for s in sigmas_mm], "objects": {}}
    keys = ("radial_mae_mm_mean", "surface_error_mm", "rigid_residual_mm_p50", "spread_ratio_p50", "turned_better",
            "ransac_success", "rotation_error_deg_p50", "translation_error_mm_p50")
    for o in obj_ids:
        rows = {}
        net = doc["objects"][str(o)]["predictors"]
        for name in ("oracle",):
            rows[name] = {"sigma_mm": 0.0, **{k: net[name][k] for k in keys}, "AR_noicp": net[name]["AR_noicp"]}
        for pr in preds:
            if pr.budget:
                s = summarise(pr.tallies.get(o, Tally()))
                rows[pr.name] = {"sigma_mm": pr.sigma_mm, **{k: s[k] for k in keys},
                                 "AR_noicp": _ar(scores[f"{pr.name}/noicp"], o)["AR"]}
        rows["network"] = {"sigma_mm": None, **{k: net["network"][k] for k in keys},
                           "AR_noicp": net["network"]["AR_noicp"]}
        curve_s = [0.0] + [float(s) for s in sigmas_mm]
        curve_ar = [rows["oracle"]["AR_noicp"]] + [rows[noise_name(s)]["AR_noicp"] for s in sigmas_mm]
        mae = rows["network"]["radial_mae_mm_mean"]
        s_mae = mae / MAE_PER_SIGMA if mae is not None else None
        order = np.argsort(curve_s)
        cs, ca = [curve_s[i] for i in order], [curve_ar[i] for i in order]
        out["objects"][str(o)] = {
            "rows": rows,
            "network_sigma_same_mae_mm": s_mae,
            "noise_ar_noicp_at_network_mae": interpolate(s_mae, cs, ca) if s_mae is not None else None,
            "network_sigma_same_ar_mm": sigma_at(rows["network"]["AR_noicp"], cs, ca, falling=True),
        }
    return out


def plot_error_budget(doc: dict, path: Path) -> Path:
    """AR without ICP against the radial noise sigma (mm) per object (the oracle at sigma 0), with
    the network marked at the sigma of noise with its radial MAE (and a dotted line at its AR)."""
    from dltpose.analysis.surface import _figure, _save
    plt = _figure()
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    eb = doc["error_budget"]
    xmax = max(eb["sigmas_mm"])
    for k, (o, b) in enumerate(eb["objects"].items()):
        colour = f"C{k}"
        s = [0.0] + list(eb["sigmas_mm"])
        ar = [b["rows"]["oracle"]["AR_noicp"]] + [b["rows"][noise_name(x)]["AR_noicp"] for x in eb["sigmas_mm"]]
        ax.plot(s, ar, "o-", color=colour, label=f"obj {o}: oracle + noise")
        net_ar = b["rows"]["network"]["AR_noicp"]
        ax.axhline(net_ar, color=colour, ls=":", lw=1)
        sm = b["network_sigma_same_mae_mm"]
        if sm is not None:
            ax.plot([sm], [net_ar], "*", ms=14, color=colour,
                    label=f"obj {o}: network (at the sigma of its MAE, {sm:.1f} mm)")
            xmax = max(xmax, sm)
    ax.set(xlabel="Gaussian radial noise sigma (mm)", ylabel="AR without ICP", ylim=(-0.02, 1.02),
           xlim=(-0.5, 1.05 * xmax), title="Error budget: pose stage vs radial noise")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    out = _save(fig, path)
    plt.close(fig)
    return out


# --- output ---------------------------------------------------------------------------------------

def clean(x):
    """JSON-ready: numpy scalars and arrays as Python ones, NaN and inf as None."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    return x


def _f(v, fmt: str = ".1f", width: int = 6) -> str:
    return ("-" if v is None else format(v, fmt)).rjust(width)


def format_diagnosis(doc: dict) -> str:
    """The printed tables: per object, accuracy (radial MAE per channel, surface-error
    percentiles) and pose (RANSAC success, pre-ICP errors, AR, the error's structure) per
    predictor; then the error budget when the document has one."""
    lines = [f"diagnosis of {doc['run']} on {doc['dataset']}/{doc['split']}: {doc['images']} images, ground-truth "
             f"masks; lengths mm"]
    for o, b in doc["objects"].items():
        lines.append("")
        lines.append(f"obj {o}: {b['instances']} instances")
        nk = max((len(p["radial_mae_mm"] or []) for p in b["predictors"].values()), default=0)
        head = (f"{'predictor':<12} {'radial MAE per channel':>{max(6 * nk, 22)}}  {'mean':>6}   "
                f"{'surface error p10':>17} {'p25':>6} {'p50':>6} {'p75':>6} {'p90':>6}")
        lines.append(head)
        for name, p in b["predictors"].items():
            mae = " ".join(_f(v, ".1f", 5) for v in (p["radial_mae_mm"] or [None] * nk))
            se = p["surface_error_mm"] or {}
            lines.append(f"{name:<12} {mae:>{max(6 * nk, 22)}}  {_f(p['radial_mae_mm_mean'])}   "
                         f"{_f(se.get('p10'), '.1f', 17)} {_f(se.get('p25'))} {_f(se.get('p50'))} "
                         f"{_f(se.get('p75'))} {_f(se.get('p90'))}")
        lines.append(f"{'predictor':<12} {'RANSAC ok':>9} {'rot deg':>8} {'t mm':>6} {'<15deg':>6}  {'AR ICP':>6} "
                     f"{'no ICP':>6}   {'rigid res':>9} {'spread':>6} {'turned':>6}")
        for name, p in b["predictors"].items():
            lines.append(f"{name:<12} {_f(p['ransac_success'], '.2f', 9)} {_f(p['rotation_error_deg_p50'], '.1f', 8)} "
                         f"{_f(p['translation_error_mm_p50'])} {_f(p['rotation_within_15deg'], '.2f')}  "
                         f"{_f(p['AR'], '.3f')} {_f(p['AR_noicp'], '.3f')}   "
                         f"{_f(p['rigid_residual_mm_p50'], '.1f', 9)} {_f(p['spread_ratio_p50'], '.2f')} "
                         f"{_f(p['turned_better'], '.2f')}")
    lines.append("")
    lines.append("all objects: " + "; ".join(f"{n} AR {_f(v['AR'], '.3f', 0)} / {v['AR_noicp']:.3f} without ICP"
                                             for n, v in doc["overall"].items()))
    if "error_budget" in doc:
        lines.append("")
        lines.append(format_budget(doc["error_budget"]))
    return "\n".join(lines)


def format_budget(eb: dict) -> str:
    """The error-budget table: per object, the oracle, each noisy oracle and the network."""
    lines = ["error budget: oracle radial maps + Gaussian noise sigma (mm) through DLT -> RANSAC, no ICP"]
    for o, b in eb["objects"].items():
        lines.append("")
        lines.append(f"obj {o}")
        lines.append(f"{'row':<12} {'sigma':>5} {'radial MAE':>10} {'surf p50':>8} {'rigid res':>9} {'spread':>6} "
                     f"{'turned':>6} {'RANSAC ok':>9} {'rot deg':>8} {'AR no ICP':>9}")
        for name, r in b["rows"].items():
            se = (r["surface_error_mm"] or {}).get("p50")
            lines.append(f"{name:<12} {_f(r['sigma_mm'], 'g', 5)} {_f(r['radial_mae_mm_mean'], '.2f', 10)} "
                         f"{_f(se, '.1f', 8)} {_f(r['rigid_residual_mm_p50'], '.1f', 9)} "
                         f"{_f(r['spread_ratio_p50'], '.2f')} {_f(r['turned_better'], '.2f')} "
                         f"{_f(r['ransac_success'], '.2f', 9)} {_f(r['rotation_error_deg_p50'], '.1f', 8)} "
                         f"{_f(r['AR_noicp'], '.3f', 9)}")
        sm, sa, am = b["network_sigma_same_mae_mm"], b["network_sigma_same_ar_mm"], b["noise_ar_noicp_at_network_mae"]
        at = _f(am, '.3f', 0) if am is not None else "beyond the sweep"
        same_ar = _f(sa, '.1f', 0) if sa is not None else "> " + format(max(eb["sigmas_mm"]), "g")
        lines.append(f"network equivalent: noise with its radial MAE has sigma {_f(sm, '.1f', 0)} mm (AR without ICP "
                     f"there {at}); the noise that gives its AR has sigma {same_ar} mm")
    return "\n".join(lines)
