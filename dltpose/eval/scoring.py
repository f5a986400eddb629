"""Scores of pose estimates under the BOP'19 protocol, plus ADD(-S) and the YCB-V AUC.

Input: one :class:`GtEntry` per ground-truth instance of every image that has targets and one
:class:`EstimateErrors` per estimate kept by :func:`select_estimates`, holding its errors w.r.t.
every GT instance of the same object in its image. Output: :func:`score_all`'s JSON-ready dict.

BOP'19 conventions reproduced here (``bop_toolkit``: ``scripts/eval_bop19_pose.py``,
``scripts/eval_calc_errors.py``, ``scripts/eval_calc_scores.py``,
``bop_toolkit_lib/pose_matching.py``, ``bop_toolkit_lib/score.py``):

* Estimates: only those whose (scene, image, object) is a target; per target the ``inst_count``
  highest-scored ones (``n_top = -1``), Python's stable sort on file order breaking score ties.
* Valid GTs (``visib_gt_min = -1``): per image and target object the ``inst_count`` most visible
  instances (ties: lower gt_id first); instances of non-target objects are invalid. Only images
  with targets take part.
* Matching, per image and object: estimates by descending score (ties: file order), each takes
  among the valid, not yet matched GTs the one of lowest error strictly below the threshold (ties:
  lowest gt_id); one-to-one. Invalid GTs are never candidates.
* Correct iff ``error / diameter < th`` (MSSD, ADD, ADI; diameter in mm), ``error * (640 / width)
  < th`` (MSPD; px, width of the image in px), ``error < th`` (VSD, one error per tau).
* Recall = matched valid GTs / valid GTs (0 when there are none), pooled over the dataset.
  AR_VSD = mean over the 10 taus x 10 thresholds, AR_MSSD / AR_MSPD over 10 thresholds,
  AR = mean of the three.

ADD(-S) (ADD for asymmetric objects, ADI = ADD-S for symmetric ones) uses the same matching with
a threshold of 0.1 x diameter. The AUCs follow PoseCNN's YCB-V protocol (see :func:`vocap_auc`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from dltpose.bop.results import PoseEstimate
from dltpose.bop.scene_gt import GtInfo, GtPose
from dltpose.bop.targets import Target

# Thresholds exactly as eval_bop19_pose.py builds them (np.arange, passed on via str() -> float(),
# which round-trips), e.g. the third one is 0.15000000000000002.
VSD_TAUS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))  # unitless (x diameter)
VSD_THS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))   # unitless
MSSD_THS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))  # fraction of diameter
MSPD_THS: tuple[float, ...] = tuple(float(x) for x in np.arange(5, 51, 5))          # px at width 640
ADD_TH = 0.1             # fraction of diameter
MSPD_REF_WIDTH = 640.0   # px
TARGET_MIN_VISIB = 0.1   # visib_fract of an instance that makes it a target (enumerate_test_targets.py)
BOP19_VISIB_GT_MIN = -1.0  # eval_bop19_pose.py: the inst_count most visible GTs are valid
AUC_MAX_M = 0.1          # PoseCNN's AUC upper limit, m


@dataclass
class GtEntry:
    """One ground-truth instance ``gt_id`` (index in scene_gt's list) of an image that has targets.

    ``valid``: the instance counts as a target (see :func:`gt_entries`)."""
    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    valid: bool


@dataclass
class EstimateErrors:
    """Errors of one kept estimate w.r.t. the G GT instances of its object in its image.

    ``est_id``: index in the results list (breaks score ties: lower first). ``gt_ids`` (G,) int,
    ascending. ``vsd`` (G, n_tau) unitless in [0, 1]; ``mssd``, ``add``, ``adi`` (G,) mm;
    ``mspd`` (G,) px at the image's own resolution. Errors may be inf (never correct)."""
    scene_id: int
    im_id: int
    obj_id: int
    est_id: int
    score: float
    gt_ids: np.ndarray
    vsd: np.ndarray
    mssd: np.ndarray
    mspd: np.ndarray
    add: np.ndarray
    adi: np.ndarray


# --------------------------------------------------------------------------------------------
# Targets, estimates and GT validity.

def targets_from_gt(scene_gt: Mapping[int, Mapping[int, Sequence[GtPose]]],
                    scene_gt_info: Mapping[int, Mapping[int, Sequence[GtInfo]]],
                    min_visib: float = TARGET_MIN_VISIB) -> list[Target]:
    """Targets of a split without ``test_targets_bop19.json``, as enumerate_test_targets.py makes them.

    ``scene_gt`` / ``scene_gt_info``: ``{scene_id: {im_id: [instance, ...]}}``. Per image, every
    object with at least one instance of ``visib_fract >= min_visib`` is a target and
    ``inst_count`` is the number of such instances. Order: scenes and images ascending, objects in
    the order of their first such instance."""
    out: list[Target] = []
    for scene_id in sorted(scene_gt):
        infos_scene = scene_gt_info[scene_id]
        for im_id in sorted(scene_gt[scene_id]):
            poses, infos = scene_gt[scene_id][im_id], infos_scene[im_id]
            _check_same_length(scene_id, im_id, poses, infos)
            counts: dict[int, int] = {}
            for pose, info in zip(poses, infos):
                if info.visib_fract >= min_visib:
                    counts[int(pose.obj_id)] = counts.get(int(pose.obj_id), 0) + 1
            out.extend(Target(int(scene_id), int(im_id), obj_id, n) for obj_id, n in counts.items())
    return out


def _target_index(targets: Iterable[Target]) -> dict[tuple[int, int, int], int]:
    out: dict[tuple[int, int, int], int] = {}
    for t in targets:
        key = (int(t.scene_id), int(t.im_id), int(t.obj_id))
        if key in out:
            raise ValueError(f"target scene {key[0]} image {key[1]} object {key[2]} is listed twice")
        out[key] = int(t.inst_count)
    return out


def select_estimates(estimates: Sequence[PoseEstimate], targets: Sequence[Target]) -> list[tuple[int, PoseEstimate]]:
    """The estimates BOP'19 evaluates, as ``(est_id, estimate)`` with est_id the index in ``estimates``.

    Only estimates whose (scene, image, object) is a target; of each target's estimates the
    ``inst_count`` of highest score, equal scores kept in input order (stable sort). Returned
    target by target in ``targets`` order, each by descending score."""
    inst = _target_index(targets)
    groups: dict[tuple[int, int, int], list[int]] = {}
    for i, e in enumerate(estimates):
        key = (int(e.scene_id), int(e.im_id), int(e.obj_id))
        if key in inst:
            groups.setdefault(key, []).append(i)
    out: list[tuple[int, PoseEstimate]] = []
    for t in targets:
        idx = groups.get((int(t.scene_id), int(t.im_id), int(t.obj_id)), [])
        idx = sorted(idx, key=lambda i: float(estimates[i].score), reverse=True)[:int(t.inst_count)]
        out.extend((i, estimates[i]) for i in idx)
    return out


def gt_entries(scene_gt: Mapping[int, Mapping[int, Sequence[GtPose]]],
               scene_gt_info: Mapping[int, Mapping[int, Sequence[GtInfo]]],
               targets: Sequence[Target], visib_gt_min: float = BOP19_VISIB_GT_MIN) -> list[GtEntry]:
    """One :class:`GtEntry` per GT instance of every image that has targets (others take no part).

    ``visib_gt_min < 0`` (BOP'19's setting): per image and target object, the ``inst_count``
    instances of highest ``visib_fract`` are valid (equal visibility: lower gt_id first).
    ``visib_gt_min >= 0``: an instance is valid iff its object is a target of the image and
    ``visib_fract >= visib_gt_min``. Both agree when inst_count counts the instances with
    ``visib_fract >= visib_gt_min`` (targets from :func:`targets_from_gt`). Instances of non-target
    objects are never valid. Order: scene, image, gt_id ascending."""
    per_image: dict[tuple[int, int], dict[int, int]] = {}
    for (scene_id, im_id, obj_id), n in _target_index(targets).items():
        per_image.setdefault((scene_id, im_id), {})[obj_id] = n
    out: list[GtEntry] = []
    for scene_id, im_id in sorted(per_image):
        try:
            poses, infos = scene_gt[scene_id][im_id], scene_gt_info[scene_id][im_id]
        except KeyError:
            raise ValueError(f"targets name scene {scene_id} image {im_id}, which has no ground truth") from None
        _check_same_length(scene_id, im_id, poses, infos)
        im_targets = per_image[(scene_id, im_id)]
        if visib_gt_min >= 0:
            valid = [int(p.obj_id) in im_targets and info.visib_fract >= visib_gt_min
                     for p, info in zip(poses, infos)]
        else:
            valid = [False] * len(poses)
            left = dict(im_targets)
            for g in sorted(range(len(poses)), key=lambda g: infos[g].visib_fract, reverse=True):
                o = int(poses[g].obj_id)
                if left.get(o, 0) > 0:
                    valid[g] = True
                    left[o] -= 1
        out.extend(GtEntry(scene_id, im_id, g, int(p.obj_id), bool(v)) for g, (p, v) in enumerate(zip(poses, valid)))
    return out


def _check_same_length(scene_id: int, im_id: int, poses: Sequence, infos: Sequence) -> None:
    if len(poses) != len(infos):
        raise ValueError(f"scene {scene_id} image {im_id}: scene_gt has {len(poses)} instances "
                         f"but scene_gt_info {len(infos)}")


# --------------------------------------------------------------------------------------------
# Matching and AUC.

def greedy_match(errors: np.ndarray, threshold: float, allowed: np.ndarray | None = None) -> np.ndarray:
    """BOP's greedy one-to-one matching of one image and object.

    ``errors`` (E, G): rows are estimates in matching order (descending score), columns GTs in
    gt_id order; ``allowed`` (G,) bool: GTs that may be matched (None: all). Each estimate in
    turn takes the allowed, unmatched GT of lowest error with ``error < threshold`` (the first
    such GT on equal errors). Returns (E,) int: the matched column per estimate, -1 for none.
    NaN and inf errors never match; ``threshold=inf`` matches on lowest finite error."""
    err = np.asarray(errors, dtype=np.float64)
    if err.ndim != 2:
        raise ValueError(f"errors must be (E, G), got shape {err.shape}")
    n_gt = err.shape[1]
    ok = [True] * n_gt if allowed is None else [bool(a) for a in np.asarray(allowed).reshape(n_gt)]
    return np.array(_match_rows(err.tolist(), ok, float(threshold)), dtype=np.int64).reshape(err.shape[0])


def _match_rows(rows: list[list[float]], ok: list[bool], threshold: float) -> list[int]:
    """:func:`greedy_match` on Python lists: ``rows`` E lists of G errors, ``ok`` G flags."""
    taken = [False] * len(ok)
    out = []
    for row in rows:
        best, best_j = threshold, -1
        for j, x in enumerate(row):
            if ok[j] and not taken[j] and x < best:
                best, best_j = x, j
        if best_j >= 0:
            taken[best_j] = True
        out.append(best_j)
    return out


def vocap_auc(errors_m: Sequence[float] | np.ndarray, max_m: float = AUC_MAX_M) -> float:
    """Area under the accuracy-threshold curve, PoseCNN's ``VOCap`` (YCB-V ADD-S / ADD(-S) AUC).

    ``errors_m`` (n,): one error per target instance in m, inf for a missed one (n counts every
    target). Errors > ``max_m`` count as missed; with d_1 <= ... <= d_k the remaining ones and
    acc_j = j / n: mrec = [0, d_1..d_k, max_m], mpre = [0, acc_1..acc_k, acc_k] (made
    non-decreasing), AUC = sum over i with mrec[i] != mrec[i-1] of (mrec[i] - mrec[i-1]) * mpre[i],
    divided by max_m (x10 for 0.1 m). In [0, 1]; 0 without any error <= max_m."""
    D = np.asarray(errors_m, dtype=np.float64).reshape(-1)
    n = D.size
    D = D.copy()
    D[~(D <= max_m)] = np.inf          # > max_m and NaN
    d = np.sort(D[np.isfinite(D)])
    if n == 0 or d.size == 0:
        return 0.0
    acc = np.arange(1, d.size + 1, dtype=np.float64) / n
    mrec = np.concatenate(([0.0], d, [max_m]))
    mpre = np.maximum.accumulate(np.concatenate(([0.0], acc, [acc[-1]])))
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) * (1.0 / max_m))


