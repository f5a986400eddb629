"""Speed and accuracy of RANSAC-Umeyama and ICP (dltpose.pose) on synthetic instances.

    python -m bench.pose [--json] [--sizes 1000 5000 20000] [--instances 5]

Each instance: a model (the built-in IC-BIN juice carton; also the real YCB-V cracker box when
../shared/fixtures/ycbv is present) at a random pose 600-1000 mm in front of the camera; N
correspondences on its camera-facing surface, as DLTPose makes them: ``cam`` = the true
surface point in the camera frame plus 1 mm (per axis) Gaussian depth noise, ``obj`` = the same
point in the object frame, except that 30 % of the ``obj`` are gross DLT errors (uniform in the
model's bounding box). ICP refines the RANSAC pose against all N ``cam`` points, with the model
as 10 000 surface samples and normals (its KD-tree built once per model, as a pipeline caches
it; the build time is listed separately). Times are the best of 5 rounds, in ms per instance;
errors are the worst over the instances (translation mm, rotation degrees), after RANSAC
alone (ransac_err_*) and after ICP (err_*); hyps and icp_iters are the most hypotheses scored
and ICP updates made over the instances; fitness the lowest ICP fitness.

Target: RANSAC + ICP <= 30 ms per instance at 5k correspondences with 30 % outliers, pose
within 1 mm and 0.5 degrees.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from bench.report import best_time, emit, parser
from dltpose.geometry.rotations import rotation_angle_deg
from dltpose.pose import icp, ransac_umeyama
from dltpose.geometry.shape import sample_surface

OUTLIER_FRACTION = 0.3
NOISE_MM = 1.0
INLIER_THRESH_MM = 5.0
MODEL_POINTS = 10_000


def _models():
    from dltpose.datasets.builtin_models import make_juice_carton

    models = [("icbin carton", make_juice_carton())]
    ycbv = Path(__file__).resolve().parent.parent.parent / "shared" / "fixtures" / "ycbv" / "models"
    if (ycbv / "obj_000002.ply").is_file():
        from dltpose.bop.models import load_model
        models.append(("ycbv cracker box", load_model(ycbv / "obj_000002.ply")))
    return models


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def make_instance(mesh, n: int, seed: int):
    """One synthetic instance: (R, t, obj (n, 3), cam (n, 3)); see the module docstring."""
    rng = np.random.default_rng(seed)
    R = _random_rotation(rng)
    t = np.array([rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(600, 1000)])
    pts, nrm = sample_surface(mesh, 4 * n, seed=seed + 1, return_normals=True)
    cam_true = pts @ R.T + t
    facing = np.einsum("ij,ij->i", nrm @ R.T, cam_true) < 0    # normal towards the camera
    idx = np.flatnonzero(facing)[:n]
    obj, cam = pts[idx].copy(), cam_true[idx] + rng.normal(scale=NOISE_MM, size=(len(idx), 3))
    # Back-projected depth comes in raster order, spatially coherent; sort likewise.
    uv = cam[:, :2] / cam[:, 2:]
    order = np.lexsort((uv[:, 0], np.round(uv[:, 1] * 200)))
    obj, cam = obj[order], cam[order]
    bad = rng.random(len(obj)) < OUTLIER_FRACTION
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    obj[bad] = rng.uniform(lo, hi, size=(int(bad.sum()), 3))
    return R, t, obj, cam


def _meets_target(row: dict) -> bool:
    return row["total_ms"] <= 30.0 and row["err_mm"] <= 1.0 and row["err_deg"] <= 0.5


def main(argv=None) -> int:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 20000])
    ap.add_argument("--instances", type=int, default=5)
    args = ap.parse_args(argv)

    rows = []
    for name, mesh in _models():
        mpts, mnrm = sample_surface(mesh, MODEL_POINTS, seed=0, return_normals=True)
        t0 = time.perf_counter()
        tree = cKDTree(mpts)
        tree_ms = 1e3 * (time.perf_counter() - t0)
        for n in args.sizes:
            insts = [make_instance(mesh, n, seed=1000 * k + n) for k in range(args.instances)]
            ransac = [ransac_umeyama(o, c, INLIER_THRESH_MM, seed=k) for k, (_, _, o, c) in enumerate(insts)]
            refined = [icp(mpts, mnrm, c, r.R, r.t, tree=tree) for (_, _, _, c), r in zip(insts, ransac)]

            def run_ransac():
                for k, (_, _, o, c) in enumerate(insts):
                    ransac_umeyama(o, c, INLIER_THRESH_MM, seed=k)

            def run_icp():
                for (_, _, _, c), r in zip(insts, ransac):
                    icp(mpts, mnrm, c, r.R, r.t, tree=tree)

            def run_both():
                for k, (_, _, o, c) in enumerate(insts):
                    r = ransac_umeyama(o, c, INLIER_THRESH_MM, seed=k)
                    icp(mpts, mnrm, c, r.R, r.t, tree=tree)

            k = len(insts)
            rows.append(dict(
                model=name, n_corr=len(insts[0][2]),
                ransac_ms=1e3 * best_time(run_ransac) / k,
                icp_ms=1e3 * best_time(run_icp) / k,
                total_ms=1e3 * best_time(run_both) / k,
                hyps=max(r.n_hypotheses for r in ransac),
                icp_iters=max(r.iterations for r in refined),
                ransac_err_mm=max(float(np.linalg.norm(r.t - t)) for (_, t, _, _), r in zip(insts, ransac)),
                ransac_err_deg=max(rotation_angle_deg(r.R, R) for (R, _, _, _), r in zip(insts, ransac)),
                err_mm=max(float(np.linalg.norm(r.t - t)) for (_, t, _, _), r in zip(insts, refined)),
                err_deg=max(rotation_angle_deg(r.R, R) for (R, _, _, _), r in zip(insts, refined)),
                fitness=min(r.fitness for r in refined),
                tree_build_ms=tree_ms,
            ))
    columns = ["model", "n_corr", "ransac_ms", "icp_ms", "total_ms", "hyps", "icp_iters",
               "ransac_err_mm", "ransac_err_deg", "err_mm", "err_deg", "fitness", "tree_build_ms"]
    checks = [f"{r['model']}: {'met' if _meets_target(r) else 'NOT met'}"
              for r in rows if r["n_corr"] == 5000]
    emit("RANSAC-Umeyama + ICP per instance (30 % outliers, 1 mm noise)", columns, rows, args.json,
         outliers=OUTLIER_FRACTION, noise_mm=NOISE_MM, inlier_thresh_mm=INLIER_THRESH_MM,
         model_points=MODEL_POINTS, instances=args.instances,
         target_5k="total <= 30 ms, error <= 1 mm and 0.5 deg: " + ("; ".join(checks) or "not measured"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
