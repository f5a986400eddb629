"""Keypoints for the radial maps, in the object frame (mm).

    python -m dltpose.keypoints --models DIR --method {auto,symmetric,optimized,fps,bbox} [--num N] --out DIR

Methods:

* ``symmetric`` (the paper's Algorithm 1, for symmetric objects): take the minimum-volume oriented
  bounding box (OBB); reflect the half of the surface on one side of each of its three mid-planes
  across that plane and score the plane by the bidirectional Chamfer distance between the
  reflected half and the other half; keep the two best planes (normals a, b, third OBB axis c).
  The centres of the OBB faces normal to a and to b, pushed outward by an offset d so that all
  four are equidistant (distance R) from the OBB centre, give the keypoints, in symmetric pairs
  (k1, k2) = centre +- R a and (k3, k4) = centre +- R b. Those four lie in one plane, where the
  DLT is rank-deficient (a point and its mirror image across that plane have the same distances),
  so we lift the pairs by +- R / sqrt(2) along c: the four then form a regular tetrahedron, stay
  equidistant from the centre and each pair stays mirror-symmetric across its plane.
* ``optimized`` (for asymmetric objects, in the role the paper gives KeyGNet): N keypoints that
  minimise the DLT's noise amplification over the object's surface. For the refined (Gauss-Newton)
  DLT a surface point's error covariance is sigma^2 (J^T J)^-1 with J the unit vectors from the
  keypoints to the point, so the amplification is the geometric dilution of precision
  GDOP = sqrt(trace((J^T J)^-1)) (error in mm per mm of radial noise); we minimise its mean over
  surface samples, with the keypoints kept within the OBB grown by a margin and at least a
  minimum distance apart, from several seeded starts.
* ``fps``: farthest point sampling on the surface; ``bbox``: OBB corners (a tetrahedron of
  alternate corners for 4), then the other corners, then the centre.
* ``auto``: ``optimized`` for every object, symmetric or not.

Symmetric objects need no keypoint structure: their training targets come from a canonical
symmetric pose (:func:`dltpose.geometry.canonical_pose.target_pose`), which makes any keypoints'
radial maps consistent across the symmetric twins of a view, so the keypoints are placed by the
DLT's noise amplification like everyone else's. The paper instead orders each symmetric pair's
channels nearer-the-camera first (its Fig. 3); ordering each pair on its own mirrors the DLT's
points whenever one pair swaps and the other does not, so that ordering is not used. Algorithm 1
stays available (``--method symmetric``); its ``symmetric_pairs`` are recorded in the keypoint
file as a description of the placement.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from dltpose.bop.fileio import load_json, write_text_atomic
from dltpose.bop.layout import keypoints_path, model_ids, model_path
from dltpose.bop.models import load_model
from dltpose.bop.ply import Mesh
from dltpose.cli import run_cli
from dltpose.errors import BopFormatError
from dltpose.geometry.shape import max_pairwise_distance
from dltpose.geometry.shape import OrientedBox, chamfer, oriented_bounding_box, sample_surface

METHODS = ("auto", "symmetric", "optimized", "fps", "bbox")
SAMPLES = 4000          # surface samples used to score and optimise keypoints
EVAL_SAMPLES = 2000     # samples for the reported amplification


@dataclass
class KeypointSet:
    """Keypoints (N_k, 3) mm in the object frame with how they were made.

    ``pairs``: index pairs of mirror-symmetric keypoints (the symmetric method's placement, a
    record only); ``amplification``: mean GDOP over the surface (mm per mm)."""
    keypoints: np.ndarray
    method: str
    params: dict[str, Any] = field(default_factory=dict)
    pairs: list[tuple[int, int]] = field(default_factory=list)
    amplification: float | None = None
    obj_id: int | None = None

    def to_json(self) -> dict[str, Any]:
        return {"obj_id": self.obj_id, "method": self.method, "params": self.params, "units": "mm",
                "frame": "object", "keypoints": [[float(x) for x in k] for k in self.keypoints],
                "symmetric_pairs": [list(p) for p in self.pairs], "amplification_gdop": self.amplification}


def load_keypoints(path: str | Path) -> KeypointSet:
    """Read a keypoint file written by :func:`save_keypoints`."""
    path = Path(path)
    d = load_json(path)
    try:
        k = np.asarray(d["keypoints"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise BopFormatError(path, "'keypoints'", "expected a list of [x, y, z] in mm") from None
    if k.ndim != 2 or k.shape[1] != 3 or len(k) < 4:
        raise BopFormatError(path, "'keypoints'", f"expected at least 4 points [x, y, z], got shape {k.shape}")
    pairs = [tuple(int(i) for i in p) for p in d.get("symmetric_pairs", [])]
    if any(len(p) != 2 or not all(0 <= i < len(k) for i in p) for p in pairs):
        raise BopFormatError(path, "'symmetric_pairs'", "expected pairs of keypoint indices")
    return KeypointSet(k, str(d.get("method", "")), dict(d.get("params", {})), pairs,
                       d.get("amplification_gdop"), d.get("obj_id"))


def save_keypoints(path: str | Path, ks: KeypointSet) -> None:
    write_text_atomic(path, json.dumps(ks.to_json(), indent=1) + "\n")


# --- amplification --------------------------------------------------------------------------

def gdop(points: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Per-point geometric dilution of precision of the refined DLT, (P,): the RMS 3D error (mm)
    per mm of independent radial noise, sqrt(trace((J^T J)^-1)), J = unit vectors keypoint->point.
    Points where J^T J is singular get +inf."""
    d = np.asarray(points, dtype=np.float64)[:, None, :] - np.asarray(keypoints, dtype=np.float64)[None]
    u = d / np.maximum(np.linalg.norm(d, axis=2, keepdims=True), 1e-12)
    a = np.einsum("pki,pkj->pij", u, u)
    a00, a01, a02, a11, a12, a22 = a[:, 0, 0], a[:, 0, 1], a[:, 0, 2], a[:, 1, 1], a[:, 1, 2], a[:, 2, 2]
    c00, c11, c22 = a11 * a22 - a12 ** 2, a00 * a22 - a02 ** 2, a00 * a11 - a01 ** 2
    det = a00 * c00 + a01 * (a02 * a12 - a01 * a22) + a02 * (a01 * a12 - a02 * a11)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.sqrt((c00 + c11 + c22) / det)
    return np.where(det > 1e-12, g, np.inf)