# --------------------------------------------------------------------------------------------
# Scores.

@dataclass
class _Group:
    """The estimates of one image and object, in matching order, errors normalised for thresholds."""
    obj_id: int
    gt_keys: list[tuple[int, int, int]]  # (scene, im, gt_id) per column
    allowed: np.ndarray                  # (G,) bool, valid GTs
    vsd: np.ndarray                      # (E, G, n_tau)
    mssd: np.ndarray                     # (E, G) fraction of diameter
    mspd: np.ndarray                     # (E, G) px at width 640
    add_s: np.ndarray                    # (E, G) ADI, fraction of diameter
    add_or_s: np.ndarray                 # (E, G) ADD or ADI by symmetry, fraction of diameter
    add_s_m: np.ndarray                  # (E, G) ADI, m
    add_or_s_m: np.ndarray               # (E, G) ADD or ADI, m


def _width(image_width_px: int | Mapping[tuple[int, int], int], scene_id: int, im_id: int) -> float:
    if isinstance(image_width_px, Mapping):
        try:
            return float(image_width_px[(scene_id, im_id)])
        except KeyError:
            raise ValueError(f"no image width given for scene {scene_id} image {im_id}") from None
    return float(image_width_px)


def _groups(gts: Sequence[GtEntry], ests: Sequence[EstimateErrors], diameters_mm: Mapping[int, float],
            image_width_px: int | Mapping[tuple[int, int], int], symmetric: set[int], n_tau: int) -> list[_Group]:
    gt_by_key = {(g.scene_id, g.im_id, g.gt_id): g for g in gts}
    by_io: dict[tuple[int, int, int], list[EstimateErrors]] = {}
    for e in ests:
        by_io.setdefault((int(e.scene_id), int(e.im_id), int(e.obj_id)), []).append(e)
    out = []
    for (scene_id, im_id, obj_id), es in sorted(by_io.items()):
        es = sorted(es, key=lambda e: (-float(e.score), int(e.est_id)))
        gt_ids = [int(x) for x in np.asarray(es[0].gt_ids).reshape(-1)]
        keys = [(scene_id, im_id, g) for g in gt_ids]
        for e in es:
            if [int(x) for x in np.asarray(e.gt_ids).reshape(-1)] != gt_ids:
                raise ValueError(f"scene {scene_id} image {im_id} object {obj_id}: estimates disagree on the GT ids")
        for k in keys:
            g = gt_by_key.get(k)
            if g is None:
                raise ValueError(f"estimate of scene {scene_id} image {im_id} object {obj_id} refers to GT {k[2]}, "
                                 "which has no GtEntry (is the image a target?)")
            if g.obj_id != obj_id:
                raise ValueError(f"scene {scene_id} image {im_id}: GT {k[2]} is object {g.obj_id}, not {obj_id}")
        try:
            diam = float(diameters_mm[obj_id])
        except KeyError:
            raise ValueError(f"no diameter given for object {obj_id}") from None
        factor = MSPD_REF_WIDTH / _width(image_width_px, scene_id, im_id)
        G = len(gt_ids)

        def stack(name: str, shape: tuple[int, ...]) -> np.ndarray:
            rows = []
            for e in es:
                a = np.asarray(getattr(e, name), dtype=np.float64)
                if a.shape != shape:
                    raise ValueError(f"estimate {e.est_id}: '{name}' has shape {a.shape}, expected {shape}")
                rows.append(a)
            return np.stack(rows) if rows else np.zeros((0,) + shape)

        vsd = stack("vsd", (G, n_tau))
        mssd, mspd, add, adi = (stack(n, (G,)) for n in ("mssd", "mspd", "add", "adi"))
        add_or_s = adi if obj_id in symmetric else add
        out.append(_Group(
            obj_id=obj_id, gt_keys=keys,
            allowed=np.array([gt_by_key[k].valid for k in keys], dtype=bool),
            vsd=vsd,
            mssd=mssd / diam,          # eval_calc_scores: e / diameter, then e < th
            mspd=factor * mspd,        # eval_calc_scores: (640 / width) * e, then e < th
            add_s=adi / diam, add_or_s=add_or_s / diam,
            add_s_m=adi / 1000.0, add_or_s_m=add_or_s / 1000.0,
        ))
    return out


