"""Rigid pose from 3D-3D correspondences: closed-form Umeyama and RANSAC around it.

- :func:`umeyama` / :func:`umeyama_batch`: closed-form least-squares rotation and translation
  (no scale) between paired point sets, always a proper rotation.
- :func:`ransac_umeyama`: robust pose from DLT surface estimates (object frame) paired with
  depth back-projections (camera frame): minimal 3-point samples, all hypotheses scored in
  vectorised batches, the best refitted on its inliers.

Conventions (see README "Units and frames"): lengths in millimetres; a pose (R, t) maps the object
(model) frame to the OpenCV camera frame, ``x_cam_mm = R @ x_obj_mm + t_mm``; point sets are
(N, 3) arrays, one point a row.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Relative size of the second singular value of the cross-covariance below which the rotation
# is undetermined (all points on one line, or coincident).
_DEGENERATE_RTOL = 1e-9
# Hypotheses scored per chunk: the adaptive stop is checked between chunks, and a chunk's
# (chunk, N) residual matrix bounds the memory used.
_CHUNK_HYPOTHESES = 32
_CHUNK_PAIRS = 1 << 21          # N * chunk float64 values, 16 MiB


# --------------------------------------------------------------------------- Umeyama


def check_points(a: np.ndarray, name: str) -> np.ndarray:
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
    src = check_points(src, "src")
    dst = check_points(dst, "dst")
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
    obj = check_points(obj_pts, "obj_pts")
    cam = check_points(cam_pts, "cam_pts")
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
