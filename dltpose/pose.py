"""Rigid pose from 3D-3D correspondences and its refinement against depth.

- :func:`umeyama` / :func:`umeyama_batch`: closed-form least-squares rotation and translation
  (no scale) between paired point sets, always a proper rotation.
- :func:`ransac_umeyama`: robust pose from DLT surface estimates (object frame) paired with
  depth back-projections (camera frame): minimal 3-point samples, all hypotheses scored in
  vectorised batches, the best refitted on its inliers.
- :func:`icp`: trimmed point-to-plane ICP of a model surface against the observed depth points.

Conventions (as everywhere in dltpose, see README "Units and frames"): lengths in millimetres;
a pose (R, t) maps the object (model) frame to the OpenCV camera frame,
``x_cam_mm = R @ x_obj_mm + t_mm``; point sets are (N, 3) arrays, one point a row.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

# Relative size of the second singular value of the cross-covariance below which the rotation
# is undetermined (all points on one line, or coincident).
_DEGENERATE_RTOL = 1e-9
# Hypotheses scored per chunk: the adaptive stop is checked between chunks, and a chunk's
# (chunk, N) residual matrix bounds the memory used.
_CHUNK_HYPOTHESES = 32
_CHUNK_PAIRS = 1 << 21          # N * chunk float64 values, 16 MiB


# --------------------------------------------------------------------------- Umeyama


def _as_points(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of points, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    return a


def _proper_rotation_from_svd(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R = U diag(1, 1, d) V^T maximising trace(R^T cov) over proper rotations, for a batch
    cov (..., 3, 3); also the singular values (..., 3). ``d = sign(det(U V^T))`` flips the
    weakest axis when the best orthogonal fit would be a reflection (Umeyama 1991)."""
    U, S, Vt = np.linalg.svd(cov)
    d = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0.0, -1.0, 1.0)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt, S