def amplification(mesh: Mesh, keypoints: np.ndarray, n: int = EVAL_SAMPLES, seed: int = 0) -> float:
    """Mean GDOP over ``n`` surface samples (mm of surface error per mm of radial noise)."""
    return float(np.mean(gdop(sample_surface(mesh, n, seed), keypoints)))


# --- methods ---------------------------------------------------------------------------------

def bbox_keypoints(mesh: Mesh, num: int = 4) -> KeypointSet:
    """OBB corners: 4 alternate corners (a tetrahedron), then the other 4, then the centre."""
    box = oriented_bounding_box(mesh.vertices)
    c = box.corners()          # index = 4 * ix + 2 * iy + iz with each i in {0, 1}
    order = [0, 3, 5, 6, 7, 4, 2, 1]   # alternate corners (even parity) first
    pts = [c[i] for i in order] + [box.center]
    if not 4 <= num <= len(pts):
        raise ValueError(f"bbox keypoints: num must be 4..{len(pts)}, got {num}")
    return KeypointSet(np.asarray(pts[:num]), "bbox", {"num": num})


def fps_keypoints(mesh: Mesh, num: int = 4, seed: int = 0, samples: int = SAMPLES) -> KeypointSet:
    """Farthest point sampling on the surface, starting from the sample farthest from the centroid."""
    pts = sample_surface(mesh, samples, seed)
    chosen = [int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))]
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(num - 1):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[i], axis=1))
    return KeypointSet(pts[chosen], "fps", {"num": num, "seed": seed, "samples": samples})


def plane_scores(pts: np.ndarray, box: OrientedBox) -> np.ndarray:
    """Chamfer distance (mm) between each OBB mid-plane's reflected half and the other half, (3,)."""
    q = box.to_box(pts)
    scores = np.empty(3)
    for i in range(3):
        pos, neg = q[q[:, i] > 0], q[q[:, i] <= 0]
        if len(pos) < 10 or len(neg) < 10:
            scores[i] = np.inf
            continue
        refl = pos.copy()
        refl[:, i] = -refl[:, i]
        scores[i] = chamfer(refl, neg, tree_b=cKDTree(neg))
    return scores


def symmetric_keypoints(mesh: Mesh, offset_mm: float | None = None, seed: int = 0,
                        samples: int = SAMPLES) -> KeypointSet:
    """The paper's Algorithm 1, made non-coplanar (see the module docstring).

    ``offset_mm``: how far beyond the larger of the two chosen half-extents the keypoints sit
    (default 10 % of the model diameter)."""
    pts = sample_surface(mesh, samples, seed)
    box = oriented_bounding_box(mesh.vertices)
    scores = plane_scores(pts, box)
    a, b = (int(i) for i in np.argsort(scores, kind="stable")[:2])
    c = 3 - a - b
    if offset_mm is None:
        offset_mm = 0.1 * max_pairwise_distance(mesh.vertices)
    R = 0.5 * max(box.extents[a], box.extents[b]) + float(offset_mm)
    ax, bx, cx = box.axes[:, a], box.axes[:, b], box.axes[:, c]
    h = R / np.sqrt(2.0)
    kp = np.array([box.center + R * ax + h * cx, box.center - R * ax + h * cx,
                   box.center + R * bx - h * cx, box.center - R * bx - h * cx])
    return KeypointSet(kp, "symmetric", {"offset_mm": float(offset_mm), "seed": seed, "samples": samples,
                                         "planes": [a, b], "plane_chamfer_mm": [float(s) for s in scores]},
                       pairs=[(0, 1), (2, 3)])


