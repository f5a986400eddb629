"""Point-to-plane ICP of a model surface against observed depth points, from one start or
several at once (:func:`icp`'s ``alternatives``: the starts run batched, the best-fitting one is
continued).

Conventions as in :mod:`dltpose.pose.ransac`: mm, poses model -> OpenCV camera.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from dltpose.geometry.rotations import orthonormalise, rotations_from_axis_angles
from dltpose.pose.ransac import check_points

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
            Rn = orthonormalise(R[go] @ np.transpose(rotations_from_axis_angles(w[~done]), (0, 2, 1)))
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
    return orthonormalise(R[None])[0], t


def icp(model_pts: np.ndarray, model_normals: np.ndarray, observed_pts: np.ndarray,
        R0: np.ndarray, t0: np.ndarray, *, max_iterations: int = 30, max_dist_mm: float = 20.0,
        trim_fraction: float = 0.8, fitness_dist_mm: float = 5.0, rot_tol_rad: float = 5e-4,
        trans_tol_mm: float = 5e-2, coarse_points: int | None = 1000, max_points: int | None = None,
        seed: int = 0, tree=None, workers: int = 1,
        alternatives: Sequence[tuple[np.ndarray, np.ndarray]] = ()) -> IcpResult:
    """Refine a model-to-camera pose by trimmed point-to-plane ICP.

    model_pts: (M, 3) points on the model surface, object frame, mm (e.g.
    ``dltpose.geometry.shape.sample_surface(mesh, n, seed, return_normals=True)``; their spacing sets a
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
      :class:`dltpose.pose.nearest_grid.NearestGrid` (an order of magnitude faster); anything with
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
    model = check_points(model_pts, "model_pts")
    normals = check_points(model_normals, "model_normals")
    obs = check_points(observed_pts, "observed_pts")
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