def umeyama_batch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transforms for a batch of paired point sets, dst ≈ R @ src + t.

    src, dst: (H, n, 3) float, the same unit (mm), paired row by row; weights: optional
    (H, n) or (n,) non-negative. Returns R (H, 3, 3) proper rotations and t (H, 3) in dst's
    unit. No input checks and no degeneracy test (a collinear set gets some proper rotation
    that fits it): this is the inner loop of :func:`ransac_umeyama`, which screens its samples.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if weights is None:
        mu_s, mu_d = src.mean(axis=1), dst.mean(axis=1)
        sc, dc = src - mu_s[:, None], dst - mu_d[:, None]
        cov = np.swapaxes(dc, 1, 2) @ sc
    else:
        w = np.broadcast_to(np.asarray(weights, dtype=np.float64), src.shape[:2])
        w = w / w.sum(axis=1, keepdims=True)
        mu_s = np.einsum("hn,hni->hi", w, src)
        mu_d = np.einsum("hn,hni->hi", w, dst)
        sc, dc = src - mu_s[:, None], dst - mu_d[:, None]
        cov = np.swapaxes(dc * w[..., None], 1, 2) @ sc
    R, _ = _proper_rotation_from_svd(cov)
    t = mu_d - np.einsum("hij,hj->hi", R, mu_s)
    return R, t


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form least-squares rigid transform (rotation + translation, no scale) with
    ``dst ≈ R @ src + t``, i.e. minimising sum_i w_i |dst_i - R src_i - t|^2.

    src, dst: (N, 3) float points paired row by row, in one unit (mm): e.g. src in the object
    frame and dst in the camera frame gives the model-to-camera pose. weights: optional (N,)
    non-negative per-point weights. Returns R (3, 3), a proper rotation (det +1) even when the
    best orthogonal fit is a reflection, and t (3,) in the points' unit.

    Raises ValueError for mismatched shapes, fewer than 3 points (with positive weight), or
    degenerate input whose rotation is undetermined (all points collinear or coincident in
    src or dst). Coplanar points are fine.
    """
    src = _as_points(src, "src")
    dst = _as_points(dst, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    if weights is None:
        n_used = len(src)
        w = np.full(len(src), 1.0 / max(len(src), 1))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(src),):
            raise ValueError(f"weights: expected shape ({len(src)},), got {w.shape}")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValueError("weights must be finite and non-negative")
        n_used = int((w > 0).sum())
        if n_used:
            w = w / w.sum()
    if n_used < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs (with positive weight), got {n_used}")
    mu_s, mu_d = w @ src, w @ dst
    sc, dc = src - mu_s, dst - mu_d
    cov = (dc * w[:, None]).T @ sc
    R, S = _proper_rotation_from_svd(cov)
    if not S[0] > 0 or S[1] <= _DEGENERATE_RTOL * S[0]:
        raise ValueError("umeyama: degenerate input, the points are collinear or coincident "
                         "(the rotation about their line is undetermined)")
    return R, mu_d - R @ mu_s


# --------------------------------------------------------------------------- RANSAC


@dataclass(frozen=True)
class RansacResult:
    """Outcome of :func:`ransac_umeyama`.

    R (3, 3), t (3,) mm: the model-to-camera pose, x_cam = R @ x_obj + t, refitted by Umeyama
    on its inliers. inliers: (N,) bool, the correspondences whose residual |cam - (R obj + t)|
    is below the threshold for this final pose. n_inliers: inliers.sum(). inlier_ratio:
    n_inliers / N. rmse_mm: root-mean-square residual over the inliers (mm). n_hypotheses:
    minimal-sample hypotheses scored (fewer than asked when the adaptive stop ended early).
    n_refits: Umeyama refits accepted after the best hypothesis.
    """
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    n_inliers: int
    inlier_ratio: float
    rmse_mm: float
    n_hypotheses: int
    n_refits: int


def _triangle_ok(tri_o: np.ndarray, tri_c: np.ndarray, thresh: float) -> np.ndarray:
    """Screen minimal samples (k, 3, 3) in both frames: True where the triangle is not
    (nearly) collinear in either frame and its side lengths agree between the frames within
    2 * thresh (a rigid motion keeps distances, and inliers move by less than thresh each, so
    a failed check means the sample holds an outlier and its hypothesis is wasted)."""
    def sides(tri):
        e = tri[:, [1, 2, 2]] - tri[:, [0, 0, 1]]
        return e, np.sqrt((e * e).sum(-1))

    eo, lo = sides(tri_o)
    ec, lc = sides(tri_c)
    ok = (np.abs(lo - lc) <= 2.0 * thresh).all(axis=1)
    # Height over the longest side: a thin triangle fixes the rotation about that side only
    # up to noise / height, so such samples cannot win and are skipped.
    min_h = 0.5 * thresh
    for e, l in ((eo, lo), (ec, lc)):
        a, b = e[:, 0], e[:, 1]
        cx = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
        cy = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
        cz = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        area2 = np.sqrt(cx * cx + cy * cy + cz * cz)
        ok &= area2 >= min_h * np.maximum(l.max(axis=1), 1e-300)
        ok &= area2 > 0
    return ok


def _draw_samples(rng: np.random.Generator, obj: np.ndarray, cam: np.ndarray, n_wanted: int,
                  thresh: float) -> np.ndarray:
    """(H, 3) indices of up to ``n_wanted`` screened minimal samples, in draw order."""
    n = len(obj)
    found, have, drawn = [], 0, 0
    limit = max(2000, 200 * n_wanted)   # give up on data where almost no sample passes
    while have < n_wanted and drawn < limit:
        # Draw enough for the pass rate seen so far (at least 1/64 assumed): on poor surface
        # estimates few triangles pass, and many small draws cost more than one large one.
        rate = max(have / drawn, 1.0 / 64.0) if drawn else 0.25
        k = min(int(math.ceil(1.5 * (n_wanted - have) / rate)) + 32, max(limit - drawn, 32))
        idx = rng.integers(0, n, size=(k, 3))
        idx = idx[_triangle_ok(obj[idx], cam[idx], thresh)]
        found.append(idx)
        have += len(idx)
        drawn += k
    return np.concatenate(found)[:n_wanted]


def _sq_residuals(R: np.ndarray, t: np.ndarray, obj: np.ndarray, cam: np.ndarray) -> np.ndarray:
    d = cam - obj @ R.T - t
    return np.einsum("ij,ij->i", d, d)


def ransac_umeyama(obj_pts: np.ndarray, cam_pts: np.ndarray, inlier_thresh_mm: float,
                   iterations: int = 256, seed: int = 0, confidence: float = 0.999,
                   refit_iterations: int = 4, max_points: int | None = None) -> RansacResult:
    """Robust model-to-camera pose from paired 3D points by RANSAC over minimal Umeyama fits.

    obj_pts: (N, 3) object-frame points, mm (in DLTPose: the per-pixel surface-point
    estimates). cam_pts: (N, 3) camera-frame points, mm, paired row by row with obj_pts (the
    depth back-projections of the same pixels). inlier_thresh_mm: a pair is an inlier of a
    pose when |cam - (R @ obj + t)| < inlier_thresh_mm (mm; about 3-5 x the per-axis noise).
    iterations: the most minimal-sample hypotheses scored (256 is ample for 50 % outliers).
    seed: seeds the sampling; the same inputs and seed give the identical result.
    confidence: stop after a chunk of hypotheses once the probability of having drawn an
    all-inlier sample, given the best inlier ratio so far, reaches this (1.0 scores all).
    refit_iterations: most Umeyama refits on the inliers after the best hypothesis; refitting
    stops once the inlier set stops changing or a refit would raise the truncated squared
    error sum_i min(r_i^2, thresh^2).
    max_points: draw and score the hypotheses on a seeded random subset of at most this many
    pairs (None: all); the refits, inliers and ratio always use all pairs. A few hundred pairs
    rank hypotheses as well as thousands, at a fraction of the cost.

    Minimal samples of 3 pairs are screened first (no collinear triangles, and side lengths
    must agree between the frames within 2 * threshold). Hypotheses come from
    :func:`umeyama_batch`, a chunk at a time; the squared residuals of all N points under all
    hypotheses of a chunk are one matrix product (chunk, 15) @ (15, N) with per-point
    features, no loop over hypotheses or points.
    The winner has the most inliers, ties going to the smaller truncated squared error.

    Raises ValueError for fewer than 3 pairs, mismatched shapes, a non-positive threshold, or
    data with no usable (non-degenerate) minimal sample.
    """
    obj = _as_points(obj_pts, "obj_pts")
    cam = _as_points(cam_pts, "cam_pts")
    if obj.shape != cam.shape:
        raise ValueError(f"obj_pts and cam_pts must have the same shape, got {obj.shape} and {cam.shape}")
    n = len(obj)
    if n < 3:
        raise ValueError(f"ransac_umeyama needs at least 3 correspondences, got {n}")
    if not inlier_thresh_mm > 0:
        raise ValueError(f"inlier_thresh_mm must be positive, got {inlier_thresh_mm}")
    if iterations < 1:
        raise ValueError(f"iterations must be at least 1, got {iterations}")
    tau2 = float(inlier_thresh_mm) ** 2
    rng = np.random.default_rng(seed)
    obj_all, cam_all = obj, cam
    if max_points is not None and n > max_points:
        keep = np.sort(rng.choice(n, size=int(max_points), replace=False))
        obj, cam, n = obj[keep], cam[keep], int(max_points)

    # Centre both sets: the expanded squared residual below subtracts large terms, and small
    # coordinates keep that cancellation harmless in float64.
    mo, mc = obj.mean(axis=0), cam.mean(axis=0)
    o, c = obj - mo, cam - mc
    # |c - R o - t|^2 = |c|^2 + |o|^2 + |t|^2 - 2 vec(R).vec(c o^T) - 2 t.c + 2 (R^T t).o, so
    # one matrix product (chunk, 15) @ (15, N) gives every hypothesis' squared residuals.
    feats_t = np.concatenate([(c[:, :, None] * o[:, None, :]).reshape(n, 9), c, o], axis=1).T.copy()
    base = np.einsum("ij,ij->i", c, c) + np.einsum("ij,ij->i", o, o)

    chunk = max(1, min(_CHUNK_HYPOTHESES, _CHUNK_PAIRS // n))
    best = (-1, np.inf, None, None)            # (count, truncated cost, R, t) in centred frame
    scored = 0
    log_fail = math.log(max(1.0 - confidence, 1e-300)) if confidence < 1.0 else -np.inf
    while scored < iterations:
        # Drawn chunk by chunk, so that an early stop also skips the drawing; the draw order
        # depends on the seed only, so the result is deterministic.
        wanted = min(chunk, iterations - scored)
        idx = _draw_samples(rng, o, c, wanted, float(inlier_thresh_mm))
        if len(idx) == 0:
            break
        R_h, t_h = umeyama_batch(o[idx], c[idx])
        coef = np.concatenate([-2.0 * R_h.reshape(-1, 9), -2.0 * t_h,
                               2.0 * np.einsum("hji,hj->hi", R_h, t_h)], axis=1)
        d2 = coef @ feats_t                       # (chunk, N)
        d2 += base
        d2 += np.einsum("hi,hi->h", t_h, t_h)[:, None]
        counts = np.count_nonzero(d2 < tau2, axis=1)
        # Ties on the count (common among good hypotheses on small sets) go to the smaller
        # truncated squared error, computed for the tied ones only.
        tied = np.flatnonzero(counts == counts.max())
        costs = np.minimum(d2[tied], tau2).sum(axis=1)
        k = int(tied[np.argmin(costs)])
        cost_k = float(costs.min())
        if counts[k] > best[0] or (counts[k] == best[0] and cost_k < best[1]):
            best = (int(counts[k]), cost_k, R_h[k], t_h[k])
        scored += len(idx)
        if len(idx) < wanted:
            break                                 # the sampler gave up: hardly any usable samples
        w3 = (best[0] / n) ** 3
        if w3 >= 1.0 or (w3 > 0.0 and scored >= log_fail / math.log1p(-w3)):
            break
    if scored == 0:
        raise ValueError("ransac_umeyama: no usable minimal sample (the points are degenerate "
                         "or the two sets never agree within the threshold)")

    R = best[2]
    t = best[3] + mc - R @ mo
    obj, cam, n = obj_all, cam_all, len(obj_all)
    d2 = _sq_residuals(R, t, obj, cam)
    inl = d2 < tau2
    cost = float(np.minimum(d2, tau2).sum())
    refits = 0
    for _ in range(refit_iterations):
        if inl.sum() < 3:
            break
        try:
            R2, t2 = umeyama(obj[inl], cam[inl])
        except ValueError:
            break
        d2_new = _sq_residuals(R2, t2, obj, cam)
        cost_new = float(np.minimum(d2_new, tau2).sum())
        # Judged by the truncated squared error, not the bare count: a noisy minimal-sample
        # pose can count an outlier or two more than the least-squares pose that is far
        # more accurate.
        if cost_new > cost:
            break
        inl_new = d2_new < tau2
        changed = not np.array_equal(inl_new, inl)
        R, t, d2, inl, cost = R2, t2, d2_new, inl_new, cost_new
        refits += 1
        if not changed:
            break
    count = int(inl.sum())
    rmse = float(np.sqrt(d2[inl].mean())) if count else float("inf")
    return RansacResult(R=R, t=t, inliers=inl, n_inliers=count, inlier_ratio=count / n,
                        rmse_mm=rmse, n_hypotheses=scored, n_refits=refits)


# --------------------------------------------------------------------------- ICP


@dataclass(frozen=True)
class IcpResult:
    """Outcome of :func:`icp`.

    R (3, 3), t (3,) mm: the refined model-to-camera pose. fitness: fraction of ALL observed
    points within ``fitness_dist_mm`` of the model surface under that pose (in [0, 1]; the
    pipeline's score of the estimate). rmse_mm: root-mean-square point-to-plane distance (mm)
    over those inlier points (inf when there are none). inliers: (K,) bool, which observed
    points counted. iterations: ICP updates applied. converged: True when the update computed
    at the returned pose fell below both tolerances (that last, negligible update is not
    applied); False when max_iterations ran out or fewer than 6 matches were left (R, t are
    then the last pose reached, possibly the start). start: which starting pose the result
    came from (0: ``R0, t0``; k: ``alternatives[k - 1]``).
    """
    R: np.ndarray
    t: np.ndarray
    fitness: float
    rmse_mm: float
    inliers: np.ndarray
    iterations: int
    converged: bool
    start: int = 0


def rotation_from_axis_angle(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the axis-angle vector w (3,) in radians (Rodrigues)."""
    return _rotations_from_axis_angles(np.asarray(w, dtype=np.float64).reshape(1, 3))[0]


def _point_to_plane_steps(q: np.ndarray, m: np.ndarray, nrm: np.ndarray, use: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Small motions (w rad (S, 3), dt mm (S, 3)) of S point sets q (S, n, 3) in the object
    frame, q -> q + w x q + dt, each minimising sum over its used points (``use`` (S, n) bool)
    of (n_i . (q_i' - m_i))^2 for matched model points m and unit normals nrm (S, n, 3), from
    the linearised 6x6 normal equations."""
    wgt = use.astype(np.float64)
    cnt = np.maximum(wgt.sum(axis=1), 1.0)
    r = ((q - m) * nrm).sum(axis=2) * wgt
    # Rotating about the centroid instead of the origin, with the rotation columns scaled to
    # mm, keeps the system well conditioned; the damping only resolves sliding directions
    # (e.g. along a cylinder's axis) that the matched surface leaves unconstrained.
    cen = (wgt[:, None, :] @ q)[:, 0, :] / cnt[:, None]
    qc = (q - cen[:, None, :]) * wgt[..., None]
    scale = np.maximum(np.sqrt((qc * qc).sum(axis=(1, 2)) / cnt), 1e-9)
    J = np.empty(q.shape[:2] + (6,))
    # qc x nrm, written out: np.cross costs more than the rest of the step on ~1000 points.
    J[..., 0] = qc[..., 1] * nrm[..., 2] - qc[..., 2] * nrm[..., 1]
    J[..., 1] = qc[..., 2] * nrm[..., 0] - qc[..., 0] * nrm[..., 2]
    J[..., 2] = qc[..., 0] * nrm[..., 1] - qc[..., 1] * nrm[..., 0]
    J[..., :3] *= (1.0 / scale)[:, None, None]
    J[..., 3:] = nrm * wgt[..., None]
    Jt = np.transpose(J, (0, 2, 1))
    A = Jt @ J
    b = -(Jt @ r[..., None])[..., 0]
    tr = np.trace(A, axis1=1, axis2=2)
    A[:, np.arange(6), np.arange(6)] += (1e-9 * tr / 6.0 + 1e-300)[:, None]
    x = np.linalg.solve(A, b[..., None])[..., 0]
    w = x[:, :3] / scale[:, None]
    dt = x[:, 3:] - np.cross(w, cen)     # back from the centroid to the object-frame origin
    return w, dt


def _rotations_from_axis_angles(w: np.ndarray) -> np.ndarray:
    """(S, 3, 3) rotations of the axis-angle vectors w (S, 3), rad (Rodrigues)."""
    theta = np.linalg.norm(w, axis=1)
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    small = theta < 1e-12
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(th) / th)
    b = np.where(small, 0.0, (1.0 - np.cos(th)) / th ** 2)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _orthonormalise(R: np.ndarray) -> np.ndarray:
    """Nearest proper rotations of R (..., 3, 3), to stop round-off from accumulating over many
    updates."""
    U, _, Vt = np.linalg.svd(R)
    flip = np.linalg.det(U) * np.linalg.det(Vt) < 0
    if np.any(flip):
        U = U.copy()
        U[flip, :, 2] *= -1.0
    return U @ Vt


def _match(pts: np.ndarray, R: np.ndarray, t: np.ndarray, tree, ub: float, workers: int
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The camera-frame points pts (n, 3) in the object frame of each pose (R (S, 3, 3), t (S, 3)),
    R^T (p - t), and their nearest model samples: q (S, n, 3), d (S, n) mm, j (S, n), all poses
    through one query."""
    q = (pts[None] - t[:, None, :]) @ R
    d, j = tree.query(q.reshape(-1, 3), distance_upper_bound=ub, workers=workers)
    return q, d.reshape(len(R), -1), j.reshape(len(R), -1)


def _icp_stage(pts: np.ndarray, model: np.ndarray, normals: np.ndarray, tree, R: np.ndarray, t: np.ndarray,
               limit: int, max_dist: float, ub: float, trim_fraction: float, rot_tol: float, trans_tol: float,
               workers: int):
    """ICP updates of S poses (R (S, 3, 3), t (S, 3)) at once on the same observed points
    ``pts`` (n, 3): each pose stops when its update falls below the tolerances (that update is
    not applied), when fewer than 6 matches are left, or after ``limit`` updates. Returns
    (R, t, updates (S,), small (S,) bool, q (S, n, 3), d (S, n), j (S, n)), the last three the
    object-frame points and their matches at the returned poses. All starts go through one
    nearest-neighbour query and one batched solve per iteration, so trying several starts costs
    far less than running ICP several times."""
    S, n = len(R), len(pts)
    R, t = R.copy(), t.copy()
    its = np.zeros(S, dtype=np.int64)
    small = np.zeros(S, dtype=bool)
    active = np.ones(S, dtype=bool)
    q = np.empty((S, n, 3))
    d = np.empty((S, n))
    j = np.empty((S, n), dtype=np.int64)
    stale = np.ones(S, dtype=bool)              # q, d, j not yet at the current pose
    while True:
        upd = np.flatnonzero(active & stale)
        if len(upd):
            q[upd], d[upd], j[upd] = _match(pts, R[upd], t[upd], tree, ub, workers)
            stale[upd] = False
        live = np.flatnonzero(active & (its < limit))
        if len(live) == 0:
            break
        ok = d[live] <= max_dist
        n_ok = ok.sum(axis=1)
        few = n_ok < 6
        if few.any():
            active[live[few]] = False
            live, ok, n_ok = live[~few], ok[~few], n_ok[~few]
            if len(live) == 0:
                break
        if trim_fraction < 1.0:
            for r_, s_ in enumerate(live):
                keep = int(math.ceil(trim_fraction * n_ok[r_]))
                if keep < n_ok[r_]:
                    ok[r_] &= d[s_] <= np.partition(d[s_][ok[r_]], keep - 1)[keep - 1]
        jj = np.where(ok, j[live], 0)
        w, dt = _point_to_plane_steps(q[live], model[jj], normals[jj], ok)
        done = (np.linalg.norm(w, axis=1) < rot_tol) & (np.linalg.norm(dt, axis=1) < trans_tol)
        small[live[done]] = True
        active[live[done]] = False
        go = live[~done]
        if len(go):
            # The step moves the object-frame points: q' = dR q + dt. As the inverse pose
            # that is R' = R dR^T and t' = t - R' dt.
            Rn = _orthonormalise(R[go] @ np.transpose(_rotations_from_axis_angles(w[~done]), (0, 2, 1)))
            R[go] = Rn
            t[go] = t[go] - (Rn @ dt[~done][..., None])[..., 0]
            its[go] += 1
            stale[go] = True
    if stale.any():
        upd = np.flatnonzero(stale)
        q[upd], d[upd], j[upd] = _match(pts, R[upd], t[upd], tree, ub, workers)
    return R, t, its, small, q, d, j


def _check_pose(R0: np.ndarray, t0: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R0, dtype=np.float64)
    t = np.asarray(t0, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"{name}: R must be (3, 3) and t (3,), got {R.shape} and {t.shape}")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: R must be a rotation matrix (orthonormal, det +1)")
    return _orthonormalise(R[None])[0], t


def icp(model_pts: np.ndarray, model_normals: np.ndarray, observed_pts: np.ndarray,
        R0: np.ndarray, t0: np.ndarray, *, max_iterations: int = 30, max_dist_mm: float = 20.0,
        trim_fraction: float = 0.8, fitness_dist_mm: float = 5.0, rot_tol_rad: float = 5e-4,
        trans_tol_mm: float = 5e-2, coarse_points: int | None = 1000, max_points: int | None = None,
        seed: int = 0, tree=None, workers: int = 1,
        alternatives: Sequence[tuple[np.ndarray, np.ndarray]] = ()) -> IcpResult:
    """Refine a model-to-camera pose by trimmed point-to-plane ICP.

    model_pts: (M, 3) points on the model surface, object frame, mm (e.g.
    ``dltpose.shape.sample_surface(mesh, n, seed, return_normals=True)``; their spacing sets a
    floor on the distances measured, so sample densely, about 1-2 mm apart).
    model_normals: (M, 3) unit outward normals at those points, object frame.
    observed_pts: (K, 3) observed points, camera frame, mm (the segmented object's
    back-projected depth). R0 (3, 3), t0 (3,) mm: the starting pose, x_cam = R0 @ x_obj + t0
    (a rotation; re-orthonormalised). Keyword arguments:

    - max_iterations: most ICP updates, both stages together (per start).
    - max_dist_mm: matches farther than this (mm) from their nearest model point are dropped,
      each iteration (gross outliers, background); must exceed the start pose's error.
    - trim_fraction: of the matches left, only this fraction with the smallest distances is
      used (0 < f <= 1), so that outliers near the surface do not pull the fit.
    - fitness_dist_mm: an observed point counts for ``fitness`` when its nearest model point
      is within this distance (mm) under the final pose.
    - rot_tol_rad, trans_tol_mm: converged when an update rotates by less than rot_tol_rad
      (radians) and translates by less than trans_tol_mm (mm).
    - coarse_points: first iterate on a random subset of this many observed points, with 10x
      looser tolerances and at most half of max_iterations, then on all of them (None: no
      coarse stage). The coarse stage is cheap and takes up the large motions; the fine stage
      then needs an iteration or two, and gives the accuracy of all the points.
    - max_points: the fine stage uses a random subset of at most this many points (None: all).
      The fitness is always measured on all observed points.
    - seed: seeds those subsets; same inputs and seed, identical result.
    - tree: the nearest-neighbour structure of model_pts, built beforehand to reuse across calls
      for one model: a ``cKDTree(model_pts)`` (exact) or a
      :class:`dltpose.nearest_grid.NearestGrid` (an order of magnitude faster); anything with
      ``query(q, distance_upper_bound=, workers=) -> (d, j)``.
    - workers: threads for the KD-tree queries (-1: all cores).
    - alternatives: further starting poses ``[(R, t), ...]``, for starts that a wrong but
      self-consistent estimate makes likely (the estimate turned by an approximate symmetry of
      the shape). Every start runs the coarse stage (each with its own iteration budget); the
      one whose coarse points then lie within fitness_dist_mm most often goes on to the fine
      stage (ties to the earlier start, R0 first). Without a coarse stage (few points) every
      start runs the fine stage and the final fitness decides. ``IcpResult.start`` says which.

    The nearest-neighbour structure holds the model points in the object frame and is never
    rebuilt: each iteration maps the observed points into the object frame with the current
    inverse pose, matches each to its nearest model point, and solves the linearised
    point-to-plane least squares for a small rotation and translation (applied by Rodrigues'
    formula, then re-orthonormalised). The final update, once below the tolerances, is not
    applied, so that the returned pose is exactly the one its fitness was measured at (and a
    query is saved). Returns an :class:`IcpResult`.
    """
    model = _as_points(model_pts, "model_pts")
    normals = _as_points(model_normals, "model_normals")
    obs = _as_points(observed_pts, "observed_pts")
    if normals.shape != model.shape:
        raise ValueError(f"model_normals must match model_pts' shape {model.shape}, got {normals.shape}")
    if len(model) == 0 or len(obs) == 0:
        raise ValueError("icp needs at least one model point and one observed point")
    starts = [_check_pose(R0, t0, "R0, t0")]
    starts += [_check_pose(Ra, ta, f"alternatives[{k}]") for k, (Ra, ta) in enumerate(alternatives)]
    if not 0.0 < trim_fraction <= 1.0:
        raise ValueError(f"trim_fraction must be in (0, 1], got {trim_fraction}")
    if not (max_dist_mm > 0 and fitness_dist_mm > 0):
        raise ValueError("max_dist_mm and fitness_dist_mm must be positive")
    if tree is None:
        tree = cKDTree(model)

    rng = np.random.default_rng(seed)

    def subset(pts: np.ndarray, k: int | None) -> np.ndarray:
        if k is None or len(pts) <= k:
            return pts
        # Sorted indices keep the input order: depth points come in raster order, and
        # spatially coherent queries run faster through the KD-tree.
        return pts[np.sort(rng.choice(len(pts), size=int(k), replace=False))]

    fine = subset(obs, max_points)
    coarse = subset(fine, coarse_points) if coarse_points is not None and len(fine) > coarse_points else None
    ub = max(max_dist_mm, fitness_dist_mm)
    common = dict(max_dist=max_dist_mm, ub=ub, trim_fraction=trim_fraction, workers=workers)
    Rs = np.stack([R for R, _ in starts])
    ts = np.stack([t for _, t in starts])
    its = np.zeros(len(starts), dtype=np.int64)
    if coarse is not None:
        Rs, ts, its, _, _, d, _ = _icp_stage(coarse, model, normals, tree, Rs, ts, max_iterations // 2,
                                             rot_tol=10 * rot_tol_rad, trans_tol=10 * trans_tol_mm, **common)
        # The start whose coarse points fit best goes on alone (argmax: ties to the earlier start).
        start = int(np.argmax(np.count_nonzero(d < fitness_dist_mm, axis=1)))
        Rs, ts, its = Rs[start:start + 1], ts[start:start + 1], its[start:start + 1]
    Rs, ts, n_up, small, q, d, j = _icp_stage(fine, model, normals, tree, Rs, ts, max_iterations - int(its.max()),
                                              rot_tol=rot_tol_rad, trans_tol=trans_tol_mm, **common)
    if fine is not obs:
        q, d, j = _match(obs, Rs, ts, tree, ub, workers)
    if coarse is None:
        k = int(np.argmax(np.count_nonzero(d < fitness_dist_mm, axis=1)))
        start = k
    else:
        k = 0
    R, t, it, converged = Rs[k], ts[k], int(its[k] + n_up[k]), bool(small[k])
    q, d, j = q[k], d[k], j[k]
    inl = d < fitness_dist_mm
    n_in = int(inl.sum())
    if n_in:
        jj = j[inl]
        plane = np.einsum("ij,ij->i", q[inl] - model[jj], normals[jj])
        rmse = float(np.sqrt(np.mean(plane * plane)))
    else:
        rmse = float("inf")
    return IcpResult(R=R, t=t, fitness=n_in / len(obs), rmse_mm=rmse, inliers=inl,
                     iterations=it, converged=converged, start=start)


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (degrees, in [0, 180]) of the rotation between R_a and R_b (3, 3)."""
    # From the chord |R_a - R_b|_F = 2 sqrt(2) sin(angle / 2): unlike arccos of the trace it
    # stays accurate for tiny angles.
    chord = float(np.linalg.norm(np.asarray(R_a, dtype=np.float64) - np.asarray(R_b, dtype=np.float64)))
    return float(np.degrees(2.0 * np.arcsin(min(chord / (2.0 * math.sqrt(2.0)), 1.0))))
