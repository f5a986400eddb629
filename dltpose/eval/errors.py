"""BOP pose errors, computed as the official BOP toolkit (``bop_toolkit_lib``) computes them.

Units and frames: model points in mm (model frame); poses (R (3, 3), t (3,) mm) map model ->
camera, ``x_cam = R x + t`` (OpenCV camera: x right, y down, z forward); K (3, 3) in px. The
estimate is (R_e, t_e), the ground truth (R_g, t_g). A symmetry transform S (4, 4), t in mm, maps
the model onto itself: the ground truth in pose (R_g S_R, R_g S_t + t_g) looks the same.

* MSSD (mm) = min over S of max over points x of ||(R_e x + t_e) - (R_g (S_R x + S_t) + t_g)||.
* MSPD (px) = the same with the distance of the projections ``K p / p_z`` of both points.
* ADD (mm) = mean over x of ||(R_e x + t_e) - (R_g x + t_g)||; ADI (mm) = mean over the
  ground-truth points of the distance to the nearest estimated point.
* VSD (BOP'19 variant, dimensionless): see :func:`vsd`. Rendering is split off so that one model
  depth image per pose serves every tau and every ground truth.

Toolkit shortcuts that change scores (scripts/eval_calc_errors.py), reproduced by the ``*_bop``
functions: ADD, ADI (and AD) and MSSD are ``inf`` when ``||t_e - t_g|| >= diameter`` (the
bounding spheres do not overlap); VSD is 1 for every tau, without rendering, when the projections
of the bounding spheres (radius = diameter / 2) do not overlap (:func:`sphere_projections_overlap`;
CUS uses it too). MSPD has no shortcut: :func:`mspd` is what the toolkit scores.

The score thresholds and the per-dataset VSD delta are the toolkit's constants below
(scripts/eval_bop19_pose.py). They are built with the same ``np.arange`` calls, so a threshold
like 0.15000000000000002 equals the toolkit's to the bit (it matters where an error equals it).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from dltpose.eval.depth_render import BOP_PIXEL_OFFSET

if TYPE_CHECKING:
    from dltpose.bop.models_info import ModelInfo
    from dltpose.eval.depth_render import DepthRenderer

#: Largest step of the discretised continuous symmetries, as a fraction of the diameter that the
#: point furthest from the axis travels (eval_bop19_pose.py ``max_sym_disc_step``).
MAX_SYM_DISC_STEP = 0.01
#: VSD misalignment tolerances tau (fractions of the diameter: BOP'19 normalises by it).
VSD_TAUS = np.arange(0.05, 0.51, 0.05)
VSD_NORMALIZED_BY_DIAMETER = True
#: Correctness thresholds: VSD error, MSSD / diameter, MSPD * 640 / image width (px).
CORRECT_TH_VSD = np.arange(0.05, 0.51, 0.05)
CORRECT_TH_MSSD = np.arange(0.05, 0.51, 0.05)
CORRECT_TH_MSPD = np.arange(5, 51, 5)
#: Minimum visible fraction of a ground truth that is a target (test_targets_bop19.json).
VISIB_GT_MIN = 0.1
#: VSD visibility tolerance delta (mm) per dataset; every dataset not listed uses 15 mm.
VSD_DELTAS_MM = {"hb": 15.0, "icbin": 15.0, "icmi": 15.0, "itodd": 5.0, "lm": 15.0, "lmo": 15.0,
                 "ruapc": 15.0, "tless": 15.0, "tudl": 15.0, "tyol": 15.0, "ycbv": 15.0, "hope": 15.0}
VSD_DELTA_DEFAULT_MM = 15.0

_BOUND_POINTS = 64       # model points of the lower bounds in _min_max_dist
_CHUNK_POINTS = 1 << 20   # symmetries x points evaluated at once in mssd/mspd (~25 MB a temporary)


def vsd_delta_mm(dataset: str) -> float:
    """VSD delta (mm) of a BOP dataset name (``"itodd"`` -> 5, every other -> 15)."""
    return VSD_DELTAS_MM.get(str(dataset).lower(), VSD_DELTA_DEFAULT_MM)


# --------------------------------------------------------------------------- symmetries


def _rotations_about(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(k, 3, 3) rotations by ``angles`` (k,) rad about the unit ``axis`` (3,) (Rodrigues)."""
    c, s = np.cos(angles)[:, None, None], np.sin(angles)[:, None, None]
    a = axis
    cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return c * np.eye(3) + (1.0 - c) * np.outer(a, a) + s * cross