def _tp_per_object(groups: list[_Group], errors_of, thresholds: Sequence[float]) -> list[dict[int, int]]:
    """Matched valid GTs per object at each threshold; ``errors_of(group)`` gives the (E, G) errors."""
    tps: list[dict[int, int]] = [{} for _ in thresholds]
    for grp in groups:
        rows, ok = errors_of(grp).tolist(), grp.allowed.tolist()
        for tp, th in zip(tps, thresholds):
            n = sum(j >= 0 for j in _match_rows(rows, ok, th))
            tp[grp.obj_id] = tp.get(grp.obj_id, 0) + n
    return tps


def _recall(tp: int, n: int) -> float:
    return tp / float(n) if n > 0 else 0.0


def _matched_errors(groups: list[_Group], attr: str) -> dict[tuple[int, int, int], float]:
    """Errors (m) of the estimate matched to each valid GT without a threshold (lowest-error greedy)."""
    out: dict[tuple[int, int, int], float] = {}
    for grp in groups:
        err = getattr(grp, attr)
        m = greedy_match(err, np.inf, grp.allowed)
        for e, j in enumerate(m):
            if j >= 0:
                out[grp.gt_keys[j]] = float(err[e, j])
    return out


def score_all(gts: Sequence[GtEntry], ests: Sequence[EstimateErrors], diameters_mm: Mapping[int, float],
              image_width_px: int | Mapping[tuple[int, int], int], symmetric_obj_ids: Iterable[int] = (),
              *, vsd_taus: Sequence[float] = VSD_TAUS, vsd_ths: Sequence[float] = VSD_THS,
              mssd_ths: Sequence[float] = MSSD_THS, mspd_ths: Sequence[float] = MSPD_THS,
              add_th: float = ADD_TH, auc_max_m: float = AUC_MAX_M) -> dict:
    """All scores, as a JSON-ready dict.

    ``gts``: every GT instance of the images with targets; ``ests``: the kept estimates (errors
    as in :class:`EstimateErrors`, VSD columns in ``vsd_taus`` order); ``diameters_mm``
    {obj_id: mm}; ``image_width_px``: one width or {(scene_id, im_id): width} in px;
    ``symmetric_obj_ids``: objects scored with ADD-S (ADI) in ADD(-S).

    Keys: ``AR``, ``AR_VSD``, ``AR_MSSD``, ``AR_MSPD``; ``ADD(-S)`` and ``ADD-S`` (recall at
    ``add_th`` x diameter); ``AUC_ADD-S`` and ``AUC_ADD(-S)`` pooled over all target instances,
    ``AUC_ADD-S_mean_obj`` and ``AUC_ADD(-S)_mean_obj`` the mean of the per-object AUCs;
    ``recalls`` {"vsd": [tau][th], "mssd": [th], "mspd": [th]} (the threshold sweep);
    ``thresholds`` (the values of the sweep); ``n_targets`` (valid GTs), ``n_estimates``;
    ``per_object`` {str(obj_id): the same keys without ``per_object``, the AUCs per object},
    for the objects with targets."""
    symmetric = {int(o) for o in symmetric_obj_ids}
    vsd_taus, vsd_ths = [float(x) for x in vsd_taus], [float(x) for x in vsd_ths]
    mssd_ths, mspd_ths = [float(x) for x in mssd_ths], [float(x) for x in mspd_ths]
    groups = _groups(gts, ests, diameters_mm, image_width_px, symmetric, len(vsd_taus))

    n_obj: dict[int, int] = {}
    for g in gts:
        if g.valid:
            n_obj[g.obj_id] = n_obj.get(g.obj_id, 0) + 1
    n_est_obj: dict[int, int] = {}
    for e in ests:
        n_est_obj[int(e.obj_id)] = n_est_obj.get(int(e.obj_id), 0) + 1
    objs = sorted(n_obj)
    n_all = sum(n_obj.values())

    # Matched valid GTs per object: vsd_tp[tau][th], mssd_tp[th], mspd_tp[th], add_*_tp ({obj_id: count}).
    vsd_tp = [_tp_per_object(groups, lambda grp, i=i: grp.vsd[:, :, i], vsd_ths) for i in range(len(vsd_taus))]
    mssd_tp = _tp_per_object(groups, lambda grp: grp.mssd, mssd_ths)
    mspd_tp = _tp_per_object(groups, lambda grp: grp.mspd, mspd_ths)
    add_or_s_tp = _tp_per_object(groups, lambda grp: grp.add_or_s, [add_th])[0]
    add_s_tp = _tp_per_object(groups, lambda grp: grp.add_s, [add_th])[0]
    auc_err = {"ADD-S": _matched_errors(groups, "add_s_m"), "ADD(-S)": _matched_errors(groups, "add_or_s_m")}
    valid_keys = [(g.scene_id, g.im_id, g.gt_id, g.obj_id) for g in gts if g.valid]

    def block(sel: set[int] | None) -> dict:
        """Scores over the objects in ``sel`` (None: all)."""
        def tp(d: dict[int, int]) -> int:
            return sum(v for o, v in d.items() if sel is None or o in sel)
        n = n_all if sel is None else sum(n_obj[o] for o in sel)
        r_vsd = [[_recall(tp(d), n) for d in row] for row in vsd_tp]
        r_mssd = [_recall(tp(d), n) for d in mssd_tp]
        r_mspd = [_recall(tp(d), n) for d in mspd_tp]
        # eval_bop19_pose.py: np.mean of the recalls listed tau by tau, then of the three.
        ar_vsd = float(np.mean([r for row in r_vsd for r in row]))
        ar_mssd, ar_mspd = float(np.mean(r_mssd)), float(np.mean(r_mspd))
        out = {"AR": float(np.mean([ar_vsd, ar_mssd, ar_mspd])), "AR_VSD": ar_vsd, "AR_MSSD": ar_mssd,
               "AR_MSPD": ar_mspd, "ADD(-S)": _recall(tp(add_or_s_tp), n), "ADD-S": _recall(tp(add_s_tp), n)}
        for name, errs in auc_err.items():
            e = [errs.get(k[:3], np.inf) for k in valid_keys if sel is None or k[3] in sel]
            out[f"AUC_{name}"] = vocap_auc(e, auc_max_m)
        out["recalls"] = {"vsd": r_vsd, "mssd": r_mssd, "mspd": r_mspd}
        out["n_targets"] = int(n)
        out["n_estimates"] = int(sum(v for o, v in n_est_obj.items() if sel is None or o in sel))
        return out

    scores = block(None)
    per_object = {str(o): block({o}) for o in objs}
    for name in ("ADD-S", "ADD(-S)"):
        per = [p[f"AUC_{name}"] for p in per_object.values()]
        scores[f"AUC_{name}_mean_obj"] = float(np.mean(per)) if per else 0.0
    scores["thresholds"] = {"vsd_tau": vsd_taus, "vsd": vsd_ths, "mssd_fraction_of_diameter": mssd_ths,
                            "mspd_px_at_width_640": mspd_ths, "add_fraction_of_diameter": float(add_th),
                            "auc_max_m": float(auc_max_m)}
    scores["per_object"] = per_object
    return scores