def optimized_keypoints(mesh: Mesh, num: int = 4, seed: int = 0, margin: float = 0.25,
                        min_separation: float = 0.3, starts: int = 6, samples: int = 1500) -> KeypointSet:
    """Keypoints minimising the mean GDOP over the surface (see the module docstring).

    ``margin``: the keypoints stay inside the OBB grown by this fraction of each extent on each
    side; ``min_separation``: minimum pairwise distance as a fraction of the model diameter."""
    rng = np.random.default_rng(seed)
    pts = sample_surface(mesh, samples, seed)
    box = oriented_bounding_box(mesh.vertices)
    diameter = max_pairwise_distance(mesh.vertices)
    half = 0.5 * box.extents * (1.0 + 2.0 * margin)
    min_d = min_separation * diameter
    q_pts = box.to_box(pts)

    def objective(flat: np.ndarray) -> float:
        k = flat.reshape(num, 3)
        g = gdop(q_pts, k)
        if not np.all(np.isfinite(g)):
            return 1e6
        d = np.linalg.norm(k[:, None] - k[None], axis=2)[np.triu_indices(num, 1)]
        penalty = np.sum(np.maximum(0.0, min_d - d) ** 2) / diameter ** 2 * 100.0
        return float(np.mean(g) + penalty)

    bounds = [(-h, h) for _ in range(num) for h in half]
    starts_k = [box.to_box(fps_keypoints(mesh, num, seed).keypoints)]
    if num <= 9:
        starts_k.append(box.to_box(bbox_keypoints(mesh, num).keypoints))
    if num == 4:   # a regular tetrahedron filling the allowed box: GDOP's optimum for distant points
        starts_k.append(np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64) * half)
    while len(starts_k) < starts:
        starts_k.append(rng.uniform(-half, half, size=(num, 3)))
    best = None
    for s in starts_k:
        res = minimize(objective, np.clip(s, -half, half).ravel(), method="L-BFGS-B", bounds=bounds,
                       options={"maxiter": 200})
        if best is None or res.fun < best.fun:
            best = res
    kp = box.from_box(best.x.reshape(num, 3))
    return KeypointSet(kp, "optimized", {"num": num, "seed": seed, "margin": margin,
                                         "min_separation": min_separation, "starts": starts, "samples": samples})


def make_keypoints(mesh: Mesh, method: str, num: int = 4, seed: int = 0) -> KeypointSet:
    """Keypoints of one mesh by ``method`` (``auto``: ``optimized``), with amplification."""
    if method == "auto":
        method = "optimized"
    if method == "symmetric":
        if num != 4:
            raise ValueError("the symmetric method makes exactly 4 keypoints (two symmetric pairs)")
        ks = symmetric_keypoints(mesh, seed=seed)
    elif method == "optimized":
        ks = optimized_keypoints(mesh, num, seed)
    elif method == "fps":
        ks = fps_keypoints(mesh, num, seed)
    elif method == "bbox":
        ks = bbox_keypoints(mesh, num)
    else:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    ks.amplification = amplification(mesh, ks.keypoints, seed=seed)
    return ks


# --- CLI --------------------------------------------------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dltpose.keypoints",
                                 description="Keypoints (mm, object frame) for each model of a folder, one JSON file each.")
    ap.add_argument("--models", required=True, type=Path, help="folder of obj_OBJID.ply models (mm)")
    ap.add_argument("--method", default="auto", choices=METHODS,
                    help="auto: optimized, for symmetric objects too (their targets use a canonical symmetric pose)")
    ap.add_argument("--num", type=int, default=4, help="keypoints per object (>= 4; symmetric: exactly 4)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, type=Path, help="output folder for obj_OBJID.json")
    args = ap.parse_args(argv)
    if args.num < 4:
        ap.error("--num must be at least 4 (the DLT needs 4 non-coplanar keypoints)")
    ids = model_ids(args.models)
    if not ids:
        raise BopFormatError(args.models, None, "no object models (obj_OBJID.ply) in this folder")
    print(f"{'obj_id':>6} {'method':<10} {'amplification (mm/mm)':>22}  file")
    for obj_id in ids:
        mesh = load_model(model_path(args.models, obj_id))
        ks = make_keypoints(mesh, args.method, args.num, args.seed)
        ks.obj_id = obj_id
        extra = ""
        if ks.method == "optimized":   # report what it reached beside the two baselines
            base = {m: make_keypoints(mesh, m, args.num, args.seed).amplification for m in ("fps", "bbox")
                    if m != "bbox" or args.num <= 9}
            ks.params["baseline_amplification"] = base
            extra = "  (" + ", ".join(f"{m} {a:.3f}" for m, a in base.items()) + ")"
        out = keypoints_path(args.out, obj_id)
        save_keypoints(out, ks)
        print(f"{obj_id:>6} {ks.method:<10} {ks.amplification:>22.3f}  {out}{extra}")
    return 0


if __name__ == "__main__":
    run_cli(main)