def _symmetry_fields(info: Any) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """Discrete (4, 4) transforms and continuous (axis, offset_mm) pairs of a ModelInfo or of a
    raw models_info.json entry (a mapping)."""
    if info is None:
        return [], []
    if isinstance(info, Mapping):
        disc = [np.asarray(T, dtype=np.float64).reshape(4, 4) for T in info.get("symmetries_discrete", [])]
        cont = [(np.asarray(s["axis"], np.float64), np.asarray(s["offset"], np.float64))
                for s in info.get("symmetries_continuous", [])]
        return disc, cont
    disc = [np.asarray(T, dtype=np.float64).reshape(4, 4) for T in info.symmetries_discrete]
    cont = [(np.asarray(s.axis, np.float64), np.asarray(s.offset_mm, np.float64)) for s in info.symmetries_continuous]
    return disc, cont


def symmetry_transforms(info: ModelInfo | Mapping | None, max_sym_disc_step: float = MAX_SYM_DISC_STEP, *,
                        skip_zero_step: bool = False) -> np.ndarray:
    """The symmetry transforms (S, 4, 4) (t in mm) that BOP scores MSSD and MSPD with, in the
    toolkit's order (``bop_toolkit_lib.misc.get_symmetry_transformations``).

    Discrete list: the identity, then each ``symmetries_discrete`` entry. Each continuous symmetry
    (axis, normalised here as the toolkit's rotation_matrix does; offset = a point on the axis)
    becomes n = ceil(pi / max_sym_disc_step) rotations (315 for 0.01) by i * 2 pi / n about the
    axis through the offset, i = 0 ... n - 1: R = rotation, t = offset - R offset. Without a
    continuous symmetry the result is the discrete list. With one, it is every combination
    R = Rc Rd, t = Rc td + tc, discrete-major (identity first), continuous steps of all
    continuous symmetries concatenated: (1 + D) * n * C transforms; the first is the identity
    (the i = 0 step of the identity), and with C > 1 the identity recurs.

    ``skip_zero_step=True`` starts at i = 1, as the toolkit did before its pull request #70
    ("Fix missing identity in get_symmetry_transformations", 2023): then, with a continuous
    symmetry, the identity is NOT in the list and a perfect estimate scores MSSD > 0. Use it
    only to reproduce scores computed with an older toolkit.
    """
    disc, cont = _symmetry_fields(info)
    disc = [np.eye(4)] + disc
    if not cont:
        return np.stack(disc)
    n = int(math.ceil(math.pi / max_sym_disc_step))
    step = 2.0 * math.pi / n
    conts = []
    for axis, offset in cont:
        axis = axis / np.linalg.norm(axis)
        Rc = _rotations_about(axis, np.arange(1 if skip_zero_step else 0, n) * step)
        C = np.tile(np.eye(4), (len(Rc), 1, 1))
        C[:, :3, :3] = Rc
        C[:, :3, 3] = offset - Rc @ offset
        conts.append(C)
    C = np.concatenate(conts)                                 # (m, 4, 4)
    D = np.stack(disc)                                        # (d, 4, 4)
    return (C[None, :, :, :] @ D[:, None, :, :]).reshape(-1, 4, 4)


def _as_syms(syms: np.ndarray | Sequence[np.ndarray] | None) -> np.ndarray:
    if syms is None:
        return np.eye(4)[None]
    S = np.asarray(syms, dtype=np.float64)
    if S.ndim == 2:
        S = S[None]
    if S.ndim != 3 or S.shape[1:] != (4, 4) or len(S) == 0:
        raise ValueError(f"symmetries must be (S, 4, 4) with S >= 1, got {S.shape}")
    return S


# --------------------------------------------------------------------------- point errors


