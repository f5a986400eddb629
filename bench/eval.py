"""Speed of the BOP evaluation (dltpose.eval): seconds per 1,000 estimates for each error, VSD's
rendering apart from the rest, at 1 and 2 workers, against a straightforward loop.

    python -m bench.eval [--json] [--data ROOT] [--workers 1,2] [--naive 40]

Data: a test split generated here with ``datagen.render`` (IC-BIN preset, pyrender, 640x480,
2 scenes x 3 frames) unless ``--data ROOT`` names a BOP root holding ``icbin/test``. Estimates:
one per GT instance, the pose perturbed (3 mm, 2 degrees), scored by visibility, plus one false
positive per image (a GT pose shifted by 100 mm).

Rows: ``dltpose.eval`` as the CLI runs it (each pose rendered once and reused for all taus and
all pairs, MSSD / MSPD by branch and bound over the symmetries), per error kind the seconds summed
over the workers, and the wall time of the whole evaluation; and ``naive``: the same errors with
a per-pair loop that re-renders both poses for every tau and loops over symmetries in Python, on
the first ``--naive`` estimates, scaled to 1,000. ``speedup`` compares the error computation
(render + errors), the part the naive loop does.
"""
from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.report import emit, parser
from dltpose.bop import layout
from dltpose.bop.results import PoseEstimate, save_results
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.eval import errors as E
from dltpose.eval import evaluate as ev
from dltpose.geometry.rotations import rotation_from_axis_angle

KINDS = ("render", "vsd", "mssd", "mspd", "add", "adi")


def make_split(root: Path) -> None:
    import subprocess
    import sys
    subprocess.run([sys.executable, "-m", "datagen.render", "--dataset", "icbin", "--renderer", "pyrender",
                    "--scenes", "2", "--frames-per-scene", "3", "--seed", "21", "--split", "test",
                    "--out", str(root)], check=True, capture_output=True)


def make_estimates(dataset_dir: Path, seed: int = 0) -> list[PoseEstimate]:
    rng = np.random.default_rng(seed)
    out = []
    split = dataset_dir / "test"
    for sid in layout.scene_ids(split):
        s = layout.scene_dir(split, sid)
        gt, info = load_scene_gt(layout.scene_gt_path(s)), load_scene_gt_info(layout.scene_gt_info_path(s))
        for im, poses in gt.items():
            for p, i in zip(poses, info[im]):
                R = rotation_from_axis_angle(rng.normal(size=3) * math.radians(2.0) / math.sqrt(3)) @ p.R
                out.append(PoseEstimate(sid, im, p.obj_id, i.visib_fract, R, p.t_mm + rng.normal(size=3) * 3.0, 0.5))
            p = poses[0]
            out.append(PoseEstimate(sid, im, p.obj_id, 0.05, p.R, p.t_mm + np.array([100.0, 0, 0]), 0.5))
    return out


def naive_image_errors(task: ev.ImageTask) -> int:
    """The errors of :func:`dltpose.eval.evaluate.image_errors`, computed the straightforward
    way; returns the number of estimates done."""
    models = ev._WORKER["models"]
    from dltpose.bop.images import read_depth
    depth = read_depth(task.depth_path, task.depth_scale)
    H, W = depth.shape
    dist_test = E.depth_to_dist(depth, task.K)
    for _, e in task.estimates:
        m = models[e.obj_id]
        for gt_id, obj_id, R_g, t_g in task.gts:
            if obj_id != e.obj_id:
                continue
            for tau in E.VSD_TAUS:
                if E.sphere_projections_overlap(0.5 * m.diameter_mm, e.t_mm, t_g):
                    d_e = E.render_dist(m.renderer, e.R, e.t_mm, task.K, W, H)
                    d_g = E.render_dist(m.renderer, R_g, t_g, task.K, W, H)
                    E.vsd(d_e, d_g, dist_test, ev._WORKER["delta_mm"], [tau], m.diameter_mm)
            if E.spheres_overlap(m.diameter_mm, e.t_mm, t_g):
                est = E.transform_points(e.R, e.t_mm, m.pts)
                min(float(np.linalg.norm(est - E.transform_points(R_g @ S[:3, :3], R_g @ S[:3, 3] + t_g, m.pts),
                                         axis=1).max()) for S in m.syms)
                E.add(e.R, e.t_mm, R_g, t_g, m.pts)
                E.adi(e.R, e.t_mm, R_g, t_g, m.pts)
            pe = E.project_points(task.K, E.transform_points(e.R, e.t_mm, m.pts))
            min(float(np.linalg.norm(pe - E.project_points(task.K, E.transform_points(R_g @ S[:3, :3], R_g @ S[:3, 3] + t_g,
                                                                                     m.pts)), axis=1).max()) for S in m.syms)
    return len(task.estimates)


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, help="BOP root with icbin/test (default: generate one)")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--naive", type=int, default=40, help="estimates for the naive loop (default 40)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_eval_") as tmp:      # removed at the end, also on errors
        run(args, Path(tmp))