# --------------------------------------------------------------------------------------------
# Table.

_COLUMNS = [("AR", "AR"), ("AR_VSD", "AR_VSD"), ("AR_MSSD", "AR_MSSD"), ("AR_MSPD", "AR_MSPD"),
            ("ADD(-S)", "ADD(-S)"), ("AUC ADD-S", "AUC_ADD-S"), ("AUC ADD(-S)", "AUC_ADD(-S)")]


def format_table(scores: Mapping) -> str:
    """A fixed-width table of :func:`score_all`'s result: one row per object, then ``all``.

    Scores are fractions in [0, 1] with 3 decimals. The ``all`` row pools every target instance
    (BOP's recall; the AUC over all instances); the mean of the per-object AUCs follows below."""
    widths = [6] + [max(len(h), 7) for h, _ in _COLUMNS] + [7]
    head = ["obj"] + [h for h, _ in _COLUMNS] + ["targets"]

    def row(label: str, s: Mapping) -> str:
        cells = [label] + [f"{float(s[k]):.3f}" for _, k in _COLUMNS] + [str(int(s["n_targets"]))]
        return "  ".join(c.rjust(w) for c, w in zip(cells, widths))

    lines = ["  ".join(c.rjust(w) for c, w in zip(head, widths))]
    lines.append("-" * len(lines[0]))
    for obj, s in sorted(scores.get("per_object", {}).items(), key=lambda kv: int(kv[0])):
        lines.append(row(str(obj), s))
    lines.append("-" * len(lines[0]))
    lines.append(row("all", scores))
    if "AUC_ADD-S_mean_obj" in scores:
        lines.append(f"mean over objects: AUC ADD-S {scores['AUC_ADD-S_mean_obj']:.3f}, "
                     f"AUC ADD(-S) {scores['AUC_ADD(-S)_mean_obj']:.3f}; estimates {int(scores['n_estimates'])}")
    return "\n".join(lines)