def _rt(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(R, dtype=np.float64).reshape(3, 3), np.asarray(t, dtype=np.float64).reshape(3)


def _points(pts: np.ndarray) -> np.ndarray:
    p = np.asarray(pts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"points must be (N, 3) with N >= 1, got {p.shape}")
    return p


def _apply(pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(s, N, 3) points ``pts`` (N, 3) under each of the s poses R (s, 3, 3), t (s, 3). The
    estimate goes through here too, so that an estimate equal to a ground truth pose gives
    exactly 0 (the same arithmetic on both sides)."""
    return pts @ R.transpose(0, 2, 1) + t[:, None, :]


def transform_points(R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) mm of model points ``pts`` (N, 3) mm in pose (R, t)."""
    R, t = _rt(R, t)
    return _apply(_points(pts), R[None], t[None])[0]


def project_points(K: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) of camera-frame points (..., 3): ``K p`` divided by its z."""
    uvw = np.asarray(pts_cam, dtype=np.float64) @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def _gt_poses(R_g: np.ndarray, t_g: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth composed with each symmetry: R_g S_R (S, 3, 3), R_g S_t + t_g (S, 3)."""
    return R_g @ S[:, :3, :3], S[:, :3, 3] @ R_g.T + t_g


def _sq_max_dist(est: np.ndarray, pts: np.ndarray, R_s: np.ndarray, t_s: np.ndarray,
                 K: np.ndarray | None) -> np.ndarray:
    """(s,) max over points of the squared distance between ``est`` (N, d) and ``pts`` (N, 3)
    under each pose s (3D if K is None, else their projections), in chunks of bounded size."""
    chunk = max(1, _CHUNK_POINTS // len(pts))
    out = np.empty(len(R_s))
    for i in range(0, len(R_s), chunk):
        q = _apply(pts, R_s[i:i + chunk], t_s[i:i + chunk])
        if K is not None:
            q = project_points(K, q)
        diff = q - est[None]
        out[i:i + chunk] = np.einsum("snk,snk->sn", diff, diff).max(axis=1)
    return out


def _bound_points(pts: np.ndarray) -> np.ndarray:
    """Indices of a few model points for the lower bounds of :func:`_min_max_dist`: the ones
    farthest from the centroid (where rotation errors peak) and an even spread of the rest."""
    n = len(pts)
    d = np.einsum("nk,nk->n", pts - pts.mean(axis=0), pts - pts.mean(axis=0))
    far = np.argsort(-d, kind="stable")[:_BOUND_POINTS // 2]
    spread = np.arange(0, n, max(1, n // (_BOUND_POINTS // 2)))
    return np.unique(np.concatenate([far, spread]))


def _min_max_dist(est: np.ndarray, pts: np.ndarray, R_s: np.ndarray, t_s: np.ndarray,
                  K: np.ndarray | None, stop_above: float | None = None) -> float:
    """min over poses s of max over points of the distance between ``est`` (N, d) and the points
    under pose s (3D if K is None, else their projections).

    Exact branch and bound: the max over a subset of the points is a lower bound of the max over
    all, so the poses are visited by increasing bound, in growing batches, and the search stops
    once the next bound is no smaller than the best exact value found. With hundreds of
    symmetries (a discretised continuous one) a handful get the full evaluation.
    ``stop_above``: if every bound is at least this distance, return inf at once (the caller
    only needs to know that the error exceeds every threshold of correctness)."""
    if len(R_s) <= 2 or len(pts) <= 2 * _BOUND_POINTS:
        return math.sqrt(float(_sq_max_dist(est, pts, R_s, t_s, K).min()))
    idx = _bound_points(pts)
    bound = _sq_max_dist(est[idx], pts[idx], R_s, t_s, K)
    if stop_above is not None and float(bound.min()) >= stop_above ** 2:
        return math.inf
    order = np.argsort(bound, kind="stable")
    best, i, step = np.inf, 0, 4
    while i < len(order):
        sel = order[i:i + step]
        sel = sel[bound[sel] < best]
        if len(sel) == 0:
            break
        best = min(best, float(_sq_max_dist(est, pts, R_s[sel], t_s[sel], K).min()))
        i, step = i + step, step * 2
    return math.sqrt(best)


def mssd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray,
         syms: np.ndarray | Sequence[np.ndarray] | None = None, stop_above: float | None = None) -> float:
    """Maximum Symmetry-aware Surface Distance (mm) over model points ``pts`` (N, 3) mm, with
    symmetries ``syms`` (S, 4, 4) from :func:`symmetry_transforms` (None: the identity only).
    ``stop_above`` (mm): may return inf instead of an error known to be at least this large."""
    R_e, t_e = _rt(R_e, t_e)
    R_g, t_g = _rt(R_g, t_g)
    pts = _points(pts)
    est = _apply(pts, R_e[None], t_e[None])[0]
    return _min_max_dist(est, pts, *_gt_poses(R_g, t_g, _as_syms(syms)), None, stop_above)


def mspd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, K: np.ndarray, pts: np.ndarray,
         syms: np.ndarray | Sequence[np.ndarray] | None = None, stop_above: float | None = None) -> float:
    """Maximum Symmetry-aware Projection Distance (px): as :func:`mssd` with the 2D distance of
    the projections under K (3, 3). Argument order as the toolkit's (K before pts).
    ``stop_above`` (px): may return inf instead of an error known to be at least this large."""
    R_e, t_e = _rt(R_e, t_e)
    R_g, t_g = _rt(R_g, t_g)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    pts = _points(pts)
    est = project_points(K, _apply(pts, R_e[None], t_e[None])[0])
    return _min_max_dist(est, pts, *_gt_poses(R_g, t_g, _as_syms(syms)), K, stop_above)


def add(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray) -> float:
    """ADD (mm): mean over model points ``pts`` (N, 3) mm of the distance between each point in
    the estimated and in the ground-truth pose."""
    d = transform_points(R_e, t_e, pts) - transform_points(R_g, t_g, pts)
    return float(np.sqrt(np.einsum("nk,nk->n", d, d)).mean())


def adi_tree(tree, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray) -> float:
    """:func:`adi` with the KD-tree of the estimate's camera-frame points built once by the
    caller (``scipy.spatial.cKDTree(transform_points(R_e, t_e, pts))``) for all its GT pairs."""
    dist, _ = tree.query(transform_points(R_g, t_g, pts), k=1)
    return float(np.mean(dist))


def adi(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray) -> float:
    """ADI (mm), a.k.a. ADD-S: mean over the points in the ground-truth pose of the distance to
    the nearest point in the estimated pose (the toolkit builds the k-d tree on the estimate)."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(transform_points(R_e, t_e, pts)).query(transform_points(R_g, t_g, pts), k=1)
    return float(np.mean(dist))


# --------------------------------------------------------------------------- shortcuts


def spheres_overlap(diameter_mm: float, t_e: np.ndarray, t_g: np.ndarray) -> bool:
    """Whether the model's bounding spheres in the two poses overlap, as the toolkit decides it:
    ``||t_e - t_g|| < diameter`` (it uses the translations as the sphere centres)."""
    d = np.asarray(t_e, np.float64).reshape(3) - np.asarray(t_g, np.float64).reshape(3)
    return bool(np.linalg.norm(d) < diameter_mm)


def sphere_projections_overlap(radius_mm: float, t1: np.ndarray, t2: np.ndarray) -> bool:
    """Whether the (approximate) image projections of two spheres of ``radius_mm`` centred at
    camera points ``t1``, ``t2`` (3,) mm overlap: with the centres projected to the normalised
    image plane (x / z, y / z), their distance < radius (1 / z1 + 1 / z2). False if a z is 0."""
    p1, p2 = np.asarray(t1, np.float64).reshape(3), np.asarray(t2, np.float64).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    dist = np.linalg.norm((p1 / p1[2])[:2] - (p2 / p2[2])[:2])
    return bool(dist < radius_mm * (1.0 / p1[2] + 1.0 / p2[2]))


def mssd_bop(R_e, t_e, R_g, t_g, pts, syms, diameter_mm: float, stop_above: float | None = None) -> float:
    """:func:`mssd` as eval_calc_errors scores it: ``inf`` when the bounding spheres do not
    overlap (:func:`spheres_overlap`)."""
    if not spheres_overlap(diameter_mm, t_e, t_g):
        return math.inf
    return mssd(R_e, t_e, R_g, t_g, pts, syms, stop_above)


def add_bop(R_e, t_e, R_g, t_g, pts, diameter_mm: float) -> float:
    """:func:`add` with the toolkit's ``inf`` shortcut (see :func:`mssd_bop`)."""
    return add(R_e, t_e, R_g, t_g, pts) if spheres_overlap(diameter_mm, t_e, t_g) else math.inf


def adi_bop(R_e, t_e, R_g, t_g, pts, diameter_mm: float) -> float:
    """:func:`adi` with the toolkit's ``inf`` shortcut (see :func:`mssd_bop`)."""
    return adi(R_e, t_e, R_g, t_g, pts) if spheres_overlap(diameter_mm, t_e, t_g) else math.inf


# --------------------------------------------------------------------------- VSD


def depth_to_dist(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Distance image (H, W) float64 mm from a depth image (H, W) mm (camera z; 0 = no depth):
    the distance from the camera centre to the point (X, Y, z) seen at pixel (row v, column u),
    X = z (u - cx) / fx, Y = z (v - cy) / fy, with pixel coordinates u, v the integer column and
    row (K's skew is ignored). 0 stays 0. Same arithmetic, in the same order, as the toolkit's
    ``misc.depth_im_to_dist_im_fast``: ((u - cx) / fx) * z, in float64."""
    depth = np.asarray(depth_mm)
    K = np.asarray(K, dtype=np.float64)
    h, w = depth.shape
    px = ((np.arange(w) - K[0, 2]) / np.float64(K[0, 0]))[None, :]
    py = ((np.arange(h) - K[1, 2]) / np.float64(K[1, 1]))[:, None]
    z = depth.astype(np.float64)
    return np.sqrt((px * z) ** 2 + (py * z) ** 2 + z ** 2)


def vsd(dist_est: np.ndarray, dist_gt: np.ndarray, dist_test: np.ndarray, delta_mm: float,
        taus: Sequence[float] | np.ndarray = VSD_TAUS, diameter_mm: float | None = None) -> np.ndarray:
    """Visible Surface Discrepancy, BOP'19 variant (step cost), one error per tau: (len(taus),).

    Inputs are distance images (H, W) mm (:func:`depth_to_dist`): of the model rendered in the
    estimated pose, in the ground-truth pose, and of the test image (0 = no measurement).
    Visibility (visibility.py, mode "bop19"; the difference taken in float32 as there):
    visible_gt = (dist_gt > 0) & ((dist_gt - dist_test <= delta) | (dist_test == 0)); visible_est
    the same from dist_est, then also where visible_gt and dist_est > 0. With inter = both,
    union = either: error(tau) = (#{inter : |dist_gt - dist_est| >= tau} + |union| - |inter|) /
    |union|, the distances divided by ``diameter_mm`` when given (BOP'19 does; taus are then
    fractions of the diameter); 1 for every tau when the union is empty."""
    taus = np.asarray(taus, dtype=np.float64).reshape(-1)
    d_est, d_gt, d_test = np.asarray(dist_est), np.asarray(dist_gt), np.asarray(dist_test)
    if not d_est.shape == d_gt.shape == d_test.shape:
        raise ValueError(f"distance images differ in shape: {d_est.shape}, {d_gt.shape}, {d_test.shape}")
    delta = np.float32(delta_mm)
    test32 = d_test.astype(np.float32)
    no_test = d_test == 0
    has_gt, has_est = d_gt > 0, d_est > 0
    visib_gt = ((d_gt.astype(np.float32) - test32 <= delta) | no_test) & has_gt
    visib_est = ((d_est.astype(np.float32) - test32 <= delta) | no_test) & has_est
    visib_est |= visib_gt & has_est
    inter = visib_gt & visib_est
    n_union = int(np.count_nonzero(visib_gt | visib_est))
    if n_union == 0:
        return np.ones(len(taus))
    n_inter = int(np.count_nonzero(inter))
    dists = np.abs(d_gt[inter].astype(np.float64) - d_est[inter].astype(np.float64))
    if diameter_mm is not None:
        dists /= diameter_mm
    dists.sort()
    n_bad = len(dists) - np.searchsorted(dists, taus, side="left")     # #{dists >= tau}
    return (n_bad + (n_union - n_inter)) / float(n_union)


def render_dist(renderer: DepthRenderer, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int,
                height: int) -> np.ndarray:
    """Distance image (H, W) mm of the model in pose (R, t) rendered as the toolkit renders for
    VSD: sampled at pixel centres (c + 0.5, r + 0.5) (its OpenGL renderers), converted with
    :func:`depth_to_dist` (which uses integer pixel coordinates, as the toolkit does)."""
    depth = renderer.render(R, t, K, width, height, pixel_offset=BOP_PIXEL_OFFSET)
    return depth_to_dist(depth, K)


DistImage = np.ndarray | Callable[[], np.ndarray]


def vsd_bop(t_e: np.ndarray, t_g: np.ndarray, diameter_mm: float, dist_est: DistImage, dist_gt: DistImage,
            dist_test: np.ndarray, delta_mm: float, taus: Sequence[float] | np.ndarray = VSD_TAUS) -> np.ndarray:
    """VSD errors (len(taus),) as eval_calc_errors scores one (estimate, ground truth) pair: 1 for
    every tau when the bounding-sphere projections (radius diameter / 2) of t_e and t_g (3,) mm
    do not overlap, else :func:`vsd` normalised by the diameter. ``dist_est`` / ``dist_gt`` are
    distance images (H, W) mm or zero-argument callables returning them (called only when
    needed, so a caller can render lazily and cache one image per pose, e.g. with
    :func:`render_dist`)."""
    taus = np.asarray(taus, dtype=np.float64).reshape(-1)
    if not sphere_projections_overlap(0.5 * diameter_mm, t_e, t_g):
        return np.ones(len(taus))
    d_est = dist_est() if callable(dist_est) else dist_est
    d_gt = dist_gt() if callable(dist_gt) else dist_gt
    return vsd(d_est, d_gt, dist_test, delta_mm, taus, diameter_mm if VSD_NORMALIZED_BY_DIAMETER else None)