def run(args, tmp: Path) -> None:
    root = args.data or tmp / "data"
    if args.data is None:
        make_split(root)
    dataset_dir = root / "icbin"
    ests = make_estimates(dataset_dir)
    csv = tmp / "bench_icbin-test.csv"
    save_results(csv, ests)
    rows = []
    for w in (int(x) for x in args.workers.split(",")):
        t0 = time.perf_counter()
        res = ev.evaluate(csv, dataset_dir, "test", workers=w, progress=False)
        wall = time.perf_counter() - t0
        n = res.meta["n_estimates_evaluated"]
        row = {"method": "dltpose.eval", "workers": w, "estimates": n}
        row.update({f"{k}_s": 1000 * res.timings_s[k] / n for k in KINDS})
        row["errors_s"] = sum(row[f"{k}_s"] for k in KINDS)
        row["wall_s"] = 1000 * wall / n
        row["AR"] = res.scores["AR"]
        rows.append(row)

    # Naive: same tasks, first --naive estimates (whole images), one process.
    from dltpose.bop.results import load_results
    from dltpose.eval.scoring import select_estimates, targets_from_gt
    split = dataset_dir / "test"
    gt = {s: load_scene_gt(layout.scene_gt_path(layout.scene_dir(split, s))) for s in layout.scene_ids(split)}
    info = {s: load_scene_gt_info(layout.scene_gt_info_path(layout.scene_dir(split, s))) for s in layout.scene_ids(split)}
    kept = select_estimates(load_results(csv), targets_from_gt(gt, info))
    from dltpose.bop.camera import load_scene_camera
    from dltpose.bop.models_info import load_models_info
    models_dir = ev.models_folder(dataset_dir)
    infos = load_models_info(layout.models_info_path(models_dir))
    ev._init_worker(str(models_dir), infos, sorted({e.obj_id for _, e in kept}), E.vsd_delta_mm("icbin"), E.VSD_TAUS)
    done, t0 = 0, time.perf_counter()
    by_image: dict = {}
    for est_id, e in kept:
        by_image.setdefault((e.scene_id, e.im_id), []).append((est_id, e))
    for (sid, im), es in sorted(by_image.items()):
        if done >= args.naive:
            break
        cam = load_scene_camera(layout.scene_camera_path(layout.scene_dir(split, sid)))[im]
        task = ev.ImageTask(sid, im, str(layout.depth_path(layout.scene_dir(split, sid), im)), cam.depth_scale,
                            cam.K, es, [(g, p.obj_id, p.R, p.t_mm) for g, p in enumerate(gt[sid][im])])
        done += naive_image_errors(task)
    naive = 1000 * (time.perf_counter() - t0) / done
    rows.append({"method": "naive loop", "workers": 1, "estimates": done, "errors_s": naive, "wall_s": naive})
    for r in rows[:-1]:
        r["speedup"] = naive / r["errors_s"] if r["workers"] == 1 else naive / r["wall_s"]
    emit("BOP evaluation: seconds per 1,000 estimates (IC-BIN, 640x480)",
         ["method", "workers", "estimates"] + [f"{k}_s" for k in KINDS] + ["errors_s", "wall_s", "speedup", "AR"],
         rows, args.json, note="workers > 1: per-kind seconds are summed over workers; speedup = naive / wall")


if __name__ == "__main__":
    main()
